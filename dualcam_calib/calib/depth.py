"""Which homography calib.yaml carries for a depth range, and its error against depth.

For ``X_wide = R X_narrow + t`` and the plane ``n . X_narrow = d`` the induced homography is
``H = K_w (R + t n^T / d) K_n^-1`` [Hartley & Zisserman, 2nd ed., eq. 13.2]; at d -> infinity
it is the rotation-only ``K_w R K_n^-1``. A point at depth Z off the plane is mapped with an
error of about ``f_wide * |t| * |1/Z - 1/d|`` pixels (the parallax the plane does not explain).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from ..geometry.camera import CameraModel
from ..geometry.homography import plane_from_homography, plane_homography
from ..runtime.mapping import map_at_depth, map_narrow_to_wide


def depth_budget(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                 H: np.ndarray, plane_depth_m: float, depths_m: np.ndarray,
                 step_px: float = 60.0) -> dict[str, Any]:
    """Mapping error for points at depth Z (along the narrow axis) mapped with ``H``.

    Exact: a point at depth Z on the ray of each narrow pixel of a grid is projected into the
    wide camera through the extrinsics and compared with ``H``'s mapping of that pixel.
    Approximate: ``f_wide |t| |1/Z - 1/d|``.
    """
    pix = narrow.pixel_grid(step_px)
    rays = narrow.unproject(pix)
    mapped = map_narrow_to_wide(narrow, wide, H, pix)
    rows = []
    b = float(np.linalg.norm(t))
    for Z in np.asarray(depths_m, dtype=np.float64):
        X = rays * (Z / rays[:, 2:3])
        truth = wide.project(X @ R.T + t)
        err = np.linalg.norm(mapped - truth, axis=1)
        rows.append({"depth_m": float(Z), "rms_px": float(np.sqrt(np.nanmean(err**2))),
                     "max_px": float(np.nanmax(err)),
                     "approx_px": float(wide.fx * b * abs(1.0 / Z - 1.0 / plane_depth_m))})
    return {"plane_depth_m": float(plane_depth_m), "baseline_m": b, "rows": rows}


# ------------------------------------------------------------------ the homography written
#: ``HomographyChoice.source`` values
PLANE_AT_BEST_DEPTH, SIFT = "plane_at_best_depth", "sift"


def frame_grid(camera: CameraModel, step_px: float = 40.0) -> np.ndarray:
    """Pixels over the whole image, its outer edges included (convention: :mod:`.camera`)."""
    nx = max(int(np.ceil(camera.width / step_px)), 1) + 1
    ny = max(int(np.ceil(camera.height / step_px)), 1) + 1
    gx, gy = np.meshgrid(np.linspace(-0.5, camera.width - 0.5, nx),
                         np.linspace(-0.5, camera.height - 0.5, ny))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def worst_error_over_depths(narrow: CameraModel, wide: CameraModel, H: np.ndarray, R: np.ndarray,
                            t: np.ndarray, depths_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(D,) the largest distance (wide px) over ``grid`` between ``H``'s mapping of a narrow
    pixel and the exact wide pixel of the point at depth ``depths_m[k]`` on its ray."""
    mapped = map_narrow_to_wide(narrow, wide, H, grid)
    out = np.empty(len(depths_m))
    for k, z in enumerate(np.asarray(depths_m, dtype=np.float64)):
        err = np.hypot(*(mapped - map_at_depth(narrow, wide, R, t, grid, z)).T)
        out[k] = float(np.nanmax(err)) if np.isfinite(err).any() else np.inf
    return out


def depth_samples(depth_range_m: tuple[float, float], n: int = 25, also: Sequence[float] = ()) -> np.ndarray:
    """Depths over the range, even in 1/Z (where the parallax is linear), ends included."""
    z0, z1 = depth_range_m
    s = np.linspace(1.0 / z1, 1.0 / z0, n)
    extra = [z for z in also if z0 <= z <= z1]
    return np.unique(np.concatenate([1.0 / s, extra, [z0, z1]]))


