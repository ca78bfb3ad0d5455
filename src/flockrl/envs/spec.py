"""What a run's ``TrainConfig.env`` names: the batched flocking world, a subclass of it, or a
PettingZoo factory.

* ``'flocking'``: :class:`~flockrl.envs.flocking.FlockingEnv`;
* ``'module:Class'`` with ``Class`` a subclass of ``FlockingEnv`` (another reward, say, by
  overriding :meth:`~flockrl.envs.flocking.FlockingEnv.reward_parts`): that class, batched like
  ``FlockingEnv`` and measured by ``flockrl evaluate``, ``report`` and ``render`` like it;
* any other ``'module:attr'``: a PettingZoo ``ParallelEnv`` factory
  (:func:`flockrl.envs.vector.pettingzoo_factory`), one world per instance.
"""

from __future__ import annotations

import importlib
from typing import Any

from flockrl.envs.flocking import FlockingEnv

__all__ = ["flocking_class", "import_attr"]


def import_attr(spec: str, what: str = "env",
                forms: str = "'flocking' or 'module:attr' (e.g. mpe2:simple_spread_v4)") -> Any:
    """``'module:attr'`` -> the object; ``attr`` may also name a submodule of ``module``.
    Raises ValueError naming ``what`` (the config field) and the part that is missing, or,
    for a spec without a colon, the ``forms`` the field accepts."""
    if ":" not in spec:
        raise ValueError(f"{what} must be {forms}, got {spec!r}")
    mod_name, attr = spec.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"{what} {spec!r}: cannot import {mod_name!r} ({exc})") from exc
    obj = getattr(mod, attr, None)
    if obj is None:
        try:
            obj = importlib.import_module(f"{mod_name}.{attr}")
        except ImportError as exc:
            raise ValueError(f"{what} {spec!r}: {mod_name!r} has no {attr!r}") from exc
    return obj


def flocking_class(spec: str) -> type[FlockingEnv] | None:
    """The flocking env class ``spec`` names (see the module docstring), or None when it names
    something else (a PettingZoo factory). Raises ValueError when it cannot be imported."""
    if spec == "flocking":
        return FlockingEnv
    obj = import_attr(spec)
    return obj if isinstance(obj, type) and issubclass(obj, FlockingEnv) else None
