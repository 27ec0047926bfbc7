"""The narrow-to-wide pixel mapping the runtime applies (numpy only).

distorted narrow pixel -> undistort with the narrow model -> ideal narrow pixel
-> ``H_wide_from_narrow`` -> ideal wide pixel -> distort with the wide model -> distorted wide
pixel. Pixel convention: see :mod:`dualcam_calib.camera`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .camera import CameraModel, as_points
from .errors import CameraModelError


def apply_homography(H: np.ndarray, points: Any) -> np.ndarray:
    """``H`` (3, 3) applied to (N, 2) points; points mapped to infinity come back as NaN."""
    p = as_points(points, 2)
    hom = p @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / hom[:, 2:3]
    out[~(np.abs(hom[:, 2]) > 1e-12)] = np.nan
    return out


def map_narrow_to_wide(narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: np.ndarray,
                       points_narrow: Any) -> np.ndarray:
    """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2).

    Empty input (shape (0,) or (0, 2)) gives (0, 2). A point that is not finite (NaN, inf), or
    that the chain cannot map, comes back as a NaN row; no floating-point warning is raised.
    """
    H = np.asarray(H_wide_from_narrow, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise CameraModelError("H_wide_from_narrow must be a finite 3x3 matrix")
    pts = as_points(points_narrow, 2)
    finite = np.all(np.isfinite(pts), axis=1)
    out = np.full(pts.shape, np.nan)
    if finite.any():
        with np.errstate(all="ignore"):
            sel = pts if finite.all() else pts[finite]
            out[finite] = wide.distort_points(apply_homography(H, narrow.undistort_points(sel)))
    return out


def image_border(camera: CameraModel, step_px: float = 1.0) -> np.ndarray:
    """Points along the image's outer edge (pixel centres -0.5 .. size - 0.5), clockwise, (N, 2).

    The first point is the top-left corner; the polygon is closed implicitly.
    """
    w, h = camera.width - 0.5, camera.height - 0.5
    nx = max(int(np.ceil(camera.width / step_px)), 1)
    ny = max(int(np.ceil(camera.height / step_px)), 1)
    xs = np.linspace(-0.5, w, nx + 1)
    ys = np.linspace(-0.5, h, ny + 1)
    top = np.stack([xs[:-1], np.full(nx, -0.5)], 1)
    right = np.stack([np.full(ny, w), ys[:-1]], 1)
    bottom = np.stack([xs[::-1][:-1], np.full(nx, h)], 1)
    left = np.stack([np.full(ny, -0.5), ys[::-1][:-1]], 1)
    return np.concatenate([top, right, bottom, left])
