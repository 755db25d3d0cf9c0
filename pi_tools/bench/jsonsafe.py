"""The benchmarks' JSON values: NaN and inf as null, numpy scalars as Python numbers (strict JSON)."""

from __future__ import annotations

import math

import numpy as np


def json_safe(v):
    """``v`` with every non-finite float (in dicts, lists and tuples too) as None, numpy scalars as
    plain numbers and dict keys as strings."""
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v
