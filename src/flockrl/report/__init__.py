"""``flockrl report``: training curves, overestimation bias, evaluation table and GIFs of run folders.

:func:`make_report` reads the run folders written by :mod:`flockrl.train`, groups the runs that
differ only in their seed, draws the paper's section VI figures (per-reward-part training
curves, collision / obstacle-hit / lost-link rates per 1000 episodes, success) plus the measured
overestimation bias and the critic losses, evaluates every run and the two reference policies
(scripted baseline, random actions) on the same held-out seeds, and writes ``report.md``.

Curves are means over non-overlapping windows of episodes; a group with several seeds is drawn
as the mean over seeds with a 95% Student-t interval of that mean (shaded).

Modules: :mod:`.stats` (intervals over seeds, curve windows), :mod:`.groups` (which runs are one
experiment, and their labels), :mod:`.runs` (a run folder's logs and evaluation),
:mod:`.plotting` (figure plumbing), :mod:`.figures` (training, bias, loss and validation
figures), :mod:`.stages` (a curriculum's stages), :mod:`.build` (report.md) and :mod:`.compare`
(``flockrl compare``: the tables over seeds alone, from the runs' evaluations).
"""

from flockrl.report.build import make_report
from flockrl.report.groups import IGNORED_FIELDS, algorithm_pairs, group_runs
from flockrl.report.stats import (
           higher_is_better,
           improvement_table,
           metric_range,
           seed_band,
           seed_table,
           seeded_pairs,
           t975,
           training_window,
           windowed,
)

__all__ = ["IGNORED_FIELDS", "algorithm_pairs", "group_runs", "higher_is_better", "improvement_table",
           "make_report", "metric_range", "seed_band", "seed_table", "seeded_pairs", "t975", "training_window",
           "windowed"]
