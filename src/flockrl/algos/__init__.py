"""Learners: MATD3 and MADDPG (one batched implementation, see :mod:`flockrl.algos.matd3`),
and any subclass of them, named ``'module:Class'``.

A run's ``TrainConfig.algo`` is ``'matd3'``, ``'maddpg'``, or ``'module:Class'`` with ``Class``
a subclass of :class:`MATD3` (or of :class:`MADDPG`), e.g. one that overrides
:meth:`MATD3.target_value` to bootstrap from another combination of its critics. Its config is
its ``default_config()`` with the run's overrides, so a subclass of ``MADDPG`` starts from
MADDPG's defaults. Training, resuming, evaluation, the bias measurement, reports, sweeps and
export all build the learner through :func:`make_learner`, so they use the subclass too.
"""

from __future__ import annotations

from typing import Any, Literal

import torch

from flockrl.algos.maddpg import MADDPG, maddpg_config
from flockrl.algos.matd3 import MATD3, MATD3Config

__all__ = ["MADDPG", "MATD3", "MATD3Config", "algo_label", "learner_class", "learner_config",
           "maddpg_config", "make_learner"]

Algo = Literal["matd3", "maddpg"]
BUILTIN: dict[str, type[MATD3]] = {"matd3": MATD3, "maddpg": MADDPG}


def learner_class(algo: Algo | str) -> type[MATD3]:
    """The learner class ``algo`` names: ``'matd3'``, ``'maddpg'`` (any case) or ``'module:Class'``.

    Raises:
        ValueError: an unknown name, a module that cannot be imported, or a class that is
            not a subclass of :class:`MATD3`.
    """
    if not isinstance(algo, str):
        raise ValueError(f"algo must be a string, got {algo!r}")
    if algo.lower() in BUILTIN:
        return BUILTIN[algo.lower()]
    from flockrl.envs.spec import import_attr

    cls = import_attr(algo, what="algo", forms="'matd3', 'maddpg' or 'module:Class' (a subclass "
                      "of flockrl.algos.MATD3)")
    if not (isinstance(cls, type) and issubclass(cls, MATD3)):
        raise ValueError(f"algo {algo!r}: {cls!r} is not a subclass of flockrl.algos.MATD3")
    return cls


def algo_label(algo: str) -> str:
    """How reports name an algorithm: ``'MATD3'``, ``'MADDPG'``, or a custom learner's class name."""
    return algo.rsplit(":", 1)[-1] if ":" in algo else algo.upper()


def make_learner(
    algo: Algo | str,
    n_agents: int,
    obs_dim: int,
    act_dim: int,
    device: torch.device | str = "cpu",
    **overrides: Any,
) -> MATD3:
    """Build ``algo``'s learner; ``overrides`` replace fields of that algorithm's default config.

    Example: ``make_learner("maddpg", 5, 34, 2, lr_actor=1e-3)``.

    Raises:
        ValueError: unknown ``algo`` or an invalid config value.
    """
    cls = learner_class(algo)
    return cls(n_agents, obs_dim, act_dim, cls.default_config(**overrides), device)


def learner_config(algo: Algo | str, **overrides: Any) -> MATD3Config:
    """``algo``'s default config with ``overrides`` replacing fields (validated on creation).

    Raises:
        ValueError: unknown ``algo`` or an invalid config value.
    """
    return learner_class(algo).default_config(**overrides)
