"""GTSAM keys of the estimators' variables: the source and each vehicle's poses."""

from __future__ import annotations

import gtsam

SOURCE_KEY = gtsam.symbol("s", 0)
_VEHICLE_SHIFT = 32


def pose_key(vehicle: int, index: int) -> int:
    """GTSAM key of pose ``index`` of ``vehicle`` (symbol 'x', vehicle in the high bits)."""
    return gtsam.symbol("x", (vehicle << _VEHICLE_SHIFT) | index)


def describe_key(key: int) -> str:
    """Human name of a key: ``source`` or ``pose v1#12``."""
    if key == SOURCE_KEY:
        return "source"
    sym = gtsam.Symbol(key)
    idx = sym.index()
    if chr(sym.chr()) == "x":
        return f"pose v{idx >> _VEHICLE_SHIFT}#{idx & ((1 << _VEHICLE_SHIFT) - 1)}"
    return str(sym)
