"""Whole stages in order over a capture: the functions the CLI calls.

Each stage takes plain inputs and returns its result dataclass; writing files is left to the
caller (the CLI), which is what keeps the stages testable without a file system.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .calibfile import CalibrationFile
from .camera import CameraModel
from .capture import Capture
from .detect import BLANK_CONTRAST_DN, Detection, detect_images, local_contrast, refuse_unusable
from .errors import CalibrationError, CaptureError, EstimationError
from .extrinsics import Extrinsics, solve_extrinsics
from .homography import (
    HomographyOptions,
    HomographyResult,
    PairImages,
    best_plane_depth,
    depth_budget,
    fit_rig_homography,
    mapping_uncertainty,
    plane_from_homography,
    plane_homography,
)
from .images import read_grey
from .intrinsics import (
    IntrinsicsOptions,
    IntrinsicsResult,
    JointRefinement,
    calibrate_intrinsics,
    refine_jointly,
)
from .mapping import map_narrow_to_wide
from .region import Region, region_r0


def detect_boards(capture: Capture, camera: str, cache_dir: Path | None,
                  progress: Callable[[Path, bool], None] | None = None) -> list[Detection]:
    """Detect the rig's target in every board image of ``camera``."""
    return detect_images(capture.boards[camera], capture.rig.target, cache_dir,
                         progress=progress)


def run_intrinsics(capture: Capture, camera: str, cache_dir: Path | None,
                   progress: Callable[[Path, bool], None] | None = None,
                   options: IntrinsicsOptions | None = None) -> IntrinsicsResult:
    """Detection and intrinsic calibration of one camera; the model hint of rig.yaml is obeyed."""
    if camera not in capture.boards or not capture.boards[camera]:
        raise CalibrationError(f"no board images for camera '{camera}'", capture.root)
    size = capture.image_size(camera)
    dets = detect_boards(capture, camera, cache_dir, progress)
    hint = capture.rig.cameras[camera].model
    opt = options or IntrinsicsOptions(model=hint)
    try:
        return calibrate_intrinsics(dets, size, opt)
    except CalibrationError as exc:  # named by its folder, boards/<camera>
        raise CalibrationError(exc.detail, capture.root / "boards" / camera) from None


def run_rig_intrinsics(capture: Capture, cache_dir: Path | None,
                       progress: Callable[[str, Path, bool], None] | None = None,
                       models: dict[str, str] | None = None, joint: bool = True,
                       ) -> tuple[dict[str, IntrinsicsResult], JointRefinement | None]:
    """Both cameras' intrinsics; refined jointly through the rig when boards are shared.

    ``progress(camera, path, cached)`` reports detection. ``models`` overrides rig.yaml's hints.
    """
    results = {}
    for cam in ("narrow", "wide"):
        model = (models or {}).get(cam) or capture.rig.cameras[cam].model
        cb = (lambda p, c, cam=cam: progress(cam, p, c)) if progress is not None else None
        results[cam] = run_intrinsics(capture, cam, cache_dir, cb, IntrinsicsOptions(model=model))
    info = None
    if joint:
        out = refine_jointly(results["narrow"], results["wide"])
        if out is not None:
            results = {"narrow": out[0], "wide": out[1]}
            info = out[2]
    return results, info


def scene_pair_problem(narrow: np.ndarray, wide: np.ndarray) -> str:
    """Why a scene pair cannot be matched, or "": the blank-frame rule of the board views."""
    for cam, image in (("narrow", narrow), ("wide", wide)):
        if (contrast := local_contrast(image)) < BLANK_CONTRAST_DN:
            return f"blank image ({cam}; no contrast: {contrast:.0f} DN edges)"
    return ""


def read_scene_pairs(capture: Capture) -> tuple[list[PairImages], dict[str, str]]:
    """The capture's usable scene pairs, decoded, and the skipped ones (stem -> reason).

    An unreadable or blank image skips its pair (reported); the stage is refused by
    :func:`.detect.refuse_unusable`'s rule: no usable pair, or most of them blank.
    """
    pairs, skipped = [], {}
    for p in capture.scene:
        try:
            n, w = read_grey(p.narrow), read_grey(p.wide)
        except CaptureError as exc:
            skipped[p.stem] = f"{exc.detail} ({exc.path.name})"
            continue
        if problem := scene_pair_problem(n, w):
            skipped[p.stem] = problem
            continue
        pairs.append(PairImages(p.stem, n, w))
    refuse_unusable("scene pairs", len(capture.scene), skipped, 1, capture.root / "scene")
    return pairs, skipped


