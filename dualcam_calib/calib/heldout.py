"""Held-out measurements of a calibration: does ``calib.yaml`` still describe the rig?

Two measurements, in neither of which the calibration chooses its own evidence (the checks
on them, and the orchestration, are :mod:`dualcam_calib.pipeline.validate`'s):

* **Board views, intrinsics fixed** (:func:`validate_boards`). Each view where the target was
  found gets one board pose with the calibration's lens model held fixed
  (:func:`.rig.fit_view_fixed`); the reprojection error says whether the intrinsics still hold.
  Every such view is reported and counted: a view that fits badly is the finding, not an
  outlier to set aside.
* **Scene pairs, narrow-to-wide transfer** (:func:`measure_pair`). SIFT matches computed afresh
  and unguided, inliers chosen by a homography fitted to those matches alone
  (:func:`.homography.fit_pair_homography`, in ideal pixels, the calibration's intrinsics
  undistorting), then the calibration's mapping applied to the narrow keypoints: mapped minus
  matched wide pixel is the transfer error. With extrinsics in the file, the mapping is the
  calibration's geometry at the scene's own plane (:func:`scene_plane_homography`: the
  plane-induced homography ``K_w (R + t v^T) K_n^-1``, its 3 plane parameters ``v`` fitted to the
  pair's inliers in pixels): a scene at one depth would otherwise measure the written
  homography's planned parallax at that depth, not whether the rig moved. The written
  homography's own transfer at the scene is reported beside it (``homography_rms_px``). Without
  extrinsics, the file's homography (:func:`~dualcam_calib.runtime.mapping.map_narrow_to_wide`).
  The independent fit's own residual, mapped through the wide distortion in the same way, is
  the match noise; ``sqrt(rms_transfer^2 - rms_own^2)`` is what the mapping adds to it. A
  knocked camera shows as a mean transfer vector well above the noise.

When both cameras saw the same board instants, the extrinsics are solved again from them
(intrinsics fixed) and compared with the calibration's (:func:`compare_extrinsics`).
Pixel convention: see :mod:`dualcam_calib.geometry.camera`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.homography import plane_from_homography, plane_homography
from ..geometry.poses import rotvec_from_rotation
from ..runtime.calibfile import CalibrationFile
from ..runtime.mapping import map_narrow_to_wide
from .detect import Detection, view_problem
from .features import detect_features
from .homography import HomographyOptions, PairFitError, fit_pair_homography
from .rig import fit_view_fixed, solve_extrinsics


def _norms(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(v, dtype=np.float64).reshape(-1, 2), axis=1)


def _rms(v: np.ndarray) -> float:
    n = _norms(v)
    return float(np.sqrt(np.mean(n * n))) if n.size else float("nan")


# ------------------------------------------------------------------ board views
@dataclass(frozen=True)
class ViewResult:
    """One board view: ``rms_px``/``max_px`` of its corners, or ``None`` with ``error`` when no
    pose fits them."""

    name: str
    corners: int
    rms_px: float | None
    max_px: float | None
    error: str = ""


@dataclass(frozen=True, eq=False)
class BoardResult:
    """One camera's board views fitted with the calibration's intrinsics fixed.

    ``views``: every image where the target was found, in capture order; ``undetected``: image
    names where it was not; ``residuals_px`` (M, 2): projected minus detected corner over all
    fitted views; ``calibration_rms_px``: the calibration's own figure, for comparison.
    """

    camera: str
    views: tuple[ViewResult, ...]
    skipped: Mapping[str, str]  # image name -> why it is not a usable view (detect.view_problem)
    residuals_px: np.ndarray
    calibration_rms_px: float | None = None

    @property
    def undetected(self) -> tuple[str, ...]:
        return tuple(self.skipped)

    @property
    def unfitted(self) -> tuple[ViewResult, ...]:
        return tuple(v for v in self.views if v.rms_px is None)

    @property
    def corners(self) -> int:
        return int(self.residuals_px.shape[0])

    @property
    def rms_px(self) -> float | None:
        return _rms(self.residuals_px) if self.corners else None

    @property
    def max_px(self) -> float | None:
        return float(_norms(self.residuals_px).max()) if self.corners else None

    def data(self) -> dict[str, Any]:
        return {"camera": self.camera, "images": len(self.views) + len(self.undetected),
                "views": len(self.views), "views_unfitted": len(self.unfitted),
                "corners": self.corners, "rms_px": self.rms_px, "max_px": self.max_px,
                "calibration_rms_px": self.calibration_rms_px,
                "undetected": list(self.undetected),
                "skipped": [{"name": n, "reason": r} for n, r in self.skipped.items()],
                "per_view": [{"name": v.name, "corners": v.corners, "rms_px": v.rms_px,
                              "max_px": v.max_px, "error": v.error} for v in self.views]}


def validate_boards(camera_name: str, camera: CameraModel, detections: Sequence[Detection],
                    calibration_rms_px: float | None = None) -> BoardResult:
    """Fit every usable view of ``detections`` with ``camera``'s intrinsics fixed.

    Usable is what calibration uses (:func:`.detect.view_problem`); the others are skipped
    with their reason.
    """
    views, skipped, residuals = [], {}, []
    for d in detections:
        name = Path(d.path).name
        reason = view_problem(d)
        if reason:
            skipped[name] = reason
            continue
        try:
            fit = fit_view_fixed(camera, d)
        except CalibrationError as exc:
            views.append(ViewResult(name, int(d.ids.size), None, None, exc.detail))
            continue
        n = _norms(fit.residuals_px)
        views.append(ViewResult(name, int(n.size), _rms(fit.residuals_px), float(n.max())))
        residuals.append(fit.residuals_px)
    res = np.concatenate(residuals) if residuals else np.zeros((0, 2))
    return BoardResult(camera_name, tuple(views), MappingProxyType(skipped), res, calibration_rms_px)


# ------------------------------------------------------------------ scene transfer
@dataclass(frozen=True, eq=False)
class PairResult:
    """One held-out scene pair.

    ``narrow_px``/``wide_px`` (N, 2): the inliers of the independent fit (distorted pixels);
    ``transfer_px`` (N, 2): the calibration's mapping of ``narrow_px`` minus ``wide_px``;
    ``own_fit_px`` (N, 2): the same for the pair's own homography (the match noise);
    ``homography_px`` (N, 2): the same for the file's homography (with extrinsics, the transfer
    uses the geometry at the scene's plane instead, see the module docstring). ``error`` says
    why a pair could not be measured (then the arrays are empty).
    """

    stem: str
    matches: int
    narrow_px: np.ndarray
    wide_px: np.ndarray
    transfer_px: np.ndarray
    own_fit_px: np.ndarray
    error: str = ""
    narrow_image: str = ""
    homography_px: np.ndarray | None = None

    @property
    def inliers(self) -> int:
        return int(self.transfer_px.shape[0])

    def stats(self) -> dict[str, Any]:
        return {"stem": self.stem, "matches": self.matches, **transfer_stats(
            self.transfer_px, self.own_fit_px), "error": self.error,
            "narrow_image": self.narrow_image, "homography_rms_px": _h_rms([self])}


def _h_rms(pairs: Sequence[PairResult]) -> float | None:
    """RMS transfer of the file's homography itself over the pairs, or None."""
    h = [p.homography_px for p in pairs if p.homography_px is not None and p.homography_px.size]
    return _rms(np.concatenate(h)) if h else None


