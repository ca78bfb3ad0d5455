"""The same results on an accelerator as on the CPU: the world, the updates, a run that is killed,
resumed and evaluated elsewhere.

These run against ``FLOCKRL_TEST_DEVICE`` (e.g. ``cuda``), else CUDA when it is available, else
the CPU itself: without an accelerator the same comparisons run CPU against CPU, which keeps
them from rotting (``benchmarks/device_check.sh`` runs them on a GPU machine). The device's
random generators draw other numbers than the CPU's, so every comparison starts both sides
from the same state and draws what it needs on the CPU.
"""

import os
from pathlib import Path

import pytest
import torch
from batches import Sample, random_batch

from flockrl.algos import make_learner
from flockrl.config import FlockingConfig
from flockrl.envs import FlockingEnv
from flockrl.evaluate import evaluate, load_learner
from flockrl.runlog import read_csv
from flockrl.train import Trainer, resolve_config, train

DEVICE = os.environ.get("FLOCKRL_TEST_DEVICE") or ("cuda" if torch.cuda.is_available() else "cpu")
ON_CPU = torch.device(DEVICE).type == "cpu"


def _close_fraction(a: torch.Tensor, b: torch.Tensor, atol: float, rtol: float) -> float:
    """The fraction of elements of ``a`` and ``b`` (any devices) within the tolerance."""
    a, b = a.detach().cpu().float(), b.detach().cpu().float()
    return torch.isclose(a, b, atol=atol, rtol=rtol).float().mean().item()


# ------------------------------------------------------------------ the world
def test_new_episodes_from_the_same_draws_agree_with_the_cpu() -> None:
    cfg = FlockingConfig()  # the paper's world: 5 agents, 10 obstacles
    cpu, dev = FlockingEnv(cfg, num_envs=512), FlockingEnv(cfg, num_envs=512, device=DEVICE)
    bits = torch.empty(512, cpu._draw_words, dtype=torch.int64).random_(
        generator=torch.Generator().manual_seed(3))
    goal_c, obst_c = cpu._episodes(bits)
    goal_d, obst_d = dev._episodes(bits.to(dev.device))
    assert goal_d.device.type == torch.device(DEVICE).type
    # placement compares distances, so a world within rounding of a threshold may differ
    assert _close_fraction(goal_c, goal_d, 1e-5, 1e-5) > 0.995
    assert _close_fraction(obst_c, obst_d, 1e-5, 1e-5) > 0.99


def test_a_seed_gives_the_same_episodes_on_the_device() -> None:
    """Episodes are drawn on the CPU whatever the device, so a reset's goals and obstacles, and
    those of the episodes that follow, are the CPU's (up to the placement's rounding)."""
    cfg = FlockingConfig()
    cpu, dev = FlockingEnv(cfg, num_envs=256), FlockingEnv(cfg, num_envs=256, device=DEVICE)
    for episode in range(2):
        if episode == 0:
            cpu.reset(seed=7)
            dev.reset(seed=7)
        else:  # the time limit starts every world's second episode
            still = torch.zeros(256, cfg.n_agents, 2)
            for _ in range(cfg.max_steps):
                cpu.step(still)
                dev.step(still.to(dev.device))
            assert int(cpu.state.step.max()) == int(dev.state.step.max()) < cfg.max_steps
        assert _close_fraction(cpu.state.goal, dev.state.goal, 1e-5, 1e-5) > 0.995
        assert _close_fraction(cpu.state.obstacles, dev.state.obstacles, 1e-5, 1e-5) > 0.99


def test_held_out_evaluation_plays_the_same_episodes_on_the_device() -> None:
    for policy in ("baseline", "random"):
        cpu = evaluate(policy=policy, episodes=60, num_envs=30, device="cpu")
        dev = evaluate(policy=policy, episodes=60, num_envs=30, device=DEVICE)
        assert dev["return"]["mean"] == pytest.approx(cpu["return"]["mean"], rel=0.02), policy
        for key in ("in_formation_rate", "success_rate"):  # a rounding may flip an episode
            assert abs(dev[key]["mean"] - cpu[key]["mean"]) <= 2 / 60, (policy, key)