@dataclass(frozen=True, eq=False)
class HomographyStage:
    """Everything the homography stage produced (see :func:`run_homography`)."""

    result: HomographyResult
    region: Region
    extrinsics: Extrinsics | None
    summary: dict[str, Any]


def _rms_max(v: np.ndarray) -> dict[str, float]:
    n = np.linalg.norm(v, axis=1) if v.ndim == 2 else np.abs(v)
    return {"rms_px": float(np.sqrt(np.nanmean(n**2))), "max_px": float(np.nanmax(n))}


def run_homography(capture: Capture, narrow: CameraModel, wide: CameraModel,
                   cache_dir: Path | None, opt: HomographyOptions | None = None,
                   depth_range_m: tuple[float, float] = (20.0, 200.0),
                   extrinsics: Extrinsics | None = None,
                   progress: Callable[[str], None] | None = None) -> HomographyStage:
    """SIFT homography over the capture's scene pairs, R0, extrinsics, plane and depth budget.

    Extrinsics are solved from the board views both cameras saw (intrinsics fixed) unless
    given; without shared boards the stage still fits H but reports no plane or depth budget.
    """
    opt = opt or HomographyOptions()
    say = progress or (lambda _msg: None)
    if not capture.scene:
        raise EstimationError("no scene pairs (scene/narrow, scene/wide)", capture.root / "scene")
    for cam, model in (("narrow", narrow), ("wide", wide)):
        if capture.image_size(cam) != model.image_size:
            raise EstimationError(
                f"{cam} images are {capture.image_size(cam)} but the {cam} calibration is for "
                f"{model.image_size}", capture.root)
    if extrinsics is None and capture.board_pairs():
        say("extrinsics from shared board views")
        try:
            dn = detect_boards(capture, "narrow", cache_dir)
            dw = detect_boards(capture, "wide", cache_dir)
            extrinsics = solve_extrinsics(narrow, wide, dn, dw)
        except CalibrationError as exc:
            say(f"no extrinsics: {exc.detail}")
    prior = None
    if extrinsics is not None:
        prior = plane_homography(narrow, wide, extrinsics.R_wide_from_narrow,
                                 extrinsics.t_wide_from_narrow_m, None, np.inf)
    pairs, skipped = read_scene_pairs(capture)
    say(f"SIFT on {len(pairs)} scene pairs")
    res = fit_rig_homography(narrow, wide, pairs, opt, prior_H=prior)
    H = res.H_wide_from_narrow
    region = region_r0(narrow, wide, H)
    grid = narrow.pixel_grid(40.0, margin_px=0.5)
    unc = mapping_uncertainty(narrow, wide, res.refinement, grid)
    summary: dict[str, Any] = {
        "H_wide_from_narrow": [[float(v) for v in row] for row in H],
        "R0": region.to_dict(),
        "matching": res.stats(),
        "skipped_pairs": [{"name": k, "reason": v} for k, v in skipped.items()],
        "mapping_uncertainty": {"rms_px": float(np.sqrt(np.mean(unc**2))), "max_px": float(unc.max())},
    }
    if extrinsics is not None:
        R, t = extrinsics.R_wide_from_narrow, extrinsics.t_wide_from_narrow_m
        plane = plane_from_homography(H, narrow, wide, R, t)
        d = plane["distance_m"]
        n = np.array(plane["normal"]) if plane["normal"] is not None else None
        H_plane = plane_homography(narrow, wide, R, t, n, d)
        H_inf = plane_homography(narrow, wide, R, t, None, np.inf)
        diff = map_narrow_to_wide(narrow, wide, H_plane, grid) - map_narrow_to_wide(
            narrow, wide, H, grid)
        zmin, zmax = depth_range_m
        d_best = best_plane_depth(zmin, zmax)
        H_best = plane_homography(narrow, wide, R, t, np.array([0.0, 0.0, 1.0]), d_best)
        # dense enough to show the zero at each plane's own depth
        planes = [z for z in (d, d_best) if zmin < z < zmax]
        depths = np.unique(np.concatenate([np.geomspace(zmin, zmax, 25), planes]))
        summary.update({
            "wide_from_narrow": extrinsics.to_dict(),
            "plane": plane,
            "sift_vs_extrinsics_plane": _rms_max(diff),
            "H_wide_from_narrow_at_infinity": [[float(v) for v in row] for row in H_inf],
            "depth_budget": {
                "depth_range_m": [float(zmin), float(zmax)],
                "fitted": depth_budget(narrow, wide, R, t, H, d, depths) if np.isfinite(d) else None,
                "best_plane_depth_m": float(d_best),
                "best": depth_budget(narrow, wide, R, t, H_best, d_best, depths),
            },
            "H_wide_from_narrow_best_depth": [[float(v) for v in row] for row in H_best],
        })
    return HomographyStage(res, region, extrinsics, summary)


