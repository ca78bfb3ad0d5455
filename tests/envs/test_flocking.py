"""Behaviour of the batched world: shapes, dynamics, each reward term, events, seeding, errors."""

import math

import pytest
import torch

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import FlockingEnv, WorldState

W = (1.5, 0.315, 2.588, 1.187)


def place(env: FlockingEnv, positions, obstacles=None, goal=(2.0, 0.0), velocities=None, step=0):
    e, n, m = env.num_envs, env.n_agents, env.n_obstacles
    pos = torch.as_tensor(positions, dtype=torch.float32).expand(e, n, 2).clone()
    obs_c = (torch.as_tensor(obstacles, dtype=torch.float32).expand(e, m, 2).clone()
             if obstacles is not None else torch.full((e, m, 2), 2.7))
    vel = (torch.zeros(e, n, 2) if velocities is None
           else torch.as_tensor(velocities, dtype=torch.float32).expand(e, n, 2).clone())
    st = WorldState(pos, vel, obs_c, torch.tensor(goal, dtype=torch.float32).expand(e, 2).clone(),
                    torch.full((e,), step, dtype=torch.long))
    return env.set_state(st)


def test_shapes_dtypes_and_spaces() -> None:
    env = FlockingEnv(num_envs=3)
    obs = env.reset(seed=0)
    assert obs.shape == (3, 5, 34) and obs.dtype == torch.float32
    assert env.obs_dim == 34 and env.act_dim == 2
    assert env.observation_space.shape == (34,) and env.action_space.shape == (2,)
    obs, rew, term, trunc, info = env.step(torch.zeros(3, 5, 2))
    assert rew.shape == (3, 5) and rew.dtype == torch.float32
    assert term.shape == trunc.shape == (3,) and term.dtype == torch.bool
    assert info["reward_parts"].shape == (3, 5, 4)
    assert torch.allclose(info["reward_parts"].sum(-1), rew)
    for k in ("collisions", "obstacle_hits", "lost_links", "agents_in_slot"):
        assert info["events"][k].shape == (3,)


def test_observation_layout() -> None:
    cfg = FlockingConfig(n_agents=3, n_obstacles=2)
    env = FlockingEnv(cfg)
    pos = [[0.0, 0.0], [0.45, 0.1], [-0.45, -0.2]]
    obs = place(env, pos, obstacles=[[1.5, 0.0], [0.3, 0.0]], goal=(2.0, 0.5),
                velocities=[[0.1, 0.2], [0.0, 0.0], [0.0, 0.0]])[0, 0]
    off0 = env.offsets[0]
    assert torch.allclose(obs[0:2], torch.tensor([0.1, 0.2]))
    assert torch.allclose(obs[2:4], torch.tensor([0.0, 0.0]))
    assert torch.allclose(obs[4:6], torch.tensor([2.0, 0.5]) + off0)
    assert torch.allclose(obs[6:10], torch.tensor([0.45, 0.1, -0.45, -0.2]))
    # nearest obstacle first
    assert torch.allclose(obs[10:14], torch.tensor([0.3, 0.0, 1.5, 0.0]))


def test_dynamics_and_speed_cap() -> None:
    env = FlockingEnv(FlockingConfig(n_obstacles=0))
    place(env, env.offsets, velocities=[[0.2, 0.0]] * 5)
    env.step(torch.full((1, 5, 2), 0.5) * torch.tensor([1.0, 0.0]))
    # v = 0.2 * 0.75 + 5 * 0.5 * 0.1 = 0.4 ; p = p0 + 0.04
    assert torch.allclose(env.state.velocities[0, :, 0], torch.full((5,), 0.4))
    assert torch.allclose(env.state.positions[0], env.offsets + torch.tensor([0.04, 0.0]), atol=1e-6)
    for _ in range(20):
        env.step(torch.ones(1, 5, 2))
    speed = env.state.velocities.norm(dim=-1)
    assert (speed <= 1.0 + 1e-5).all() and speed.max() > 0.99


