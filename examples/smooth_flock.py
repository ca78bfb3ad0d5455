"""An example reward for ``flockrl train --env``: the paper's four-part reward with a speed cost
folded into the separation term, so that a flock that rushes pays for it.

    PYTHONPATH=examples flockrl train --preset paper-matd3 --env smooth_flock:SmoothFlock --out runs/smooth

Dynamics, observations, events and success stay the world's (docs/environment.md, "Another
reward"), so the evaluation's rates compare with runs on the paper's reward; the returns do not.
"""

from __future__ import annotations

import torch

from flockrl.envs import FlockingEnv, Frame


class SmoothFlock(FlockingEnv):
    """The paper's reward minus ``speed_cost * |v_i|^2`` per agent and step."""

    speed_cost = 0.1

    def reward_parts(self, f: Frame) -> torch.Tensor:
        """``f``: the step's geometry, worlds-last -> ``(4, N, E)``: the weighted goal, comm,
        obstacle and separation terms, the speed cost in the last."""
        parts = super().reward_parts(f)
        parts[3] -= self.speed_cost * (f.vel ** 2).sum(-1)  # (N, E)
        return parts
