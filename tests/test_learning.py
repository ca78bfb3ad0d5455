"""A short real training run must clear a margin over random actions (behavioural test)."""

from pathlib import Path

import pytest
import torch

from flockrl.evaluate import evaluate
from flockrl.nets import native_bf16
from flockrl.train import resolve_config, train

NATIVE_BF16 = native_bf16(torch.device("cpu"))


@pytest.mark.parametrize("precision", [
    "fp32",
    # without native bf16 products autocast emulates them: a 2.5x longer test (AVX2 EPYC)
    pytest.param("bf16", marks=pytest.mark.skipif(
        not NATIVE_BF16, reason="this CPU has no native bf16 matmuls (AVX512-BF16 or AMX)")),
])
def test_quick_matd3_beats_random_on_two_agents(tmp_path: Path, precision: str) -> None:
    # the quick preset's algorithm and schedule, a smaller budget: ~20 s on one core
    cfg, env = resolve_config("quick", {"episodes": 800, "learning_starts": 2000, "train_every": 20,
                                        "batch_size": 256, "buffer_size": 50_000, "progress": False,
                                        "tensorboard": False, "bias_every": 10**6,
                                        "precision": precision},
                              {"n_agents": 2, "n_obstacles": 0})
    train(cfg, env, tmp_path)
    learned = evaluate(tmp_path, episodes=200, seed=10_000)
    random = evaluate(tmp_path, policy="random", episodes=200, seed=10_000)
    # measured: learned about -175, random about -385; distance to slot 0.44 vs 2.5
    assert learned["return"]["ci95"][0] > random["return"]["ci95"][1] + 100
    assert learned["final_slot_distance"]["mean"] < 0.4 * random["final_slot_distance"]["mean"]
