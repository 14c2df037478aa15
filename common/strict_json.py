"""Nested values received on the bus (a status's details, a recorded map) made into what strict
JSON (``allow_nan=False``, a browser's JSON.parse) takes, however hostile: no value raises."""

from __future__ import annotations

import math
from typing import Any

MAX_JSON_DEPTH = 32
"""Maps and lists nested deeper than this are shown as TOO_DEEP (msgpack nests up to a thousand,
past what recursion allows)."""
TOO_DEEP = "(nested too deep)"


def json_ready(value: Any, depth: int = MAX_JSON_DEPTH) -> Any:
    """``value`` as strict JSON takes it: non-finite floats as None, bytes as hex, a value JSON
    has no type for (a msgpack Timestamp) as its repr, map keys as text, and maps or lists
    nested deeper than ``depth`` as TOO_DEEP."""
    if isinstance(value, (dict, list, tuple)):
        if depth <= 0:
            return TOO_DEEP
        if isinstance(value, dict):
            return {str(k): json_ready(v, depth - 1) for k, v in value.items()}
        return [json_ready(v, depth - 1) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int)):
        return value
    return value.hex() if isinstance(value, bytes) else repr(value)
