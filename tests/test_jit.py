"""The compile toolkit (slidercrank_env/_jit.py): the numba it is pinned to, the numba
internals it relies on, the inliner patch at work, and the dependency stamp of the step
kernels covering every module whose compiled code they embed."""

from __future__ import annotations

import importlib
import inspect
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import FunctionType, ModuleType

import numba
import pytest
from numba import njit
from numba.core import inline_closurecall, ir
from packaging.specifiers import SpecifierSet

from slidercrank_env import _jit
from slidercrank_env.envs import step

ROOT = Path(__file__).resolve().parents[1]

#: What _jit.py takes from numba beyond its public API: if one moves, the toolkit breaks
#: (or, for the inliner patch, silently stops sharing copies and a cold start slows down).
INTERNALS = (
    "numba.core.inline_closurecall.InlineWorker.inline_ir",  # wrapped: one copy memo per inlined call
    "numba.core.inline_closurecall.copy",  # the module global whose deepcopy the inliner calls
    "numba.core.ir.Block",  # the copied blocks, each with its .scope
    "numba.core.event.Listener",  # the compile notice
    "numba.core.event.register",
    "numba.core.cgutils.get_null_value",  # the intrinsics' code generation
    "numba.core.cgutils.unpack_tuple",
    "numba.core.imputils.impl_ret_borrowed",
    "numba.np.arrayobj.populate_array",
    "numba.np.unsafe.ndarray.to_fixed_tuple",
    "numba.core.extending._Intrinsic",  # subclassed per helper by _intrinsic_with_python
    "numba.core.config.DISABLE_JIT",
)
jit_only = pytest.mark.skipif(numba.config.DISABLE_JIT, reason="the compiled forms only")


def _resolve(dotted: str):
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def test_numba_is_within_the_pinned_minor_versions():
    pyproject = (ROOT / "pyproject.toml").read_text()
    spec = re.search(r'"numba([^"]*)"', pyproject).group(1)
    assert numba.__version__ in SpecifierSet(spec), (
        f"numba {numba.__version__} is outside the tested range {spec}: check INTERNALS here and widen the pin")


def test_the_numba_internals_the_toolkit_relies_on_are_where_it_expects():
    missing = []
    for dotted in INTERNALS:
        try:
            _resolve(dotted)
        except (ImportError, AttributeError):
            missing.append(dotted)
    assert missing == [], f"numba {numba.__version__} moved {missing}: slidercrank_env/_jit.py needs updating"


@jit_only
def test_the_inliner_copies_the_callee_blocks_through_the_patched_global():
    """numba's inline_ir deep-copies the callee's blocks through the module global ``copy``,
    which the patch replaces: if numba copies them another way, the patch does nothing."""
    worker = inline_closurecall.InlineWorker.inline_ir
    assert getattr(worker, "_shares_scope_copies", False), "the patch is not installed"
    assert "copy.deepcopy(" in inspect.getsource(worker.__wrapped__)
    assert isinstance(inline_closurecall.copy, _jit._ScopeSharingCopy)
    assert "self.scope" in inspect.getsource(ir.Block.__init__)


@jit_only
def test_inlining_a_call_copies_its_blocks_with_one_memo(monkeypatch):
    shim = inline_closurecall.copy
    shared, real = [], shim.deepcopy

    def spy(obj, memo=None):
        if isinstance(obj, ir.Block) and memo is None:
            shared.append(shim.memos is not None)
        return real(obj, memo)

    monkeypatch.setattr(shim, "deepcopy", spy)

    @njit(inline="always")
    def inner(x):
        y = x + 1.0
        return y * y if y > 0 else -y

    @njit
    def outer(x):
        return inner(x) + inner(2.0 * x)

    assert outer(1.0) == 13.0
    assert shared and all(shared), shared


def _reached_modules(functions) -> set[str]:
    """The package modules of the functions, classes and intrinsics the Python code of
    ``functions`` names, followed through every function it reaches (globals, attributes of
    modules, closure cells, nested code): the kernels' compiled code, read independently
    of the import graph that _jit.compiled_dependencies walks."""
    seen, modules, todo = set(), set(), list(functions)
    while todo:
        value = todo.pop()
        value = getattr(value, "py_func", value)
        if isinstance(value, numba.core.extending._Intrinsic):
            modules.add(value._defn.__module__)
            continue
        name = getattr(value, "__module__", None)
        if not (isinstance(name, str) and name.startswith("slidercrank_env.")):
            continue
        if not isinstance(value, FunctionType):
            modules.add(name)
            continue
        if value.__code__ in seen:
            continue
        seen.add(value.__code__)
        modules.add(value.__module__)
        codes, names = [value.__code__], set()
        while codes:
            code = codes.pop()
            names.update(code.co_names)
            codes.extend(c for c in code.co_consts if inspect.iscode(c))
        found = [value.__globals__[n] for n in names if n in value.__globals__]
        found += [cell.cell_contents for cell in value.__closure__ or ()]
        for item in found:
            if isinstance(item, ModuleType):
                todo.extend(getattr(item, n) for n in names if hasattr(item, n))
            else:
                todo.append(item)
    return modules


def test_the_dependency_stamp_covers_every_module_the_kernels_compile():
    kernels = (step.step_kernel, step.step_kernel_per_env, step.step_one, step.reset_kernel)
    reached = _reached_modules(kernels) - {step.__name__}
    stamped = {m.__name__ for m in _jit.compiled_dependencies(step.__name__)}
    assert reached <= stamped, f"compiled into the kernels but not in their stamp: {reached - stamped}"
    assert {"slidercrank_env._jit", "slidercrank_env.physics.kernels", "slidercrank_env.envs.tasks",
            "slidercrank_env.envs.arena", "slidercrank_env.envs.actions", "slidercrank_env.envs.starting"} <= reached
    assert step._STAMP == _jit.dependency_stamp(step.__name__)


def test_an_edit_of_a_compiled_dependency_changes_the_stamp(tmp_path):
    copy = tmp_path / "slidercrank_env"
    shutil.copytree(ROOT / "slidercrank_env", copy, ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONPATH": str(tmp_path)}
    probe = "import slidercrank_env.envs.step as s; print(s._STAMP, s.__file__)"

    def stamp():
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path,
                             check=True).stdout.split()
        assert out[1].startswith(str(tmp_path))
        return out[0]

    before = stamp()
    config = copy / "envs" / "config.py"  # imported by the core, not by the kernels
    config.write_text(config.read_text() + "\n# an edit\n")
    assert stamp() == before
    tasks = copy / "envs" / "tasks.py"
    tasks.write_text(tasks.read_text() + "\n# an edit\n")
    assert stamp() != before
