"""The compile toolkit of the package's numba code: the options every compiled function
is built with (:data:`JIT`, :data:`INLINE`), stack arrays, arrays carved from a buffer,
views without reference counts, fixed-size tuples, the one-line notice on stderr while
compiling, and a linear-time copy of inlined code for numba's inliner
(:class:`_ScopeSharingCopy`).

Each helper is a plain Python function (what ``NUMBA_DISABLE_JIT`` runs) with a compiled
form inlined into its caller: an intrinsic (:func:`_intrinsic_with_python`) or, for
``fixed_tuple``, an overload. Nothing here knows the physics or the tasks. The inliner
patch and the intrinsics reach into numba's internals, so the numba dependency is pinned
to the tested minor versions (tests/test_jit.py names the internals and fails if they move).
"""

from __future__ import annotations

import copy
import hashlib
import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
from numba import types
from numba.core import cgutils, config, event, inline_closurecall, ir
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic, overload
from numba.np.arrayobj import populate_array
from numba.np.unsafe.ndarray import to_fixed_tuple

#: The options of every compiled function: cached on disk, numpy's error model (no
#: ZeroDivisionError checks in the loops), the GIL released.
JIT = dict(cache=True, error_model="numpy", nogil=True)
#: :data:`JIT` for a function compiled into each caller (numba's IR inliner).
INLINE = dict(JIT, inline="always")

#: Most stack memory the stage arrays of one pass may take.
STACK_BYTES = 128 * 1024


def unmanaged(arr):
    """A view of ``arr`` without numba's reference count (a null meminfo); plain Python
    (``NUMBA_DISABLE_JIT``) gets ``arr`` itself.

    Every array variable of an inlined call costs an atomic incref/decref pair; a step at
    small batch sizes spent much of its time in them. Views of an unmanaged array are
    unmanaged, so their refcount operations become a null test. The caller must keep the
    owner alive while the view is used (a borrowed argument, or :func:`keep_alive`)."""
    return arr


def any_layout(arr):
    """``arr`` typed, compiled, as an array of any layout (numba's "A"), with the same data;
    plain Python gets ``arr`` itself. Callers that pass their arrays through it to one
    compiled function share its one compiled version (a C-contiguous array and a slice of
    one are different types, and each type is a compile of its own)."""
    return arr


def keep_alive(obj):
    """No-op use of ``obj`` that keeps a managed owner of :func:`unmanaged` views alive up to here."""
    return None


@intrinsic
def _null_meminfo_view(typingctx, arr):
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        src = context.make_array(arr)(context, builder, value=args[0])
        dst = context.make_array(arr)(context, builder)
        for name in ("parent", "nitems", "itemsize", "data", "shape", "strides"):
            setattr(dst, name, getattr(src, name))
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        return dst._getvalue()
    return arr(arr), codegen


@intrinsic
def _retyped_any_layout(typingctx, arr):
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        return impl_ret_borrowed(context, builder, signature.return_type, args[0])
    return arr.copy(layout="A")(arr), codegen


@intrinsic
def _use(typingctx, obj):
    def codegen(context, builder, signature, args):
        return context.get_dummy_value()
    return types.none(obj), codegen


def stack_empty(shape, dtype):
    """An uninitialized C-contiguous array of ``shape`` (a tuple) on the stack of the
    compiled caller, freed when that function returns; plain Python gets ``np.empty``.

    No allocator call (a heap array's creation and release are not free), and LLVM knows
    distinct stack arrays do not overlap, so loops over them vectorize as over fresh heap
    arrays. Call it only outside loops (each call grows the frame) and for small sizes
    (:data:`STACK_BYTES`); its views carry no reference count, like :func:`unmanaged`."""
    return np.empty(shape, dtype)


def carve(A, offset, shape, dtype):
    """A C-contiguous ``dtype`` array of ``shape`` viewing the float64 array ``A`` from its
    word ``offset`` on; no bounds check (the caller's layout guarantees the room), no
    reference count (the caller keeps ``A`` alive, as with :func:`unmanaged`).

    Compiled, the shape stays the caller's values (a numpy reshape goes through a C helper
    that hides them from the optimizer), so constant shapes remain constants."""
    count = int(np.prod(shape))
    return A[offset:].view(dtype)[:count].reshape(shape)


def _is_shape(shape) -> bool:
    return isinstance(shape, types.UniTuple) and isinstance(shape.dtype, types.Integer)


