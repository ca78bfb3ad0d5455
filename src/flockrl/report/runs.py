"""A run folder's logs as arrays (:class:`Run`), group colours, and its evaluation, recomputed when
stale."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flockrl.report.groups import load_config
from flockrl.runlog import evaluated_since, peek_checkpoint, read_csv

ALGO_COLORS = {"matd3": "tab:blue", "maddpg": "tab:orange"}
PALETTE = ["tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
           "tab:cyan", "tab:gray"]


@dataclasses.dataclass
class Run:
    path: Path
    config: dict[str, Any]
    label: str
    metrics: dict[str, np.ndarray] | None
    updates: dict[str, np.ndarray] | None
    bias: dict[str, np.ndarray] | None
    val: dict[str, np.ndarray] | None = None
    eval: dict[str, Any] | None = None
    eval_note: str | None = None
    best_episode: int | None = None
    """The training episode of the validation that checkpoints/best.pt records (None: none)."""

    @property
    def algo(self) -> str:
        return str(self.config["train"].get("algo", "?"))

    @property
    def seed(self) -> Any:
        return self.config["train"].get("seed", "?")

    @property
    def name(self) -> str:
        return f"{self.label} s{self.seed}"

    @property
    def n_agents(self) -> int:
        return int(self.config["env"].get("n_agents", 0))

    def agent_mean(self, table: dict[str, np.ndarray] | None, prefix: str) -> np.ndarray | None:
        """Mean over agents of the columns ``<prefix>_<i>``."""
        if table is None:
            return None
        cols = sorted((int(k.rsplit("_", 1)[1]), v) for k, v in table.items()
                      if k.startswith(prefix + "_") and k[len(prefix) + 1:].isdigit())
        if not cols:
            return None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(np.stack([v for _, v in cols]), axis=0)


def _read_table(path: Path) -> dict[str, np.ndarray] | None:
    """A run's CSV as arrays, or None when missing, unreadable or without rows."""
    if not path.is_file():
        return None
    try:
        cols = read_csv(path)
    except (StopIteration, ValueError, OSError):
        return None
    if not cols or not next(iter(cols.values())):
        return None
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def tail_length(n: int) -> int:
    """How many of ``n`` measurements make a run's headline: the last quarter, at least one."""
    return max(1, n // 4)


def tail_mean(x: Sequence[float] | np.ndarray) -> float:
    """The mean of the last :func:`tail_length` values of ``x``, NaNs ignored: a run's headline
    critic bias from its measurements in training order."""
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all NaN
        return float(np.nanmean(a[-tail_length(a.size):]))


def critic_bias(bias: dict[str, np.ndarray] | None) -> float | None:
    """A run's critic bias, Q - Monte Carlo return (``bias.csv``'s ``bias_i`` columns, as
    :func:`_read_table` reads them, averaged over the agents), averaged over the last quarter
    of its measurements (:func:`tail_mean`, as the report's overestimation summary does); None
    without a bias.csv with rows."""
    cols = sorted((k for k in bias or () if k.startswith("bias_")), key=lambda k: int(k[5:]))
    if not cols:
        return None
    return tail_mean(np.mean(np.stack([bias[k] for k in cols]), axis=0))  # type: ignore[index]


def run_critic_bias(run: Path) -> float | None:
    """:func:`critic_bias` of the run folder's ``bias.csv``."""
    return critic_bias(_read_table(Path(run) / "bias.csv"))


def _load_runs(groups: dict[str, list[Path]]) -> list[Run]:
    runs = []
    for label, paths in groups.items():
        for p in paths:
            runs.append(Run(p, load_config(p), label, _read_table(p / "metrics.csv"),
                            _read_table(p / "updates.csv"), _read_table(p / "bias.csv"),
                            _read_table(p / "val.csv"), best_episode=_best_episode(p)))
    return runs


def _best_episode(run: Path) -> int | None:
    """The episode of best.pt's own ``best`` record, or None (no best.pt, or not readable)."""
    path = run / "checkpoints" / "best.pt"
    if not path.is_file():
        return None
    try:
        return int((peek_checkpoint(path) or {})["best"]["episode"])
    except (KeyError, TypeError, ValueError):
        return None


def _colors(labels: Sequence[str], algos: dict[str, str]) -> dict[str, str]:
    """matd3 tab:blue, maddpg tab:orange (first group of each); the rest from PALETTE."""
    out: dict[str, str] = {}
    used: set[str] = set()
    spare = iter(PALETTE * (1 + len(labels) // len(PALETTE)))
    for lab in labels:
        c = ALGO_COLORS.get(algos[lab])
        if c is None or c in used:
            c = next(spare)
        out[lab] = c
        used.add(c)
    return out


# ---------------------------------------------------------------------------------- evaluation
def _eval_ok(res: dict[str, Any] | None, episodes: int, seed: int,
             env: dict[str, Any] | None = None) -> bool:
    """Whether ``res`` (an eval.json) is the run's evaluation on ``episodes`` from ``seed``, in
    the run's own world: the agent and obstacle counts of ``env`` (the run's config's env
    section), which an evaluation with ``--agents`` / ``--obstacles`` written by an earlier
    version under the same name would not have."""
    from flockrl.evaluate import metric_keys

    if not isinstance(res, dict):
        return False
    return (res.get("episodes") == episodes and res.get("seed", seed) == seed
            and all(k in res for k in metric_keys(res)) and not counts_differ(res, env))


def counts_differ(res: dict[str, Any], env: dict[str, Any] | None) -> list[str]:
    """The agent / obstacle counts (``"n_obstacles 20, not 10"``) in which the evaluation
    ``res`` ran otherwise than the run's env section ``env`` says; empty when they agree or
    either side does not say."""
    ran = res.get("env")
    if not isinstance(ran, dict) or not isinstance(env, dict):
        return []
    return [f"{k} {ran[k]}, not {env[k]}" for k in ("n_agents", "n_obstacles")
            if k in ran and k in env and ran[k] != env[k]]


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _env_class(run: Run) -> Any:
    """The flocking env class of a run (FlockingEnv or the subclass its config names), or None
    for a run on a PettingZoo env or on a class that cannot be imported here."""
    from flockrl.evaluate import env_class_of

    try:
        return env_class_of(run.config["train"].get("env", "flocking"))
    except ValueError:
        return None


def pettingzoo_run(run: Run) -> bool:
    """Whether a run trained on a PettingZoo env (False where its env cannot be imported)."""
    from flockrl.run_config import names_pettingzoo_env

    return names_pettingzoo_env(str(run.config["train"].get("env", "flocking")))


def _run_eval(run: Run, episodes: int, seed: int) -> None:
    from flockrl.evaluate import evaluate

    env = run.config.get("env")
    path = run.path / "eval.json"
    res = _read_json(path) if path.is_file() else None
    if _eval_ok(res, episodes, seed, env) and evaluated_since(run.path, path):
        run.eval = res
        return
    if (isinstance(res, dict) and evaluated_since(run.path, path)
            and _eval_ok(res, res.get("episodes", -1), res.get("seed", -1), env)):
        # the run's own, current evaluation on other episodes: kept, as compare and sweep
        # summaries read it; this report's goes beside it
        path = run.path / f"eval_{episodes}ep_seed{seed}.json"
        res = _read_json(path) if path.is_file() else None
        if _eval_ok(res, episodes, seed, env) and evaluated_since(run.path, path):
            run.eval = res
            return
    if _env_class(run) is None and not pettingzoo_run(run):
        run.eval_note = (f"trained on {run.config['train']['env']!r}, which cannot be imported "
                         "here: not evaluated")
        return
    try:
        run.eval = evaluate(run.path, episodes=episodes, seed=seed,
                            out=None if path.name == "eval.json" else path)
    except (FileNotFoundError, ValueError) as exc:
        run.eval_note = f"not evaluated: {exc}"


# ---------------------------------------------------------------------------------- figures
