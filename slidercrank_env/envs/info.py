"""The ``info`` dict of a step: its entries (:data:`INFO`, where a step's outputs hold each:
:class:`InfoPlan`), built when it is first read (:class:`LazyInfo`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .arena import FLAG, FLAGS, Rows
from .tasks import REWARD_TERMS

#: The entries of a step's info, in order: key -> (what it holds, unit), all SI. A key names
#: a row of the envs' table (:class:`~.arena.Rows`; "q", "q_dot": the n rows of the modes),
#: a flag (:data:`~.arena.FLAGS`) or, "reward_terms", one entry per reward term.
INFO = {
    "theta": ("crank angle θ (not wrapped)", "rad"),
    "theta_dot": ("crank speed θ̇", "rad/s"),
    "q": ("modal amplitudes, an array (n,)", "m"),
    "q_dot": ("modal velocities, an array (n,)", "m/s"),
    "w_mid": ("mid-span deflection w(l/2)", "m"),
    "t": ("time since the episode's start", "s"),
    "torque": ("motor torque applied over the step", "N m"),
    "voltage": ("piezo voltage applied over the step", "V"),
    "saturated": ("an action was outside the box (clipped)", "bool"),
    "reward_terms": ("dict: the unweighted reward terms, one per row of the reward table", "-"),
    "diverged": ("terminated by numerical divergence", "bool"),
    "failure": ("terminated by the deflection bound", "bool"),
    "omega_ref": ("the episode's reference (or prescribed) crank speed", "rad/s"),
}
INFO_KEYS = tuple(INFO)
MODE_KEYS = ("q", "q_dot")
TERMS_KEY = "reward_terms"
#: The keys of a single env's lazy info, and of a vector env's (with Gymnasium's masks ``_key``).
SINGLE_KEYS = frozenset(INFO_KEYS)
STACKED_KEYS = frozenset(INFO_KEYS + tuple("_" + k for k in INFO_KEYS))
_MISSING = object()
_ROW, _MODES, _FLAG, _TERMS = range(4)


def info_table() -> str:
    """:data:`INFO` as the rows of a markdown table (the env docstrings' Info section)."""
    rows = [("Key", "Value", "Unit")] + [(key, what, unit) for key, (what, unit) in INFO.items()]
    widths = [max(len(row[c]) for row in rows) for c in range(3)]
    lines = ["| " + " | ".join(cell.ljust(w) for cell, w in zip(row, widths)) + " |" for row in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


class InfoPlan:
    """Where each :data:`INFO` entry lives in a step's outputs: the rows of the envs' table
    up to ``rows.memory`` and the flags; builds the entries of one env (:meth:`single`) or
    stacked over the envs (:meth:`stacked`)."""

    def __init__(self, rows: Rows, n_modes: int):
        terms = slice(rows.terms, rows.terms + len(REWARD_TERMS))
        self.plan = []
        for key in INFO_KEYS:
            if key == TERMS_KEY:
                self.plan.append((key, _TERMS, terms))
            elif key in MODE_KEYS:
                self.plan.append((key, _MODES, slice(getattr(rows, key), getattr(rows, key) + n_modes)))
            elif key in FLAGS:
                self.plan.append((key, _FLAG, int(FLAG[key])))
            else:
                self.plan.append((key, _ROW, getattr(rows, key)))

    def single(self, values: np.ndarray, flags: bytes) -> dict:
        """The entries of one env from its column ``values`` and its flag bytes: Python
        floats and bools, the modes' arrays copies."""
        numbers = values.tolist()
        out = {}
        for key, kind, at in self.plan:
            if kind == _ROW:
                out[key] = numbers[at]
            elif kind == _FLAG:
                out[key] = flags[at] == 1
            elif kind == _MODES:
                out[key] = values[at].copy()
            else:
                out[key] = dict(zip(REWARD_TERMS, numbers[at]))
        return out

    def stacked(self, values: np.ndarray, flags: np.ndarray, every: np.ndarray) -> dict:
        """The entries over the envs from fresh copies of the output rows ``values`` (rows, B)
        and ``flags`` (FLAGS, B), each with Gymnasium's mask ``_key`` (``every``)."""
        out = {}
        for key, kind, at in self.plan:
            if kind == _TERMS:
                terms = dict(zip(REWARD_TERMS, values[at]))
                out[key] = {**terms, **dict.fromkeys(["_" + name for name in terms], every)}
            else:
                out[key] = flags[at] if kind == _FLAG else values[at].T if kind == _MODES else values[at]
        return {**out, **dict.fromkeys(["_" + key for key in out], every)}


def _filling(name: str):
    """``dict.<name>``, after the lazy entries are in."""
    method = getattr(dict, name)

    def call(self, *args, **kwargs):
        self._fill()
        return method(self, *args, **kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = method.__doc__
    return call


class LazyInfo(dict):
    """A ``dict`` (subclass) whose entries are computed the first time any of them is read.

    Creating a step's info (thirteen entries, two arrays, a nested dict) takes longer than
    the step's physics, and most callers never read most steps' info: stable-baselines3,
    for example, only asks every step whether it holds "episode" or "terminal_observation".
    So a step returns a LazyInfo holding a snapshot of the step's outputs (copied at step
    time: later steps do not change it) and the function that turns them into the entries.

    It behaves as the dict it stands for: indexing, ``in``, ``len``, iteration, ``==``,
    ``repr``, copying, pickling (as a plain dict), ``dict(info)`` and ``{**info}`` all see
    every entry, as does ``json.dumps``. Looking up or setting a key that is not one of the
    step's (the wrappers' "episode", "terminal_observation", "TimeLimit.truncated") builds
    nothing. The one difference: C code that walks a dict's storage without its methods
    (``PyDict_Next``, e.g. orjson without ``OPT_PASSTHROUGH_SUBCLASS``) sees only the entries
    built so far (before any read, only the one entry stored at once); pass it ``dict(info)``.
    """

    __slots__ = ("_src",)  # (lazy keys, build, its argument) until built, then None

    def __init__(self, *args, **kwargs):  # LazyInfo(...) is a plain dict with nothing lazy
        dict.__init__(self, *args, **kwargs)
        self._src = None

    def _fill(self) -> None:
        src = self._src
        if src is None:
            return
        self._src = None
        keys, build, arg = src
        entries = build(arg)
        # keys set before the build (not the step's own) go after the step's, as in a plain dict
        earlier = {k: v for k, v in dict.items(self) if k not in keys}
        dict.clear(self)
        dict.update(self, entries)
        dict.update(self, earlier)

    def _lazy(self, key) -> bool:
        """Whether ``key`` is one of the step's entries and they are not built yet (builds nothing)."""
        src = self._src
        try:
            return src is not None and key in src[0]
        except TypeError:  # an unhashable key: dict raises its own error below
            return False

    def __getitem__(self, key):
        if self._lazy(key):
            self._fill()
        return dict.__getitem__(self, key)

    def get(self, key, default=None):
        if self._lazy(key):
            self._fill()
        return dict.get(self, key, default)

    def __contains__(self, key) -> bool:
        return self._lazy(key) or dict.__contains__(self, key)

    def __setitem__(self, key, value) -> None:
        if self._lazy(key):
            self._fill()
        dict.__setitem__(self, key, value)

    def __delitem__(self, key) -> None:
        if self._lazy(key):
            self._fill()
        dict.__delitem__(self, key)

    def pop(self, key, default=_MISSING):
        if self._lazy(key):
            self._fill()
        return dict.pop(self, key) if default is _MISSING else dict.pop(self, key, default)

    def setdefault(self, key, default=None):
        if self._lazy(key):
            self._fill()
        return dict.setdefault(self, key, default)

    def __len__(self) -> int:
        src = self._src
        if src is None:
            return dict.__len__(self)
        return dict.__len__(self) + sum(1 for k in src[0] if not dict.__contains__(self, k))

    def __eq__(self, other) -> bool:
        self._fill()
        if isinstance(other, LazyInfo):
            other._fill()
        return dict.__eq__(self, other)

    def __ne__(self, other) -> bool:
        result = self.__eq__(other)
        return result if result is NotImplemented else not result

    __hash__ = None

    def __reduce__(self):
        self._fill()
        return dict, (dict.copy(self),)

    def __reduce_ex__(self, protocol):
        return self.__reduce__()

    def __repr__(self) -> str:
        self._fill()
        return dict.__repr__(self)

    for _name in ("__iter__", "__reversed__", "keys", "values", "items", "copy", "update", "popitem", "clear",
                  "__or__", "__ror__", "__ior__", "__sizeof__"):
        locals()[_name] = _filling(_name)
    del _name


_new = dict.__new__


_set = dict.__setitem__


def lazy_info(keys: frozenset, build: Callable[[Any], dict], arg: Any, key: str, value: Any) -> LazyInfo:
    """A :class:`LazyInfo` with the entries ``build(arg)``, whose keys are ``keys``, not built
    yet, and ``key: value`` stored at once (one of ``keys``, which the build then provides
    again, or another entry), so that C code that tests a dict's storage for emptiness, such
    as ``json.dumps``, goes on to call its methods."""
    info = _new(LazyInfo)
    _set(info, key, value)
    info._src = (keys, build, arg)
    return info