def best_depth_homography(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                          depth_range_m: tuple[float, float], grid: np.ndarray
                          ) -> tuple[float, np.ndarray, float]:
    """``(d, H, worst)``: the plane ``Z = d`` (normal the narrow optical axis) whose induced
    homography has the smallest worst-case mapping error over the depth range and ``grid``,
    found over ``1/d`` (bounded scalar search; the error is ~ ``|1/Z - 1/d|``, so the optimum
    is near the harmonic midpoint of the range, :func:`~.geometry.homography.best_plane_depth`,
    but lens distortion moves it), and that worst case."""
    z0, z1 = depth_range_m
    coarse = grid[:: max(1, grid.shape[0] // 400)]
    ends = np.array([z0, z1])
    e3 = np.array([0.0, 0.0, 1.0])

    def worst(s: float) -> float:
        H = plane_homography(narrow, wide, R, t, e3, 1.0 / s)
        return float(worst_error_over_depths(narrow, wide, H, R, t, ends, coarse).max())

    res = minimize_scalar(worst, bounds=(1.0 / z1, 1.0 / z0), method="bounded",
                          options={"xatol": 1e-4 * (1.0 / z0 - 1.0 / z1)})
    d = 1.0 / float(res.x)
    H = plane_homography(narrow, wide, R, t, e3, d)
    full = worst_error_over_depths(narrow, wide, H, R, t, depth_samples(depth_range_m, also=[d]), grid)
    return d, H, float(full.max())


@dataclass(frozen=True, eq=False)
class HomographyChoice:
    """The homography ``calib.yaml`` carries, and why.

    With extrinsics, the plane-induced homography at the best depth
    (:func:`best_depth_homography`) is written when its worst-case error over the depth range,
    plus the rotation check, is no larger than the SIFT homography's worst case over the range
    (the parallax of its scene plane, through the extrinsics). The rotation check
    (``rotation_check_px``) is what the extrinsics and the SIFT homography disagree on: the
    largest pixel distance over the narrow frame between the SIFT homography and the
    extrinsics' homography of the plane SIFT saw (the plane fitted with the extrinsics' R and
    t, :func:`~dualcam_calib.geometry.homography.plane_from_homography`). A wrong rotation moves
    every mapped pixel, and the plane cannot absorb it, except the part about the axis across
    the baseline, which looks like a change of the plane's depth from one plane (and is then
    a shift of the best depth, not a test failure). Otherwise, and without extrinsics, the
    SIFT homography.
    """

    H_wide_from_narrow: np.ndarray
    source: str
    reason: str
    depth_range_m: tuple[float, float]
    plane_depth_m: float | None = None
    worst_px_sift: float | None = None
    worst_px_plane: float | None = None
    rotation_check_px: float | None = None

    @property
    def worst_px_written(self) -> float | None:
        return self.worst_px_plane if self.source == PLANE_AT_BEST_DEPTH else self.worst_px_sift

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "reason": self.reason,
                "depth_range_m": [float(v) for v in self.depth_range_m],
                "plane_depth_m": self.plane_depth_m, "worst_px_written": self.worst_px_written,
                "worst_px_sift": self.worst_px_sift, "worst_px_plane_at_best_depth": self.worst_px_plane,
                "rotation_check_px": self.rotation_check_px,
                "H_wide_from_narrow": [[float(v) for v in row] for row in self.H_wide_from_narrow]}


def choose_homography(narrow: CameraModel, wide: CameraModel, H_sift: np.ndarray,
                      R: np.ndarray | None, t: np.ndarray | None, depth_range_m: tuple[float, float],
                      grid_step_px: float = 40.0) -> HomographyChoice:
    """The homography to write (see :class:`HomographyChoice`), over the whole narrow frame."""
    if R is None or t is None:
        return HomographyChoice(H_sift, SIFT, "no extrinsics (no board view both cameras saw): "
                                "the SIFT homography of the scene pairs", tuple(depth_range_m))
    grid = frame_grid(narrow, grid_step_px)
    plane = plane_from_homography(H_sift, narrow, wide, R, t)
    n = None if plane["normal"] is None else np.array(plane["normal"])
    H_seen = plane_homography(narrow, wide, R, t, n, plane["distance_m"])
    diff = np.hypot(*(map_narrow_to_wide(narrow, wide, H_seen, grid)
                      - map_narrow_to_wide(narrow, wide, H_sift, grid)).T)
    rot_px = float(np.nanmax(diff))
    d, H_best, worst_plane = best_depth_homography(narrow, wide, R, t, depth_range_m, grid)
    worst_sift = float(worst_error_over_depths(narrow, wide, H_sift, R, t, depth_samples(depth_range_m),
                                               grid).max())
    z0, z1 = depth_range_m
    common = dict(depth_range_m=(float(z0), float(z1)), plane_depth_m=d, worst_px_sift=worst_sift,
                  worst_px_plane=worst_plane, rotation_check_px=rot_px)
    if worst_plane + rot_px <= worst_sift:
        return HomographyChoice(H_best, PLANE_AT_BEST_DEPTH,
                                f"plane at {d:.1f} m from the extrinsics: worst {worst_plane:.3f} px over "
                                f"{z0:g}-{z1:g} m (+ {rot_px:.3f} px disagreement with SIFT) against "
                                f"{worst_sift:.3f} px for the SIFT homography", **common)
    return HomographyChoice(H_sift, SIFT,
                            f"SIFT homography: worst {worst_sift:.3f} px over {z0:g}-{z1:g} m; the plane "
                            f"at {d:.1f} m from the extrinsics would be {worst_plane:.3f} px, but the "
                            f"extrinsics disagree with SIFT by {rot_px:.3f} px", **common)