def test_walls_clamp_position_and_zero_normal_velocity() -> None:
    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=0))
    wall_x = 5.5 / 2 - 0.1
    place(env, [[wall_x - 0.01, 0.0], [wall_x - 0.5, 0.0]], velocities=[[1.0, 0.5], [0.0, 0.0]], goal=(1.0, 0.0))
    env.step(torch.tensor([[[1.0, 0.0], [0.0, 0.0]]]))
    assert env.state.positions[0, 0, 0].item() == pytest.approx(wall_x)
    assert env.state.velocities[0, 0, 0].item() == 0.0
    # tangential part kept: v = (1.25, 0.375) rescaled to the speed cap, then v_x zeroed
    assert env.state.velocities[0, 0, 1].item() == pytest.approx(0.375 / math.hypot(1.25, 0.375), rel=1e-5)


def _one_step_parts(env: FlockingEnv, positions, **kw) -> tuple[torch.Tensor, dict]:
    place(env, positions, **kw)
    _, _, _, _, info = env.step(torch.zeros(env.num_envs, env.n_agents, 2))
    return info["reward_parts"][0], info["events"]


def test_goal_term() -> None:
    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=0))
    slots = torch.tensor([2.0, 0.0]) + env.offsets
    # agent 0 within rho_g of its slot, agent 1 at 0.3 from its slot
    pos = torch.stack([slots[0] + torch.tensor([0.05, 0.0]), slots[1] + torch.tensor([0.0, 0.3])])
    parts, ev = _one_step_parts(env, pos)
    assert parts[0, 0].item() == pytest.approx(1.5 * 4.0)
    assert parts[1, 0].item() == pytest.approx(-1.5 * 0.3, abs=1e-5)
    assert ev["agents_in_slot"].item() == 1


def test_comm_separation_obstacle_terms_constant_and_linear() -> None:
    # 3 agents in a line: links 0-1 and 0-2 (spacing 0.45). Put agent 2 at 0.6 (link lost),
    # agent 1 at 0.35 (collision with 0, link kept), an obstacle 0.3 from agent 2.
    for mode in ("constant", "linear"):
        env = FlockingEnv(FlockingConfig(n_agents=3, n_obstacles=1, penalty=mode))
        pos = [[0.0, 0.0], [0.35, 0.0], [-0.6, 0.0]]
        parts, ev = _one_step_parts(env, pos, obstacles=[[-0.6, 0.3]])
        if mode == "constant":
            assert parts[:, 1].tolist() == pytest.approx([-10 * W[1], 0.0, -10 * W[1]])
            assert parts[:, 3].tolist() == pytest.approx([-10 * W[3], -10 * W[3], 0.0])
            assert parts[:, 2].tolist() == pytest.approx([0.0, 0.0, -10 * W[2]])
        else:
            assert parts[:, 1].tolist() == pytest.approx([-0.1 * W[1], 0.0, -0.1 * W[1]], abs=1e-5)
            assert parts[:, 3].tolist() == pytest.approx([-0.05 * W[3], -0.05 * W[3], 0.0], abs=1e-5)
            assert parts[:, 2].tolist() == pytest.approx([0.0, 0.0, -0.1 * W[2]], abs=1e-5)
        # set_state counts the placed configuration as already inside the zones: no new events
        assert ev["collisions"].item() == 0 and ev["lost_links"].item() == 0


def test_events_count_entries_not_steps() -> None:
    env = FlockingEnv(FlockingConfig(n_agents=2, n_obstacles=1, max_steps=50))
    # agent 1 flies into agent 0 and through the obstacle's zone, then stays
    place(env, [[0.0, 0.0], [0.6, 0.0]], obstacles=[[0.3, 0.3]], goal=(1.0, 0.0))
    coll = hits = lost = 0
    for t in range(6):
        a = torch.tensor([[[0.0, 0.0], [-1.0, 0.0]]]) if t < 2 else torch.zeros(1, 2, 2)
        _, _, _, _, info = env.step(a)
        coll += info["events"]["collisions"].item()
        hits += info["events"]["obstacle_hits"].item()
        lost += info["events"]["lost_links"].item()
    d = (env.state.positions[0, 0] - env.state.positions[0, 1]).norm().item()
    assert d < 0.4
    assert coll == 1  # one pair entered the zone once, although it stays inside
    assert hits == 1
    assert lost == 0  # the link was broken at placement (0.6 > 0.5): not a new event


