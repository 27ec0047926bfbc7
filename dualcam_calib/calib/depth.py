"""Which homography calib.yaml carries for a depth range, and its error against depth.

For ``X_wide = R X_narrow + t`` and the plane ``n . X_narrow = d`` the induced homography is
``H = K_w (R + t n^T / d) K_n^-1`` [Hartley & Zisserman, 2nd ed., eq. 13.2]; at d -> infinity
it is the rotation-only ``K_w R K_n^-1``. A point at depth Z off the plane is mapped with an
error of about ``f_wide * |t| * |1/Z - 1/d|`` pixels (the parallax the plane does not explain).

Every figure here is measured exactly (the point at depth Z on a narrow pixel's ray, projected
through the extrinsics, against the homography's mapping of that pixel) on one grid over the
whole narrow frame (:func:`frame_grid`) and one set of depths (:func:`depth_samples`): the
choice compares the candidates' :class:`DepthBudget` maxima, which are the worst cases
reported.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.homography import plane_from_homography, plane_homography
from ..runtime.mapping import map_at_depth, map_narrow_to_wide

#: ``HomographyChoice.source`` values
PLANE_AT_BEST_DEPTH, SIFT = "plane_at_best_depth", "sift"


def frame_grid(camera: CameraModel, step_px: float = 40.0) -> np.ndarray:
    """Pixels over the whole image, its outer edges included (convention: :mod:`..geometry.camera`)."""
    nx = max(int(np.ceil(camera.width / step_px)), 1) + 1
    ny = max(int(np.ceil(camera.height / step_px)), 1) + 1
    gx, gy = np.meshgrid(np.linspace(-0.5, camera.width - 0.5, nx),
                         np.linspace(-0.5, camera.height - 0.5, ny))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def depth_samples(depth_range_m: tuple[float, float], n: int = 25, also: Sequence[float] = ()) -> np.ndarray:
    """Depths over the range, even in 1/Z (where the parallax is linear), ends included, and
    those of ``also`` inside the range."""
    z0, z1 = depth_range_m
    s = np.linspace(1.0 / z1, 1.0 / z0, n)
    extra = [z for z in also if z0 <= z <= z1]
    return np.unique(np.concatenate([1.0 / s, extra, [z0, z1]]))


def mapping_errors(narrow: CameraModel, wide: CameraModel, H: np.ndarray, R: np.ndarray,
                   t: np.ndarray, depths_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(D, N) distance (wide px) between ``H``'s mapping of each narrow pixel of ``grid`` and
    the exact wide pixel of the point at depth ``depths_m[k]`` on its ray (NaN where either is
    undefined)."""
    mapped = map_narrow_to_wide(narrow, wide, H, grid)
    return np.stack([np.hypot(*(mapped - map_at_depth(narrow, wide, R, t, grid, z)).T)
                     for z in np.asarray(depths_m, dtype=np.float64)])


def _worst(errors: np.ndarray) -> np.ndarray:
    """(D,) the largest finite error of each row of ``errors``; inf for a row with none."""
    return np.array([float(np.nanmax(e)) if np.isfinite(e).any() else np.inf for e in errors])


