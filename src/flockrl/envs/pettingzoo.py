"""PettingZoo ``ParallelEnv`` adapter over ONE world of :class:`FlockingEnv`.

The adapter is thin: it steps ``FlockingEnv(config, num_envs=1, device="cpu")`` and converts
to numpy / python only at the boundary. Agents are ``uav_0 .. uav_{N-1}``; all of them act
every step and leave together when the episode ends (after ``max_steps`` steps, or earlier on
success when ``terminate_on_success``). The observations returned on that last step are the
last ones of the episode (the batched world has already reset internally); ``agents`` is then
empty and ``step`` raises until ``reset`` is called.
"""

from __future__ import annotations

from collections import deque
from typing import Any, ClassVar, NoReturn

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from flockrl.config import FlockingConfig
from flockrl.envs.flocking import EVENTS, PARTS, FlockingEnv, WorldState

TRAIL_LENGTH = 12
"""Number of recent positions drawn as a trail by ``render``."""


class FlockingParallelEnv(ParallelEnv):
    """One flocking world under the PettingZoo Parallel API.

    Args:
        config: the world's constants.
        render_mode: None or "rgb_array" (``render`` then returns an (H, W, 3) uint8 frame).
        env_class: the batched world stepped underneath, :class:`FlockingEnv` or a subclass
            of it (e.g. with another ``reward_parts``).

    Per agent: observation float32 (obs_dim,), action float32 (2,) in [-1, 1], reward a python
    float (sum of the four weighted parts). ``step`` infos per agent: the agent's weighted
    reward parts ``goal, comm, obstacle, separation`` (floats) and the world's event counts
    of the step ``collisions, obstacle_hits, lost_links, agents_in_slot`` (ints).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "name": "flocking_v0",
                                          "is_parallelizable": True, "render_fps": 10}

    def __init__(self, config: FlockingConfig | None = None,
                 render_mode: str | None = None, env_class: type[FlockingEnv] = FlockingEnv) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.config = config if config is not None else FlockingConfig()
        self.render_mode = render_mode
        if not (isinstance(env_class, type) and issubclass(env_class, FlockingEnv)):
            raise TypeError(f"env_class must be FlockingEnv or a subclass of it, got {env_class!r}")
        self.batched_env = env_class(self.config, num_envs=1, device="cpu")
        n = self.config.n_agents
        self.possible_agents: list[str] = [f"uav_{i}" for i in range(n)]
        self.agents: list[str] = []  # filled by reset
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        high = np.full(self.config.obs_dim, np.inf, dtype=np.float32)
        self.observation_spaces = {a: spaces.Box(-high, high, dtype=np.float32)
                                   for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
                              for a in self.possible_agents}
        self._actions = np.zeros((1, n, 2), dtype=np.float32)
        self._actions_t = torch.from_numpy(self._actions)  # shares memory with _actions
        # rendering only: the state shown after the episode ended, recent positions, the figure
        self._final_state: WorldState | None = None
        self._trail: deque[np.ndarray] = deque(maxlen=TRAIL_LENGTH)
        self._renderer: Any = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None,
              options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start an episode; ``seed`` reseeds the world's generator (None continues it)."""
        obs = self.batched_env.reset(seed=seed)[0].numpy()  # (N, obs_dim)
        self.agents = self.possible_agents[:]
        self._final_state = None
        if self.render_mode is not None:
            self._trail.clear()
            self._trail.append(self.batched_env.state.positions[0].numpy().copy())
        return dict(zip(self.agents, obs)), {a: {} for a in self.agents}

    def _fill_actions(self, actions: dict[str, Any]) -> None:
        """Copy the action dict into the (1, N, 2) buffer; ValueError naming a bad agent."""
        try:
            arr = np.asarray([actions[a] for a in self.agents], dtype=np.float32)
        except (KeyError, ValueError, TypeError):
            arr = None
        if arr is None or arr.shape != self._actions.shape[1:] or len(actions) != len(self.agents):
            self._reject(actions)
        if not np.isfinite(arr).all():
            bad = [a for a, row in zip(self.agents, arr) if not np.isfinite(row).all()]
            raise ValueError(f"actions of {bad} contain NaN or inf")
        self._actions[0] = arr

    def _reject(self, actions: dict[str, Any]) -> NoReturn:
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"actions must have one entry per live agent: missing {missing}, "
                             f"unknown {unknown}")
        for agent, act in actions.items():
            try:
                shape = np.asarray(act, dtype=np.float32).shape
            except (ValueError, TypeError) as err:
                raise ValueError(f"action of {agent} is not a float array: {err}") from None
            if shape != (2,):
                raise ValueError(f"action of {agent} must have shape (2,), got {shape}")
        raise ValueError("malformed action dict")  # unreachable in practice

    def step(self, actions: dict[str, Any]) -> tuple[
            dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict]]:
        """Advance the world one step with an action (2,) for every live agent."""
        if not self.agents:
            raise RuntimeError("the episode has ended (or reset was never called): call reset()")
        self._fill_actions(actions)
        before = self.batched_env.state.clone() if self.render_mode is not None else None
        _, rew, term, trunc, info = self.batched_env.step(self._actions_t)
        final_obs = info["final_obs"][0]  # (N, obs_dim): the obs before any auto-reset
        obs = final_obs.numpy()
        agents = self.agents
        parts = info["reward_parts"][0].tolist()  # N lists of 4
        ev = info["events"]
        counts = {k: int(ev[k]) for k in EVENTS}  # (1,) tensors
        infos = {a: {**dict(zip(PARTS, p)), **counts} for a, p in zip(agents, parts)}
        done_t, done_u = bool(term[0]), bool(trunc[0])
        rewards = dict(zip(agents, rew[0].tolist()))
        terminations = dict.fromkeys(agents, done_t)
        truncations = dict.fromkeys(agents, done_u)
        observations = dict(zip(agents, obs))
        if before is not None:
            if done_t or done_u:
                from flockrl.render import state_before_reset

                self._final_state = state_before_reset(before, info["final_obs"])
            self._trail.append(final_obs[:, 2:4].numpy().copy())
        if done_t or done_u:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8 frame of the world (its last state once the episode ended)."""
        if self.render_mode is None:
            gymnasium.logger.warn("You are calling render method without specifying any render "
                                  "mode. Create the environment with render_mode='rgb_array'.")
            return None
        from flockrl.render import Renderer

        if self._renderer is None:
            env = self.batched_env
            self._renderer = Renderer(self.config, env.offsets, env.adjacency)
        state = self._final_state if self._final_state is not None else self.batched_env.state
        return self._renderer.draw(state, world=0, trails=list(self._trail))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
