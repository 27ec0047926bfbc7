"""The one producer of the metrics data: every number a calibration run reports.

Stages return typed results (:mod:`dualcam_calib.calib`, :mod:`.calibrate`); the functions here
turn them into the plain data of the output files, each built in one place:

* :func:`camera_block`, :func:`camera_report`: a camera's block and ``intrinsics_<camera>.json``;
* :func:`homography_summary`, :func:`homography_json`: ``homography.json`` (and the homography
  command's YAML);
* :func:`calibration_quality`: calib.yaml's per-camera extras and ``quality``;
* :func:`build_metrics`: ``metrics.json``, with the verdict (:func:`.checks.evaluate`: each
  check, its number, its threshold, its status, against :class:`.checks.ReportThresholds`).

:mod:`dualcam_calib.report` renders these data alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ..calib.analysis import projection_uncertainty
from ..calib.intrinsics import IntrinsicsResult
from ..calib.misfit import Misfit, compute_misfit, misfit_fields
from ..calib.model_choice import selection_to_dict
from ..calib.rig_mapping import RigMapping
from ..errors import SchemaError
from ..geometry.camera import CameraModel
from ..io.capture import Capture
from ..io.targets import target_to_dict
from ..runtime.calibfile import plain_data
from .checks import ReportThresholds, evaluate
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