def _c_array(context, builder, arrty, shape_type, shape, data):
    """The struct of a C-contiguous array ``arrty`` over ``data`` with the dimensions ``shape``."""
    dims = [context.cast(builder, d, shape_type.dtype, types.intp)
            for d in cgutils.unpack_tuple(builder, shape, shape_type.count)]
    itemsize = context.get_constant(types.intp, context.get_abi_sizeof(context.get_data_type(arrty.dtype)))
    strides, step = [], itemsize
    for d in reversed(dims):
        strides.insert(0, step)
        step = builder.mul(step, d)
    ary = context.make_array(arrty)(context, builder)
    populate_array(ary, data=data, shape=dims, strides=strides, itemsize=itemsize, meminfo=None)
    return ary._getvalue()


@intrinsic
def _stack_array(typingctx, shape, dtype):
    if not (_is_shape(shape) and isinstance(dtype, types.NumberClass)):
        return None
    arrty = types.Array(dtype.dtype, shape.count, "C")

    def codegen(context, builder, signature, args):
        count = context.get_constant(types.intp, 1)
        for d in cgutils.unpack_tuple(builder, args[0], shape.count):
            count = builder.mul(count, context.cast(builder, d, shape.dtype, types.intp))
        data = builder.alloca(context.get_data_type(dtype.dtype), size=count)
        data.align = 64
        return _c_array(context, builder, arrty, shape, args[0], data)
    return arrty(shape, dtype), codegen


@intrinsic
def _carved_array(typingctx, A, offset, shape, dtype):
    if not (isinstance(A, types.Array) and A.dtype == types.float64 and isinstance(offset, types.Integer)
            and _is_shape(shape) and isinstance(dtype, types.NumberClass)):
        return None
    elem_type = dtype.dtype
    arrty = types.Array(elem_type, shape.count, "C")

    def codegen(context, builder, signature, args):
        src = context.make_array(A)(context, builder, value=args[0])
        first = builder.gep(src.data, [context.cast(builder, args[1], offset, types.intp)])
        data = builder.bitcast(first, context.get_data_type(elem_type).as_pointer())
        return _c_array(context, builder, arrty, shape, args[2], data)
    return arrty(A, offset, shape, dtype), codegen


def fixed_tuple(arr, n):
    """The first ``n`` items of the 1-D ``arr`` as a tuple; compiled, ``n`` must be a constant."""
    return tuple(arr[:n])


@overload(fixed_tuple, inline="always")
def _fixed_tuple_impl(arr, n):
    return lambda arr, n: to_fixed_tuple(arr, n)


def _intrinsic_with_python(intrinsic_, python):
    """``intrinsic_`` under the name and docstring of the plain function ``python``, which it
    runs when called from Python (``NUMBA_DISABLE_JIT``, and the core's numpy views).

    Compiled code calls the intrinsic directly: numba emits its code at the call site. An
    ``@overload`` wrapper would be compiled in full as a function of its own for every
    argument type, only to be inlined (about a second of a single env's first start)."""
    if config.DISABLE_JIT:
        return python
    cls = type(intrinsic_)
    intrinsic_.__class__ = type(python.__name__, (cls,), {"__call__": lambda self, *a, **k: python(*a, **k),
                                                          "__doc__": python.__doc__})
    return intrinsic_


stack_empty = _intrinsic_with_python(_stack_array, stack_empty)
carve = _intrinsic_with_python(_carved_array, carve)
unmanaged = _intrinsic_with_python(_null_meminfo_view, unmanaged)
any_layout = _intrinsic_with_python(_retyped_any_layout, any_layout)
keep_alive = _intrinsic_with_python(_use, keep_alive)


PACKAGE = __name__.rpartition(".")[0]


def _uses_numba(module: ModuleType) -> bool:
    """Whether ``module`` holds anything of numba's (``njit``, ``overload``, ``types``, ...):
    the mark of a module that defines compiled code."""
    for value in list(vars(module).values()):
        name = value.__name__ if isinstance(value, ModuleType) else getattr(value, "__module__", None)
        if isinstance(name, str) and name.split(".")[0] == "numba":
            return True
    return False


