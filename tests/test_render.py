"""Frames and GIFs: shapes, content, and the episode recorder."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import torch

from flockrl.config import FlockingConfig
from flockrl.envs import FlockingEnv
from flockrl.render import Renderer, record_episode, render_frame, state_before_reset


def test_render_frame_shape_and_content() -> None:
    env = FlockingEnv(FlockingConfig(n_agents=5, n_obstacles=3), num_envs=2)
    env.reset(seed=0)
    trails = []
    for _ in range(3):
        env.step(torch.ones(2, 5, 2))
        trails.append(env.state.positions[1].clone())
    frame = render_frame(env.state, env.config, env.offsets, env.adjacency, world=1,
                         size=(320, 208), trails=trails)
    assert frame.shape == (208, 320, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20
    # a reused renderer draws the new state, not the old one
    r = Renderer(env.config, env.offsets, env.adjacency, size=(320, 208))
    a = r.draw(env.state, world=0)
    env.step(torch.ones(2, 5, 2))
    assert not np.array_equal(a, r.draw(env.state, world=0))
    r.close()


def test_state_before_reset_is_exact() -> None:
    env = FlockingEnv(FlockingConfig(n_agents=3, n_obstacles=2, max_steps=2), num_envs=1)
    env.reset(seed=1)
    env.step(torch.zeros(1, 3, 2))
    before = env.state.clone()
    want = before.clone()
    _, _, _, trunc, info = env.step(torch.full((1, 3, 2), 0.5))
    assert bool(trunc[0])  # env.state is already the next episode's
    shown = state_before_reset(before, info["final_obs"])
    assert int(shown.step[0]) == 2
    torch.testing.assert_close(shown.goal, want.goal)
    torch.testing.assert_close(shown.obstacles, want.obstacles)
    assert not torch.equal(shown.positions, want.positions)
    # the oracle: the same world with a longer time limit is not reset after step 2, so its
    # state is the one the recorder reconstructs, positions and velocities apart
    twin = FlockingEnv(FlockingConfig(n_agents=3, n_obstacles=2, max_steps=3), num_envs=1)
    twin.reset(seed=1)
    twin.step(torch.zeros(1, 3, 2))
    twin.step(torch.full((1, 3, 2), 0.5))
    torch.testing.assert_close(twin.state.obstacles, shown.obstacles, rtol=0, atol=0)
    torch.testing.assert_close(shown.positions, twin.state.positions, rtol=0, atol=0)
    torch.testing.assert_close(shown.velocities, twin.state.velocities, rtol=0, atol=0)
    assert not torch.equal(twin.state.positions, twin.state.velocities)


def test_agent_colours_are_distinct_and_neither_red_nor_green() -> None:
    """Links are drawn green (held) and red (lost); no agent may wear those colours, at any N."""
    from matplotlib.colors import rgb_to_hsv, to_rgb

    from flockrl import render
    from flockrl.render import agent_colors

    assert agent_colors(14) == render._TAB20  # up to 14: tab20 less its greens, reds and greys
    for n in (15, 17, 33, 64):  # beyond: generated hues, kept away from red (0) and green (1/3)
        colours = agent_colors(n)
        assert len(colours) == n and len(set(colours)) == n
        for c in colours:
            hue = rgb_to_hsv(to_rgb(c))[0]
            for link in (0.0, 1 / 3):
                assert min(abs(hue - link), 1 - abs(hue - link)) > 0.04, (n, c)


def test_record_episode_writes_gif(tmp_path) -> None:
    cfg = FlockingConfig(n_agents=3, n_obstacles=2, max_steps=5)
    env = FlockingEnv(cfg, num_envs=2)
    path = tmp_path / "ep.gif"

    def policy(obs: torch.Tensor) -> torch.Tensor:
        return obs[..., 4:6].clamp(-1, 1)  # towards the own slot

    m = record_episode(env, policy, path, seed=3, world=1, fps=5, size=(240, 156))
    frames = iio.imread(path, index=None)
    assert frames.shape[0] == cfg.max_steps + 1 == m["frames"]
    assert frames.shape[1:3] == (156, 240)
    assert m["length"] == cfg.max_steps and m["path"] == str(path)
    assert set(m["reward_parts"]) == {"goal", "comm", "obstacle", "separation"}
    assert abs(sum(m["reward_parts"].values()) - m["return"]) < 1e-3
    assert len(m["returns"]) == cfg.n_agents and isinstance(m["collisions"], int)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_record_episode_counts_success_as_evaluation_does(tmp_path) -> None:
    """A GIF's ``success`` and ``in_formation`` are the evaluation's (flockrl.rollout) for the
    same world and seed: in formation at the end, and for success also no collision and no hit
    (a flock that ends in its slots after a collision is in formation, not a success)."""
    from flockrl.baselines import PotentialFieldController
    from flockrl.rollout import run_episodes

    cfg = FlockingConfig()
    env = FlockingEnv(cfg, num_envs=6)
    policy = PotentialFieldController(cfg)
    ref = run_episodes(env, policy, 6, seed=5)
    assert bool(((ref["in_formation"] == 1) & (ref["success"] == 0)).any())  # the case that differs
    for w in range(6):
        m = record_episode(env, policy, tmp_path / f"{w}.gif", seed=5, world=w, size=(96, 64))
        assert m["in_formation"] == bool(ref["in_formation"][w]), w
        assert m["success"] == bool(ref["success"][w]), w


def test_render_draws_a_whole_evaluation_episode_of_a_terminating_run(tmp_path, capsys) -> None:
    """A run trained with ``terminate_on_success`` is evaluated on whole episodes (flockrl
    evaluate switches the terminal off); its GIF shows that episode, not one cut at success."""
    import json

    import yaml

    from flockrl.cli import main
    from flockrl.run_config import TrainConfig, config_to_dict

    cfg = FlockingConfig(n_agents=3, n_obstacles=0, max_steps=80, terminate_on_success=True)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(yaml.safe_dump(config_to_dict(TrainConfig(), cfg)))
    cut = record_episode(FlockingEnv(cfg, num_envs=1), _baseline(cfg), tmp_path / "cut.gif", seed=7)
    assert cut["length"] < cfg.max_steps  # the baseline reaches its slots: the case that differs
    assert main(["render", str(run), "--policy", "baseline", "--seed", "7",
                 "--out", str(tmp_path / "whole.gif")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["length"] == cfg.max_steps and shown["frames"] == cfg.max_steps + 1


def _baseline(cfg: FlockingConfig):
    from flockrl.baselines import PotentialFieldController

    return PotentialFieldController(cfg)


def test_the_frame_draws_the_worlds_geometry_and_the_envs_lost_links() -> None:
    """What the renderer draws against the env itself: obstacles at their centres with the
    obstacle radius and the critical zone around them, a slot for each agent at goal +
    offsets with the goal radius, an agent circle per agent, and a link drawn red exactly where
    the env counts the formation link as lost."""
    from matplotlib.colors import to_hex

    from flockrl.envs.flocking import WorldState
    from flockrl.render import LINK_LOST, LINK_OK

    cfg = FlockingConfig(n_agents=5, n_obstacles=2)
    env = FlockingEnv(cfg, num_envs=1)
    env.reset(seed=0)
    pos = env.offsets + torch.tensor([0.5, 0.2])
    pos[1] += torch.tensor([cfg.comm_range, 0.0])  # agent 1 out of reach of its neighbours
    state = WorldState(positions=pos[None], velocities=torch.zeros(1, 5, 2),
                       obstacles=torch.tensor([[[1.0, 1.0], [-1.0, -1.2]]]),
                       goal=torch.tensor([[2.0, 0.5]]), step=torch.tensor([3]))
    env.set_state(state)
    broken = env.state_dict()["broken"][0]  # (N, N): the env's lost formation links
    r = Renderer(cfg, env.offsets, env.adjacency, size=(400, 260))
    r.draw(state)
    for k, centre in enumerate(state.obstacles[0].tolist()):
        assert r.obstacles[k].radius == cfg.obstacle_radius and r.zones[k].radius == cfg.obstacle_zone
        np.testing.assert_allclose(r.obstacles[k].center, centre)
        np.testing.assert_allclose(r.zones[k].center, centre)
    np.testing.assert_allclose([s.center for s in r.slots], (state.goal[0] + env.offsets).numpy(), atol=1e-6)
    assert all(s.radius == cfg.goal_radius for s in r.slots)
    np.testing.assert_allclose([a.center for a in r.agents], pos.numpy(), atol=1e-6)
    drawn_lost = {tuple(sorted(p)) for p, c in zip(r.pairs.tolist(), r.links.get_colors(), strict=True)
                  if to_hex(c) == LINK_LOST}
    drawn_ok = {tuple(sorted(p)) for p, c in zip(r.pairs.tolist(), r.links.get_colors(), strict=True)
                if to_hex(c) == LINK_OK}
    env_lost = {(i, j) for i, j in broken.nonzero().tolist() if i < j}
    assert drawn_lost == env_lost and drawn_lost and drawn_ok  # both kinds in this frame
    assert len(drawn_lost) + len(drawn_ok) == int(env.adjacency.sum()) // 2
    r.close()
