"""The shape of a calibration board: printed flat, mounted bent.

Board coordinates are those of :mod:`dualcam_calib.io.targets` (origin at the board's top-left
outer corner, x along its squares_x side, y down its squares_y side, z = 0 on the printed
surface, +z along its normal away from a camera that sees the print; metres). A real board is
never quite flat ("large boards are never flat": mrcal's documentation), and a sag of under a
millimetre moves a narrow camera's projection by pixels while its residuals stay tiny. The
model is mrcal's: two axis-aligned parabolas, zero at the board's edges,

    z(x, y) = sag_x (1 - u^2) + sag_y (1 - v^2),   u = 2 x / W - 1,   v = 2 y / H - 1,

with (W, H) the board's physical size and (u, v) clamped to [-1, 1] (flat beyond the board);
``sag_x + sag_y`` is the displacement of its centre.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def sag_basis(points_m: Any, size_m: tuple[float, float]) -> np.ndarray:
    """(N, 2) the two parabolas' values ``1 - u^2``, ``1 - v^2`` at board points (N, 2|3)."""
    p = np.asarray(points_m, dtype=np.float64)
    w, h = float(size_m[0]), float(size_m[1])
    u = np.clip(2.0 * p[:, 0] / w - 1.0, -1.0, 1.0)
    v = np.clip(2.0 * p[:, 1] / h - 1.0, -1.0, 1.0)
    return np.stack([1.0 - u * u, 1.0 - v * v], axis=1)


def sagged_points(points_m: Any, size_m: tuple[float, float], sag_m: Any) -> np.ndarray:
    """Board points (N, 3) of the printed (flat) board on the bent one: z moved by the sag."""
    p = np.array(points_m, dtype=np.float64).reshape(-1, 3)
    p[:, 2] = p[:, 2] + sag_basis(p, size_m) @ np.asarray(sag_m, dtype=np.float64).reshape(2)
    return p
