"""The batched, worlds-last env, eager and compiled (``compile=True``), against a plain oracle:
one world and one agent at a time, in float64 NumPy, written straight from the rules in
docs/environment.md.

The env works in float32 with squared distances, so a world is left out of the exact
comparisons on a step where some distance lies within ``AMBIGUOUS`` of a zone's edge, or two
obstacles are that close to equally near one agent (their order is then a matter of rounding).
"""

import math

import numpy as np
import pytest
import torch

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv

AMBIGUOUS = 1e-4


def oracle_step(env: FlockingEnv, state, actions: np.ndarray, prev: list[dict]) -> list[dict]:
    """One step of every world; returns per world: state after the move, reward parts (N, 4),
    flags, events, observation and whether it is ambiguous."""
    c = env.config
    off = env.offsets.double().numpy()
    adj = env.adjacency.numpy()
    wall = env._wall.double().numpy()
    n, m = env.n_agents, env.n_obstacles
    out = []
    for w in range(env.num_envs):
        p = state.positions[w].double().numpy().copy()
        v = state.velocities[w].double().numpy().copy()
        obst = state.obstacles[w].double().numpy()
        goal = state.goal[w].double().numpy()
        near_edge = False
        for i in range(n):
            a = np.clip(actions[w, i].astype(np.float64), -1, 1)
            v[i] = v[i] * (1 - c.damping) + c.force_scale * c.dt * a
            speed = np.hypot(*v[i])
            if speed > c.max_speed:
                v[i] *= c.max_speed / speed
            near_edge |= abs(speed - c.max_speed) < AMBIGUOUS
            p[i] = p[i] + v[i] * c.dt
            for k in range(2):
                if abs(p[i, k]) > wall[k]:
                    p[i, k] = np.sign(p[i, k]) * wall[k]
                    v[i, k] = 0.0
                near_edge |= abs(abs(p[i, k]) - wall[k]) < AMBIGUOUS
        parts = np.zeros((n, 4))
        flags = {"sep": np.zeros((n, n), bool), "obs": np.zeros((n, m), bool),
                 "broken": np.zeros((n, n), bool)}
        obs_rows = []
        for i in range(n):
            to_slot = goal + off[i] - p[i]
            dist = np.hypot(*to_slot)
            in_slot = dist <= c.goal_radius
            near_edge |= abs(dist - c.goal_radius) < AMBIGUOUS
            comm = obst_pen = sep = 0.0
            others = []
            for j in range(n):
                if j == i:
                    continue
                d = np.hypot(*(p[j] - p[i]))
                others.append(p[j] - p[i])
                near_edge |= min(abs(d - c.separation_zone), abs(d - c.comm_range)) < AMBIGUOUS
                if d < c.separation_zone:
                    flags["sep"][i, j] = True
                    sep += -c.penalty_value if c.penalty == "constant" else -(c.separation_zone - d)
                if adj[i, j] and d > c.comm_range:
                    flags["broken"][i, j] = True
                    comm += -c.penalty_value if c.penalty == "constant" else -(d - c.comm_range)
            vecs = [obst[k] - p[i] for k in range(m)]
            dists = [np.hypot(*x) for x in vecs]
            for k, d in enumerate(dists):
                near_edge |= abs(d - c.obstacle_zone) < AMBIGUOUS
                if d < c.obstacle_zone:
                    flags["obs"][i, k] = True
                    obst_pen += -c.penalty_value if c.penalty == "constant" else -(c.obstacle_zone - d)
            ranked = sorted(range(m), key=lambda k: dists[k])
            gaps = np.diff([dists[k] for k in ranked])
            near_edge |= bool(len(gaps) and gaps.min() < AMBIGUOUS)
            goal_term = c.r_goal if in_slot else -dist
            parts[i] = [c.w_goal * goal_term, c.w_comm * comm, c.w_obstacle * obst_pen,
                        c.w_separation * sep]
            obs_rows.append(np.concatenate([v[i], p[i], to_slot, *others, *[vecs[k] for k in ranked]]))
        triu = np.triu(np.ones((n, n), bool), 1)
        events = {
            "collisions": int((flags["sep"] & ~prev[w]["sep"] & triu).sum()),
            "obstacle_hits": int((flags["obs"] & ~prev[w]["obs"]).sum()),
            "lost_links": int((flags["broken"] & ~prev[w]["broken"] & triu).sum()),
        }
        out.append({"positions": p, "velocities": v, "parts": parts, "flags": flags,
                    "events": events, "obs": np.stack(obs_rows), "ambiguous": near_edge})
    return out


