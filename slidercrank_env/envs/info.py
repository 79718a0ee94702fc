"""The ``info`` dict of a step, built when it is first read."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .tasks import REWARD_TERMS

INFO_KEYS = ("theta", "theta_dot", "q", "q_dot", "w_mid", "t", "torque", "voltage", "saturated", "reward_terms",
             "diverged", "failure", "omega_ref")
TERM_KEYS = REWARD_TERMS
_MISSING = object()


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