def worst_error_over_depths(narrow: CameraModel, wide: CameraModel, H: np.ndarray, R: np.ndarray,
                            t: np.ndarray, depths_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(D,) the largest distance (wide px) over ``grid`` between ``H``'s mapping of a narrow
    pixel and the exact wide pixel of the point at depth ``depths_m[k]`` on its ray."""
    return _worst(mapping_errors(narrow, wide, H, R, t, depths_m, grid))


@dataclass(frozen=True, eq=False)
class DepthBudget:
    """One homography's mapping error against depth over a grid of narrow pixels.

    ``depths_m`` (D,): along the narrow axis; ``rms_px``/``max_px`` (D,): over the grid, exact;
    ``approx_px`` (D,): ``f_wide |t| |1/Z - 1/d|`` with ``d = plane_depth_m``, the depth of the
    homography's plane (``inf``: the rotation-only homography).
    """

    plane_depth_m: float
    baseline_m: float
    depths_m: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    approx_px: np.ndarray

    @property
    def worst_px(self) -> float:
        """The worst case over the depth range and the grid."""
        return float(self.max_px.max())

    def to_dict(self) -> dict[str, Any]:
        d = self.plane_depth_m
        return {"plane_depth_m": float(d) if np.isfinite(d) else None, "baseline_m": self.baseline_m,
                "worst_px": self.worst_px,
                "rows": [{"depth_m": float(z), "rms_px": float(r), "max_px": float(m), "approx_px": float(a)}
                         for z, r, m, a in zip(self.depths_m, self.rms_px, self.max_px, self.approx_px,
                                               strict=True)]}


def depth_budget(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                 H: np.ndarray, plane_depth_m: float, depths_m: np.ndarray, grid: np.ndarray
                 ) -> DepthBudget:
    """``H``'s :class:`DepthBudget` over ``grid`` (narrow pixels) at ``depths_m``
    (:func:`mapping_errors`); ``plane_depth_m``: the depth of its plane, for the approximation."""
    z = np.asarray(depths_m, dtype=np.float64)
    err = mapping_errors(narrow, wide, H, R, t, z, grid)
    with np.errstate(invalid="ignore"):
        sq = np.where(np.isfinite(err), err**2, 0.0).sum(axis=1) / np.isfinite(err).sum(axis=1)
    b = float(np.linalg.norm(t))
    return DepthBudget(float(plane_depth_m), b, z, np.sqrt(sq), _worst(err),
                       wide.fx * b * np.abs(1.0 / z - 1.0 / plane_depth_m))


# ------------------------------------------------------------------ the homography written
def best_depth_homography(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                          depth_range_m: tuple[float, float], grid: np.ndarray
                          ) -> tuple[float, np.ndarray]:
    """``(d, H)``: the plane ``Z = d`` (normal the narrow optical axis) whose induced
    homography has the smallest worst-case mapping error over the depth range and ``grid``,
    found over ``1/d`` (bounded scalar search; the error is ~ ``|1/Z - 1/d|``, so the optimum
    is near the harmonic midpoint of the range, :func:`~..geometry.homography.best_plane_depth`,
    but lens distortion moves it)."""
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
    return d, plane_homography(narrow, wide, R, t, e3, d)


@dataclass(frozen=True, eq=False)
class HomographyChoice:
    """The homography ``calib.yaml`` carries, and why.

    With extrinsics, the plane-induced homography at the best depth
    (:func:`best_depth_homography`, at ``plane_depth_m``) is written when its worst-case error
    over the depth range, plus the rotation check, is no larger than the SIFT homography's
    worst case over the range (the parallax of its scene plane, through the extrinsics). The
    rotation check (``rotation_check_px``) is what the extrinsics and the SIFT homography
    disagree on: the largest pixel distance over the narrow frame (``sift_vs_plane_px``, per
    grid pixel) between the SIFT homography and ``H_scene_plane``, the extrinsics' homography
    of the plane SIFT saw (``scene_plane``: the plane fitted with the extrinsics' R and t,
    :func:`~dualcam_calib.geometry.homography.plane_from_homography`). A wrong rotation moves
    every mapped pixel, and the plane cannot absorb it, except the part about the axis across
    the baseline, which looks like a change of the plane's depth from one plane (and is then
    a shift of the best depth, not a test failure). Otherwise, and without extrinsics, the
    SIFT homography. ``budgets``: both candidates' :class:`DepthBudget` by source, on the
    grid and depths the choice compared.
    """

    H_wide_from_narrow: np.ndarray
    source: str
    reason: str
    depth_range_m: tuple[float, float]
    plane_depth_m: float | None = None
    rotation_check_px: float | None = None
    scene_plane: Mapping[str, Any] | None = None
    H_scene_plane: np.ndarray | None = None
    H_best_depth: np.ndarray | None = None
    sift_vs_plane_px: np.ndarray | None = None
    budgets: Mapping[str, DepthBudget] = field(default_factory=dict)

    def _worst(self, source: str) -> float | None:
        budget = self.budgets.get(source)
        return None if budget is None else budget.worst_px

    @property
    def worst_px_sift(self) -> float | None:
        return self._worst(SIFT)

    @property
    def worst_px_plane(self) -> float | None:
        return self._worst(PLANE_AT_BEST_DEPTH)

    @property
    def worst_px_written(self) -> float | None:
        return self._worst(self.source)

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "reason": self.reason,
                "depth_range_m": [float(v) for v in self.depth_range_m],
                "plane_depth_m": self.plane_depth_m, "worst_px_written": self.worst_px_written,
                "worst_px_sift": self.worst_px_sift, "worst_px_plane_at_best_depth": self.worst_px_plane,
                "rotation_check_px": self.rotation_check_px}


def choose_homography(narrow: CameraModel, wide: CameraModel, H_sift: np.ndarray | None,
                      R: np.ndarray | None, t: np.ndarray | None, depth_range_m: tuple[float, float],
                      grid: np.ndarray | None = None) -> HomographyChoice:
    """The homography to write (see :class:`HomographyChoice`), over ``grid`` (default: the
    whole narrow frame every 40 px, :func:`frame_grid`).

    ``H_sift`` None (a capture without scene pairs): the plane at the best depth from the
    extrinsics, with nothing to cross-check it (no rotation check, no SIFT candidate); without
    extrinsics either there is nothing to write (CalibrationError).
    """
    if R is None or t is None:
        if H_sift is None:
            raise CalibrationError("no scene pairs and no extrinsics (no board view both cameras "
                                   "saw): nothing maps the narrow camera to the wide one")
        return HomographyChoice(H_sift, SIFT, "no extrinsics (no board view both cameras saw): "
                                "the SIFT homography of the scene pairs", tuple(depth_range_m))
    grid = frame_grid(narrow) if grid is None else grid
    if H_sift is None:
        return _boards_only_choice(narrow, wide, R, t, depth_range_m, grid)
    plane = plane_from_homography(H_sift, narrow, wide, R, t)
    n = None if plane["normal"] is None else np.array(plane["normal"])
    H_seen = plane_homography(narrow, wide, R, t, n, plane["distance_m"])
    diff = np.hypot(*(map_narrow_to_wide(narrow, wide, H_seen, grid)
                      - map_narrow_to_wide(narrow, wide, H_sift, grid)).T)
    rot_px = float(np.nanmax(diff))
    z0, z1 = (float(z) for z in depth_range_m)
    d, H_best = best_depth_homography(narrow, wide, R, t, (z0, z1), grid)
    # one set of depths for both: each curve's zero (its own plane) is on it
    depths = depth_samples((z0, z1), also=[d, plane["distance_m"]])
    budgets = {SIFT: depth_budget(narrow, wide, R, t, H_sift, plane["distance_m"], depths, grid),
               PLANE_AT_BEST_DEPTH: depth_budget(narrow, wide, R, t, H_best, d, depths, grid)}
    worst_sift, worst_plane = budgets[SIFT].worst_px, budgets[PLANE_AT_BEST_DEPTH].worst_px
    common = dict(depth_range_m=(z0, z1), plane_depth_m=d, rotation_check_px=rot_px,
                  scene_plane=plane, H_scene_plane=H_seen, H_best_depth=H_best,
                  sift_vs_plane_px=diff, budgets=budgets)
    if worst_plane + rot_px <= worst_sift:
        return HomographyChoice(H_best, PLANE_AT_BEST_DEPTH,
                                f"plane at {d:.1f} m from the extrinsics: worst {worst_plane:.3f} px over "
                                f"{z0:g}-{z1:g} m (+ {rot_px:.3f} px disagreement with SIFT) against "
                                f"{worst_sift:.3f} px for the SIFT homography", **common)
    return HomographyChoice(H_sift, SIFT,
                            f"SIFT homography: worst {worst_sift:.3f} px over {z0:g}-{z1:g} m; the plane "
                            f"at {d:.1f} m from the extrinsics would be {worst_plane:.3f} px, but the "
                            f"extrinsics disagree with SIFT by {rot_px:.3f} px", **common)


def _boards_only_choice(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                        depth_range_m: tuple[float, float], grid: np.ndarray) -> HomographyChoice:
    """The plane at the best depth from the extrinsics alone (no scene pairs to fit SIFT to)."""
    z0, z1 = (float(z) for z in depth_range_m)
    d, H_best = best_depth_homography(narrow, wide, R, t, (z0, z1), grid)
    budget = depth_budget(narrow, wide, R, t, H_best, d, depth_samples((z0, z1), also=[d]), grid)
    return HomographyChoice(H_best, PLANE_AT_BEST_DEPTH,
                            f"plane at {d:.1f} m from the extrinsics: worst {budget.worst_px:.3f} px over "
                            f"{z0:g}-{z1:g} m; no scene pairs, so no SIFT homography to check the "
                            "extrinsics' rotation against", (z0, z1), plane_depth_m=d,
                            H_best_depth=H_best, budgets={PLANE_AT_BEST_DEPTH: budget})
