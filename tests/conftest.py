import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

# The suite runs many tiny tensor ops; on a 2-core machine intra-op threads only add
# contention (measured ~10x slower for tiny training runs), so tests use one thread.
torch.set_num_threads(1)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "needs_compiler: needs a C++ compiler (torch.compile on CPU); skipped without one")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if any(shutil.which(cc) for cc in ("c++", "g++", "clang++")):
        return
    skip = pytest.mark.skip(reason="FlockingEnv(compile=True) needs a C++ compiler for "
                                   "torch.compile on CPU")
    for item in items:
        if "needs_compiler" in item.keywords:
            item.add_marker(skip)


TINY_TRAIN = {"episodes": 8, "num_envs": 4, "batch_size": 16, "buffer_size": 500,
              "learning_starts": 40, "train_every": 10, "tensorboard": False, "progress": False,
              "bias_every": 4, "bias_worlds": 2, "num_units": 16, "checkpoint_every": 4}
TINY_ENV = {"n_agents": 3, "n_obstacles": 2, "max_steps": 10}


@pytest.fixture
def tiny_train() -> dict:
    """TrainConfig fields of a run that trains, logs, checkpoints and measures bias in seconds."""
    return dict(TINY_TRAIN)


@pytest.fixture
def tiny_env() -> dict:
    """FlockingConfig fields of a small world for such a run."""
    return dict(TINY_ENV)


@pytest.fixture
def write_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[[str, str], str]:
    """``write_module(name, source)`` puts a module where imports find it and returns its name
    (for the ``'module:Class'`` specs of ``--env`` and ``--algo``)."""
    def write(name: str, source: str) -> str:
        (tmp_path / f"{name}.py").write_text(source)
        monkeypatch.syspath_prepend(str(tmp_path))
        return name

    return write
