"""Compile every form of the numba kernels into numba's cache, in parallel processes.

A first use compiles the kernels it needs (a notice on stderr says so) and caches them
for later runs. A machine that will start many processes (test workers, Ray workers, a
container image) can pay that once, up front, on all its cores::

    python -m slidercrank_env.precompile

The forms fall into two groups of about equal compile time, :func:`_single_group` and
:func:`_vector_group`, each compiled in a process of its own, so that two cores take about
the time of the larger.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

GROUPS = ("single", "vector")
ENV_IDS = ("SliderCrank-v0", "SliderCrankConstantSpeed-v0")
_RANDOMIZED = {"randomize": {"EI": [0.9, 1.1]}}  # any range: the per-env parameter form of the kernels


def compile_group(group: str) -> None:
    """Run everything of ``group`` once, in this process (what compiles it)."""
    if group not in GROUPS:
        raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
    if group == "single":
        _single_group()
    else:
        _vector_group()


def _single_group() -> None:
    """The single envs (nominal and randomized, float32 and float64 actions), the randomized
    vector envs, the batched integrator with one parameter set per column, the model's
    accelerations."""
    import numpy as np

    from .physics import kernels

    for env_id in ENV_IDS:
        for options in ({}, _RANDOMIZED):
            _run_single(env_id, options, (np.float32, np.float64))
        _run_vector(env_id, _RANDOMIZED, (np.float32,))
    model, states, xi = _model_and_states()
    per_column = [np.repeat(a[..., None], 2, axis=-1) for a in model.packed]
    inputs = np.zeros(2)
    kernels.rk4_steps(states, inputs, inputs, 1e-3, 1, False, *per_column, np.empty(2))
    model.accelerations(xi, xi, 0.0, 0.0)


def _vector_group() -> None:
    """The nominal vector envs (float32 and float64 actions), the batched integrator with a
    shared parameter set, the model's bias forces and energy."""
    import numpy as np

    from .physics import rk4_step

    for env_id in ENV_IDS:
        _run_vector(env_id, {}, (np.float32, np.float64))
    model, states, xi = _model_and_states()
    rk4_step(model, states.T, 0.0, 0.0, 1e-3, 1)
    model.bias_forces(xi, xi)
    model.energy(xi, xi)


def _run_single(env_id: str, options: dict, dtypes: tuple) -> None:
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id, **options)
    env.reset(seed=0)
    for dtype in dtypes:
        env.step(np.zeros(env.action_space.shape, dtype))


def _run_vector(env_id: str, options: dict, dtypes: tuple) -> None:
    import gymnasium as gym
    import numpy as np

    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", **options)
    envs.reset(seed=0)
    for dtype in dtypes:
        envs.step(np.zeros(envs.action_space.shape, dtype))


def _model_and_states():
    """The default model, two states (2N, 2) and two generalized coordinates (2, N), zero."""
    import numpy as np

    from .physics import SliderCrankModel, SliderCrankParams

    model = SliderCrankModel(SliderCrankParams())
    return model, np.zeros((2 * model.n_dof, 2)), np.zeros((2, model.n_dof))


def precompile(groups: tuple[str, ...] = GROUPS, quiet: bool = False) -> float:
    """Compile ``groups`` in one process each, at once; returns the wall time [s]. Raises
    ``RuntimeError`` with the process's stderr if one fails."""
    start = time.perf_counter()
    procs = {g: subprocess.Popen([sys.executable, "-m", "slidercrank_env.precompile", "--group", g], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True) for g in groups}
    failed = {}
    for group, proc in procs.items():
        _, err = proc.communicate()
        if proc.returncode != 0:
            failed[group] = err
    if failed:
        raise RuntimeError("precompiling failed: " + "; ".join(f"{g}: {e.strip()[-2000:]}" for g, e in failed.items()))
    seconds = time.perf_counter() - start
    if not quiet:
        print(f"slidercrank_env: kernels compiled or loaded from the cache in {seconds:.1f} s", file=sys.stderr)
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m slidercrank_env.precompile", description=__doc__.split("\n")[0])
    parser.add_argument("--group", choices=GROUPS, help="compile one group in this process (default: every "
                                                       "group, each in a process of its own)")
    args = parser.parse_args(argv)
    if args.group:
        compile_group(args.group)
    else:
        precompile()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
