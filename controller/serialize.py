"""Plain JSON from numerical results: one conversion for model files and run records."""

from __future__ import annotations

import math


def jsonable(obj):
    """``obj`` with numpy scalars and arrays as Python numbers and lists, mapping keys as
    strings, and non-finite floats as None (JSON has no NaN)."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj
