"""Replay storage: per-agent proportional prioritized replay over joint transitions."""

from flockrl.buffers.replay import ReplayBuffer, ReplaySample
from flockrl.buffers.sum_tree import SumTree

__all__ = ["ReplayBuffer", "ReplaySample", "SumTree"]