def test_truncation_reset_and_final_obs() -> None:
    env = FlockingEnv(FlockingConfig(max_steps=5), num_envs=2)
    env.reset(seed=1)
    for t in range(5):
        obs, _, term, trunc, info = env.step(torch.ones(2, 5, 2) * 0.3)
        assert not term.any()
        if t < 4:
            assert not trunc.any() and "episode" not in info
    assert trunc.all()
    assert (env.state.step == 0).all()
    # the returned obs is the new episode's first one: agents back at the start formation
    assert torch.allclose(obs[:, :, 2:4], env.offsets.expand(2, -1, -1))
    assert not torch.allclose(info["final_obs"][:, :, 2:4], obs[:, :, 2:4])
    assert (info["episode"]["length"] == 5).all()
    assert info["episode"]["reward_parts"].shape == (2, 5, 4)


def test_episode_totals_match_step_sums() -> None:
    env = FlockingEnv(FlockingConfig(max_steps=10), num_envs=4)
    env.reset(seed=2)
    g = torch.Generator().manual_seed(0)
    total = torch.zeros(4, 5, 4)
    ev = torch.zeros(4, 3, dtype=torch.long)
    for _ in range(10):
        _, _, _, _, info = env.step(torch.rand(4, 5, 2, generator=g) * 2 - 1)
        total += info["reward_parts"]
        ev += torch.stack([info["events"][k] for k in ("collisions", "obstacle_hits", "lost_links")], 1)
    assert torch.allclose(info["episode"]["reward_parts"], total, atol=1e-4)
    assert torch.equal(info["episode"]["collisions"], ev[:, 0])
    assert torch.equal(info["episode"]["lost_links"], ev[:, 2])


EPISODE_EVENTS = ("collisions", "obstacle_hits", "lost_links")


