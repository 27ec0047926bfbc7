"""The one producer of the metrics data: every number a calibration run reports.

Stages return typed results (:mod:`dualcam_calib.calib`, :mod:`.calibrate`); the functions here
turn them into the plain data of the output files, each built in one place:

* :func:`camera_block`, :func:`camera_report`: a camera's block and ``intrinsics_<camera>.json``;
* :func:`homography_summary`, :func:`homography_json`: ``homography.json`` (and the homography
  command's YAML);
* :func:`calibration_quality`: calib.yaml's per-camera extras and ``quality``;
* :func:`build_metrics`: ``metrics.json``, with the verdict (:func:`evaluate`: each check, its
  number, its threshold, its status, against :class:`ReportThresholds`).

:mod:`dualcam_calib.report` renders these data alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..calib.analysis import projection_uncertainty
from ..calib.depth import PLANE_AT_BEST_DEPTH, SIFT
from ..calib.intrinsics import IntrinsicsResult
from ..calib.misfit import FAIL_PX, FAIL_SIGMA, Misfit, compute_misfit, misfit_fields
from ..calib.model_choice import selection_to_dict
from ..calib.rig_mapping import RigMapping
from ..errors import SchemaError
from ..geometry.camera import CameraModel
from ..io.capture import Capture
from ..io.targets import target_to_dict
from ..runtime.calibfile import CalibrationFile, plain_data
from ..verdict import Check, grade, worst
from .results import HomographyStage, RigCalibrationRun


# ------------------------------------------------------------------ cameras
def camera_block(result: IntrinsicsResult, misfit: Misfit | None = None) -> dict[str, Any]:
    """A camera's block: the intrinsics CLI's YAML and the head of intrinsics_<camera>.json.

    The projection uncertainty is the headline one (:attr:`.IntrinsicsResult.headline_uncertainty_px`)
    with, where the misfit check fails, the systematic part the model cannot absorb added in
    quadrature (``projection_uncertainty_parts_px`` states the three); ``misfit``: the
    camera's :func:`..calib.misfit.compute_misfit`, computed here when not given.
    """
    misfit = misfit or compute_misfit(result)
    statistical = result.headline_uncertainty_px
    total = misfit.total_uncertainty_px(statistical)
    block = result.camera.to_dict()
    block.update({
        "rms_px": result.rms_px,
        "sigma_px": float(result.fit.sigma_px),
        "views_used": int(result.fit.view_used.sum()),
        "views_total": len(result.view_names) + len(result.undetected),
        "corners_used": int(result.fit.inlier.sum()),
        "outlier_share": result.outlier_share,
        "std": result.std(),
        "heldout_rms_px": float(result.model_selection[result.camera.model].heldout_rms_px),
        "projection_uncertainty_rms_px": total,
        "projection_uncertainty_source": result.headline_source,
        "projection_uncertainty_parts_px": {"statistical": statistical,
                                            "systematic": misfit.systematic_px, "total": total},
        "propagated_uncertainty_rms_px": float(result.uncertainty.rms_px),
        "cross_validation": None if result.cross_validation is None else result.cross_validation.to_dict(),
        "noise_scale": float(result.fit.scale),
        "corner_sigma_median_px": _median_sigma(result),
        "corners_covered": bool(result.corners_covered),
        "distortion_monotonic": bool(result.monotonic.ok),
        "joint_refinement": result.joint,
        "board_shape": result.board_shape.to_dict(),
        "misfit": misfit.to_dict(),
        "warnings": list(result.warnings),
    })
    return block


def board_sag(intr: dict[str, IntrinsicsResult]) -> dict[str, Any]:
    """The board's shape the calibration used (``board_sag_mm`` of metrics.json): the two
    parabolas' coefficients (mm, [0, 0] for a plane) and their 1-sigma, the displacement of the
    board's centre, and each camera's own decision. The joint solve finds one shape for both
    cameras; separate solves each their own (the mean is the board's)."""
    shapes = {cam: res.board_shape for cam, res in intr.items()}
    bent = [sh for sh in shapes.values() if sh.kept]
    sag = np.mean([sh.sag_mm for sh in bent], axis=0) if bent else np.zeros(2)
    std = (np.sqrt(np.mean([np.square(sh.std_mm) for sh in bent], axis=0)) if bent
           else np.full(2, np.nan))
    return {"kept": bool(bent), "sag_mm": [float(v) for v in sag], "std_mm": [float(v) for v in std],
            "centre_mm": float(sag.sum()), "centre_std_mm": float(np.hypot(*std)),
            "cameras": {cam: sh.to_dict() for cam, sh in shapes.items()}}


def _median_sigma(result: IntrinsicsResult) -> float | None:
    """The detector's median corner sigma (px) over the inliers, None without sigmas."""
    sigma = result.observations.sigma_px
    return None if sigma is None else float(np.median(sigma[result.fit.inlier]))


def camera_report(result: IntrinsicsResult, misfit: Misfit | None = None) -> dict[str, Any]:
    """``intrinsics_<camera>.json``: the block, every view and corner, coverage, uncertainty,
    the misfit fields (``misfit``: the camera's :func:`..calib.misfit.compute_misfit`, computed here
    when not given)."""
    misfit = misfit or compute_misfit(result)
    obs, fit = result.observations, result.fit
    views = []
    for v, name in enumerate(result.view_names):
        sel = obs.view == v
        inl = sel & fit.inlier
        r = fit.residuals[inl]
        views.append({
            "name": name, "corners": int(sel.sum()), "inliers": int(inl.sum()),
            "used": bool(fit.view_used[v]),
            "rms_px": float(np.sqrt(np.mean(np.sum(r * r, 1)))) if r.size else None,
            "cam_from_board": None if not fit.view_used[v] else {
                "rvec": [float(x) for x in fit.rvecs[v]],
                "t_m": [float(x) for x in fit.tvecs[v]]},
        })
    corners = {
        "view": [int(v) for v in obs.view],
        "id": [int(i) for i in obs.corner_id],
        "observed_px": np.round(obs.image_points, 4).tolist(),
        "residual_px": np.round(np.nan_to_num(fit.residuals, nan=0.0), 5).tolist(),
        "inlier": [bool(b) for b in fit.inlier],
    }
    return {
        "camera": camera_block(result, misfit),
        "model_selection": selection_to_dict(result.model_selection),
        "views": views,
        "undetected": list(result.undetected),
        "skipped": [{"name": n, "reason": r} for n, r in result.skipped.items()],
        "corners": corners,
        "coverage": {"grid": result.coverage.tolist(), "corners_covered": result.corners_covered},
        "monotonic": result.monotonic.to_dict(),
        "uncertainty": result.uncertainty.to_dict(),
        "covariance": {"names": list(result.param_names), "matrix": result.covariance.tolist()},
        "misfit_fields": misfit_fields(misfit),
    }




# ------------------------------------------------------------------ homography
def _matrix(H: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in H]


def _grid_axes(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The column and row positions of a regular grid (N, 2), rows then columns."""
    return np.unique(grid[:, 0]), np.unique(grid[:, 1])


def _uncertainty_data(mapping: RigMapping) -> dict[str, Any]:
    unc, total = mapping.uncertainty, mapping.uncertainty["total"]
    xs, ys = _grid_axes(mapping.grid_px)
    return {"homography": mapping.uncertainty_of,
            "rms_px": float(np.sqrt(np.mean(total**2))), "max_px": float(total.max()),
            "parts": {k: {"rms_px": float(np.sqrt(np.mean(v**2))), "max_px": float(v.max())}
                      for k, v in unc.items() if k != "total"},
            "map": {"x_px": xs.tolist(), "y_px": ys.tolist(),
                    "total_px": np.round(total.reshape(ys.size, xs.size), 5).tolist()}}


def homography_summary(mapping: RigMapping) -> dict[str, Any]:
    """The rig mapping as plain data (``homography.json`` without the matches).

    ``H_wide_from_narrow`` and ``R0`` are calib.yaml's, ``written`` says which homography that
    is and why, ``H_wide_from_narrow_sift`` is the SIFT fit; the mapping uncertainty is the
    written one's over the whole narrow frame. With extrinsics, also the plane SIFT saw, the
    rotation check's distances (``sift_vs_extrinsics_plane``) and both candidates' depth budgets
    on the same grid (``depth_budget``; ``source`` names the written one). The mapping
    uncertainty names the homography it is of (the written one unless the extrinsics have no
    covariance, or the cameras none). Without scene pairs (boards only) ``H_wide_from_narrow_sift``
    and ``matching`` are None, and there is no scene plane nor rotation check.
    """
    fit, choice = mapping.fit, mapping.choice
    summary: dict[str, Any] = {
        "H_wide_from_narrow": _matrix(choice.H_wide_from_narrow),
        "R0": mapping.region.to_dict(),
        "written": choice.to_dict(),
        "H_wide_from_narrow_sift": None if fit is None else _matrix(fit.H_wide_from_narrow),
        "matching": None if fit is None else fit.stats(),
        "skipped_pairs": [{"name": k, "reason": v} for k, v in mapping.skipped.items()],
        "mapping_uncertainty": _uncertainty_data(mapping),
    }
    if mapping.extrinsics is not None:
        diff = choice.sift_vs_plane_px
        summary["wide_from_narrow"] = mapping.extrinsics.to_dict()
        if fit is not None:
            summary.update({
                "plane": dict(choice.scene_plane),
                "sift_vs_extrinsics_plane": {"rms_px": float(np.sqrt(np.nanmean(diff**2))),
                                             "max_px": choice.rotation_check_px}})
        summary.update({
            "H_wide_from_narrow_at_infinity": _matrix(mapping.H_at_infinity),
            "H_wide_from_narrow_best_depth": _matrix(choice.H_best_depth),
            "depth_budget": {"depth_range_m": [float(v) for v in choice.depth_range_m],
                             "source": choice.source,
                             **{k: b.to_dict() for k, b in choice.budgets.items()}},
        })
    return summary


def homography_json(stage: HomographyStage) -> str:
    """``homography.json``: the summary and every SIFT match (None without scene pairs)."""
    return json.dumps({**stage.summary, "matches": _matches(stage)}, allow_nan=False)


def _matches(stage: HomographyStage) -> dict[str, Any] | None:
    return None if stage.result is None else stage.result.matches_data()


def calibration_quality(intr: dict[str, IntrinsicsResult], summary: dict[str, Any]
                        ) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """calib.yaml's per-camera extras and its ``quality`` block."""
    extra = {}
    for cam, res in intr.items():
        s = camera_block(res)
        extra[cam] = {"rms_px": s["rms_px"], "heldout_rms_px": s["heldout_rms_px"],
                      "projection_uncertainty_rms_px": s["projection_uncertainty_rms_px"],
                      "views_used": s["views_used"], "outlier_share": s["outlier_share"]}
    quality: dict[str, Any] = {"narrow_rms_px": extra["narrow"]["rms_px"],
                               "wide_rms_px": extra["wide"]["rms_px"]}
    if summary["matching"] is not None:  # None: boards only, no SIFT fit
        quality["homography_inliers"] = summary["matching"]["inliers"]
        quality["homography_inlier_rms_px"] = summary["matching"]["inlier_rms_px"]
    quality["mapping_uncertainty_rms_px"] = summary["mapping_uncertainty"]["rms_px"]
    quality["mapping_uncertainty_max_px"] = summary["mapping_uncertainty"]["max_px"]
    written = summary["written"]
    quality["homography_source"] = written["source"]
    quality["depth_range_m"] = written["depth_range_m"]
    if written["plane_depth_m"] is not None:
        quality["homography_plane_depth_m"] = written["plane_depth_m"]
        worst = {"written": written["worst_px_written"], "sift": written["worst_px_sift"],
                 "plane_at_best_depth": written["worst_px_plane_at_best_depth"]}
        quality["worst_mapping_px_over_depth_range"] = {k: v for k, v in worst.items() if v is not None}
        if written["rotation_check_px"] is not None:
            quality["rotation_check_px"] = written["rotation_check_px"]
    if "plane" in summary:
        quality["plane_distance_m"] = summary["plane"]["distance_m"]
    quality["board_sag_mm"] = board_sag(intr)["sag_mm"]
    return extra, quality


# ------------------------------------------------------------------ metrics.json
METRICS_SCHEMA = "dualcam-calib-metrics/1"
MAP_STEP_PX = 40.0  # grid of the uncertainty, distortion and homography-difference maps


@dataclass(frozen=True)
class ReportThresholds:
    """Pass / warn limits of the verdict table: ``(pass_max, warn_max)``, above warn it fails.

    Defaults are those of a careful manual calibration of automotive cameras: reprojection
    RMS under half a pixel, sub-0.1 px projection uncertainty where the target was seen
    (mrcal's guidance), few outliers, and a narrow-to-wide mapping good to a pixel over the
    working depth range, which keeps a 20 px traffic-light box's IoU above ~0.9.
    """

    reprojection_rms_px: tuple[float, float] = (0.5, 1.0)
    heldout_over_train: tuple[float, float] = (1.3, 1.6)  # overfitting shows as a large ratio
    #: ... unless the held-out error exceeds the training error by no more than this (px): a
    #: ratio of 3 between 0.006 and 0.018 px is no overfitting worth a verdict
    heldout_excess_px: tuple[float, float] = (0.05, 0.1)
    projection_uncertainty_rms_px: tuple[float, float] = (0.1, 0.25)
    outlier_share: tuple[float, float] = (0.03, 0.10)
    homography_min_inliers: tuple[int, int] = (200, 50)  # at least (pass, warn)
    homography_inlier_rms_px: tuple[float, float] = (1.0, 2.0)
    mapping_uncertainty_max_px: tuple[float, float] = (0.5, 1.0)
    sift_vs_extrinsics_plane_max_px: tuple[float, float] = (1.0, 3.0)
    parallax_worst_px: tuple[float, float] = (1.0, 3.0)
    # plausible ranges (min, max): outside, the units are wrong (a target spec in mm given as
    # metres makes the baseline 1000x), not the calibration
    baseline_m: tuple[float, float] = (0.002, 2.0)
    board_size_m: tuple[float, float] = (0.02, 5.0)
    #: the board's fitted bend at its centre, mm: modelled, so no failure, but above this a
    #: stiffer backing is worth its cost (a bend the model misses costs pixels)
    board_sag_mm: float = 1.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReportThresholds:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise SchemaError(f"unknown thresholds {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


# ------------------------------------------------------------------ data
def _axis(n: int, step_px: float) -> np.ndarray:
    """Cell centres every ``step_px`` over ``0 .. n - 1``, centred in the image."""
    a = np.arange(0.0, n, step_px)
    return a + (n - 1 - a[-1]) / 2


def _grid(camera: CameraModel, step_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axes and (N, 2) points of a regular grid over the image (rows then columns)."""
    xs, ys = _axis(camera.width, step_px), _axis(camera.height, step_px)
    gx, gy = np.meshgrid(xs, ys)
    return xs, ys, np.stack([gx.ravel(), gy.ravel()], axis=1)


def distortion_displacement(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """How far distortion moves each pixel: |distorted - ideal pinhole pixel|, NaN past 90 deg."""
    ideal = camera.undistort_points(pixels)
    return np.linalg.norm(ideal - pixels, axis=1)


def _camera_metrics(result: IntrinsicsResult, step_px: float) -> dict[str, Any]:

    cam = result.camera
    xs, ys, pix = _grid(cam, step_px)
    shape = (ys.size, xs.size)
    sigma = projection_uncertainty(cam, result.covariance, pix).reshape(shape)
    disp = distortion_displacement(cam, pix).reshape(shape)
    data = camera_report(result)
    data["model"] = cam.to_dict()
    data["maps"] = {"step_px": step_px, "x_px": xs, "y_px": ys,
                    "projection_uncertainty_px": np.round(sigma, 5),
                    "distortion_px": np.round(disp, 3)}
    return data


def _homography_metrics(run: RigCalibrationRun, capture: Capture) -> dict[str, Any]:
    stage = run.homography
    data = dict(stage.summary)
    data["matches"] = _matches(stage)
    data["scene_pairs"] = [{"stem": p.stem, "narrow": str(Path(p.narrow).resolve()),
                            "wide": str(Path(p.wide).resolve())} for p in capture.scene]
    diff = stage.choice.sift_vs_plane_px
    if diff is not None:  # the rotation check over the frame, on the stage's one grid
        xs, ys = _grid_axes(stage.mapping.grid_px)
        data["maps"] = {"x_px": xs, "y_px": ys,
                        "sift_vs_extrinsics_plane_px": np.round(diff.reshape(ys.size, xs.size), 5)}
    return data


def build_metrics(run: RigCalibrationRun, thresholds: ReportThresholds | None = None,
                  files: dict[str, str] | None = None, step_px: float = MAP_STEP_PX) -> dict[str, Any]:
    """All numbers of a calibration run as JSON-ready data (``metrics.json``), with the verdict.

    ``files`` names the outputs written beside the report (listed in it).
    """
    th = thresholds or ReportThresholds()
    cal, capture = run.calibration, run.capture
    metrics: dict[str, Any] = {
        "schema": METRICS_SCHEMA,
        "rig": cal.rig, "created_utc": cal.created_utc, "generator": cal.generator,
        "capture": str(Path(capture.root).resolve()),
        "calibration": cal.to_data(),
        "cameras": {cam: _camera_metrics(res, step_px) for cam, res in run.intrinsics.items()},
        "joint_refinement": run.intrinsics["narrow"].joint,
        "joint_reason": run.joint.reason,
        "homography": _homography_metrics(run, capture),
        "target": target_to_dict(capture.rig.target),
        "board_sag_mm": board_sag(run.intrinsics),
        "thresholds": asdict(th),
        "files": dict(files or {}),
    }
    metrics = plain_data(metrics, non_finite="null")
    metrics["checks"] = [c.to_dict() for c in evaluate(metrics, th)]
    return metrics


def unobserved_regions(counts: np.ndarray) -> list[str]:
    """The parts of an image (its corners and edge middles, a 3 x 3 split of the coverage grid)
    in which no corner was observed."""
    rows, cols = counts.shape
    r = [slice(0, rows // 3), slice(rows // 3, rows - rows // 3), slice(rows - rows // 3, rows)]
    c = [slice(0, cols // 3), slice(cols // 3, cols - cols // 3), slice(cols - cols // 3, cols)]
    names = [["top-left corner", "top edge", "top-right corner"],
             ["left edge", "centre", "right edge"],
             ["bottom-left corner", "bottom edge", "bottom-right corner"]]
    return [names[i][j] for i in range(3) for j in range(3) if counts[r[i], c[j]].sum() == 0]


def heldout_grade(ratio: float | None, excess_px: float | None, th: ReportThresholds) -> str:
    """The held-out check's status: the better of the ratio's and the excess's grades."""
    if ratio is None or excess_px is None:
        return grade(ratio, *th.heldout_over_train)
    return min(grade(ratio, *th.heldout_over_train), grade(excess_px, *th.heldout_excess_px),
               key=("pass", "warn", "fail").index)


def _rule(limits: tuple[float, float], unit: str, at_least: bool = False) -> str:
    op = ">=" if at_least else "<="
    return f"{op} {limits[0]:g} {unit} (warn {op} {limits[1]:g})".replace("  ", " ")


def _plausible(name: str, value: float, limits: tuple[float, float], unit: str, scale: float,
               note: str) -> Check:
    lo, hi = limits
    ok = lo <= value <= hi
    return Check(name, value * scale, unit, f"{lo * scale:g}-{hi * scale:g} {unit}",
                 "pass" if ok else "fail", "" if ok else note)


def _sag_check(sag: dict[str, Any], limit_mm: float) -> Check:
    """The board's flatness: its fitted bend at the centre (a WARN with advice when large)."""
    centre = sag["centre_mm"]
    if not sag["kept"]:
        why = "; ".join(f"{cam}: {c['reason']}" for cam, c in sag["cameras"].items())
        return Check("target: board bend at its centre", 0.0, "mm", f"<= {limit_mm:g} mm", "pass",
                     f"modelled as a plane ({why})")
    note = (f"two parabolas {sag['sag_mm'][0]:+.2f}, {sag['sag_mm'][1]:+.2f} mm "
            f"(+- {sag['std_mm'][0]:.2f}, {sag['std_mm'][1]:.2f}), estimated with the cameras")
    if abs(centre) > limit_mm:
        note += ("; the board bends more than a millimetre: mount it on a stiffer backing "
                 "(aluminium composite, glass) - the model corrects a smooth bend, not a warp")
    return Check("target: board bend at its centre", centre, "mm", f"<= {limit_mm:g} mm",
                 "pass" if abs(centre) <= limit_mm else "warn", note)


def _misfit_check(cam: str, mf: dict[str, Any]) -> Check:
    """The residuals binned over the image and the board (:mod:`..calib.misfit`): no cell past
    both limits; a failure names the likely cause and the systematic part it adds."""
    note = mf["note"]
    if mf["status"] == "fail":
        note += (f"; its systematic part, {mf['systematic_px']:.3f} px RMS, is in the projection "
                 "uncertainty (a lower bound where the fit absorbed the cause)")
    return Check(f"{cam}: model fits the data", mf["worst_px"], "px",
                 f"no cell mean above {FAIL_SIGMA:g} sigma and {FAIL_PX:g} px", mf["status"], note)


def evaluate(metrics: dict[str, Any], th: ReportThresholds) -> list[Check]:
    """The verdict table: each check, its number, its threshold and pass / warn / fail."""
    checks: list[Check] = []
    target = metrics.get("target")
    if target:
        side = max(target["squares_x"], target["squares_y"]) * target["square_size_m"]
        checks.append(_plausible("target: board size", side, th.board_size_m, "m", 1.0,
                                 "implausible for a printed target: is square_size_m in metres?"))
    if (sag := metrics.get("board_sag_mm")) is not None:
        checks.append(_sag_check(sag, th.board_sag_mm))
    for cam in ("narrow", "wide"):
        s = metrics["cameras"][cam]["camera"]
        rms, held = s["rms_px"], s.get("heldout_rms_px")
        checks.append(Check(f"{cam}: reprojection RMS", rms, "px",
                            _rule(th.reprojection_rms_px, "px"), grade(rms, *th.reprojection_rms_px),
                            f"{s['corners_used']} corners in {s['views_used']} views, {s['model']}"))
        # both from the camera's own solve (the reported RMS may be after the joint refinement)
        train = metrics["cameras"][cam]["model_selection"].get(s["model"], {}).get("train_rms_px")
        ratio = held / train if held is not None and train else None
        excess = held - train if held is not None and train else None
        checks.append(Check(f"{cam}: held-out / training RMS", ratio, "",
                            f"{_rule(th.heldout_over_train, '')}, or held-out within "
                            f"{th.heldout_excess_px[0]:g} px (warn {th.heldout_excess_px[1]:g}) "
                            "of training", heldout_grade(ratio, excess, th),
                            "5-fold cross-validation of the chosen model; large means overfitting"
                            + (f" (held-out {held:.4f} px, training {train:.4f} px)"
                               if excess is not None else "")))
        unc = s["projection_uncertainty_rms_px"]
        checks.append(Check(f"{cam}: projection uncertainty RMS", unc, "px",
                            _rule(th.projection_uncertainty_rms_px, "px"),
                            grade(unc, *th.projection_uncertainty_rms_px),
                            "1-sigma where the target was seen, rotation compensated: the larger of "
                            "the propagated one and half the two halves' difference"))
        if (mf := s.get("misfit")) is not None:
            checks.append(_misfit_check(cam, mf))
        share = s["outlier_share"]
        checks.append(Check(f"{cam}: outlier corners", share, "",
                            _rule(th.outlier_share, ""), grade(share, *th.outlier_share),
                            "share of corners rejected as gross misdetections (the rest weighted)"))
        checks.append(Check(f"{cam}: image corners covered", bool(s["corners_covered"]), "",
                            "target seen in every corner cell", "pass" if s["corners_covered"] else "warn",
                            "" if s["corners_covered"] else "add views with the board in the corners"))
        mono = metrics["cameras"][cam]["monotonic"]
        checks.append(Check(f"{cam}: distortion monotonic", bool(mono["ok"]), "",
                            "no fold inside the image", "pass" if mono["ok"] else "fail",
                            f"smallest outward step {mono['min_step_px']:.3g} px"))
    unseen = unobserved_regions(np.array(metrics["cameras"]["narrow"]["coverage"]["grid"]))
    return checks + _homography_checks(metrics["homography"], th, unseen)


def _homography_checks(h: dict[str, Any], th: ReportThresholds, unseen: list[str]) -> list[Check]:
    """The verdict's rows on the homography stage (``h``: metrics.json's ``homography``);
    ``unseen``: the parts of the narrow image where no corner was observed."""
    m = h["matching"]
    lo_pass, lo_warn = th.homography_min_inliers
    if m is None:  # boards only: the written homography is the extrinsics' plane, unchecked
        checks = [Check("homography: scene pairs", 0, "", ">= 1 (the SIFT cross-check)", "warn",
                        "none in the capture: the homography is the plane at the best depth from "
                        "the extrinsics, and nothing checks their rotation (add scene/ pairs, e.g. "
                        "extract --kind scene, for the SIFT cross-check)")]
    else:
        n = m["inliers"]
        checks = [
            Check("homography: SIFT inliers", n, "", _rule((lo_pass, lo_warn), "", True),
                  "pass" if n >= lo_pass else "warn" if n >= lo_warn else "fail",
                  f"of {m['matches']} matches over {len(m['pairs'])} scene pairs"),
            Check("homography: inlier transfer RMS", m["inlier_rms_px"], "px",
                  _rule(th.homography_inlier_rms_px, "px"),
                  grade(m["inlier_rms_px"], *th.homography_inlier_rms_px),
                  f"match noise sigma {m['noise_sigma_px']:.3g} px")]
    unc = h["mapping_uncertainty"]
    mu = unc["max_px"]
    parts = unc.get("parts", {})
    largest = max(parts, key=lambda k: parts[k]["max_px"]) if parts else ""
    of, written = unc["homography"], h["written"]["source"]
    whose = "calib.yaml's" if of == written else f"not calib.yaml's {written.replace('_', ' ')}"
    note = (f"1-sigma of the {of.replace('_', ' ')} homography ({whose}) over the whole narrow frame "
            f"(the detector's domain); largest part: {largest.replace('_', ' ')}")
    if unseen:
        note += (f"; the narrow camera never saw the target in its {', '.join(unseen)}: the "
                 "mapping there is extrapolated - capture boards there")
    checks.append(Check("mapping uncertainty (max over the narrow frame)", mu, "px",
                        _rule(th.mapping_uncertainty_max_px, "px"),
                        grade(mu, *th.mapping_uncertainty_max_px), note))
    if "depth_budget" in h:
        checks += _rig_checks(h, th)
    return checks


def _rig_checks(h: dict[str, Any], th: ReportThresholds) -> list[Check]:
    """The rows that need the extrinsics: the rotation check, the written homography's
    parallax over the depth range (the other candidate's reported), the baseline. Boards only
    (no SIFT fit): no rotation check and no other candidate."""
    checks = []
    if "sift_vs_extrinsics_plane" in h:
        d = h["sift_vs_extrinsics_plane"]["max_px"]
        checks.append(Check("SIFT H vs extrinsics-plane H (max)", d, "px",
                            _rule(th.sift_vs_extrinsics_plane_max_px, "px"),
                            grade(d, *th.sift_vs_extrinsics_plane_max_px),
                            "boards (extrinsics) and scene (SIFT) agree on the plane: the rotation check"))
    budget, written = h["depth_budget"], h["written"]
    zmin, zmax = budget["depth_range_m"]
    best = f"plane at the best depth, {written['plane_depth_m']:.1f} m from the extrinsics"
    if "plane" not in h:
        worst_w = budget[budget["source"]]["worst_px"]
        checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the written homography", worst_w, "px",
                            _rule(th.parallax_worst_px, "px"), grade(worst_w, *th.parallax_worst_px),
                            f"calib.yaml's: the {best} (no scene pairs); worst over the whole "
                            "narrow frame"))
        return [*checks, _baseline_check(h, th)]
    scene = f"scene plane at {h['plane']['distance_m']:.1f} m"
    if budget["source"] == PLANE_AT_BEST_DEPTH:
        what, other, other_key = best, "the SIFT homography", SIFT
        why = f"{scene}; not written: the plane at the best depth is no worse, the rotation check included"
    else:
        what, other = f"SIFT homography ({scene})", "the plane at the best depth"
        other_key = PLANE_AT_BEST_DEPTH
        why = (f"{best}; not written: with the rotation check ({written['rotation_check_px']:.3f} px) "
               "it is worse than the SIFT homography")
    worst_w = budget[budget["source"]]["worst_px"]
    checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the written homography", worst_w, "px",
                        _rule(th.parallax_worst_px, "px"), grade(worst_w, *th.parallax_worst_px),
                        f"calib.yaml's: the {what}; worst over the whole narrow frame"))
    checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with {other}", budget[other_key]["worst_px"], "px",
                        "reported", "info", why))
    return [*checks, _baseline_check(h, th)]


