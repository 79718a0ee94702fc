"""Packaging: the top-level packages resolve to this repository, imports stay light, and
the console script is installed."""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _modules_after_import(statement: str, **env: str) -> set[str]:
    """Top-level module names loaded by ``statement`` in a fresh interpreter."""
    code = f"import sys, json\n{statement}\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=str(REPO), env=dict(os.environ, MPLBACKEND="Agg", **env))
    assert run.returncode == 0, run.stderr
    return set(json.loads(run.stdout.strip().splitlines()[-1]))


@pytest.mark.parametrize("name", ["slidercrank_env", "slidercrank_env.physics", "agents", "baselines"])
def test_packages_resolve_to_this_repo(name):
    module = importlib.import_module(name)
    path = Path(module.__file__).resolve()
    assert REPO in path.parents, f"{name} imported from {path}, not from {REPO}"


def test_import_slidercrank_env_is_light():
    loaded = _modules_after_import("import slidercrank_env")
    heavy = {"torch", "stable_baselines3", "matplotlib", "agents", "baselines", "tensorboard", "pandas"}
    assert not loaded & heavy, f"import slidercrank_env loaded {sorted(loaded & heavy)}"


def test_import_physics_has_no_gym_or_torch():
    """The physics layer works with gymnasium, torch and the upper layers made unimportable.

    ``slidercrank_env/__init__`` registers the Gymnasium ids, so the package is loaded here
    without running it: the physics' own imports (and the compile toolkit, ``_jit``) are all
    that run."""
    blocked = ["gymnasium", "gym", "torch", "stable_baselines3", "matplotlib", "agents", "baselines"]
    statement = (
        "import importlib, types\n"
        f"for name in {blocked!r}: sys.modules[name] = None\n"
        "package = types.ModuleType('slidercrank_env')\n"
        f"package.__path__ = [{str(REPO / 'slidercrank_env')!r}]; sys.modules['slidercrank_env'] = package\n"
        "mod = importlib.import_module('slidercrank_env.physics')\n"
        "m = mod.SliderCrankModel(mod.SliderCrankParams.paper())\n"
        "assert m.energy([0.1, 0.0], [1.0, 0.0]) > 0\n"
        "ours = {name for name in sys.modules if name.startswith('slidercrank_env.')}\n"
        "assert {name.split('.')[1] for name in ours} == {'physics', '_jit', 'errors'}, sorted(ours)\n"
        "[sys.modules.pop(name) for name in " + repr(blocked) + "]"
    )
    loaded = _modules_after_import(statement)
    assert "numba" in loaded  # it really loaded and compiled
    assert not loaded & set(blocked), f"physics pulled in {sorted(loaded & set(blocked))}"


def test_console_script_declared():
    scripts = [ep for ep in metadata.entry_points(group="console_scripts") if ep.name == "slidercrank"]
    assert len(scripts) == 1
    assert scripts[0].value == "benchmark.cli:main"


def _console_script() -> str:
    candidate = Path(sys.executable).parent / "slidercrank"
    found = str(candidate) if candidate.exists() else shutil.which("slidercrank")
    assert found, "the 'slidercrank' console script is not installed next to the interpreter or on PATH"
    return found


def test_console_script_help_exits_zero():
    run = subprocess.run([_console_script(), "--help"], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, MPLBACKEND="Agg"))
    assert run.returncode == 0, run.stderr
    assert "usage: slidercrank" in run.stdout
    for command in ("demo", "bench", "evaluate", "compare", "train", "reproduce"):
        assert command in run.stdout


def test_cli_help_does_not_load_torch():
    """``slidercrank --help`` lists the sub-commands without importing any of them."""
    loaded = _modules_after_import(
        "from benchmark import cli\n"
        "try:\n    cli.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0, e.code")
    assert not loaded & {"torch", "stable_baselines3", "agents", "baselines"}


def test_second_process_loads_every_kernel_from_the_cache():
    """A new process compiles nothing once the kernels are cached: numba keys a closure's
    cache entries by its pickled cells, so a cell that pickles differently per process (a
    dispatcher does) would recompile the step kernel (~40 s) in every new process."""
    code = ("import numpy as np, gymnasium as gym, slidercrank_env\n"
            "env = gym.make('SliderCrank-v0'); env.reset(seed=0); env.step(np.zeros(2, np.float32))\n"
            "venv = gym.make_vec('SliderCrank-v0', num_envs=3, vectorization_mode='vector_entry_point')\n"
            "venv.reset(seed=0); venv.step(np.zeros((3, 2), np.float32))\n"
            "rand = {'EI': [0.9, 1.1]}  # the per-env parameter kernels (closures of another constant)\n"
            "env = gym.make('SliderCrank-v0', randomize=rand); env.reset(seed=0); env.step(np.zeros(2, np.float32))\n"
            "venv = gym.make_vec('SliderCrank-v0', num_envs=3, vectorization_mode='vector_entry_point', randomize=rand)\n"
            "venv.reset(seed=0); venv.step(np.zeros((3, 2), np.float32))\n")
    env = dict(os.environ, NUMBA_DEBUG_CACHE="1")
    for _ in range(2):  # the first run fills the cache if this test runs alone
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, env=env)
        assert run.returncode == 0, run.stderr
    log = (run.stdout + run.stderr).splitlines()
    assert any("data loaded" in line and "step_kernel" in line for line in log)  # it did use the cache
    assert not [line for line in log if "data saved" in line]


def test_a_compile_prints_one_notice_on_stderr_and_a_cached_run_none(tmp_path):
    """Compiling (an empty numba cache) says so on stderr, once per process, however many
    kernels compile; a process that loads them from the cache prints nothing."""
    code = ("import numpy as np\n"
            "from slidercrank_env.envs.starting import orbit_state\n"
            "from slidercrank_env.physics import SliderCrankModel, SliderCrankParams\n"
            "out = np.empty(2); orbit_state(np.zeros((1, 4, 2)), 1.0, 1.0, 1.0, 0.5, out)\n"
            "SliderCrankModel(SliderCrankParams.paper()).midspan_deflection([0.0, 1e-3])\n")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=str(REPO),
                           env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))) for _ in range(2)]
    assert [run.returncode for run in runs] == [0, 0], runs[0].stderr
    notices = [line for line in runs[0].stderr.splitlines() if "compiling the numba kernels" in line]
    assert len(notices) == 1 and notices[0].startswith("slidercrank_env:")
    assert "compiling" not in runs[1].stderr
