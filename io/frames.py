"""Unit and up-axis conversion between a USD/world frame and the solver frame.

The solver frame is SI (metres) and Y-up. A world frame is (meters_per_unit, up_axis) with
up_axis "Y" or "Z". Z-up -> Y-up is the rotation (x, y, z) -> (x, z, -y) (right-handed, a
-90 degree turn about X); its inverse is (x, y, z) -> (x, -z, y). These are the only places in
wick where units and axes change: at the USD boundary (and once for config vectors).
"""

from __future__ import annotations

import numpy as np

_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Row-vector matrix: p_solver = p_zup @ _Z_TO_Y (so (x,y,z) -> (x, z, -y))."""


def axis_matrix(up_axis: str) -> np.ndarray:
    """3x3 row-vector rotation from a world frame with `up_axis` to the Y-up solver frame."""
    up = str(up_axis).upper()
    if up == "Y":
        return np.eye(3)
    if up == "Z":
        return _Z_TO_Y.copy()
    raise ValueError(f"up axis must be 'Y' or 'Z', not {up_axis!r}")


def to_solver(points, meters_per_unit: float = 1.0, up_axis: str = "Y") -> np.ndarray:
    """World/USD points (units, up axis) -> solver frame [m], Y-up. Shape [..., 3], float32."""
    p = np.asarray(points, dtype=np.float64)
    return ((p @ axis_matrix(up_axis)) * float(meters_per_unit)).astype(np.float32)


def from_solver(points, meters_per_unit: float = 1.0, up_axis: str = "Y") -> np.ndarray:
    """Solver frame [m], Y-up -> world/USD points in `meters_per_unit` units and `up_axis`."""
    p = np.asarray(points, dtype=np.float64)
    return ((p @ axis_matrix(up_axis).T) / float(meters_per_unit)).astype(np.float32)


def vector_to_solver(v, up_axis: str = "Y") -> np.ndarray:
    """A direction or velocity (no unit change) into the solver frame, float64 [3]."""
    return np.asarray(v, dtype=np.float64) @ axis_matrix(up_axis)


def vector_from_solver(v, up_axis: str = "Y") -> np.ndarray:
    return np.asarray(v, dtype=np.float64) @ axis_matrix(up_axis).T
