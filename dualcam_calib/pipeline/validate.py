"""Validation of a calibration on a held-out capture: does ``calib.yaml`` still describe the rig?

Two measurements, in neither of which the calibration chooses its own evidence:

* **Board views, intrinsics fixed.** Each view where the target was found gets one board pose
  with the calibration's lens model held fixed (:func:`.extrinsics.fit_view_fixed`); the
  reprojection error says whether the intrinsics still hold. Every such view is reported and
  counted: a view that fits badly is the finding, not an outlier to set aside.
* **Scene pairs, narrow-to-wide transfer.** SIFT matches computed afresh and unguided, inliers
  chosen by a homography fitted to those matches alone (in ideal pixels, the calibration's
  intrinsics undistorting), then the calibration's mapping applied to the narrow keypoints:
  mapped minus matched wide pixel is the transfer error. With extrinsics in the file, the
  mapping is the calibration's geometry at the scene's own plane (the plane-induced
  homography ``K_w (R + t v^T) K_n^-1``, its 3 plane parameters ``v`` fitted to the pair's
  inliers in pixels): a scene at one depth would otherwise measure the written homography's
  planned parallax at that depth, not whether the rig moved. The written homography's own
  transfer at the scene is reported beside it (``homography_rms_px``, info). Without
  extrinsics, the file's homography (:func:`.mapping.map_narrow_to_wide`). The independent
  fit's own residual, mapped through the wide distortion in the same way, is the match noise;
  ``sqrt(rms_transfer^2 - rms_own^2)`` is what the mapping adds to it. A knocked camera shows
  as a mean transfer vector well above the noise.

When both cameras saw the same board instants, the extrinsics are solved again from them
(intrinsics fixed) and compared with the calibration's: a diagnostic (``info``), not judged.

Metrics are data (:meth:`ValidationResult.data`); :func:`render_validation_html` draws them.
Pixel convention: see :mod:`dualcam_calib.geometry.camera`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from ..calib.detect import Detection, refuse_unusable, skipped_summary, view_problem
from ..calib.features import detect_features, match_features
from ..calib.homography import HomographyOptions, check_spread, refine_homography, robust_homography
from ..calib.rig import fit_view_fixed, solve_extrinsics
from ..errors import CalibrationError, CaptureError, EstimationError, FailedCalibrationError
from ..geometry.camera import CameraModel
from ..geometry.poses import rotvec_from_rotation
from ..io.capture import CAMERAS, Capture
from ..io.fileio import OutputLocks, atomic_write_files
from ..report.html import Check, grade, worst
from ..report.validation import render_validation_html
from ..runtime.calibfile import CalibrationFile
from ..runtime.mapping import map_narrow_to_wide
from .calibrate import detect_boards, read_scene_pairs
from .metrics import ReportThresholds

SCHEMA = "dualcam-calib-validation/1"


def check_max_error_px(value: Any) -> float:
    """``value`` as a positive finite threshold in pixels; CalibrationError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise CalibrationError(f"--max-error-px must be a positive finite number of pixels, "
                               f"got {value!r}")
    return float(value)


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
    from scipy.optimize import least_squares

    from ..geometry.homography import plane_from_homography, plane_homography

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