def oracle_flags(env: FlockingEnv) -> list[dict]:
    """The zone flags of the env's current state (what a reset starts from)."""
    zero = np.zeros((env.num_envs, env.n_agents, 2), np.float32)
    s = env.state.clone()
    s.velocities.zero_()
    # a zero action on a resting world does not move it: its flags are the state's own
    res = oracle_step(env, s, zero, [{"sep": np.zeros((env.n_agents,) * 2, bool),
                                      "obs": np.zeros((env.n_agents, env.n_obstacles), bool),
                                      "broken": np.zeros((env.n_agents,) * 2, bool)}] * env.num_envs)
    return [r["flags"] for r in res]


@pytest.mark.parametrize("cfg", [
    FlockingConfig(),
    FlockingConfig(penalty="linear", n_agents=9, n_obstacles=6, arena_width=7.0, arena_height=4.0),
    FlockingConfig(n_agents=2, n_obstacles=1, max_steps=7),
], ids=["paper", "linear-N9", "N2-short"])
@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.needs_compiler)],
                         ids=["eager", "compiled"])
def test_env_matches_oracle_over_random_rollouts(cfg: FlockingConfig, compiled: bool) -> None:
    env = FlockingEnv(cfg, num_envs=12, compile=compiled)
    env.reset(seed=3)
    env.state.step[::3] = 2  # some worlds end earlier: resets of part of the batch too
    prev = oracle_flags(env)
    rng = np.random.default_rng(0)
    compared = 0
    for t in range(60):
        # actions beyond [-1, 1] exercise the clipping; a strong drift reaches the walls
        actions = (rng.uniform(-1.3, 1.3, (env.num_envs, env.n_agents, 2))
                   + np.where(t % 20 < 10, 0.8, -0.8)).astype(np.float32)
        before = env.state.clone()
        ref = oracle_step(env, before, actions, prev)
        _, rew, term, trunc, info = env.step(torch.from_numpy(actions))
        done = (term | trunc).numpy()
        for w, r in enumerate(ref):
            if r["ambiguous"]:
                continue
            compared += 1
            np.testing.assert_allclose(info["reward_parts"][w].numpy(), r["parts"], atol=2e-4)
            np.testing.assert_allclose(rew[w].numpy(), r["parts"].sum(1), atol=5e-4)
            np.testing.assert_allclose(info["final_obs"][w].numpy(), r["obs"], atol=2e-5)
            for k, want in r["events"].items():
                assert int(info["events"][k][w]) == want, (t, w, k)
            if not done[w]:
                np.testing.assert_allclose(env.state.positions[w].numpy(), r["positions"], atol=2e-6)
                np.testing.assert_allclose(env.state.velocities[w].numpy(), r["velocities"], atol=2e-6)
        # a world that ended starts from its new episode's flags
        fresh = oracle_flags(env) if done.any() else None
        prev = [fresh[w] if fresh is not None and done[w] else r["flags"] for w, r in enumerate(ref)]
    assert compared > 0.9 * 60 * env.num_envs  # ambiguity is rare