def _baseline_check(h: dict[str, Any], th: ReportThresholds) -> Check:
    e = h["wide_from_narrow"]
    base = _plausible("extrinsics: baseline", e["baseline_m"], th.baseline_m, "mm", 1000.0,
                      "implausible for a two-camera rig: check the target's size units")
    spread = (f"+- {e['std_translation_mm']:.2f} mm, rotation +- {e['std_rotation_deg']:.3f} "
              f"deg, {e['shared_instants']} shared views")
    return replace(base, note="; ".join(n for n in (base.note, spread) if n))


def overall_status(metrics: dict[str, Any]) -> str:
    return worst(c["status"] for c in metrics["checks"])


def with_verdict(cal: CalibrationFile, metrics: dict[str, Any]) -> CalibrationFile:
    """``cal`` with the run's verdict in its ``quality``: ``verdict`` (pass / warn / fail) and
    ``failed_checks`` (names), so that the file itself says whether it may be used."""
    failed = [c["name"] for c in metrics["checks"] if c["status"] == "fail"]
    return replace(cal, quality={**cal.quality, "verdict": overall_status(metrics),
                                 "failed_checks": failed})


def check_metrics(data: Any, source: str | Path) -> dict[str, Any]:
    """``metrics.json`` content validated enough to render (SchemaError naming the file)."""
    if not isinstance(data, dict) or data.get("schema") != METRICS_SCHEMA:
        found = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise SchemaError(f"not a {METRICS_SCHEMA} file (schema: {found!r})", source)
    missing = [k for k in ("rig", "created_utc", "generator", "capture", "cameras", "homography",
                           "checks", "calibration") if k not in data]
    if missing:
        raise SchemaError(f"missing keys {missing}", source)
    return data