@dataclass(frozen=True, eq=False)
class RigCalibrationRun:
    """The whole-rig calibration: every stage's result and the calibration file."""

    intrinsics: dict[str, IntrinsicsResult]
    joint: JointRefinement | None
    homography: HomographyStage
    calibration: CalibrationFile

    def stage_files(self) -> dict[str, str]:
        """The per-stage JSON written beside calib.yaml: every view, corner and match."""
        import json

        res = self.homography.result
        return {
            "intrinsics_narrow.json": json.dumps(self.intrinsics["narrow"].report(), allow_nan=False),
            "intrinsics_wide.json": json.dumps(self.intrinsics["wide"].report(), allow_nan=False),
            "homography.json": json.dumps({**self.homography.summary, "matches": res.matches_data()},
                                          allow_nan=False),
        }


def _extrinsics_from_joint(joint: JointRefinement) -> Extrinsics:
    return Extrinsics(joint.R_wide_from_narrow, joint.t_wide_from_narrow_m, joint.rig_covariance,
                      joint.shared_instants, joint.rms_px)


def run_calibration(capture: Capture, cache_dir: Path | None, created_utc: str,
                    progress: Callable[[str, str, float], None] | None = None,
                    zeta: float = 0.5, depth_range_m: tuple[float, float] = (20.0, 200.0),
                    homography_options: HomographyOptions | None = None) -> RigCalibrationRun:
    """Intrinsics of both cameras (joint), extrinsics, homography, R0: the calibration file.

    ``progress(stage, message, fraction)`` reports what is running.
    """
    from . import __version__

    say = progress or (lambda _s, _m, _f: None)
    n_boards = {cam: len(capture.boards[cam]) for cam in ("narrow", "wide")}
    done = {"narrow": 0, "wide": 0}

    def detected(cam: str, path: Path, cached: bool) -> None:
        done[cam] += 1
        say("detect", f"{cam} {path.name}{' (cached)' if cached else ''}",
            done[cam] / max(n_boards[cam], 1))

    say("intrinsics", "detecting and solving both cameras", 0.0)
    intr, joint = run_rig_intrinsics(capture, cache_dir, detected)
    say("homography", "SIFT matching and robust fit", 0.0)
    ext = _extrinsics_from_joint(joint) if joint is not None else None
    stage = run_homography(capture, intr["narrow"].camera, intr["wide"].camera, cache_dir,
                           homography_options, depth_range_m, extrinsics=ext,
                           progress=lambda msg: say("homography", msg, 0.5))
    summary = stage.summary
    extra = {}
    for cam, res in intr.items():
        s = res.summary()
        extra[cam] = {"rms_px": s["rms_px"], "heldout_rms_px": s["heldout_rms_px"],
                      "projection_uncertainty_rms_px": s["projection_uncertainty_rms_px"],
                      "views_used": s["views_used"], "outlier_share": s["outlier_share"]}
    budget = summary.get("depth_budget")
    quality: dict[str, Any] = {
        "narrow_rms_px": extra["narrow"]["rms_px"], "wide_rms_px": extra["wide"]["rms_px"],
        "homography_inliers": summary["matching"]["inliers"],
        "homography_inlier_rms_px": summary["matching"]["inlier_rms_px"],
        "mapping_uncertainty_rms_px": summary["mapping_uncertainty"]["rms_px"],
        "mapping_uncertainty_max_px": summary["mapping_uncertainty"]["max_px"],
    }
    if budget is not None:
        quality["plane_distance_m"] = summary["plane"]["distance_m"]
        quality["parallax_worst_px_at_fitted_plane"] = (
            max(r["max_px"] for r in budget["fitted"]["rows"]) if budget["fitted"] else None)
        quality["best_plane_depth_m"] = budget["best_plane_depth_m"]
        quality["parallax_worst_px_at_best_plane"] = max(r["max_px"] for r in budget["best"]["rows"])
    ext_final = stage.extrinsics
    cal = CalibrationFile(
        capture.rig.name, created_utc, f"dualcam-calib {__version__}",
        intr["narrow"].camera, intr["wide"].camera, stage.result.H_wide_from_narrow, stage.region,
        zeta,
        ext_final.R_wide_from_narrow if ext_final is not None else None,
        ext_final.t_wide_from_narrow_m if ext_final is not None else None,
        extra, quality)
    say("done", "calibration complete", 1.0)
    return RigCalibrationRun(intr, joint, stage, cal)