def scene_plane_homography(cal: CalibrationFile, H_pair: np.ndarray, narrow_px: np.ndarray,
                           wide_px: np.ndarray) -> np.ndarray:
    """The calibration's homography of the plane a scene pair shows: ``K_w (R + t v^T) K_n^-1``
    with the file's cameras and extrinsics and ``v = n / d`` fitted to the pair's inliers
    (distorted pixels, wide residual), started from the plane the pair's own homography
    induces."""
    R, t = cal.R_wide_from_narrow, cal.t_wide_from_narrow_m
    plane = plane_from_homography(H_pair, cal.narrow, cal.wide, R, t)
    v0 = (np.zeros(3) if plane["normal"] is None
          else np.array(plane["normal"]) / plane["distance_m"])
    step = max(1, narrow_px.shape[0] // 2000)
    n_px, w_px = narrow_px[::step], wide_px[::step]

    def H_of(v: np.ndarray) -> np.ndarray:
        norm = float(np.linalg.norm(v))
        return plane_homography(cal.narrow, cal.wide, R, t, v / norm if norm > 0 else None,
                                1.0 / norm if norm > 0 else np.inf)

    def resid(v: np.ndarray) -> np.ndarray:
        return np.nan_to_num(map_narrow_to_wide(cal.narrow, cal.wide, H_of(v), n_px) - w_px,
                             nan=1e3).ravel()

    v = least_squares(resid, v0, x_scale=np.full(3, 0.01), loss="soft_l1", f_scale=1.0).x
    return H_of(v)


def transfer_stats(transfer_px: np.ndarray, own_fit_px: np.ndarray) -> dict[str, Any]:
    """Summary of transfer errors (N, 2) and the independent fit's residuals (N, 2), px."""
    n = _norms(transfer_px)
    if n.size == 0:
        return {"inliers": 0, "rms_px": None, "median_px": None, "p95_px": None, "max_px": None,
                "mean_px": None, "mean_norm_px": None, "own_fit_rms_px": None,
                "mapping_error_px": None}
    rms, own = _rms(transfer_px), _rms(own_fit_px)
    mean = np.asarray(transfer_px).mean(axis=0)
    return {"inliers": int(n.size), "rms_px": rms, "median_px": float(np.median(n)),
            "p95_px": float(np.percentile(n, 95)), "max_px": float(n.max()),
            "mean_px": [float(mean[0]), float(mean[1])], "mean_norm_px": float(np.hypot(*mean)),
            "own_fit_rms_px": own,
            # what the mapping adds to the match noise (independent errors add in quadrature)
            "mapping_error_px": float(np.sqrt(max(0.0, rms * rms - own * own)))}


def unmeasured_pair(stem: str, matches: int, error: str) -> PairResult:
    """A pair that could not be measured, and why (``error``)."""
    z = np.zeros((0, 2))
    return PairResult(stem, matches, z, z, z, z, error)


def measure_pair(cal: CalibrationFile, stem: str, narrow_image: np.ndarray, wide_image: np.ndarray,
                 opt: HomographyOptions | None = None) -> PairResult:
    """Transfer error of the calibration on one scene pair (see the module docstring).

    A pair whose matches admit no homography comes back with ``error`` set, not raised: it is
    reported beside the others.
    """
    opt = opt or HomographyOptions()
    narrow, wide = cal.narrow, cal.wide
    fn, fw = detect_features(narrow_image, opt.sift), detect_features(wide_image, opt.sift)
    try:  # one unguided pass: the calibration must not pick the matches
        fit = fit_pair_homography([(fn, fw)], opt, f"scene pair {stem}", max(narrow.width, narrow.height),
                                  (narrow, wide))
    except PairFitError as exc:
        return unmeasured_pair(stem, exc.matches, exc.detail)
    # inliers as the calibration stage defines them: the residual in the distorted wide image
    n_px, w_px, own, keep = fit.src_px, fit.dst_px, fit.transfer_px, fit.inlier
    file_h = map_narrow_to_wide(narrow, wide, cal.H_wide_from_narrow, n_px[keep]) - w_px[keep]
    transfer = file_h
    if cal.R_wide_from_narrow is not None and cal.t_wide_from_narrow_m is not None and keep.sum() >= 4:
        H_scene = scene_plane_homography(cal, fit.H, n_px[keep], w_px[keep])
        transfer = map_narrow_to_wide(narrow, wide, H_scene, n_px[keep]) - w_px[keep]
    fine = np.all(np.isfinite(transfer), axis=1) & np.all(np.isfinite(file_h), axis=1)
    idx = np.nonzero(keep)[0][fine]
    return PairResult(stem, fit.matches, n_px[idx], w_px[idx], transfer[fine], own[idx],
                      homography_px=file_h[fine])


def pooled_stats(pairs: Sequence[PairResult]) -> dict[str, Any]:
    """:func:`transfer_stats` over every measured pair, with the pair and match counts."""
    measured = [p for p in pairs if p.inliers]
    t = np.concatenate([p.transfer_px for p in measured]) if measured else np.zeros((0, 2))
    o = np.concatenate([p.own_fit_px for p in measured]) if measured else np.zeros((0, 2))
    return {"pairs": len(pairs), "pairs_measured": len(measured),
            "matches": sum(p.matches for p in pairs), **transfer_stats(t, o),
            "homography_rms_px": _h_rms(measured)}


# ------------------------------------------------------------------ extrinsics diagnostic
@dataclass(frozen=True)
class ExtrinsicsComparison:
    """Held-out ``wide_from_narrow`` against the calibration's.

    ``rotation_vector_deg``: ``R_held @ R_cal^T`` as a rotation vector in the wide frame (a wide
    camera turned by ``w`` after calibration gives ``w``); ``translation_diff_mm``: ``|t_held -
    t_cal|``. ``error`` says why it could not be solved (then the numbers are ``None``).
    """

    shared_instants: int = 0
    rotation_deg: float | None = None
    rotation_vector_deg: tuple[float, float, float] | None = None
    translation_diff_mm: float | None = None
    baseline_mm: float | None = None
    rms_px: Mapping[str, float] = field(default_factory=dict)
    error: str = ""

    def data(self) -> dict[str, Any]:
        return {"shared_instants": self.shared_instants, "rotation_deg": self.rotation_deg,
                "rotation_vector_deg": (list(self.rotation_vector_deg)
                                        if self.rotation_vector_deg is not None else None),
                "translation_diff_mm": self.translation_diff_mm, "baseline_mm": self.baseline_mm,
                "rms_px": dict(self.rms_px), "error": self.error}


def compare_extrinsics(cal: CalibrationFile, narrow_dets: Sequence[Detection],
                       wide_dets: Sequence[Detection]) -> ExtrinsicsComparison:
    """Solve the extrinsics from the held-out board pairs with the calibration's cameras."""
    if cal.R_wide_from_narrow is None or cal.t_wide_from_narrow_m is None:
        return ExtrinsicsComparison(error="the calibration has no wide_from_narrow")
    try:
        ext = solve_extrinsics(cal.narrow, cal.wide, narrow_dets, wide_dets)
    except CalibrationError as exc:
        return ExtrinsicsComparison(error=exc.detail)
    dR = ext.R_wide_from_narrow @ cal.R_wide_from_narrow.T
    w = np.degrees(rotvec_from_rotation(dR))
    dt = ext.t_wide_from_narrow_m - cal.t_wide_from_narrow_m
    return ExtrinsicsComparison(
        ext.shared_instants, float(np.linalg.norm(w)), (float(w[0]), float(w[1]), float(w[2])),
        float(1000 * np.linalg.norm(dt)), float(1000 * np.linalg.norm(ext.t_wide_from_narrow_m)),
        MappingProxyType({k: float(v) for k, v in ext.rms_px.items()}))
