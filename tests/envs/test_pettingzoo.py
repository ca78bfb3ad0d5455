"""PettingZoo adapter: API conformance, seeding, episode end, agreement with the batched env."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from flockrl.config import FlockingConfig
from flockrl.envs import FlockingEnv, parallel_env
from flockrl.envs.flocking import EVENTS, PARTS
from flockrl.envs.pettingzoo import FlockingParallelEnv

SMALL = {"n_agents": 3, "n_obstacles": 4, "max_steps": 12}


def test_parallel_api() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports its findings as warnings
        parallel_api_test(parallel_env(**SMALL), num_cycles=30)
        parallel_api_test(parallel_env(n_agents=3, n_obstacles=0, max_steps=5,
                                       terminate_on_success=True), num_cycles=10)


def test_parallel_seed() -> None:
    parallel_seed_test(lambda: parallel_env(**SMALL), num_cycles=20)


def test_spaces_and_metadata() -> None:
    env = parallel_env(**SMALL)
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"]
    assert env.metadata["name"] == "flocking_v0" and env.metadata["render_modes"] == ["rgb_array"]
    cfg = env.config
    for a in env.possible_agents:
        ob, ac = env.observation_space(a), env.action_space(a)
        assert ob is env.observation_space(a) and ac is env.action_space(a)
        assert ob.shape == (cfg.obs_dim,) and ob.dtype == np.float32 and np.isinf(ob.high).all()
        assert ac.shape == (2,) and ac.dtype == np.float32
        assert (ac.low == -1).all() and (ac.high == 1).all()
    obs, infos = env.reset(seed=1)
    assert set(obs) == set(infos) == set(env.possible_agents) and env.agents == env.possible_agents
    assert all(o.dtype == np.float32 and o.shape == (cfg.obs_dim,) for o in obs.values())


def test_episode_end_and_agreement_with_batched_env() -> None:
    cfg = FlockingConfig(**SMALL)
    env = FlockingParallelEnv(cfg)
    ref = FlockingEnv(cfg, num_envs=1)
    obs, _ = env.reset(seed=7)
    ref_obs = ref.reset(seed=7)
    first = np.stack([obs[a] for a in env.possible_agents])
    np.testing.assert_array_equal(first, ref_obs[0].numpy())
    rng = np.random.default_rng(0)
    for t in range(cfg.max_steps):
        acts = rng.uniform(-1, 1, size=(cfg.n_agents, 2)).astype(np.float32)
        obs, rew, term, trunc, infos = env.step(dict(zip(env.agents, acts)))
        r_obs, r_rew, _, r_trunc, r_info = ref.step(torch.from_numpy(acts)[None])
        want = r_info["final_obs"][0].numpy()  # last obs of the episode at t = max_steps - 1
        for i, a in enumerate(env.possible_agents):
            np.testing.assert_array_equal(obs[a], want[i])
            assert isinstance(rew[a], float) and rew[a] == pytest.approx(float(r_rew[0, i]), abs=0)
            assert set(infos[a]) == set(PARTS) | set(EVENTS)
            assert sum(infos[a][p] for p in PARTS) == pytest.approx(rew[a], rel=1e-5, abs=1e-5)
            assert infos[a]["collisions"] == int(r_info["events"]["collisions"][0])
            assert term[a] is False and trunc[a] is (t == cfg.max_steps - 1)
        if t < cfg.max_steps - 1:
            assert env.agents == env.possible_agents
    assert bool(r_trunc[0]) and env.agents == []
    # the returned obs is the episode's last one, not the batched env's auto-reset obs
    assert not np.array_equal(want, r_obs[0].numpy())
    with pytest.raises(RuntimeError):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_bad_actions_raise() -> None:
    env = parallel_env(**SMALL)
    env.reset(seed=0)
    ok = {a: np.zeros(2, np.float32) for a in env.agents}
    with pytest.raises(ValueError, match="uav_1"):
        env.step({k: v for k, v in ok.items() if k != "uav_1"})
    with pytest.raises(ValueError, match="uav_2"):
        env.step({**ok, "uav_2": np.zeros(3)})
    with pytest.raises(ValueError, match="uav_9"):
        env.step({**ok, "uav_9": np.zeros(2)})
    with pytest.raises(ValueError, match="uav_0"):
        env.step({**ok, "uav_0": np.array([np.nan, 0.0])})
    env.step(ok)  # still usable


def test_render() -> None:
    env = parallel_env(render_mode="rgb_array", **SMALL)
    env.reset(seed=3)
    first = env.render()
    for _ in range(SMALL["max_steps"]):
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    last = env.render()  # the episode's last state, not the auto-reset one
    # the oracle: the batched env has moved on to a new world; the frame is drawn from the
    # last observation's positions and the ended episode's obstacles and goal
    final = env._final_state
    assert final is not None
    np.testing.assert_array_equal(final.positions[0].numpy(), np.stack([obs[a][2:4] for a in obs]))
    assert not torch.equal(final.obstacles, env.batched_env.state.obstacles)
    auto = env._renderer.draw(env.batched_env.state, world=0, trails=list(env._trail))
    assert not np.array_equal(last, auto)
    np.testing.assert_array_equal(last, env.render())
    env.close()
    for frame in (first, last):
        assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
        assert frame.ndim == 3 and frame.shape[2] == 3
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 20
    assert not np.array_equal(first, last)
    plain = parallel_env(**SMALL)
    plain.reset(seed=0)
    with pytest.warns(UserWarning):
        assert plain.render() is None
    with pytest.raises(ValueError):
        parallel_env(render_mode="human")


def test_success_terminates_all_agents() -> None:
    env = parallel_env(n_agents=3, n_obstacles=0, max_steps=20, terminate_on_success=True)
    env.reset(seed=0)
    world = env.batched_env
    s = world.state.clone()
    s.positions = world.goal_slots.clone()  # every agent in its slot, at rest
    world.set_state(s)
    obs, _, term, trunc, _ = env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert all(term.values()) and not any(trunc.values()) and env.agents == []
    np.testing.assert_allclose(obs["uav_0"][2:4], s.positions[0, 0].numpy())