_FROM_IMPORT = re.compile(r"^[ \t]*from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.M)
_IMPORT = re.compile(r"^[ \t]*import[ \t]+([\w., \t]+)", re.M)


def _imported(module: ModuleType) -> set[str]:
    """The package's loaded modules that ``module``'s source imports, anywhere in it (read
    with a pattern, not parsed: a tenth of the time, and a false find only adds a module)."""
    try:
        source = Path(module.__file__).read_text(encoding="utf-8")
    except (OSError, TypeError):  # no source file (e.g. a zip install)
        return set()
    package = module.__spec__.parent if module.__spec__ else module.__name__.rpartition(".")[0]
    names = set()
    for base, imported in _FROM_IMPORT.findall(source):
        base = importlib.util.resolve_name(base, package) if base.startswith(".") else base
        names.add(base)
        names.update(f"{base}.{word.split()[0]}" for word in imported.strip("()").split(",") if word.split())
    for imported in _IMPORT.findall(source):
        names.update(word.split()[0] for word in imported.split(",") if word.split())
    return {name for name in names if name.startswith(PACKAGE + ".") and name in sys.modules}


def compiled_dependencies(name: str) -> list[ModuleType]:
    """The package's modules, other than ``name``, whose compiled code the kernels of the
    module ``name`` may embed: those it imports, directly or through each other, that define
    compiled code (:func:`_uses_numba`); by name."""
    seen, todo = {name}, [name]
    while todo:
        for other in _imported(sys.modules[todo.pop()]) - seen:
            seen.add(other)
            todo.append(other)
    return [sys.modules[m] for m in sorted(seen - {name}) if _uses_numba(sys.modules[m])]


def dependency_stamp(name: str) -> int:
    """A hash of the source of :func:`compiled_dependencies` of the module ``name``.

    numba's cache tracks only the file of a compiled function, not the code it inlines or
    calls from other modules; a kernel that holds the stamp in its closure is cached under
    it, so that a change in those modules recompiles it instead of running stale code."""
    digest = hashlib.sha256()
    for module in compiled_dependencies(name):
        try:
            digest.update(Path(module.__file__).read_bytes())
        except (OSError, TypeError):  # no source file (e.g. a zip install): numba cannot cache anyway
            digest.update(module.__name__.encode())
    return int(digest.hexdigest()[:15], 16)


class _CompileNotice(event.Listener):
    """Prints one line on stderr when this package's kernels start compiling (a numba cache
    miss: the first use on a machine, or after a change of the source), once per process."""

    shown = False

    def on_start(self, ev) -> None:
        if _CompileNotice.shown:
            return
        func = getattr(ev.data.get("dispatcher"), "py_func", None)
        if getattr(func, "__module__", "").startswith("slidercrank_env."):
            _CompileNotice.shown = True
            print("slidercrank_env: compiling the numba kernels for this machine (first use; cached for later "
                  "runs) ...", file=sys.stderr, flush=True)

    def on_end(self, ev) -> None:
        return None


event.register("numba:compile", _CompileNotice())


class _ScopeSharingCopy:
    """The ``copy`` module as numba's inliner sees it, with one change: while a call is being
    inlined, the callee's blocks are deep-copied with one memo per scope.

    The inliner copies the callee block by block, each with a fresh memo, so every block
    takes its own copy of the callee's whole scope (all its variables): quadratic in the
    size of the callee, and the kernels nest inlined functions several levels deep (most
    of a cold start went there). With a shared memo the scope is copied once; the copies
    are otherwise the same, and the inliner points every inlined block at the caller's
    scope afterwards, so the compiled code does not change."""

    def __init__(self) -> None:
        self.memos: dict | None = None

    def deepcopy(self, obj, memo=None):
        if memo is None and self.memos is not None and isinstance(obj, ir.Block):
            memo = self.memos.setdefault(id(obj.scope), {})
        return copy.deepcopy(obj, memo)

    def __getattr__(self, name):
        return getattr(copy, name)


def _install_scope_sharing_copy() -> None:
    """Route the block copies of ``InlineWorker.inline_ir`` through :class:`_ScopeSharingCopy`:
    numba's inliner copies the callee's blocks with ``copy.deepcopy``, looked up as the global
    ``copy`` of ``numba.core.inline_closurecall``, which this replaces."""
    worker = inline_closurecall.InlineWorker
    if getattr(worker.inline_ir, "_shares_scope_copies", False):
        return
    shim = _ScopeSharingCopy()
    original = worker.inline_ir

    def inline_ir(self, *args, **kwargs):
        outer, shim.memos = shim.memos, {}
        try:
            return original(self, *args, **kwargs)
        finally:
            shim.memos = outer

    inline_ir._shares_scope_copies = True
    inline_ir.__wrapped__ = original
    inline_closurecall.copy = shim
    worker.inline_ir = inline_ir


_install_scope_sharing_copy()
