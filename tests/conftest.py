"""Session set-up: the numba kernels are compiled once, before any test runs.

Every process that builds an env compiles the kernels it needs on an empty numba cache
(a clean clone, CI): the xdist workers, and the subprocesses some tests start (Ray
trials, vector-env workers, CLI runs). :func:`slidercrank_env.precompile.precompile`
compiles every form in two parallel processes first, so that they all load it instead.
The project's own modules are byte-compiled first, for the same reason: an editable
install leaves them uncompiled, and where PYTHONDONTWRITEBYTECODE is set (as on CI
machines) every one of those processes would otherwise compile each module it imports.

The slowest tests (Ray sweeps, outside RL libraries, the reproduction's CLI run) are
collected first: xdist hands tests out in collection order, and the slow ones, most of
their time waiting on subprocesses, would otherwise start last and run alone at the end.
"""

from __future__ import annotations

import compileall
from pathlib import Path

PACKAGES = ("slidercrank_env", "agents", "baselines", "benchmark", "reproduction")


def pytest_configure(config) -> None:
    if hasattr(config, "workerinput"):  # an xdist worker: its controller has compiled the kernels
        return
    root = Path(__file__).resolve().parents[1]
    for package in PACKAGES:
        compileall.compile_dir(root / package, quiet=1)
    from slidercrank_env.precompile import precompile

    precompile()


SLOW_FIRST = ("test_sweep.py", "test_clients.py", "test_reproduce.py")


def pytest_collection_modifyitems(config, items) -> None:
    def rank(item) -> int:
        name = item.path.name
        return SLOW_FIRST.index(name) if name in SLOW_FIRST else len(SLOW_FIRST)

    items.sort(key=rank)  # stable: the order within each file is kept
