"""Session set-up: the numba kernels are compiled once, before any test runs.

Every process that builds an env compiles the kernels it needs on an empty numba cache
(a clean clone, CI): the xdist workers, and the subprocesses some tests start (Ray
trials, vector-env workers, CLI runs). :func:`slidercrank_env.precompile.precompile`
compiles every form in two parallel processes first, so that they all load it instead.

The slowest tests (Ray sweeps, outside RL libraries, the reproduction's CLI run) are
collected first: xdist hands tests out in collection order, and the slow ones, most of
their time waiting on subprocesses, would otherwise start last and run alone at the end.
"""

from __future__ import annotations


def pytest_configure(config) -> None:
    if hasattr(config, "workerinput"):  # an xdist worker: its controller has compiled the kernels
        return
    from slidercrank_env.precompile import precompile

    precompile()


SLOW_FIRST = ("test_sweep.py", "test_clients.py", "test_reproduce.py")


def pytest_collection_modifyitems(config, items) -> None:
    def rank(item) -> int:
        name = item.path.name
        return SLOW_FIRST.index(name) if name in SLOW_FIRST else len(SLOW_FIRST)

    items.sort(key=rank)  # stable: the order within each file is kept
