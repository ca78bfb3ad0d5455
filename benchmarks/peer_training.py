"""A peer's whole training run on MPE simple_spread, timed, and its policy evaluated on the
episodes ``flockrl evaluate`` uses: AgileRL's MATD3 or MADDPG at flockrl's settings.

    python benchmarks/peer_training.py --algo matd3 --seed 0 --out runs/agilerl-matd3-s0

Needs the ``[bench]`` extra (agilerl, mpe2). The loop is AgileRL's own off-policy loop
(``agilerl.training.train_multi_agent_off_policy``) without its evolutionary parts: one
``simple_spread_v4`` world with continuous actions (as openai/maddpg runs it), Gaussian
exploration noise 0.1, a uniform replay of 10^6 transitions, one ``learn()`` per 100 env steps
once ``--learning-starts`` steps are stored, batch 1024, lr 1e-2 for actors and critics,
gamma 0.95, tau 0.01, two hidden layers of 64 and (MATD3) actors every second update: the
values ``flockrl train --env mpe2:simple_spread_v4`` uses (``sweeps/simple-spread.yaml``).
Differences that remain, by the peer's design: one batch for all agents (no per-agent
prioritized replay: compare with ``flockrl train --no-per``), no uniform random actions before
learning starts, no action regulariser, no gradient clipping, and AgileRL 2.58's
``MATD3.learn`` takes the target actors' actions without target policy smoothing.

Writes ``OUT/result.json``: the training's wall seconds (the loop only; the validations are
timed apart, ``validation_seconds``: flockrl's ``wall_time.txt`` holds both), env steps and ``learn()`` calls; the validation curve (``--val-episodes``
episodes seeded from 20000 every ``--val-every`` episodes, as flockrl validates); and the final
policy's return on ``--eval-episodes`` episodes seeded 10000, 10001, ... (the mean over agents
of each episode's summed reward, with a 95% bootstrap interval), which is what ``flockrl
evaluate RUN`` reports for a flockrl run on the same env (``eval.json``'s ``return``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch


def make_agent(algo: str, env: Any, seed: int, batch_size: int = 1024) -> Any:
    from agilerl.algorithms import MADDPG, MATD3

    torch.manual_seed(seed)
    np.random.seed(seed)
    ids = list(env.possible_agents)
    kwargs: dict[str, Any] = {
        "observation_spaces": [env.observation_space(a) for a in ids],
        "action_spaces": [env.action_space(a) for a in ids],
        "agent_ids": ids,
        "O_U_noise": False,
        "expl_noise": 0.1,
        "net_config": {"encoder_config": {"hidden_size": [64, 64]}},
        "batch_size": batch_size,
        "lr_actor": 1e-2,
        "lr_critic": 1e-2,
        "learn_step": 100,
        "gamma": 0.95,
        "tau": 0.01,
        "device": "cpu",
    }
    return MATD3(**kwargs, policy_freq=2) if algo == "matd3" else MADDPG(**kwargs)


def _batched(d: dict[str, Any]) -> dict[str, np.ndarray]:
    """One world's per-agent values with a leading world axis of 1 (AgileRL's vector layout)."""
    return {k: np.asarray(v, dtype=np.float32)[None] for k, v in d.items()}


def episode_returns(agent: Any, make_env: Any, seeds: range) -> np.ndarray:
    """``(len(seeds), N)``: each agent's summed reward in the episode seeded ``s``, the policy
    acting without noise."""
    agent.set_training_mode(False)
    env = make_env()
    out = []
    for s in seeds:
        obs, info = env.reset(seed=s)
        total = np.zeros(len(env.possible_agents))
        while env.agents:
            action, _ = agent.get_action(obs=_batched(obs), infos=info)
            obs, rew, _, _, info = env.step({a: action[a][0] for a in env.agents})
            total += [rew[a] for a in env.possible_agents]
        out.append(total)
    agent.set_training_mode(True)
    return np.array(out)


def bootstrap(x: np.ndarray, seed: int = 0, n: int = 2000) -> list[float]:
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), (n, len(x)))].mean(1)
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def train(args: argparse.Namespace) -> dict[str, Any]:
    from agilerl.components.data import MultiAgentTransition, transition_to_tensordict
    from agilerl.components.replay_buffer import ReplayBuffer
    from agilerl.components.sampler import Sampler
    from mpe2 import simple_spread_v4

    make_env = lambda: simple_spread_v4.parallel_env(continuous_actions=True)
    env = make_env()
    agent = make_agent(args.algo, env, args.seed, args.batch_size)
    memory = ReplayBuffer(max_size=1_000_000, device="cpu")
    sample = Sampler(memory=memory).sample
    agent.set_training_mode(True)
    steps = learns = 0
    train_s = val_s = 0.0
    curve: list[dict[str, float]] = []
    t0 = time.perf_counter()
    for ep in range(1, args.episodes + 1):
        obs, info = env.reset(seed=args.seed * 10_000_000 + ep)
        obs = _batched(obs)
        while env.agents:
            action, raw = agent.get_action(obs=obs, infos=info)
            nxt, rew, term, _, info = env.step({a: action[a][0] for a in env.agents})
            nxt = _batched(nxt)
            tr = transition_to_tensordict(MultiAgentTransition(
                obs=obs, action=raw, reward=_batched(rew), next_obs=nxt,
                done=_batched({a: float(t) for a, t in term.items()})))
            tr.batch_size = torch.Size([1])
            memory.add(tr)
            steps += 1
            if steps % 100 == 0 and len(memory) >= args.batch_size and steps > args.learning_starts:
                agent.learn(sample(args.batch_size))
                learns += 1
            obs = nxt
        agent.reset_action_noise([0])
        if args.val_every and ep % args.val_every == 0:
            t1 = time.perf_counter()
            train_s += t1 - t0
            r = episode_returns(agent, make_env, range(20_000, 20_000 + args.val_episodes))
            curve.append({"episode": ep, "env_steps": steps, "reward_total": float(r.mean())})
            print(f"episode {ep}: validation return {r.mean():.2f} ({train_s:.0f} s)", flush=True)
            t0 = time.perf_counter()
            val_s += t0 - t1
    train_s += time.perf_counter() - t0
    r = episode_returns(agent, make_env, range(10_000, 10_000 + args.eval_episodes))
    per_ep = r.mean(1)
    return {
        "peer": "agilerl", "algo": args.algo, "seed": args.seed, "episodes": args.episodes,
        "env": {"env": "mpe2:simple_spread_v4", "env_kwargs": {"continuous_actions": True}},
        "batch_size": args.batch_size, "learning_starts": args.learning_starts,
        "train_seconds": train_s, "validation_seconds": val_s, "env_steps": steps, "learn_calls": learns,
        "threads": torch.get_num_threads(), "validation": curve,
        "eval": {"episodes": args.eval_episodes, "seed": 10_000,
                 "return": {"mean": float(per_ep.mean()), "ci95": bootstrap(per_ep)},
                 "return_per_agent": [float(v) for v in r.mean(0)]},
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=["matd3", "maddpg"], default="matd3")
    p.add_argument("--episodes", type=int, default=60_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--learning-starts", type=int, default=1024 * 25,
                   help="env steps stored before the first learn() (flockrl's default: batch x "
                        "episode length)")
    p.add_argument("--val-every", type=int, default=5000)
    p.add_argument("--val-episodes", type=int, default=200)
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--out", required=True, help="folder for result.json")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    res = train(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "result.json.tmp"
    tmp.write_text(json.dumps(res, indent=2))
    tmp.replace(out / "result.json")
    print(f"{res['algo']} seed {res['seed']}: {res['train_seconds']:.0f} s of training, "
          f"{res['learn_calls']} learn() calls; return {res['eval']['return']['mean']:.2f} "
          f"{res['eval']['return']['ci95']} on {res['eval']['episodes']} episodes")
    return res


if __name__ == "__main__":
    main()
