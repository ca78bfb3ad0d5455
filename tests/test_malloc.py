"""flockrl._malloc: freed update temporaries stay in the heap (no page faults per update)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = r"""
import json, resource
import flockrl, torch
from flockrl.algos import make_learner
from flockrl.buffers import ReplaySample
torch.manual_seed(0)
n, b, o, a = 5, 1024, 34, 2
learner = make_learner("maddpg", n, o, a, torch.device("cpu"))
batch = ReplaySample(indices=torch.zeros(n, b, dtype=torch.long), weights=torch.ones(n, b), obs=torch.randn(n, b, n, o),
              actions=torch.rand(n, b, n, a) * 2 - 1, rewards=torch.randn(n, b),
              next_obs=torch.randn(n, b, n, o), terminated=torch.zeros(n, b))
for _ in range(12):  # the heap grows to its working size
    learner.update(batch)
faults = []
for _ in range(11):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    learner.update(batch)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
# the median update: an occasional update that grows the heap further is not the steady state
print(json.dumps({"tuned": flockrl.MALLOC_TUNED, "faults": sorted(faults)[5]}))
"""


def _probe(tuning: str) -> dict:
    env = {**os.environ, "FLOCKRL_MALLOC_TUNING": tuning, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, check=True,
                         capture_output=True, text=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt is Linux-only")
def test_tuned_heap_avoids_page_faults_per_update() -> None:
    off, on = _probe("0"), _probe("1")
    assert off["tuned"] is False and on["tuned"] is True
    if off["faults"] < 100:  # e.g. transparent huge pages always on: few faults either way
        pytest.skip(f"only {off['faults']:.0f} page faults per update with glibc's defaults")
    # glibc defaults: thousands of fresh pages per paper-sized update; tuned: almost none
    assert on["faults"] < 0.1 * off["faults"], (on, off)
