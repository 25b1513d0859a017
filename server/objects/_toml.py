"""A small deterministic TOML writer for ``object.toml`` (``tomllib`` only reads).

Supports what object descriptions need: strings, bools, ints, floats (``repr``, so values round-trip exactly),
lists of those, lists of lists, and nested tables (dicts). Output is byte-stable for equal input.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def _scalar(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            raise ValueError(f"TOML value must be finite, got {f}")
        if f == 0.0:
            return "0.0"
        return repr(f)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _value(value: Any) -> str:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    return _scalar(value)


def _is_table(value: Any) -> bool:
    return isinstance(value, Mapping)


def dumps(data: Mapping[str, Any]) -> str:
    """Serialise ``data`` (a dict of tables) to TOML text; key order is kept."""
    lines: list[str] = []

    def emit(table: Mapping[str, Any], path: list[str]) -> None:
        plain = [(k, v) for k, v in table.items() if not _is_table(v) and v is not None]
        subs = [(k, v) for k, v in table.items() if _is_table(v)]
        if path and (plain or not subs):
            if lines:
                lines.append("")
            lines.append("[" + ".".join(_key(p) for p in path) + "]")
        for key, value in plain:
            lines.append(f"{_key(key)} = {_value(value)}")
        for key, value in subs:
            emit(value, [*path, key])

    emit(data, [])
    return "\n".join(lines) + "\n"


def _key(key: str) -> str:
    if key and all(c.isalnum() or c in "_-" for c in key):
        return key
    return json.dumps(key)