@pytest.mark.parametrize("n_agents,n_obstacles", [(5, 10), (9, 3)])
def test_steps_from_the_same_state_agree_with_the_cpu(n_agents: int, n_obstacles: int) -> None:
    cfg = FlockingConfig(n_agents=n_agents, n_obstacles=n_obstacles)
    cpu = FlockingEnv(cfg, num_envs=256)
    cpu.reset(seed=0)
    dev = FlockingEnv(cfg, num_envs=256, device=DEVICE)
    dev.reset(seed=0)
    obs_c = cpu.set_state(cpu.state.clone())
    obs_d = dev.set_state(cpu.state.clone())
    assert _close_fraction(obs_c, obs_d, 1e-5, 1e-5) == 1.0
    gen = torch.Generator().manual_seed(4)
    events = {}
    for _ in range(20):  # fewer than max_steps: no episode ends, so no device draws
        act = torch.rand(256, n_agents, 2, generator=gen) * 2 - 1
        obs_c, rew_c, term_c, trunc_c, info_c = cpu.step(act)
        obs_d, rew_d, term_d, trunc_d, info_d = dev.step(act.to(dev.device))
        assert obs_d.device.type == torch.device(DEVICE).type
        assert _close_fraction(obs_c, obs_d, 1e-4, 1e-4) > 0.999
        assert _close_fraction(rew_c, rew_d, 1e-4, 1e-4) > 0.999
        assert torch.equal(term_c | trunc_c, (term_d | trunc_d).cpu())
        for k, v in info_c["events"].items():
            events[k] = events.get(k, 0) + (v.cpu() == info_d["events"][k].cpu()).float().mean()
    assert all(v / 20 > 0.999 for v in events.values()), events


def test_the_compiled_step_agrees_with_the_eager_one_on_the_device() -> None:
    if ON_CPU:
        pytest.skip("on the CPU: tests/envs/test_flocking_oracle.py compares the compiled step")
    cfg = FlockingConfig()
    eager = FlockingEnv(cfg, num_envs=128, device=DEVICE)
    fused = FlockingEnv(cfg, num_envs=128, device=DEVICE, compile=True)
    eager.reset(seed=1)
    start = eager.state.clone()
    fused.reset(seed=1)
    fused.set_state(start)
    eager.set_state(start)
    gen = torch.Generator().manual_seed(5)
    for _ in range(10):
        act = (torch.rand(128, 5, 2, generator=gen) * 2 - 1).to(eager.device)
        obs_e, rew_e, *_ = eager.step(act)
        obs_f, rew_f, *_ = fused.step(act)
        assert _close_fraction(obs_e, obs_f, 1e-4, 1e-4) > 0.999
        assert _close_fraction(rew_e, rew_f, 1e-4, 1e-4) > 0.999


# ------------------------------------------------------------------ the updates
def _batch(n: int, b: int, o: int, a: int, device: str) -> Sample:
    return random_batch(n, b, o, a, seed=6, terminal_rate=0.1, device=device)