def test_partial_resets_keep_each_worlds_totals() -> None:
    """Worlds that end at different steps (step counters staggered, so only some worlds reset
    in a step): at every world that ends, ``info["episode"]`` equals an oracle kept outside the
    env, per world and zeroed only where that world ended: the sums of ``info["reward_parts"]``
    and of the per-step event counts, the step counter (from the world's counter at the start),
    and, from the final observation's positions p_i and the goal before the step,
    final_slot_distance = mean_i |goal + offset_i - p_i| and agents_in_slot = #{i: that
    distance <= goal_radius}. Worlds that ended start afresh: step 0, at rest in the start
    formation. Agents 0 and 1 fly at their nearest obstacle and worlds 0 and 3 start with the
    goal at (or 0.12 from) the start formation, so hits and agents in slot occur (and agents
    between goal_radius and twice it), not only zeros."""
    cfg = FlockingConfig(max_steps=7)
    e, n = 6, cfg.n_agents
    env = FlockingEnv(cfg, num_envs=e)
    env.reset(seed=1)
    st = env.state.clone()
    st.step[::3] = 4  # worlds 0 and 3 end 3 steps before the others, every episode
    st.goal[0] = 0.0  # world 0 ends with agents in their slots,
    st.goal[3] = torch.tensor([0.12, 0.0])  # world 3 with agents just outside goal_radius
    obs = env.set_state(st)
    parts = torch.zeros(e, n, 4)
    events = torch.zeros(e, 3, dtype=torch.long)
    length = st.step.clone()
    g = torch.Generator().manual_seed(0)
    seen = {"partial": 0, "ends": 0, **{k: 0 for k in (*EPISODE_EVENTS, "agents_in_slot")}}
    k_obs = 6 + 2 * (n - 1)  # the nearest obstacle's vector in the observation
    for t in range(30):
        a = torch.rand(e, n, 2, generator=g) * 2 - 1
        to = obs[:, :2, k_obs:k_obs + 2]
        a[:, :2] = to / to.norm(dim=-1, keepdim=True)
        goal, steps_before = env.state.goal.clone(), env.state.step.clone()
        obs, _, term, trunc, info = env.step(a)
        parts += info["reward_parts"]
        events += torch.stack([info["events"][k] for k in EPISODE_EVENTS], 1)
        length += 1
        done = term | trunc
        assert torch.equal(done, steps_before + 1 == cfg.max_steps) and not term.any()
        if not done.any():
            assert "episode" not in info
            continue
        seen["partial"] += int(done.sum()) < e
        ep = info["episode"]
        final = info["final_obs"]
        for w in done.nonzero().flatten().tolist():
            msg = f"step {t} world {w}"
            torch.testing.assert_close(ep["reward_parts"][w], parts[w], rtol=0, atol=1e-4, msg=msg)
            for i, k in enumerate(EPISODE_EVENTS):
                assert int(ep[k][w]) == int(events[w, i]), (msg, k)
                seen[k] += int(events[w, i])
            assert int(ep["length"][w]) == int(length[w]), msg
            dist = (goal[w] + env.offsets - final[w, :, 2:4]).norm(dim=-1)  # (N,)
            got = float(ep["final_slot_distance"][w])
            assert got == pytest.approx(float(dist.mean()), abs=1e-5), msg
            assert int(ep["agents_in_slot"][w]) == int((dist <= cfg.goal_radius).sum()), msg
            seen["agents_in_slot"] += int(ep["agents_in_slot"][w])
            seen["ends"] += 1
        parts[done], events[done], length[done] = 0, 0, 0
        # the worlds that ended restart; the others go on where they were
        assert torch.equal(env.state.step, torch.where(done, 0, steps_before + 1))
        assert torch.equal(env.state.positions[done], env.offsets.expand(int(done.sum()), -1, -1))
        assert (env.state.velocities[done] == 0).all()
        assert torch.equal(obs[done][..., 2:4], env.state.positions[done])  # their first obs
        assert (obs[done][..., 0:2] == 0).all()
        assert torch.equal(obs[~done], final[~done])
    assert seen["ends"] == 24 and seen["partial"] == 8
    assert min(seen[k] for k in (*EPISODE_EVENTS, "agents_in_slot")) > 0, seen


