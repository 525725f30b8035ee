"""A minimal TOML writer for tests (the standard library only reads TOML).

Supports what spec files use: strings, booleans, integers, floats (including nan/inf),
arrays of scalars, tables and arrays of tables, one level deep.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r}")


def dumps(doc: Mapping[str, Any]) -> str:
    """TOML text of ``doc``."""
    head: list[str] = []
    body: list[str] = []
    for key, value in doc.items():
        if isinstance(value, Mapping):
            body.append(f"[{key}]")
            body.extend(f"{k} = {_scalar(v)}" for k, v in value.items())
            body.append("")
        elif isinstance(value, list) and value and all(isinstance(x, Mapping) for x in value):
            for item in value:
                body.append(f"[[{key}]]")
                body.extend(f"{k} = {_scalar(v)}" for k, v in item.items())
                body.append("")
        else:
            head.append(f"{key} = {_scalar(value)}")
    return "\n".join(head + [""] + body)
