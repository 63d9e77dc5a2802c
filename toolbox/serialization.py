"""JSON-safe conversion shared by result files, model export and the command line."""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

__all__ = ["jsonable"]


def jsonable(obj: Any, fallback: Callable[[Any], Any] | None = None) -> Any:
    """``obj`` with numpy scalars/arrays made Python, tuples made lists and NaN/inf made ``None``.

    Objects of other types are returned unchanged, or passed through ``fallback`` (e.g. ``str``)
    when given.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v, fallback) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, fallback) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), fallback)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if obj is None or isinstance(obj, str) or fallback is None:
        return obj
    return fallback(obj)
