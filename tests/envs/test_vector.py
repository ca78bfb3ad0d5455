"""PettingZooVecEnv against a recording fake ParallelEnv: the action map onto each agent's Box,
termination against truncation, the pre-reset observation, and the episode totals of worlds
that end at different steps. Every expectation is read from what the fake env itself received
and returned (its log), not from the wrapper."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from flockrl.envs.vector import PettingZooVecEnv

AGENTS = ["a0", "a1"]
LOW = {"a0": [0.0, -2.0], "a1": [-3.0, 10.0]}  # not [-1, 1], and different per agent
HIGH = {"a0": [1.0, 4.0], "a1": [-1.0, 20.0]}


class Recorder(ParallelEnv):
    """Two agents, Box observations (3,) and Box actions ``LOW``..``HIGH``; logs every call.

    The observation of agent i at step t of the episode reset with seed s is ``[s, t, i]``
    (s = -1 without a seed); rewards are normal draws from ``default_rng(s)``. Agent ``a1``
    terminates at step ``term_at`` (None: never), every agent is truncated at step
    ``max_cycles`` (the time limit). ``log`` holds dicts: ``{"kind": "reset", "seed", "obs"}`` and
    ``{"kind": "step", "t", "actions", "obs", "rewards", "term", "trunc"}``, copies of what
    was received and returned.
    """

    def __init__(self, max_cycles: int = 100, term_at: int | None = None) -> None:
        self.metadata = {"name": "recorder_v0"}
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.max_cycles, self.term_at = max_cycles, term_at
        self._obs_sp = {a: spaces.Box(-np.inf, np.inf, (3,), np.float32) for a in AGENTS}
        self._act_sp = {a: spaces.Box(np.array(LOW[a], np.float32), np.array(HIGH[a], np.float32))
                        for a in AGENTS}
        self.log: list[dict[str, Any]] = []

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_sp[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_sp[agent]

    def _observe(self) -> dict[str, np.ndarray]:
        return {a: np.array([self.seed, self.t, i], np.float32)
                for i, a in enumerate(self.possible_agents) if a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.seed = -1 if seed is None else seed
        self.rng = np.random.default_rng(seed)
        self.t, self.agents = 0, list(self.possible_agents)
        obs = self._observe()
        self.log.append({"kind": "reset", "seed": self.seed,
                         "obs": {a: o.copy() for a, o in obs.items()}})
        return obs, {a: {} for a in self.agents}

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        self.t += 1
        obs = self._observe()
        rew = {a: float(self.rng.normal()) for a in self.agents}
        term = {a: a == "a1" and self.t == self.term_at for a in self.agents}
        trunc = {a: self.t >= self.max_cycles for a in self.agents}
        self.log.append({"kind": "step", "t": self.t,
                         "actions": {a: np.array(v, copy=True) for a, v in actions.items()},
                         "obs": {a: o.copy() for a, o in obs.items()}, "rewards": dict(rew),
                         "term": dict(term), "trunc": dict(trunc)})
        infos = {a: {} for a in self.agents}
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, infos


def _stack(obs: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([obs[a] for a in AGENTS])


def test_the_fake_is_a_conforming_parallel_env() -> None:
    """The fake passes PettingZoo's own API test, so what the wrapper meets is a real env's
    behaviour (agents removed once done, obs in the spaces)."""
    from pettingzoo.test import parallel_api_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports its findings as warnings
        parallel_api_test(Recorder(max_cycles=6, term_at=4), num_cycles=20)
        parallel_api_test(Recorder(max_cycles=5), num_cycles=20)


def test_actions_arrive_scaled_affinely_onto_each_agents_box() -> None:
    """Learner actions a in [-1, 1] reach the env as low + (a + 1) / 2 (high - low), per agent
    and per dimension: -1 -> low, 0 -> the middle, 1 -> high (values exact in float32)."""
    env = Recorder()
    vec = PettingZooVecEnv(lambda: env, num_envs=1)
    assert vec.n_agents == 2 and vec.obs_dim == 3 and vec.act_dim == 2
    vec.reset(seed=0)
    cases = [  # (a0's action, a1's action) -> what each agent receives
        (([-1, -1], [-1, -1]), ([0.0, -2.0], [-3.0, 10.0])),  # low
        (([0, 0], [0, 0]), ([0.5, 1.0], [-2.0, 15.0])),  # middle
        (([1, 1], [1, 1]), ([1.0, 4.0], [-1.0, 20.0])),  # high
        (([-1, 1], [0.5, -0.5]), ([0.0, 4.0], [-1.5, 12.5])),  # dimensions and agents apart
    ]
    for sent, want in cases:
        vec.step(torch.tensor([sent], dtype=torch.float32))  # (1, 2, 2)
        got = env.log[-1]["actions"]
        assert set(got) == set(AGENTS)
        for a, w in zip(AGENTS, want, strict=True):
            assert got[a].shape == (2,) and got[a].dtype == np.float32
            np.testing.assert_array_equal(got[a], np.array(w, np.float32), err_msg=f"{sent} {a}")
    with pytest.raises(ValueError, match="shape"):
        vec.step(torch.zeros(1, 2, 3))


class Shaped(Recorder):
    """The recorder with other spaces: ``act`` and ``obs`` replace every agent's Box."""

    def __init__(self, act: spaces.Space | None = None, obs: spaces.Space | None = None,
                 **kw: Any) -> None:
        super().__init__(**kw)
        if act is not None:
            self._act_sp = {a: act for a in AGENTS}
        if obs is not None:
            self._obs_sp = {a: obs for a in AGENTS}


