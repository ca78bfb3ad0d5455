"""The README's formation pictures: the scripted baseline mid-episode, N=5 and N=9.

    python benchmarks/figures.py [--out docs/img]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import imageio.v3 as iio
import torch

from flockrl.baselines import PotentialFieldController
from flockrl.envs import FlockingConfig, FlockingEnv
from flockrl.render import Renderer


def snapshot(n_agents: int, seed: int, step: int, path: Path) -> None:
    cfg = FlockingConfig(n_agents=n_agents)
    env = FlockingEnv(cfg)
    policy = PotentialFieldController(cfg)
    obs = env.reset(seed=seed)
    trail = [env.state.positions[0].clone()]
    for _ in range(step):
        obs, *_ = env.step(policy(obs))
        trail.append(env.state.positions[0].clone())
    r = Renderer(cfg, env.offsets, env.adjacency)
    frame = r.draw(env.state, trails=[t.numpy() for t in trail[-12:]])
    r.close()
    iio.imwrite(path, frame)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="docs/img")
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    snapshot(5, seed=10_003, step=18, path=out / "flock_n5.png")
    snapshot(9, seed=10_003, step=18, path=out / "flock_n9.png")
    print(f"wrote {out / 'flock_n5.png'} and {out / 'flock_n9.png'}")


if __name__ == "__main__":
    main()