def test_seeding_is_deterministic() -> None:
    def run(seed: int) -> torch.Tensor:
        env = FlockingEnv(num_envs=8)
        obs = [env.reset(seed=seed)]
        g = torch.Generator().manual_seed(5)
        for _ in range(120):  # crosses two automatic resets
            obs.append(env.step(torch.rand(8, 5, 2, generator=g) * 2 - 1)[0])
        return torch.stack(obs)

    a, b, c = run(7), run(7), run(8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def _band_coords(env: FlockingEnv) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection fraction t along start->goal and lateral distance of every obstacle, (E, M)."""
    s = env.state
    length = s.goal.norm(dim=-1, keepdim=True)
    u = s.goal / length
    t = (s.obstacles * u[:, None]).sum(-1) / length
    lat = (s.obstacles[..., 0] * u[:, None, 1] - s.obstacles[..., 1] * u[:, None, 0]).abs()
    return t, lat


def _clearances(env: FlockingEnv) -> tuple[torch.Tensor, torch.Tensor]:
    s, e = env.state, env.num_envs
    slots = torch.cat([env.offsets.expand(e, -1, -1), s.goal[:, None] + env.offsets], 1)
    clear = torch.cdist(s.obstacles, slots).amin((1, 2))
    sep = (torch.cdist(s.obstacles, s.obstacles) + torch.eye(env.n_obstacles) * 9).amin((1, 2))
    return clear, sep


@pytest.mark.parametrize("min_sep", [0.3, 0.9])
def test_obstacle_band_constraints(min_sep: float) -> None:
    cfg = FlockingConfig(obstacle_min_separation=min_sep)
    env = FlockingEnv(cfg, num_envs=512)
    env.reset(seed=0)
    assert (env.state.goal.norm(dim=-1) >= cfg.min_goal_distance - 1e-5).all()
    t, lat = _band_coords(env)
    in_band = (t >= cfg.obstacle_band_start - 1e-4) & (t <= cfg.obstacle_band_end + 1e-4) & (
        lat <= cfg.obstacle_band + 1e-4)
    # the first obstacle always lies on the flock's path
    assert in_band[:, 0].all() and (lat[:, 0] <= cfg.obstacle_near_segment + 1e-4).all()
    clear, sep = _clearances(env)
    assert (clear >= cfg.obstacle_slot_clearance - 1e-4).float().mean() > 0.97
    if min_sep == 0.3:  # dense: the band holds all ten
        assert in_band.float().mean() > 0.97
        assert (sep >= min_sep - 1e-4).float().mean() > 0.99
    else:  # default: the band fills up to its capacity, the rest spill over the arena
        assert 3.0 < in_band.float().sum(1).mean() < 9.0
        assert (sep >= min_sep - 1e-4).float().mean() > 0.85


def test_uniform_layout_spreads_obstacles() -> None:
    """Over 512 worlds (seed 0), statistics that tell the layouts apart, measured against the
    band geometry of the config: the fraction of obstacles inside the band (uniform ~0.16 =
    roughly the band's share of the arena, band ~0.37) and the fraction of worlds whose first
    obstacle lies farther than ``obstacle_near_segment`` from the start->goal segment (uniform
    ~0.86, band 0: its first obstacle is on the flock's path). The band layout is measured
    alongside, so the thresholds are shown to separate the two."""
    stats = {}
    for layout in ("uniform", "band"):
        cfg = FlockingConfig(obstacle_layout=layout)
        env = FlockingEnv(cfg, num_envs=512)
        env.reset(seed=0)
        t, lat = _band_coords(env)  # (E, M)
        in_band = ((t >= cfg.obstacle_band_start) & (t <= cfg.obstacle_band_end)
                   & (lat <= cfg.obstacle_band))
        off_path = lat[:, 0] > cfg.obstacle_near_segment + 1e-4
        stats[layout] = (in_band.float().mean().item(), off_path.float().mean().item())
        if layout == "uniform":  # spread over the whole arena width
            o = env.state.obstacles
            assert o[..., 0].min() < -2.0 and o[..., 0].max() > 2.0
    (u_band, u_off), (b_band, b_off) = stats["uniform"], stats["band"]
    assert u_band < 0.25 and u_off > 0.5, stats
    assert b_band > 0.25 and b_off < 0.5, stats


@pytest.mark.parametrize("field,value", [
    ("n_agents", 1), ("comm_range", -0.5), ("separation_zone", 0.5), ("formation_spacing", 0.6),
    ("penalty", "quadratic"), ("arena_height", 0.9), ("damping", 1.0), ("dt", float("nan")),
])
def test_bad_config_names_the_field(field: str, value) -> None:
    with pytest.raises(ValueError, match=field if field not in ("separation_zone",) else "formation_spacing"):
        FlockingConfig(**{field: value})


def test_bad_actions() -> None:
    env = FlockingEnv(num_envs=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((2, 5, 2), math.nan))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((2, 5, 2), math.inf))
    # out-of-range finite actions are clipped: identical to a = 1
    st = env.state.clone()
    env.step(torch.full((2, 5, 2), 7.0))
    p_big = env.state.positions.clone()
    env.set_state(st)
    env.step(torch.ones(2, 5, 2))
    assert torch.allclose(env.state.positions, p_big)


def test_compile_flag_must_be_a_bool() -> None:
    with pytest.raises(TypeError, match="compile"):
        FlockingEnv(num_envs=2, compile="yes")  # type: ignore[arg-type]


def test_set_state_rejects_bad_shapes() -> None:
    env = FlockingEnv(num_envs=2)
    st = env.state.clone()
    st.positions = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match="positions"):
        env.set_state(st)


def test_a_failed_compilation_says_how_to_do_without_it() -> None:
    from torch._inductor.exc import InductorError

    from flockrl.envs.flocking import _compiled_call

    def no_compiler(*args):
        raise InductorError(RuntimeError("no C++ compiler"), None)

    with pytest.raises(RuntimeError, match="compile=False"):
        _compiled_call(no_compiler, 1)
    assert not getattr(no_compiler, "_flockrl_compiled", False)  # the next call tries again

    def fine(x):
        return x + 1

    assert _compiled_call(fine, 1) == 2 and fine._flockrl_compiled


def test_even_parallel_loops_is_scoped() -> None:
    """The loop-parallelism heuristic replaces inductor's only inside the block, also when the
    block raises."""
    cpp = pytest.importorskip("torch._inductor.codegen.cpp")
    from flockrl.envs.fused import even_parallel_loops

    stock = cpp.CppKernel.decide_parallel_depth
    with even_parallel_loops():
        assert cpp.CppKernel.decide_parallel_depth is not stock
    assert cpp.CppKernel.decide_parallel_depth is stock
    with pytest.raises(KeyError), even_parallel_loops():
        raise KeyError("inside")
    assert cpp.CppKernel.decide_parallel_depth is stock


@pytest.mark.parametrize("k", [0, 1, 3])
def test_observing_the_k_nearest_obstacles_cuts_the_full_observation(k: int) -> None:
    """observed_obstacles=K only shortens the observation to the K nearest obstacles: the same
    worlds, rewards and events as observing all M, and the first 6 + 2 (N - 1) + 2 K numbers
    of the full observation."""
    full_cfg = FlockingConfig(n_agents=3, n_obstacles=4)
    cfg = full_cfg.replace(observed_obstacles=k)
    assert cfg.obs_dim == 6 + 2 * 2 + 2 * k and full_cfg.n_observed_obstacles == 4
    full, part = FlockingEnv(full_cfg, num_envs=16), FlockingEnv(cfg, num_envs=16)
    assert part.observation_space.shape == (cfg.obs_dim,)
    a, b = full.reset(seed=3), part.reset(seed=3)
    g = torch.Generator().manual_seed(0)
    for _ in range(60):  # past the 50-step time limit: auto-resets included
        torch.testing.assert_close(b, a[..., : cfg.obs_dim], rtol=0, atol=0)
        act = torch.rand(16, 3, 2, generator=g) * 2 - 1
        a, ra, *_, ia = full.step(act)
        b, rb, *_, ib = part.step(act)
        assert torch.equal(ra, rb)
        assert all(torch.equal(ia["events"][key], ib["events"][key]) for key in ia["events"])
    # the scripted controller reads the K obstacle vectors it is given
    from flockrl.baselines import PotentialFieldController

    assert PotentialFieldController(cfg)(b).shape == (16, 3, 2)


def test_observed_obstacles_must_fit_the_obstacles() -> None:
    for bad in (-2, 11, 1.5, True):
        with pytest.raises(ValueError, match="observed_obstacles"):
            FlockingConfig(observed_obstacles=bad)
    with pytest.raises(ValueError, match="observed_obstacles"):
        FlockingConfig(n_obstacles=2, observed_obstacles=3)
    # the observation size no longer depends on M
    assert FlockingConfig(n_obstacles=3, observed_obstacles=3).obs_dim == FlockingConfig(
        n_obstacles=10, observed_obstacles=3).obs_dim == 20


@pytest.mark.parametrize("num_envs", [1, 3])
def test_step_leaves_the_callers_actions_as_they_were(num_envs: int) -> None:
    """Clipping is the env's business: with one world the worlds-last view of the actions is
    the caller's own memory, and an in-place clip wrote into it (torch and numpy alike)."""
    import numpy as np

    env = FlockingEnv(num_envs=num_envs)
    env.reset(seed=0)
    a = torch.full((num_envs, 5, 2), 3.0)
    env.step(a)
    assert torch.equal(a, torch.full((num_envs, 5, 2), 3.0))
    b = np.full((num_envs, 5, 2), -7.0, dtype=np.float32)
    env.step(b)
    assert (b == -7.0).all()