def test_a_multi_dimensional_action_box_gets_actions_of_its_shape_and_dtype() -> None:
    """A (2, 2) float64 Box: the learner's 4 values per agent arrive as the Box's shape and
    dtype, in row-major order, and the env's own ``contains`` accepts them."""
    box = spaces.Box(-1.0, 1.0, (2, 2), np.float64)
    env = Shaped(act=box)
    vec = PettingZooVecEnv(lambda: env, num_envs=1)
    assert vec.act_dim == 4
    vec.reset(seed=0)
    vec.step(torch.tensor([[[0.5, -0.5, 0.25, 1.0], [0, 0, 0, 0]]]))
    got = env.log[-1]["actions"]["a0"]
    assert got.shape == (2, 2) and got.dtype == np.float64 and box.contains(got)
    np.testing.assert_array_equal(got, [[0.5, -0.5], [0.25, 1.0]])


@pytest.mark.parametrize("act, obs, match", [
    (spaces.Box(-np.inf, np.inf, (2,), np.float32), None, "infinite bound"),
    (spaces.Box(np.array([0.0, -1.0], np.float32), np.array([1.0, np.inf], np.float32)), None,
     "infinite bound"),
    (None, spaces.Dict({"x": spaces.Box(-1, 1, (3,))}), "observation space"),
    (None, spaces.Discrete(4), "observation space"),
])
def test_spaces_the_trainer_cannot_use_are_refused_naming_the_agent(act, obs, match) -> None:
    """An unbounded action Box would map [-1, 1] onto NaN; a Dict or Discrete observation has
    no flat float layout. Both are refused when the wrapper is built, naming the agent."""
    with pytest.raises(ValueError, match=f"agent 'a0'.*{match}"):
        PettingZooVecEnv(lambda: Shaped(act=act, obs=obs), num_envs=1)


