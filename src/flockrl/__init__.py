"""flockrl: batched multi-agent RL for UAV flocking."""

__version__ = "0.1.0"
