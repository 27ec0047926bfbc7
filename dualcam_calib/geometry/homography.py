"""Homographies between the two cameras' ideal pixels (numpy only).

``H_wide_from_narrow`` maps *ideal* narrow pixels (``K_n @ (X/Z, Y/Z, 1)``, no distortion) to
ideal wide pixels. A plane ``n . X_narrow = d`` (narrow frame, metres) seen through the rig
``X_wide = R X_narrow + t`` induces ``H = K_w (R + t n^T / d) K_n^-1`` [Hartley & Zisserman,
2nd ed., eq. 13.2]; ``d = inf`` gives the homography at infinity ``K_w R K_n^-1``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InputError
from .camera import CameraModel, as_points


def check_homography(H: Any, name: str = "H_wide_from_narrow", error: type[Exception] = InputError
                     ) -> np.ndarray:
    """``H`` as a finite, invertible (3, 3) float64 array; ``error`` with the reason otherwise.

    The one validator of the package: the runtime, the calib.yaml reader (as a SchemaError
    naming the file) and R0's construction all apply it.
    """
    try:
        Hm = np.array(H, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{name} must be a finite 3x3 matrix") from None
    if Hm.shape != (3, 3) or not np.all(np.isfinite(Hm)):
        raise error(f"{name} must be a finite 3x3 matrix")
    sv = np.linalg.svd(Hm, compute_uv=False)
    if not sv[0] > 0 or sv[2] <= 1e-12 * sv[0]:
        raise error(f"{name} is singular")
    return Hm


def apply_homography(H: np.ndarray, points: Any) -> np.ndarray:
    """``H`` (3, 3) applied to (N, 2) points; points mapped to infinity come back as NaN."""
    p = as_points(points, 2)
    hom = p @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / hom[:, 2:3]
    out[~(np.abs(hom[:, 2]) > 1e-12)] = np.nan
    return out


def plane_homography(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                     normal: np.ndarray | None, distance_m: float) -> np.ndarray:
    """``K_w (R + t n^T / d) K_n^-1``; ``normal=None`` or ``d = inf`` gives ``K_w R K_n^-1``."""
    M = np.array(R, dtype=np.float64)
    if normal is not None and np.isfinite(distance_m):
        M = M + np.outer(t, normal) / distance_m
    H = wide.camera_matrix @ M @ np.linalg.inv(narrow.camera_matrix)
    return H / H[2, 2]


def plane_from_homography(H: np.ndarray, narrow: CameraModel, wide: CameraModel, R: np.ndarray,
                          t: np.ndarray) -> dict[str, Any]:
    """The plane ``n . X_narrow = d`` that H induces given the extrinsics (least squares).

    ``K_w^-1 H K_n = s (R + t v^T)`` with ``v = n / d`` is linear in ``s`` and ``w = s v``.
    """
    M = np.linalg.inv(wide.camera_matrix) @ H @ narrow.camera_matrix
    A = np.zeros((9, 4))
    A[:, 0] = R.ravel()
    for i in range(3):
        for j in range(3):
            A[3 * i + j, 1 + j] = t[i]
    sol, *_ = np.linalg.lstsq(A, M.ravel(), rcond=None)
    s, w = sol[0], sol[1:]
    v = w / s
    resid = float(np.linalg.norm(A @ sol - M.ravel()) / np.linalg.norm(M))
    norm_v = float(np.linalg.norm(v))
    if norm_v < 1e-12:
        return {"normal": None, "distance_m": float("inf"), "relative_residual": resid}
    n = v / norm_v
    if n[2] < 0:  # the plane faces the camera
        n, norm_v = -n, -norm_v
    return {"normal": [float(x) for x in n], "distance_m": float(1.0 / norm_v),
            "relative_residual": resid}


def depth_range_problem(z_min_m: Any, z_max_m: Any) -> str:
    """Why ``(z_min_m, z_max_m)`` is not a depth range, or "" (0 < min < max, finite)."""
    ok = all(isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
             and np.isfinite(v) for v in (z_min_m, z_max_m)) and 0 < z_min_m < z_max_m
    return "" if ok else f"depth range must satisfy 0 < min < max (finite, metres), got {z_min_m}, {z_max_m}"


def best_plane_depth(z_min_m: float, z_max_m: float) -> float:
    """The depth minimising the worst-case parallax over [z_min, z_max]: 1/d = mean of 1/Z.

    The parallax of a point at depth Z mapped with the homography of a plane at depth d is
    ``~ f_wide b |1/Z - 1/d|``; its maximum over the range is smallest when 1/d is midway
    between 1/Z_min and 1/Z_max.
    """
    if problem := depth_range_problem(z_min_m, z_max_m):
        raise InputError(problem)
    return 2.0 / (1.0 / z_min_m + 1.0 / z_max_m)
