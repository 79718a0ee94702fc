"""Error messages shared by the package and its clients (baselines, agents)."""

from __future__ import annotations


def unexpected_keywords_message(caller: str, unknown, valid) -> str:
    """``f() got an unexpected keyword argument 'x'; valid: [...]``, as Python words it.

    >>> unexpected_keywords_message("f", ["x"], ["a", "b"])
    "f() got an unexpected keyword argument 'x'; valid: ['a', 'b']"
    """
    names = ", ".join(repr(k) for k in unknown)
    noun = "an unexpected keyword argument" if len(unknown) == 1 else "unexpected keyword arguments"
    return f"{caller}() got {noun} {names}; valid: {list(valid)}"