def test_the_episode_length_is_read_from_the_env_or_refused_when_unknown(tmp_path, monkeypatch) -> None:
    """``max_cycles`` (MPE) or flockrl's adapter's ``config.max_steps`` give the episode length
    behind the default learning_starts (batch x episode length); an env that states none needs
    ``learning_starts``, refused before a run folder exists."""
    import sys
    import types

    from flockrl.envs import parallel_env
    from flockrl.envs.vector import episode_length
    from flockrl.train import Trainer, resolve_config

    assert episode_length(Recorder(max_cycles=7)) == 7
    assert episode_length(parallel_env(max_steps=40)) == 40

    class NoLimit(Recorder):
        def __getattribute__(self, name: str) -> Any:
            if name == "max_cycles":
                raise AttributeError(name)
            return super().__getattribute__(name)

    assert episode_length(NoLimit()) is None
    monkeypatch.setitem(sys.modules, "nolimit_env", types.SimpleNamespace(parallel_env=NoLimit))
    base = {"env": "nolimit_env:parallel_env", "episodes": 2, "num_envs": 1, "batch_size": 8,
            "buffer_size": 100, "progress": False, "tensorboard": False, "num_units": 8,
            "val_episodes": 0}
    cfg, env_cfg = resolve_config(None, base)
    with pytest.raises(ValueError, match="learning_starts.*no episode length"):
        Trainer(cfg, env_cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    cfg, env_cfg = resolve_config(None, {**base, "learning_starts": 16})
    with pytest.warns(RuntimeWarning, match="overestimation bias is not measured"):
        assert Trainer(cfg, env_cfg, tmp_path / "run").learning_starts == 16


def test_flocking_env_options_for_a_pettingzoo_env_are_refused() -> None:
    """``--agents 9`` with ``--env mpe2:...`` would be recorded in config.yaml and never used;
    the defaults (what a saved config.yaml of such a run holds) pass."""
    from flockrl.config import FlockingConfig
    from flockrl.train import resolve_config

    with pytest.raises(ValueError, match=r"\['max_steps', 'n_agents'\].*flocking env only"):
        resolve_config(None, {"env": "mpe2:simple_spread_v4"}, {"agents": 9, "max_steps": 200})
    import dataclasses
    resolve_config(None, {"env": "mpe2:simple_spread_v4"}, dataclasses.asdict(FlockingConfig()))


def test_an_env_whose_first_reset_fails_leaves_no_run_folder(tmp_path, monkeypatch) -> None:
    """The first reset comes before the run folder is made: an env that returns too few agents
    there fails with its message and leaves nothing behind."""
    import sys
    import types

    from flockrl.train import Trainer, resolve_config

    class Few(Recorder):
        def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
            obs, info = super().reset(seed, options)
            return {"a0": obs["a0"]}, info

    monkeypatch.setitem(sys.modules, "few_env", types.SimpleNamespace(parallel_env=Few))
    cfg, env_cfg = resolve_config(None, {
        "env": "few_env:parallel_env", "episodes": 2, "num_envs": 1, "batch_size": 8,
        "buffer_size": 100, "learning_starts": 16, "progress": False, "tensorboard": False,
        "num_units": 8, "val_episodes": 0})
    with pytest.raises(ValueError, match=r"no observation for agent\(s\) \['a1'\]"):
        Trainer(cfg, env_cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


# world k: (max_cycles, term_at). World 0 hits its time limit at step 4; world 1's agent a1
# terminates at step 3 (before its limit of 6); world 2 terminates at step 5, the step of its
# own time limit (a termination, not a truncation). The worlds end at different steps.
WORLDS = [(4, None), (6, 3), (5, 5)]


def test_flags_final_obs_and_episode_totals_of_worlds_ending_apart() -> None:
    """Per world, from the fake's log: ``terminated`` exactly at the step where one agent
    terminates, ``truncated`` (and not terminated) exactly at a time-limit step without a
    termination; ``info["final_obs"]`` is the observation the env returned from that step,
    the returned obs the one its reset returned (only in worlds that ended); rewards are the
    env's; ``info["episode"]`` reward / length, where a world ended, are its rewards summed
    since its own last reset and its step count, so a world's totals survive the ends of the
    others'."""
    envs = [Recorder(m, t) for m, t in WORLDS]
    vec = PettingZooVecEnv(iter(envs).__next__, num_envs=3)
    assert all(a is b for a, b in zip(vec.envs, envs, strict=True))
    first = vec.reset(seed=10)
    assert first.shape == (3, 2, 3)
    for k, env in enumerate(envs):
        assert [e["kind"] for e in env.log] == ["reset"]
        np.testing.assert_array_equal(first[k].numpy(), _stack(env.log[0]["obs"]))
    ret = np.zeros((3, 2))  # the oracle's per-world sums since the world's last reset
    length = np.zeros(3, dtype=int)
    g = torch.Generator().manual_seed(0)
    ends = {k: [] for k in range(3)}  # (global step, kind) of each world's episode ends
    partial = 0
    for step in range(1, 26):
        seen = [len(env.log) for env in envs]
        obs, rew, term, trunc, info = vec.step(torch.rand(3, 2, 2, generator=g) * 2 - 1)
        assert obs.shape == info["final_obs"].shape == (3, 2, 3) and rew.shape == (3, 2)
        assert term.shape == trunc.shape == (3,) and term.dtype == trunc.dtype == torch.bool
        done = []
        for k, env in enumerate(envs):
            new = env.log[seen[k]:]
            st = new[0]
            assert st["kind"] == "step"
            max_cycles, term_at = WORLDS[k]
            want_term = st["t"] == term_at
            want_trunc = st["t"] == max_cycles and not want_term
            assert bool(term[k]) is want_term and bool(trunc[k]) is want_trunc, (step, k)
            ended = want_term or want_trunc
            done.append(ended)
            # reset once, right after the ending step, and only then
            assert [e["kind"] for e in new] == (["step", "reset"] if ended else ["step"]), (step, k)
            np.testing.assert_array_equal(info["final_obs"][k].numpy(), _stack(st["obs"]))
            np.testing.assert_array_equal(obs[k].numpy(), _stack(new[-1]["obs"]))
            if ended:  # the new episode's first observation, t = 0
                assert (obs[k, :, 1] == 0).all() and (info["final_obs"][k, :, 1] == st["t"]).all()
                ends[k].append((step, "term" if want_term else "trunc"))
            # only the agent that terminated is terminal; a0's episode was cut off with it
            agent_term = info["agent_terminated"][k]
            assert agent_term.dtype == torch.bool
            assert agent_term.tolist() == [bool(st["term"][a]) for a in AGENTS], (step, k)
            assert agent_term.tolist() == [False, want_term], (step, k)
            r = np.array([st["rewards"][a] for a in AGENTS])
            np.testing.assert_allclose(rew[k].numpy(), r, rtol=1e-6)
            ret[k] += r
            length[k] += 1
        if any(done):
            partial += not all(done)
            ep = info["episode"]
            assert ep["reward"].shape == (3, 2) and ep["length"].shape == (3,)
            for k in np.flatnonzero(done):
                np.testing.assert_allclose(ep["reward"][k].numpy(), ret[k], rtol=1e-5, atol=1e-5,
                                           err_msg=f"step {step} world {k}")
                assert int(ep["length"][k]) == length[k], (step, k)
                ret[k], length[k] = 0.0, 0
        else:
            assert "episode" not in info
    # the schedule the assertions above ran through: several ends per world, mostly apart
    assert ends[0] == [(s, "trunc") for s in range(4, 26, 4)]
    assert ends[1] == [(s, "term") for s in range(3, 26, 3)]
    assert ends[2] == [(s, "term") for s in range(5, 26, 5)]
    assert partial == 15  # no step ends all three


def test_the_trainer_stores_only_the_terminated_agent_as_terminal(tmp_path, monkeypatch) -> None:
    """Through the trainer, from the fake's log: the buffer's terminal flag of a step is 1 for
    the agent that terminated (a1) and 0 for the one whose episode merely ended with it (a0),
    whose target must bootstrap; at a time limit (a second run whose episodes end there) both
    are 0. A resume starts new worlds."""
    import dataclasses
    import sys
    import types

    from flockrl.train import Trainer, resolve_config

    made: list[Recorder] = []

    def factory(**kw: Any) -> Recorder:
        made.append(Recorder(**kw))
        return made[-1]

    monkeypatch.setitem(sys.modules, "recorder_env", types.SimpleNamespace(parallel_env=factory))
    cfg, env_cfg = resolve_config(None, {
        "env": "recorder_env:parallel_env", "env_kwargs": {"max_cycles": 5, "term_at": 3},
        "episodes": 10, "num_envs": 1, "batch_size": 8, "buffer_size": 100,
        "learning_starts": 100, "progress": False, "tensorboard": False, "num_units": 8,
        "val_episodes": 0})
    t = Trainer(cfg, env_cfg, tmp_path / "run")
    for _ in range(8):  # steps 1-3 (a1 terminates at 3), then 1-3 again, then 1-2
        t.step()
    steps = [e for e in made[0].log if e["kind"] == "step"]
    want = [[float(e["term"][a]) for a in AGENTS] for e in steps]
    assert want == [[0, 0], [0, 0], [0, 1]] * 2 + [[0, 0], [0, 0]]
    assert t.buffer.terminated[:8].tolist() == want

    # at the time limit (no termination; every agent truncated at step 3) no agent is terminal
    cut, _ = resolve_config(None, {**dataclasses.asdict(cfg), "env_kwargs": {"max_cycles": 3}})
    world = len(made)  # the trainer's world; a probe of the bias measurement's env follows it
    tl = Trainer(cut, env_cfg, tmp_path / "time-limit")
    for _ in range(7):
        tl.step()
    steps = [e for e in made[world].log if e["kind"] == "step"]
    assert [e["t"] for e in steps] == [1, 2, 3] * 2 + [1]
    assert [all(e["trunc"].values()) for e in steps] == [False, False, True] * 2 + [False]
    assert not any(any(e["term"].values()) for e in steps)
    assert tl.buffer.terminated[:7].tolist() == [[0.0, 0.0]] * 7

    # a resume cannot restore the env's episode in progress; it must not replay the run's first
    # worlds either
    t.save("latest")
    t.close()  # the process ends (its folder is locked while it runs)
    first = [e["seed"] for e in made[0].log if e["kind"] == "reset"]
    world = len(made)
    resumed = Trainer(cfg, env_cfg, tmp_path / "run", resume=True)
    seeds = [e["seed"] for e in made[world].log if e["kind"] == "reset"]
    assert seeds[0] == first[0] and seeds[-1] not in first  # constructed, then reset anew
    assert torch.equal(resumed.obs[0, :, 1], torch.zeros(2))  # at the start of an episode


class Closing(Recorder):
    """A Recorder that counts its ``close`` calls (``closes``), every instance in ``made``."""

    made: ClassVar[list[Closing]] = []

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self.closes = 0
        Closing.made.append(self)

    def close(self) -> None:
        self.closes += 1


def test_the_vector_env_closes_its_worlds_once() -> None:
    Closing.made = []
    with PettingZooVecEnv(Closing, num_envs=3) as vec:
        assert [e.closes for e in Closing.made] == [0, 0, 0]
    assert [e.closes for e in Closing.made] == [1, 1, 1]
    vec.close()  # a second close closes nothing again
    assert [e.closes for e in Closing.made] == [1, 1, 1]

    class Refused(Closing):  # refused when the wrapper is built: the worlds made are closed
        def action_space(self, agent: str) -> spaces.Space:
            return spaces.Discrete(3)

    Closing.made = []
    with pytest.raises(ValueError, match="action space"):
        PettingZooVecEnv(Refused, num_envs=2)
    assert [e.closes for e in Closing.made] == [1, 1]


def test_training_and_evaluation_close_every_env_they_make(tmp_path, monkeypatch) -> None:
    """The trainer's worlds, its validation worlds, the bias measurement's probe and worlds, and
    the worlds `evaluate` rolls the policy out in: each instance closed exactly once."""
    import sys
    import types

    from flockrl.evaluate import evaluate
    from flockrl.train import Trainer, resolve_config

    monkeypatch.setitem(sys.modules, "closing_env", types.SimpleNamespace(parallel_env=Closing))
    cfg, env_cfg = resolve_config(None, {
        "env": "closing_env:parallel_env", "env_kwargs": {"max_cycles": 4}, "episodes": 6,
        "num_envs": 2, "batch_size": 8, "buffer_size": 100, "learning_starts": 16,
        "progress": False, "tensorboard": False, "num_units": 8, "val_episodes": 2,
        "val_every": 3, "bias_every": 3, "bias_worlds": 2})
    Closing.made = []
    Trainer(cfg, env_cfg, tmp_path / "run").run()
    kinds = [e.max_cycles for e in Closing.made]
    assert kinds.count(4) >= 2 + 2 and kinds.count(4) < len(kinds)  # training + validation; bias
    assert [e.closes for e in Closing.made] == [1] * len(Closing.made)

    Closing.made = []
    evaluate(tmp_path / "run", episodes=3, seed=0, out=tmp_path / "eval.json")
    assert Closing.made and [e.closes for e in Closing.made] == [1] * len(Closing.made)