@pytest.mark.parametrize("algo,share", [("matd3", False), ("maddpg", False), ("matd3", True)])
def test_updates_agree_with_the_cpu(algo: str, share: bool) -> None:
    """One update of critics, actors and targets from the same weights on the same batch.
    What is computed before a step (losses, TD errors, the critics' gradients) agrees to float32
    rounding. Adam's first step moves every weight by about lr * sign(gradient), so a gradient
    within rounding of 0 may move the other way on the other device: the weights, and the actor
    loss computed after the critics' step, are compared element by element, allowing a few."""
    n, o, a, b = 5, 34, 2, 256
    torch.manual_seed(0)
    over = {"target_noise": 0.0, "policy_delay": 1, "share_params": share, "num_units": 64}
    cpu = make_learner(algo, n, o, a, "cpu", **over)
    dev = make_learner(algo, n, o, a, DEVICE, **over)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        getattr(dev, name).load_state_dict(getattr(cpu, name).state_dict())
    out_c = cpu.update(_batch(n, b, o, a, "cpu"))
    out_d = dev.update(_batch(n, b, o, a, DEVICE))
    assert out_c["actor_updated"] and out_d["actor_updated"]
    for key in ("critic_loss", "q_mean", "target_mean", "td_abs"):
        torch.testing.assert_close(out_d[key].cpu(), out_c[key], rtol=1e-4, atol=1e-4, msg=key)
    torch.testing.assert_close(out_d["actor_loss"].cpu(), out_c["actor_loss"], rtol=1e-3, atol=1e-3)
    for p, q in zip(cpu.critic.parameters(), dev.critic.parameters(), strict=True):
        torch.testing.assert_close(q.grad.cpu(), p.grad, rtol=1e-3, atol=1e-6)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for p, q in zip(getattr(cpu, name).parameters(), getattr(dev, name).parameters(), strict=True):
            assert q.device.type == torch.device(DEVICE).type
            assert _close_fraction(q, p, 1e-5, 1e-4) > 0.999, name
            if p.grad is not None:
                assert _close_fraction(q.grad, p.grad, 1e-6, 1e-3) > 0.999, name


def test_a_bf16_update_on_the_device_stays_close_to_fp32() -> None:
    if ON_CPU:
        pytest.skip("on the CPU: tests/algos/test_matd3.py compares bf16 with fp32")
    n, o, a, b = 5, 34, 2, 256
    torch.manual_seed(0)
    fp32 = make_learner("matd3", n, o, a, DEVICE, target_noise=0.0)
    bf16 = make_learner("matd3", n, o, a, DEVICE, target_noise=0.0, precision="bf16")
    for name in ("actor", "critic", "actor_target", "critic_target"):
        getattr(bf16, name).load_state_dict(getattr(fp32, name).state_dict())
    batch = _batch(n, b, o, a, DEVICE)
    out32, out16 = fp32.update(batch), bf16.update(batch)
    assert out16["critic_loss"].dtype == torch.float32
    torch.testing.assert_close(out16["critic_loss"], out32["critic_loss"], rtol=0.05, atol=0.05)


# ------------------------------------------------------------------ a run
TINY = {"episodes": 24, "num_envs": 4, "batch_size": 32, "buffer_size": 2000, "learning_starts": 200,
        "train_every": 20, "checkpoint_every": 8, "bias_every": 12, "bias_worlds": 2,
        "progress": False, "tensorboard": False, "num_units": 16, "checkpoint_buffer": True}


def test_a_run_on_the_device_is_killed_resumed_and_evaluated_on_the_cpu(tmp_path: Path) -> None:
    cfg, env = resolve_config(None, {**TINY, "device": DEVICE},
                              {"n_agents": 3, "n_obstacles": 2, "max_steps": 10})
    t = Trainer(cfg, env, tmp_path)
    while t.episodes < 12:
        t.step()
    t.save("latest")
    while t.episodes < 20:  # rows the checkpoint does not know of, then a kill
        t.step()
    t.metrics.flush()
    del t
    train(cfg, env, tmp_path, resume=True)  # loads with map_location=DEVICE
    eps = read_csv(tmp_path / "metrics.csv")["episode"]
    assert eps == [float(e) for e in range(1, 25)], "every episode exactly once"
    learner, *_ = load_learner(tmp_path, device="cpu")  # trained on the device, loaded here
    assert next(learner.actor.parameters()).device.type == "cpu"
    res = evaluate(tmp_path, episodes=20, device="cpu")
    assert res["episodes"] == 20
