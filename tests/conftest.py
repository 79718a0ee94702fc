"""Session set-up: the numba kernels are compiled once, before any test runs.

Every process that builds an env compiles the kernels it needs on an empty numba cache
(a clean clone, CI): the xdist workers, and the subprocesses some tests start (Ray
trials, vector-env workers, CLI runs). :func:`slidercrank_env.precompile.precompile`
compiles every form in two parallel processes first, so that they all load it instead.
"""

from __future__ import annotations


def pytest_configure(config) -> None:
    if hasattr(config, "workerinput"):  # an xdist worker: its controller has compiled the kernels
        return
    from slidercrank_env.precompile import precompile

    precompile()
