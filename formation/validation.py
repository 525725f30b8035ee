"""Validation of user input: the field validators (the one full check of a spec file is
:func:`formation.analysis.load_checked_spec`).

Field validators give one-line errors naming the field, the value and what was expected.

Every user-facing value (a spec field, a plug-in's parameter) is checked with these helpers, so
every message has the same form, e.g. ``control.shape_gain: expected a number > 0, got -1``
and ``run.dtt: unknown key 'dtt'; did you mean 'dt'?``. They raise
:class:`~formation.errors.SpecError` with ``field`` the dotted path of the value.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from typing import Any

from formation.errors import SpecError


def fail(path: str, message: str) -> SpecError:
    """The error for the value at ``path`` (raise it)."""
    return SpecError(path, message)


def join(path: str, key: str) -> str:
    """``path.key`` (or ``key`` at the top level)."""
    return f"{path}.{key}" if path else key


def show(value: Any) -> str:
    """``repr(value)``, shortened to 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def did_you_mean(name: str, known: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``known``, else ``"; expected one of a, b"``."""
    hint = difflib.get_close_matches(name, known, n=1)
    if hint:
        return f"; did you mean {hint[0]!r}?"
    return f"; expected one of {', '.join(known)}" if known else ""


def check_keys(table: Mapping[str, Any], allowed: Sequence[str], path: str) -> None:
    """Every key of ``table`` is one of ``allowed`` (else: unknown key, with a "did you mean")."""
    for key in table:
        if key not in allowed:
            raise fail(join(path, key), f"unknown key {key!r}{did_you_mean(key, allowed)}")


def number(value: Any, path: str) -> float:
    """A finite int or float (not a bool) as a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise fail(path, f"expected a number, got {show(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise fail(path, f"expected a finite number, got {show(value)}")
    return x


def positive(value: Any, path: str) -> float:
    """A finite number > 0."""
    x = number(value, path)
    if x <= 0:
        raise fail(path, f"expected a number > 0, got {show(value)}")
    return x


def non_negative(value: Any, path: str) -> float:
    """A finite number >= 0."""
    x = number(value, path)
    if x < 0:
        raise fail(path, f"expected a number >= 0, got {show(value)}")
    return x


def limit(value: Any, path: str) -> float:
    """A limit: a finite number > 0, or ``inf`` (TOML's ``inf``: no limit)."""
    if isinstance(value, float) and value == math.inf:
        return value
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise fail(path, f"expected a number > 0, or inf for no limit, got {show(value)}")
    return float(value)


def integer(value: Any, path: str) -> int:
    """An int (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise fail(path, f"expected an integer, got {show(value)}")
    return int(value)


def boolean(value: Any, path: str) -> bool:
    """``true`` or ``false``."""
    if not isinstance(value, bool):
        raise fail(path, f"expected true or false, got {show(value)}")
    return value