def test_observed_obstacle_order_breaks_ties_by_index() -> None:
    """Obstacles at equal distances (here: on top of each other) keep their index order."""
    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=4), num_envs=2)
    st = env.state.clone()
    st.positions[:] = torch.tensor([[0.0, 0.0], [0.45, 0.0]])
    st.velocities.zero_()
    st.obstacles[:] = torch.tensor([[2.0, 0.0], [1.0, 0.5], [2.0, 0.0], [0.0, 1.0]])
    obs = env.set_state(st)
    near = obs[0, 0, 8:].view(4, 2)
    # distances from agent 0: 2, sqrt(1.25), 2, 1: order 3, 1, then 0 and 2 (a tie) by index
    assert torch.equal(near, torch.tensor([[0.0, 1.0], [1.0, 0.5], [2.0, 0.0], [2.0, 0.0]]))
    rank = env._nearest_rank(torch.tensor([2.0, 1.25, 2.0, 1.0]).view(1, 4, 1))
    assert rank.view(-1).tolist() == [2, 1, 3, 0]


@pytest.mark.needs_compiler
def test_compiled_step_breaks_obstacle_ties_by_index() -> None:
    """The fused kernel orders obstacles like the eager step, ties included."""
    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=4), num_envs=2, compile=True)
    st = env.state.clone()
    st.positions[:] = torch.tensor([[0.0, 0.0], [0.45, 0.0]])
    st.velocities.zero_()
    st.step.zero_()
    st.obstacles[:] = torch.tensor([[2.0, 0.0], [1.0, 0.5], [2.0, 0.0], [0.0, 1.0]])
    env.set_state(st)
    obs = env.step(torch.zeros(2, 2, 2))[0]  # at rest with no force: nothing moves
    assert env.compiled
    near = obs[:, 0, 8:].reshape(2, 4, 2)
    want = torch.tensor([[0.0, 1.0], [1.0, 0.5], [2.0, 0.0], [2.0, 0.0]])
    assert torch.equal(near, want.expand(2, 4, 2))


def oracle_place(cand: np.ndarray, goal: np.ndarray, offsets: np.ndarray, cfg: FlockingConfig,
                 k_near: int) -> np.ndarray:
    """Greedy placement for one world, a loop over candidates (see FlockingEnv._place_obstacles):
    the first candidate that fits (the first obstacle from the first ``k_near``); where none
    does, the least violating, in tiers: no slot inside the obstacle zone before one inside
    it and, for the first obstacle, a near candidate before a far one within a tier."""
    clear = np.array([min(np.sum((q - o) ** 2) for o in np.concatenate([offsets, goal + offsets]))
                      for q in cand.astype(np.float64)])
    base = np.maximum(cfg.obstacle_slot_clearance ** 2 - clear, 0)
    in_zone = clear < cfg.obstacle_zone ** 2
    placed: list[int] = []
    for j in range(cfg.n_obstacles):
        ranked = []
        for k in range(len(cand)):
            if k in placed:
                continue
            sep = min((np.sum((cand[k] - cand[q]) ** 2) for q in placed), default=np.inf)
            deficit = base[k] + max(cfg.obstacle_min_separation ** 2 - sep, 0)
            far = j == 0 and k >= k_near
            ranked.append((2 * in_zone[k] + far, deficit, k))
        fits = [k for tier, deficit, k in ranked if deficit == 0 and not (j == 0 and k >= k_near)]
        placed.append(fits[0] if fits else min(ranked)[2])
    return cand[placed]


@pytest.mark.parametrize("n_obstacles,arena,n_agents", [(10, (5.5, 3.0), 5), (30, (3.0, 2.0), 5),
                                                      (10, (5.5, 3.0), 9)],
                         ids=["paper", "crowded", "nine"])
def test_obstacle_placement_matches_greedy_oracle(n_obstacles: int, arena: tuple, n_agents: int) -> None:
    """The vectorised rounds (first fit by a min over keys, least violating where nothing
    fits) pick the same candidates as a plain greedy loop; the crowded arena forces the
    least-violating branch, and nine agents' slots put candidates inside the zone."""
    cfg = FlockingConfig(n_agents=n_agents, n_obstacles=n_obstacles, arena_width=arena[0],
                         arena_height=arena[1])
    env = FlockingEnv(cfg, num_envs=6)
    g = torch.Generator().manual_seed(5)
    half = torch.tensor(arena) / 2
    cand = (torch.rand(6, 48, 2, generator=g) * 2 - 1) * half
    goal = env.state.goal
    got = env._place_obstacles(cand, goal, k_near=8).double().numpy()
    for w in range(6):
        want = oracle_place(cand[w].numpy(), goal[w].numpy(), env.offsets.numpy(), cfg, 8)
        np.testing.assert_allclose(got[w], want, atol=1e-6)