def _empty_pair(stem: str, matches: int, error: str) -> PairResult:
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
    m = match_features(fn, fw, opt.sift)  # unguided: the calibration must not pick the matches
    n_px, w_px = fn.points_px[m[:, 0]], fw.points_px[m[:, 1]]
    src, dst = narrow.undistort_points(n_px), wide.undistort_points(w_px)
    ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    n_px, w_px, src, dst = n_px[ok], w_px[ok], src[ok], dst[ok]
    what = f"scene pair {stem}"
    try:
        H0, inl = robust_homography(src, dst, opt, what)
        check_spread(n_px[inl], max(narrow.width, narrow.height), what)
        ref = refine_homography(H0, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
    except EstimationError as exc:
        return _empty_pair(stem, int(m.shape[0]), exc.detail)
    # inliers as the calibration stage defines them: the residual in the distorted wide image
    own = map_narrow_to_wide(narrow, wide, ref.H, n_px) - w_px
    keep = np.all(np.isfinite(own), axis=1) & (_norms(own) < opt.threshold_px)
    file_h = map_narrow_to_wide(narrow, wide, cal.H_wide_from_narrow, n_px[keep]) - w_px[keep]
    transfer = file_h
    if cal.R_wide_from_narrow is not None and cal.t_wide_from_narrow_m is not None and keep.sum() >= 4:
        H_scene = scene_plane_homography(cal, ref.H, n_px[keep], w_px[keep])
        transfer = map_narrow_to_wide(narrow, wide, H_scene, n_px[keep]) - w_px[keep]
    fine = np.all(np.isfinite(transfer), axis=1) & np.all(np.isfinite(file_h), axis=1)
    idx = np.nonzero(keep)[0][fine]
    return PairResult(stem, int(m.shape[0]), n_px[idx], w_px[idx], transfer[fine], own[idx],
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


# ------------------------------------------------------------------ the whole validation
@dataclass(frozen=True, eq=False)
class ValidationResult:
    """Everything :func:`validate_calibration` measured, and the checks it judged."""

    rig: str
    capture_rig: str
    capture: Path
    calibration: Mapping[str, str]
    max_error_px: float
    image_size: Mapping[str, tuple[int, int]]
    boards: Mapping[str, BoardResult]
    pairs: tuple[PairResult, ...]
    extrinsics: ExtrinsicsComparison | None
    checks: tuple[Check, ...]

    @property
    def verdict(self) -> str:
        return worst(c.status for c in self.checks)

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def pooled(self) -> dict[str, Any]:
        """Transfer statistics over every measured pair."""
        return pooled_stats(self.pairs)

    def data(self) -> dict[str, Any]:
        """JSON-ready plain data: the checks, every number, and every inlier's transfer vector."""
        measured = [p for p in self.pairs if p.inliers]

        def cat(attr: str, decimals: int) -> list[list[float]]:
            if not measured:
                return []
            return np.round(np.concatenate([getattr(p, attr) for p in measured]), decimals).tolist()

        return {
            "schema": SCHEMA,
            "rig": self.rig, "capture_rig": self.capture_rig, "capture": str(self.capture),
            "calibration": dict(self.calibration),
            "max_error_px": self.max_error_px, "verdict": self.verdict, "passed": self.passed,
            "checks": [c.to_dict() for c in self.checks],
            "image_size": {k: list(v) for k, v in self.image_size.items()},
            "boards": {cam: b.data() for cam, b in self.boards.items()},
            "scene": {
                "pairs": [p.stats() for p in self.pairs],
                "pooled": self.pooled() if self.pairs else None,
                "matches": {"pair": [p.stem for p in measured for _ in range(p.inliers)],
                            "narrow_px": cat("narrow_px", 3), "wide_px": cat("wide_px", 3),
                            "transfer_px": cat("transfer_px", 4),
                            "own_fit_px": cat("own_fit_px", 4)},
            },
            "extrinsics": self.extrinsics.data() if self.extrinsics is not None else None,
        }


def _board_check(cam: str, board: BoardResult | None, max_px: float) -> Check:
    rule = f"<= {max_px:g} px"
    name = f"{cam} board RMS (intrinsics fixed)"
    if board is None:
        return Check(name, None, "px", rule, "info", "not measured: no board images")
    if not board.views:
        return Check(name, None, "px", rule, "fail",
                     f"no usable view in the {len(board.skipped)} images ({skipped_summary(board.skipped)})")
    status = grade(board.rms_px, max_px)
    notes = [f"{len(board.views)} views, {board.corners} corners"]
    fitted = [v for v in board.views if v.rms_px is not None]
    if fitted:
        bad = max(fitted, key=lambda v: v.rms_px)
        notes.append(f"worst view {bad.name} {bad.rms_px:.3f} px")
    if board.unfitted:
        status = "fail"  # a view no pose fits is the worst fit there is
        notes.append(f"no pose fits {len(board.unfitted)} view(s): "
                     + ", ".join(v.name for v in board.unfitted))
    if board.skipped:
        notes.append(f"{len(board.skipped)} image(s) skipped ({skipped_summary(board.skipped)})")
    if board.calibration_rms_px is not None:
        notes.append(f"calibration {board.calibration_rms_px:.3f} px")
    return Check(name, board.rms_px, "px", rule, status, "; ".join(notes))


def _scene_checks(result_pairs: Sequence[PairResult], pooled: dict[str, Any] | None,
                  max_px: float, planned_px: float = 0.0) -> list[Check]:
    rule = f"<= {max_px:g} px"
    name = "scene transfer RMS (pooled)"
    if pooled is None:
        return [Check(name, None, "px", rule, "info", "not measured: no scene pairs")]
    notes = [f"{pooled['inliers']} inliers of {pooled['matches']} matches in "
             f"{pooled['pairs_measured']}/{pooled['pairs']} pairs"]
    failed = [p for p in result_pairs if not p.inliers]
    if failed:
        notes.append("not measured: " + "; ".join(f"{p.stem} ({p.error or 'no inliers'})"
                                                   for p in failed))
    checks = [Check(name, pooled["rms_px"], "px", rule, grade(pooled["rms_px"], max_px),
                    "; ".join(notes))]
    if pooled["rms_px"] is not None:
        mx, my = pooled["mean_px"]
        checks += [
            Check("scene transfer p95 / max", f"{pooled['p95_px']:.3f} / {pooled['max_px']:.3f}",
                  "px", "", "info", f"median {pooled['median_px']:.3f} px"),
            Check("mean transfer vector", pooled["mean_norm_px"], "px", "", "info",
                  f"({mx:+.3f}, {my:+.3f}) px, mapped minus matched"),
            Check("match noise (independent fit RMS)", pooled["own_fit_rms_px"], "px", "", "info",
                  "each pair's own homography, in distorted wide px"),
            Check("mapping error, noise removed", pooled["mapping_error_px"], "px", "", "info",
                  "sqrt(max(0, transfer RMS^2 - match noise^2))"),
        ]
        if pooled.get("homography_rms_px") is not None and pooled["homography_rms_px"] != pooled["rms_px"]:
            # judged: it is what the runtime maps with; the plane it was chosen for is not the
            # scene's, so it may be off by the parallax the file plans over its depth range
            limit = max_px + planned_px
            checks.append(Check("the file's homography at these scenes", pooled["homography_rms_px"], "px",
                                f"<= {max_px:g} px + {planned_px:.2f} px planned parallax",
                                grade(pooled["homography_rms_px"], limit),
                                "transfer RMS of calib.yaml's H_wide_from_narrow itself, what the "
                                "runtime maps with (the check above uses the file's cameras and "
                                "extrinsics at the scene's plane); the planned parallax is the "
                                "file's worst case over its depth range"))
    return checks


def _planned_parallax_px(cal: CalibrationFile) -> float:
    """The file's own worst mapping error of its homography over its depth range (0 when it
    does not say): what a scene off the homography's plane may show without anything wrong."""
    worst = cal.quality.get("worst_mapping_px_over_depth_range")
    value = worst.get("written") if isinstance(worst, dict) else None
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) and value >= 0 else 0.0


def _baseline_check(cal: CalibrationFile) -> Check | None:
    """The file's own baseline, plausible for a two-camera rig (metrics.ReportThresholds'
    range): a target spec in millimetres given as metres makes it 1000x."""
    if cal.t_wide_from_narrow_m is None:
        return None
    lo, hi = ReportThresholds().baseline_m
    b = float(np.linalg.norm(cal.t_wide_from_narrow_m))
    ok = lo <= b <= hi
    return Check("the file's baseline", 1000 * b, "mm", f"{1000 * lo:g}-{1000 * hi:g} mm",
                 "pass" if ok else "fail",
                 "" if ok else "implausible for a two-camera rig: was the target's size in metres?")


@dataclass(frozen=True)
class OwnVerdict:
    """What a calibration file says of itself: ``verdict`` (pass / warn / fail, None when it
    does not say), the ``failed`` checks' names, and ``source``, where that was read."""

    verdict: str | None = None
    failed: tuple[str, ...] = ()
    source: str = ""


def own_verdict(cal: CalibrationFile, path: Path | None = None) -> OwnVerdict:
    """The calibration's own verdict: calib.yaml's ``quality.verdict``, else (files written
    before it) the checks of the ``metrics.json`` beside ``path`` when it is that run's."""
    q = cal.quality
    if q.get("verdict") is not None:
        return OwnVerdict(q["verdict"], tuple(q.get("failed_checks", ())), "its quality.verdict")
    beside = None if path is None else Path(path).parent / "metrics.json"
    if beside is None or not beside.is_file():
        return OwnVerdict()
    try:
        data = json.loads(beside.read_text(encoding="utf-8"))
        if data["calibration"]["created_utc"] != cal.created_utc:
            return OwnVerdict()  # another run's
        checks = [(str(c["name"]), str(c["status"])) for c in data["checks"]]
    except (OSError, ValueError, KeyError, TypeError):
        return OwnVerdict()  # no usable metrics.json: the file says nothing
    return OwnVerdict(worst(st for _, st in checks), tuple(n for n, st in checks if st == "fail"),
                      f"the checks of {beside.name} beside it")


def refuse_failed(own: OwnVerdict, path: Path | None = None) -> None:
    """A calibration whose own verdict was FAIL is not validated (FailedCalibrationError)."""
    if own.verdict == "fail":
        failed = f": {', '.join(own.failed)} failed" if own.failed else ""
        raise FailedCalibrationError(f"the calibration's own verdict is FAIL ({own.source}{failed}); "
                                     "it is not validated: recalibrate, or give --allow-failed to "
                                     "validate it anyway", path)


def _own_verdict_check(own: OwnVerdict) -> Check:
    note = {"fail": "validated anyway (--allow-failed)", None: "not recorded in the file"}.get(
        own.verdict, "")
    if own.failed:
        note = f"{note}; failed: {', '.join(own.failed)}".lstrip("; ")
    return Check("the calibration's own verdict", (own.verdict or "-").upper(), "",
                 "reported", "info", "; ".join(x for x in (note, own.source) if x))


def _extrinsics_checks(ext: ExtrinsicsComparison) -> list[Check]:
    if ext.rotation_deg is None:
        return [Check("extrinsics vs calibration", None, "", "diagnostic", "info",
                      f"not solved: {ext.error}")]
    wx, wy, wz = ext.rotation_vector_deg or (0.0, 0.0, 0.0)
    return [
        Check("extrinsics rotation vs calibration", ext.rotation_deg, "deg", "diagnostic", "info",
              f"rotation vector ({wx:+.3f}, {wy:+.3f}, {wz:+.3f}) deg in the wide frame, "
              f"from {ext.shared_instants} shared board instants"),
        Check("extrinsics translation vs calibration", ext.translation_diff_mm, "mm", "diagnostic",
              "info", f"held-out baseline {ext.baseline_mm:.2f} mm"),
    ]


def check_capture(cal: CalibrationFile, capture: Capture) -> None:
    """Refuse a capture with nothing to validate against, or images of another size."""
    if not any(capture.boards.get(cam) for cam in CAMERAS) and not capture.scene:
        raise CaptureError("nothing to validate against: no board images (boards/narrow, "
                           "boards/wide) and no scene pairs (scene/)", capture.root)
    for cam, model in (("narrow", cal.narrow), ("wide", cal.wide)):
        if capture.images(cam) and capture.image_size(cam) != model.image_size:
            raise CalibrationError(
                f"{cam} images are {capture.image_size(cam)} but the calibration's {cam} camera "
                f"is for {model.image_size}", capture.root)


def validate_calibration(cal: CalibrationFile, capture: Capture, cache_dir: Path | None,
                         max_error_px: float = 1.0,
                         progress: Callable[[str, str, float], None] | None = None,
                         allow_failed: bool = False, own: OwnVerdict | None = None,
                         ) -> ValidationResult:
    """Apply ``cal`` to the held-out ``capture`` (board views and/or scene pairs) and judge it.

    Passes iff every camera's board RMS and the pooled scene transfer RMS are at most
    ``max_error_px``, the file's own homography transfers within that plus the parallax it
    plans over its depth range, and the file's baseline is plausible. A calibration whose own
    verdict (``own``, default :func:`own_verdict` of ``cal``) was FAIL is refused
    (:class:`~.errors.FailedCalibrationError`) unless ``allow_failed``.
    ``progress(stage, message, fraction)`` reports what is running.
    """
    max_error_px = check_max_error_px(max_error_px)
    own = own if own is not None else own_verdict(cal)
    if not allow_failed:
        refuse_failed(own)
    check_capture(cal, capture)
    say = progress or (lambda _s, _m, _f: None)
    has_boards = {cam: bool(capture.boards.get(cam)) for cam in CAMERAS}
    cams = {"narrow": cal.narrow, "wide": cal.wide}

    dets: dict[str, list[Detection]] = {}
    boards: dict[str, BoardResult] = {}
    for cam in CAMERAS:
        if not has_boards[cam]:
            continue
        total = len(capture.boards[cam])
        done = [0]

        def detected(path: Path, cached: bool, cam: str = cam, total: int = total,
                     done: list[int] = done) -> None:
            done[0] += 1
            say(f"detect {cam}", path.name + (" (cached)" if cached else ""), done[0] / total)

        dets[cam] = detect_boards(capture, cam, cache_dir, detected)
        say(f"fit {cam}", "board poses, intrinsics fixed", 1.0)
        rms = cal.camera_extra.get(cam, {}).get("rms_px")
        boards[cam] = validate_boards(cam, cams[cam], dets[cam],
                                      float(rms) if isinstance(rms, (int, float)) else None)
        # the rule calibration applies: skipped views are reported, the camera is refused only
        # with no usable view or mostly blank frames
        refuse_unusable("images", len(dets[cam]), boards[cam].skipped, 1,
                        capture.root / "boards" / cam)

    pairs = []
    images, skipped = read_scene_pairs(capture) if capture.scene else ([], {})
    paths = {p.stem: p for p in capture.scene}
    for k, pair in enumerate(images):
        say("scene", f"SIFT {pair.stem}", k / len(images))
        p = measure_pair(cal, pair.stem, pair.narrow, pair.wide)
        pairs.append(dataclasses.replace(p, narrow_image=str(paths[pair.stem].narrow)))
    pairs += [_empty_pair(stem, 0, f"skipped: {reason}") for stem, reason in skipped.items()]
    if capture.scene:
        say("scene", "done", 1.0)

    ext = None
    if capture.board_pairs() and cal.R_wide_from_narrow is not None:
        say("extrinsics", "held-out board pairs", 0.0)
        ext = compare_extrinsics(cal, dets["narrow"], dets["wide"])

    checks = [_own_verdict_check(own)]
    checks += [_board_check(cam, boards.get(cam), max_error_px) for cam in CAMERAS]
    checks += _scene_checks(pairs, pooled_stats(pairs) if pairs else None, max_error_px,
                            _planned_parallax_px(cal))
    if (baseline := _baseline_check(cal)) is not None:
        checks.append(baseline)
    if ext is not None:
        checks += _extrinsics_checks(ext)
    if capture.rig.name != cal.rig:
        checks.append(Check("rig name", capture.rig.name, "", f"== {cal.rig}", "info",
                            "the capture's rig.yaml names another rig than the calibration"))
    say("done", "validation complete", 1.0)
    return ValidationResult(
        cal.rig, capture.rig.name, capture.root,
        MappingProxyType({"rig": cal.rig, "created_utc": cal.created_utc,
                          "generator": cal.generator}),
        max_error_px, MappingProxyType({"narrow": cal.narrow.image_size, "wide": cal.wide.image_size}),
        MappingProxyType(boards), tuple(pairs), ext, tuple(checks))


def write_validation(result: ValidationResult, folder: Path, calibration_file: Path,
                     locks: OutputLocks | None = None) -> dict[str, Any]:
    """``validation.json`` and ``validation.html`` into ``folder``, together; returns the data.

    validation.json is renamed last: its presence means "complete" (and ``--force`` guards it).
    """
    data = result.data()
    data["calibration"]["file"] = str(calibration_file)
    page = render_validation_html(data)
    atomic_write_files({folder / "validation.html": page,
                        folder / "validation.json": json.dumps(data, allow_nan=False)}, locks=locks)
    return data
