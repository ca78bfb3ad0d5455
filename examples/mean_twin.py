"""An example learner for ``flockrl train --algo``: MATD3 bootstrapping from the mean of its
twin critics instead of their minimum.

MADDPG's single critic overestimates and MATD3's twin minimum underestimates on the paper's
task (docs/results.md); the mean of the two target critics sits between them. Train it with::

    PYTHONPATH=examples flockrl train --preset paper-matd3 --algo mean_twin:MeanTwin --out runs/mean-twin

Everything else (the twin critics, target smoothing, the delayed actors, PER, the
hyper-parameters) is MATD3's.
"""

from __future__ import annotations

import torch

from flockrl.algos import MATD3


class MeanTwin(MATD3):
    """MATD3 with ``y = r + gamma (1 - d) mean_k Q'_k`` (``K`` target critics)."""

    def target_value(self, next_q: torch.Tensor) -> torch.Tensor:
        """``(K, N, B)`` target critics' values -> ``(N, B)``, their mean."""
        return next_q.mean(dim=0)