@pytest.mark.needs_compiler
def test_compiled_step_rejects_nonfinite_actions_and_keeps_the_state() -> None:
    # the worlds of the compiled 'paper' oracle test: the same kernels, compiled once per run
    env = FlockingEnv(FlockingConfig(), num_envs=12, compile=True)
    env.reset(seed=0)
    env.step(torch.full((12, 5, 2), 0.5))
    before, flags = env.state.clone(), env._in_sep.clone()
    for value in (math.nan, math.inf):
        bad = torch.zeros(12, 5, 2)
        bad[1, 2, 0] = value
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step(bad)
        for name in ("positions", "velocities", "obstacles", "goal", "step"):
            assert torch.equal(getattr(env.state, name), getattr(before, name)), name
        assert torch.equal(env._in_sep, flags)


@pytest.mark.needs_compiler
@pytest.mark.parametrize("cfg,num_envs,seeds", [
    # the paper's worlds at the oracle test's 12, so the compiled kernels are the ones built
    # there (inductor's cache): 30 resets of 12 worlds need the fallback about 11 times
    (FlockingConfig(), 12, 30),
    (FlockingConfig(obstacle_layout="uniform"), 256, 3),
    (FlockingConfig(obstacle_min_separation=0.0), 256, 3),
    (FlockingConfig(n_agents=2, n_obstacles=14, arena_width=2.6, arena_height=1.8), 300, 3),
    (FlockingConfig(n_agents=9), 256, 3),
], ids=["band", "uniform", "no-separation", "crowded", "nine"])
def test_compiled_reset_gives_the_eager_episodes(cfg: FlockingConfig, num_envs: int, seeds: int) -> None:
    """The compiled reset draws the same numbers and places the same obstacles, bit for bit,
    also where no candidate fits and the least violating one is taken (a few percent of the
    worlds at the paper's settings; in the crowded arena nearly all, which the compiled path
    redoes in three padded chunks of 128); its first observation and zone flags are the
    eager ones."""
    eager = FlockingEnv(cfg, num_envs=num_envs)
    fused = FlockingEnv(cfg, num_envs=num_envs, compile=True)
    fallbacks = 0
    least_violating = eager._least_violating

    def counting(*args):
        nonlocal fallbacks
        pick = least_violating(*args)
        fallbacks += int(pick.numel())
        return pick

    eager._least_violating = counting
    for seed in range(seeds):
        obs_eager, obs_fused = eager.reset(seed=seed), fused.reset(seed=seed)
        assert torch.equal(eager.state.obstacles, fused.state.obstacles)
        assert torch.equal(eager.state.goal, fused.state.goal)
        torch.testing.assert_close(obs_fused, obs_eager, rtol=0, atol=1e-6)
        for flags in ("_in_sep", "_in_obs", "_broken"):
            assert torch.equal(getattr(eager, flags), getattr(fused, flags)), flags
    assert fallbacks > (0.8 * seeds * num_envs if cfg.n_obstacles == 14 else 3)  # needed, and matched


@pytest.mark.needs_compiler
def test_compiled_step_observes_the_k_nearest_obstacles() -> None:
    """With observed_obstacles=K the fused kernel's observation is the eager one."""
    cfg = FlockingConfig(observed_obstacles=3)
    eager, fused = FlockingEnv(cfg, num_envs=8), FlockingEnv(cfg, num_envs=8, compile=True)
    a, b = eager.reset(seed=1), fused.reset(seed=1)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
        act = torch.rand(8, 5, 2, generator=g) * 2 - 1
        a, b = eager.step(act)[0], fused.step(act)[0]
    assert fused.compiled and a.shape == (8, 5, 6 + 8 + 6)
    torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
