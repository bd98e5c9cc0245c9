"""Make results JSON-able: summary.json and every ``--json`` print go through here."""

from __future__ import annotations

import math


def jsonable(obj):
    """Replace NaN/inf by None (JSON has no NaN), numpy scalars by Python ones
    and numpy arrays by (nested) lists of them."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and getattr(obj, "ndim", 0) > 0:  # an array: .item() raises
        return jsonable(obj.tolist())
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
