import shutil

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
