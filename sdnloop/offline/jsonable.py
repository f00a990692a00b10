"""JSON output has no NaN or infinity (the CLI writes with ``allow_nan=False``): map them to null."""

from __future__ import annotations

import math

import numpy as np


def jsonable(obj):
    """``obj`` with numpy scalars as Python numbers and every non-finite float as None."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
