"""Run any PettingZoo ``ParallelEnv`` with Box spaces through the batched trainer.

``PettingZooVecEnv`` holds ``num_envs`` instances (one world each) and speaks the
:class:`flockrl.envs.FlockingEnv` protocol: tensors (num_envs, n_agents, ...), automatic
reset with ``info["final_obs"]``, and per-episode totals in ``info["episode"]``. Actions from
the learner are in [-1, 1] and are mapped affinely onto each agent's Box.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Self

import numpy as np
import torch
from gymnasium import spaces

from flockrl.envs.spec import import_attr


def pettingzoo_factory(spec: str, kwargs: dict[str, Any] | None = None) -> Callable[[], Any]:
    """'module:attr' -> a zero-argument constructor of the ParallelEnv. The constructor raises
    ValueError naming ``spec`` when the factory refuses ``kwargs`` (a TypeError) or makes
    something that is not a ParallelEnv.

    ``attr`` may be a module with a ``parallel_env`` function (``mpe2:simple_spread_v4``) or
    the function itself (``flockrl.envs:parallel_env``).
    """
    obj = import_attr(spec)
    fn = getattr(obj, "parallel_env", obj)
    if not callable(fn):
        raise ValueError(f"env {spec!r} is not a ParallelEnv factory")
    kw = dict(kwargs or {})

    def make() -> Any:
        try:
            env = fn(**kw)
        except TypeError as exc:  # a keyword the factory does not take (a typo in env_kwargs)
            raise ValueError(f"env {spec!r} refused env_kwargs {kw}: {exc}") from None
        if not hasattr(env, "possible_agents") or not callable(getattr(env, "step", None)):
            raise ValueError(f"env {spec!r} made a {type(env).__name__}, not a PettingZoo "
                             "ParallelEnv (it needs possible_agents, reset and step)")
        return env

    return make


def episode_length(env: Any) -> int | None:
    """The env's time limit in steps, where it says: ``max_cycles`` (MPE, Butterfly),
    ``max_steps`` or ``config.max_steps`` (flockrl's adapter), of the env or its ``unwrapped``;
    None when none is found (the trainer then needs ``learning_starts``)."""
    for obj in (env, getattr(env, "unwrapped", None)):
        if obj is None:
            continue
        for holder, name in ((obj, "max_cycles"), (obj, "max_steps"),
                             (getattr(obj, "config", None), "max_steps")):
            value = getattr(holder, name, None) if holder is not None else None
            if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value > 0:
                return int(value)
    return None


def longer_episodes(spec: str, kwargs: dict[str, Any] | None, steps: int) -> Callable[[], Any] | None:
    """A constructor of env ``spec`` (with ``kwargs``) whose episodes last ``steps`` steps, set
    through the time-limit keyword it takes: ``max_cycles`` (MPE, Butterfly) or ``max_steps``
    (flockrl's adapter). None where the env takes neither, or takes one and keeps its own
    length (:func:`episode_length` of an instance says which).
    """
    for keyword in ("max_cycles", "max_steps"):
        make = pettingzoo_factory(spec, {**(kwargs or {}), keyword: steps})
        try:
            env = make()
        except ValueError:  # refused the keyword
            continue
        try:
            if episode_length(env) == steps:
                return make
        finally:
            close_env(env)
    return None


def close_env(env: Any) -> None:
    """``env.close()`` where ``env`` has one (a ParallelEnv, a :class:`PettingZooVecEnv`); a
    :class:`~flockrl.envs.FlockingEnv` holds nothing to close."""
    close = getattr(env, "close", None)
    if callable(close):
        close()


class PettingZooVecEnv:
    """``num_envs`` copies of a ParallelEnv stepped in turn, as batched tensors.

    Actions are taken in [-1, 1] (the learners' tanh range) and scaled to each agent's Box:
    ``action_low + (a + 1) / 2 * (action_high - action_low)``, both ``(N, act_dim)``.

    A world ends (and is reset) at its first step where any agent terminates or truncates.
    ``terminated`` (num_envs,) says some agent terminated; ``info["agent_terminated"]``
    (num_envs, N) says which, so an agent whose episode was only cut off by another's
    termination is stored as not terminal.

    :meth:`close` closes every world's env (a ``with`` block does it on leaving).
    """

    def __init__(self, make: Callable[[], Any], num_envs: int = 1, device: str | torch.device = "cpu") -> None:
        self.envs: list[Any] = []
        self.closed = False
        try:
            self.envs.extend(make() for _ in range(num_envs))
            self._read_spaces(num_envs, device)
        except BaseException:  # a refused env (or a failing factory) is not left open
            self.close()
            raise

    def _read_spaces(self, num_envs: int, device: str | torch.device) -> None:
        self.num_envs = num_envs
        self.device = torch.device(device)
        e0 = self.envs[0]
        self.agents = list(e0.possible_agents)
        self.n_agents = len(self.agents)
        obs_sp = [e0.observation_space(a) for a in self.agents]
        act_sp = [e0.action_space(a) for a in self.agents]
        for a, sp in zip(self.agents, obs_sp, strict=True):
            if not isinstance(sp, spaces.Box):
                raise ValueError(f"agent {a!r} has observation space {sp}: the trainer needs Box "
                                 "observations (flatten Dict or Discrete ones with a wrapper)")
        for a, sp in zip(self.agents, act_sp, strict=True):
            if not isinstance(sp, spaces.Box):
                raise ValueError(f"agent {a!r} has action space {sp}: the trainer needs Box actions "
                                 "(for MPE pass env_kwargs {\"continuous_actions\": true})")
            if not (np.isfinite(sp.low).all() and np.isfinite(sp.high).all()):
                raise ValueError(f"agent {a!r} has action space {sp} with an infinite bound: the "
                                 "trainer maps the actors' [-1, 1] onto the Box, so both bounds "
                                 "must be finite (rescale the env's actions with a wrapper)")
        dims = {int(np.prod(sp.shape)) for sp in obs_sp}
        adims = {int(np.prod(sp.shape)) for sp in act_sp}
        if len(dims) != 1 or len(adims) != 1:
            raise ValueError(f"all agents need the same observation and action sizes, got {dims} and {adims}")
        self.obs_dim, self.act_dim = dims.pop(), adims.pop()
        self.action_low = torch.tensor(np.stack([sp.low.ravel() for sp in act_sp]), dtype=torch.float32)
        self.action_high = torch.tensor(np.stack([sp.high.ravel() for sp in act_sp]), dtype=torch.float32)
        self._act_shapes = [(sp.shape, sp.dtype) for sp in act_sp]
        self.max_steps = episode_length(e0)
        self._ret = torch.zeros(num_envs, self.n_agents)
        self._len = torch.zeros(num_envs, dtype=torch.long)
        self._seed = 0
        self.episode_seeds: list[int | None] = [None] * num_envs
        """The seed each world's current episode was reset with (None before the first reset):
        ``reset(seed=s)`` seeds world ``k`` with ``s + k``, and each later episode takes the next
        unused seed, in the order the worlds end."""

    def close(self) -> None:
        """Close every world's env (once; later calls do nothing)."""
        if not self.closed:
            self.closed = True
            for env in self.envs:
                close_env(env)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _obs(self, obs: dict[str, Any]) -> torch.Tensor:
        missing = [a for a in self.agents if a not in obs]
        if missing:  # a world ends at its first termination, so every agent is still there
            raise ValueError(f"the env returned no observation for agent(s) {missing}: the trainer "
                             "needs every one of possible_agents in every step until the episode ends")
        return torch.as_tensor(np.stack([np.asarray(obs[a], dtype=np.float32).ravel() for a in self.agents]))

    def env_actions(self, a: torch.Tensor) -> dict[str, np.ndarray]:
        """One world's actions ``(N, act_dim)`` in [-1, 1] (clipped there) -> the ParallelEnv's
        action dict, scaled onto each agent's Box and shaped and typed as it is."""
        a = self.action_low + (a.detach().cpu().clamp(-1, 1) + 1) * 0.5 * (self.action_high - self.action_low)
        return {ag: a[i].numpy().reshape(shape).astype(dtype, copy=False)
                for i, (ag, (shape, dtype)) in enumerate(zip(self.agents, self._act_shapes, strict=True))}

    def observations(self, obs: dict[str, Any]) -> torch.Tensor:
        """A ParallelEnv's observation dict -> ``(N, obs_dim)`` float32, in agent order."""
        return self._obs(obs)

    def reset(self, seed: int | None = None) -> torch.Tensor:
        if seed is not None:
            self._seed = seed
        out = []
        for k, env in enumerate(self.envs):
            obs, _ = env.reset(seed=self._seed + k)
            self.episode_seeds[k] = self._seed + k
            out.append(self._obs(obs))
        self._seed += self.num_envs
        self._ret.zero_()
        self._len.zero_()
        return torch.stack(out).to(self.device)

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        a = torch.as_tensor(actions, dtype=torch.float32).detach().cpu()
        if tuple(a.shape) != (self.num_envs, self.n_agents, self.act_dim):
            raise ValueError(f"actions must have shape {(self.num_envs, self.n_agents, self.act_dim)}, "
                             f"got {tuple(a.shape)}")
        obs_l, final_l, rew_l, term_l, trunc_l, agent_term_l = [], [], [], [], [], []
        for k, env in enumerate(self.envs):
            obs, rew, term, trunc, _ = env.step(self.env_actions(a[k]))
            o = self._obs(obs)
            agent_term = [bool(term.get(ag, False)) for ag in self.agents]
            t = any(agent_term)
            tr = (not t) and (any(bool(trunc.get(ag, False)) for ag in self.agents) or not env.agents)
            final_l.append(o)
            if t or tr:
                o = self._obs(env.reset(seed=self._seed)[0])
                self.episode_seeds[k] = self._seed
                self._seed += 1
            obs_l.append(o)
            rew_l.append(torch.tensor([float(rew[ag]) for ag in self.agents]))
            term_l.append(t)
            trunc_l.append(tr)
            agent_term_l.append(agent_term)
        rewards = torch.stack(rew_l)
        terminated, truncated = torch.tensor(term_l), torch.tensor(trunc_l)
        self._ret += rewards
        self._len += 1
        # the world ends at its first termination; only the agents that terminated are terminal,
        # the others' episodes are cut off there (their targets bootstrap)
        info: dict[str, Any] = {"final_obs": torch.stack(final_l).to(self.device),
                                "agent_terminated": torch.tensor(agent_term_l).to(self.device)}
        done = terminated | truncated
        if done.any():
            info["episode"] = {"reward": self._ret.clone().to(self.device), "length": self._len.clone()}
            self._ret[done] = 0
            self._len[done] = 0
        dev = self.device
        return torch.stack(obs_l).to(dev), rewards.to(dev), terminated.to(dev), truncated.to(dev), info
