"""Whole stages in order over a capture, and the writing of a run's outputs.

Each stage takes plain inputs and returns its result dataclass (:func:`run_intrinsics`,
:func:`run_rig_intrinsics`, :func:`run_homography`, :func:`run_calibration`); :func:`write_run`
turns a run into its output folder (calib.yaml, the per-stage JSON, the exports, metrics.json,
report.html) in one atomic step. The CLI calls these and prints; tests and benchmarks call
the same functions.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..calib.detect import BLANK_CONTRAST_DN, Detection, detect_images, local_contrast, refuse_unusable
from ..calib.features import Features, features_cached
from ..calib.homography import HomographyOptions, PairImages
from ..calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics
from ..calib.rig import BoardBend, Extrinsics, JointOutcome, refine_jointly
from ..calib.rig_mapping import solve_rig_mapping
from ..errors import CalibrationError, CaptureError, DualcamError, EstimationError
from ..export.formats import export_files
from ..geometry.camera import CameraModel
from ..io.capture import CAMERAS, Capture
from ..io.fileio import OutputLocks, atomic_directory, atomic_symlink, atomic_write_text
from ..io.images import read_grey
from ..report.calibration import render_report
from ..runtime.calibfile import CalibrationFile
from ..runtime.fusion import DEFAULT_ZETA
from ..workers import SubprocessWorker, WorkerError, parallel_map, worker_count
from .checks import overall_status, with_verdict
from .metrics import build_metrics, calibration_quality, camera_report, homography_json, homography_summary
from .results import HomographyStage, RigCalibrationRun


def detect_boards(capture: Capture, camera: str, cache_dir: Path | None,
                  progress: Callable[[Path, bool], None] | None = None) -> list[Detection]:
    """Detect the rig's target in every board image of ``camera``."""
    return detect_images(capture.boards[camera], capture.rig.target, cache_dir,
                         progress=progress)


def run_intrinsics(capture: Capture, camera: str, cache_dir: Path | None,
                   progress: Callable[[Path, bool], None] | None = None,
                   options: IntrinsicsOptions | None = None) -> IntrinsicsResult:
    """Detection and intrinsic calibration of one camera; the model hint of rig.yaml is obeyed."""
    dets = _detections(capture, camera, cache_dir, progress)
    return solve_intrinsics(capture, camera, dets, options)


def _detections(capture: Capture, camera: str, cache_dir: Path | None,
                progress: Callable[[Path, bool], None] | None = None) -> list[Detection]:
    if camera not in capture.boards or not capture.boards[camera]:
        raise CalibrationError(f"no board images for camera '{camera}'", capture.root)
    return detect_boards(capture, camera, cache_dir, progress)


def intrinsics_options(capture: Capture, camera: str, model: str | None = None) -> IntrinsicsOptions:
    """The intrinsics stage's options from rig.yaml: the camera's lens-model hint (``model``
    overrides it), the target's size (for its shape) and whether it is declared flat."""
    target = capture.rig.target
    return IntrinsicsOptions(model=model or capture.rig.cameras[camera].model,
                             board_size_m=target.size_m, flat_board=target.flat)


def solve_intrinsics(capture: Capture, camera: str, dets: list[Detection],
                     options: IntrinsicsOptions | None = None,
                     worker: SubprocessWorker | None = None) -> IntrinsicsResult:
    """The intrinsic solve of one camera's detections (in ``worker`` when given: the same
    function in a second process, so that two cameras' solves use two cores)."""
    size = capture.image_size(camera)
    opt = options or intrinsics_options(capture, camera)
    try:
        if worker is not None:
            try:
                return worker.call(calibrate_intrinsics, dets, size, opt)
            except WorkerError:
                pass  # no worker after all: solved here
        return calibrate_intrinsics(dets, size, opt)
    except CalibrationError as exc:  # named by its folder, boards/<camera>
        raise CalibrationError(exc.detail, capture.root / "boards" / camera) from None


def run_rig_intrinsics(capture: Capture, cache_dir: Path | None,
                       progress: Callable[[str, Path, bool], None] | None = None,
                       models: dict[str, str] | None = None, joint: bool = True,
                       detections: dict[str, list[Detection]] | None = None,
                       timings: dict[str, float] | None = None) -> JointOutcome:
    """Both cameras' intrinsics; refined jointly through the rig when boards are shared.

    ``progress(camera, path, cached)`` reports detection. ``models`` overrides rig.yaml's hints.
    The outcome says whether the joint solution was kept, and why (or why not). The wide
    camera's solve runs in a second process (it starts during the detection) beside the
    narrow one's here. ``detections``: a dict that receives each camera's detections (for
    :func:`run_homography`, which then need not detect again); ``timings``: one that receives
    the wall seconds of ``detection`` (both cameras), ``intrinsic_solves`` (both, at once) and
    ``joint_refinement``.
    """
    times = timings if timings is not None else {}
    worker = SubprocessWorker.start() if worker_count() > 1 else None
    try:
        t0 = time.perf_counter()
        dets = detections if detections is not None else {}
        for cam in CAMERAS:
            cb = (lambda p, c, cam=cam: progress(cam, p, c)) if progress is not None else None
            dets[cam] = _detections(capture, cam, cache_dir, cb)
        t1 = time.perf_counter()
        times["detection"] = t1 - t0

        def one(cam: str) -> IntrinsicsResult:
            model = (models or {}).get(cam) or capture.rig.cameras[cam].model
            return solve_intrinsics(capture, cam, dets[cam], intrinsics_options(capture, cam, model),
                                    worker if cam == "wide" else None)

        results = dict(zip(CAMERAS, parallel_map(one, CAMERAS), strict=True))
        times["intrinsic_solves"] = time.perf_counter() - t1
    finally:
        if worker is not None:
            worker.close()
    if not joint:
        return JointOutcome(results["narrow"], results["wide"], None,
                            "joint refinement not asked for: separate calibrations")
    t2 = time.perf_counter()
    outcome = refine_jointly(results["narrow"], results["wide"])
    times["joint_refinement"] = time.perf_counter() - t2
    return outcome


def scene_pair_problem(narrow: np.ndarray, wide: np.ndarray) -> str:
    """Why a scene pair cannot be matched, or "": the blank-frame rule of the board views."""
    for cam, image in (("narrow", narrow), ("wide", wide)):
        if (contrast := local_contrast(image)) < BLANK_CONTRAST_DN:
            return f"blank image ({cam}; no contrast: {contrast:.0f} DN edges)"
    return ""


def read_scene_pairs(capture: Capture) -> tuple[list[PairImages], dict[str, str]]:
    """The capture's usable scene pairs, decoded, and the skipped ones (stem -> reason).

    An unreadable or blank image skips its pair (reported); the stage is refused by
    :func:`..calib.detect.refuse_unusable`'s rule: no usable pair, or most of them blank.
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
class ScenePairs:
    """The capture's usable scene pairs, the skipped ones and their SIFT features."""

    pairs: list[PairImages]
    skipped: dict[str, str]
    features: list[tuple[Features, Features]]


def scene_features(capture: Capture, cache_dir: Path | None, opt: HomographyOptions | None = None,
                   cancelled: Callable[[], bool] = lambda: False) -> ScenePairs | None:
    """:func:`read_scene_pairs` and their keypoints (via the cache); None when ``cancelled()``
    turns true between images. Independent of the intrinsics, so it runs beside them."""
    opt = opt or HomographyOptions()
    pairs, skipped = read_scene_pairs(capture)
    feats = []
    for p in pairs:
        if cancelled():
            return None
        feats.append((features_cached(p.narrow, opt.sift, cache_dir)[0],
                      features_cached(p.wide, opt.sift, cache_dir)[0]))
    return ScenePairs(pairs, skipped, feats)


def run_homography(capture: Capture, narrow: CameraModel, wide: CameraModel,
                   cache_dir: Path | None, opt: HomographyOptions | None = None,
                   depth_range_m: tuple[float, float] | None = None,
                   extrinsics: Extrinsics | None = None,
                   progress: Callable[[str], None] | None = None,
                   covariances: tuple[np.ndarray, np.ndarray] | None = None,
                   scene: ScenePairs | None = None,
                   detections: dict[str, list[Detection]] | None = None,
                   board: BoardBend | None = None) -> HomographyStage:
    """The rig-mapping stage over the capture's scene pairs
    (:func:`~dualcam_calib.calib.rig_mapping.solve_rig_mapping`) and its plain data.

    Extrinsics are solved from the board views both cameras saw (intrinsics fixed) unless
    given; without shared boards the stage still fits H but reports no plane or depth budget.
    Without scene pairs (boards only) the written homography is the extrinsics' plane at the
    best depth, with nothing to cross-check it; without either it is refused
    (:func:`mapping_problem`). ``scene``: the pairs and their features when already read
    (:func:`scene_features`); ``detections``: the board detections when already made.
    ``depth_range_m`` defaults to the capture's rig.yaml.
    """
    say = progress or (lambda _msg: None)
    if problem := mapping_problem(capture, extrinsics is not None):
        raise EstimationError(problem, capture.root / "scene")
    for cam, model in (("narrow", narrow), ("wide", wide)):
        if capture.image_size(cam) != model.image_size:
            raise EstimationError(
                f"{cam} images are {capture.image_size(cam)} but the {cam} calibration is for "
                f"{model.image_size}", capture.root)
    boards = None
    if extrinsics is None and capture.board_pairs():
        say("extrinsics from shared board views")
        try:
            dets = detections or {}
            boards = (dets.get("narrow") or detect_boards(capture, "narrow", cache_dir),
                      dets.get("wide") or detect_boards(capture, "wide", cache_dir))
        except CalibrationError as exc:
            say(f"no extrinsics: {exc.detail}")
    if scene is not None:
        pairs, skipped, features = scene.pairs, scene.skipped, scene.features
    elif capture.scene:
        pairs, skipped = read_scene_pairs(capture)
        features = None
    else:
        pairs, skipped, features = [], {}, None
    try:
        mapping = solve_rig_mapping(narrow, wide, pairs,
                                    capture.rig.depth_range_m if depth_range_m is None else depth_range_m,
                                    opt, extrinsics, boards, covariances, features, cache_dir, skipped,
                                    say, board)
    except CalibrationError as exc:
        if pairs:
            raise
        # boards only, and the board views both cameras saw gave no extrinsics: named by the
        # missing folder, with what would help
        raise EstimationError(f"{exc.detail}; add scene/ pairs (extract --kind scene) or more board "
                              "views both cameras see", capture.root / "scene") from None
    return HomographyStage(mapping, homography_summary(mapping))


def mapping_problem(capture: Capture, have_extrinsics: bool = False) -> str:
    """Why the capture cannot give the narrow -> wide mapping, or "": it needs scene pairs (the
    SIFT homography) or board views both cameras saw (the extrinsics' plane), or both."""
    if capture.scene or have_extrinsics or capture.board_pairs():
        return ""
    return ("no scene pairs (scene/narrow, scene/wide) and no board view both cameras saw: "
            "nothing maps the narrow camera to the wide one (add scene/ pairs, or board views "
            "with the same stem in boards/narrow and boards/wide)")


def headline_covariance(result: IntrinsicsResult) -> np.ndarray:
    """The intrinsics' covariance scaled to the camera's headline uncertainty: when two halves of
    the views disagree by more than the covariance predicts, the data win."""
    propagated = float(result.uncertainty.rms_px)
    factor = result.headline_uncertainty_px / propagated if propagated > 0 else 1.0
    return result.covariance * factor**2


def run_calibration(capture: Capture, cache_dir: Path | None, created_utc: str,
                    progress: Callable[[str, str, float], None] | None = None,
                    zeta: float = DEFAULT_ZETA, depth_range_m: tuple[float, float] | None = None,
                    homography_options: HomographyOptions | None = None) -> RigCalibrationRun:
    """Intrinsics of both cameras (joint), extrinsics, homography, R0: the calibration file.

    ``progress(stage, message, fraction)`` reports what is running; ``depth_range_m``
    defaults to the capture's rig.yaml.
    """
    start = time.perf_counter()
    timings: dict[str, float] = {}
    say = progress or (lambda _s, _m, _f: None)
    if problem := mapping_problem(capture):  # before minutes of solving, not after
        raise EstimationError(problem, capture.root / "scene")
    n_boards = {cam: len(capture.boards[cam]) for cam in ("narrow", "wide")}
    done = {"narrow": 0, "wide": 0}

    def detected(cam: str, path: Path, cached: bool) -> None:
        done[cam] += 1
        say("detect", f"{cam} {path.name}{' (cached)' if cached else ''}",
            done[cam] / max(n_boards[cam], 1))

    say("intrinsics", "detecting and solving both cameras", 0.0)
    # the scene pairs' keypoints do not depend on the intrinsics: SIFT (which releases the
    # interpreter lock) runs beside the solves (which hold it much of the time)
    stop = threading.Event()
    pre = ThreadPoolExecutor(max_workers=1)
    scene = (pre.submit(_timed, timings, "scene_features", scene_features, capture, cache_dir,
                        homography_options, stop.is_set)
             if capture.scene else None)
    try:
        dets: dict[str, list[Detection]] = {}
        joint = run_rig_intrinsics(capture, cache_dir, detected, detections=dets, timings=timings)
        intr = {"narrow": joint.narrow, "wide": joint.wide}
        say("homography", "SIFT matching and robust fit", 0.0)
        t_homography = time.perf_counter()
        stage = run_homography(capture, intr["narrow"].camera, intr["wide"].camera, cache_dir,
                               homography_options, depth_range_m, extrinsics=joint.rig,
                               progress=lambda msg: say("homography", msg, 0.5),
                               covariances=(headline_covariance(intr["narrow"]),
                                            headline_covariance(intr["wide"])),
                               scene=_scene_or_none(scene), detections=dets,
                               board=BoardBend.of((joint.narrow, joint.wide), capture.rig.target.size_m))
        timings["homography"] = time.perf_counter() - t_homography
    finally:
        stop.set()
        pre.shutdown(wait=False, cancel_futures=True)
    extra, quality = calibration_quality(intr, stage.summary)
    ext_final = stage.extrinsics
    cal = CalibrationFile(
        capture.rig.name, created_utc, f"dualcam-calib {__version__}",
        intr["narrow"].camera, intr["wide"].camera, stage.choice.H_wide_from_narrow, stage.region,
        zeta,
        ext_final.R_wide_from_narrow if ext_final is not None else None,
        ext_final.t_wide_from_narrow_m if ext_final is not None else None,
        extra, quality, stage.choice.depth_range_m)
    say("done", "calibration complete", 1.0)
    timings["total"] = time.perf_counter() - start
    return RigCalibrationRun(capture, joint, stage, cal, timings)


def _timed(timings: dict[str, float], name: str, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``, its wall seconds put in ``timings[name]``."""
    t0 = time.perf_counter()
    try:
        return fn(*args)
    finally:
        timings[name] = time.perf_counter() - t0


def _scene_or_none(future: Any) -> ScenePairs | None:
    """The prefetched scene pairs; an error there (a missing or unreadable scene) is raised
    again by :func:`run_homography` itself, with its own message and order of checks. None
    (a capture of boards only): None."""
    if future is None:
        return None
    try:
        return future.result()
    except DualcamError:
        return None


# ------------------------------------------------------------------ the outputs
#: what each file of a calibrate output folder holds (listed in the report)
OUTPUT_FILES = {
    "calib.yaml": "the calibration the detector runtime loads (schema dualcam-calib/1)",
    "calib.opencv.yaml": "the same in OpenCV FileStorage form",
    "camera_info_narrow.yaml": "ROS camera_info of the narrow camera",
    "camera_info_wide.yaml": "ROS camera_info of the wide camera",
    "camchain.yaml": "Kalibr camchain",
    "intrinsics_narrow.json": "every view and corner of the narrow solve",
    "intrinsics_wide.json": "every view and corner of the wide solve",
    "homography.json": "the homography stage and every SIFT match",
    "metrics.json": "every number of this report (dualcam-calib report OUT re-renders it)",
    "report.html": "this report",
}


@dataclass(frozen=True, eq=False)
class WrittenRun:
    """What :func:`write_run` wrote: the folder, the metrics (with the verdict) and the export
    warnings."""

    folder: Path
    metrics: dict[str, Any]
    warnings: tuple[str, ...]
    calibration: CalibrationFile | None = None  # what calib.yaml holds: the run's, with its verdict

    @property
    def verdict(self) -> str:
        return overall_status(self.metrics)


def run_files(run: RigCalibrationRun, progress: Callable[[str], None] | None = None,
              cache_dir: Path | None = None
              ) -> tuple[dict[str, str], dict[str, Any], tuple[str, ...]]:
    """Every output file of ``run`` as text: (files, metrics, export warnings).

    calib.yaml comes last: its presence means "complete". ``cache_dir`` keeps the report's
    figures (:func:`..report.calibration.render_report`).
    """
    files = {
        "intrinsics_narrow.json": json.dumps(camera_report(run.intrinsics["narrow"]), allow_nan=False),
        "intrinsics_wide.json": json.dumps(camera_report(run.intrinsics["wide"]), allow_nan=False),
        "homography.json": homography_json(run.homography),
    }
    exported = export_files(run.calibration)
    files.update(exported.files)
    notes = {n: OUTPUT_FILES.get(n, "") for n in [*files, "calib.yaml", "metrics.json", "report.html"]}
    metrics = build_metrics(run, files=notes)
    calibration = with_verdict(run.calibration, metrics)  # calib.yaml says its own verdict
    metrics["calibration"] = calibration.to_data()
    files["metrics.json"] = json.dumps(metrics, allow_nan=False)
    files["report.html"] = render_report(metrics, progress, cache_dir)
    files["calib.yaml"] = calibration.dumps()
    return files, metrics, tuple(exported.warnings)


def write_run(run: RigCalibrationRun, folder: Path, locks: OutputLocks | None = None,
              latest: bool = False, progress: Callable[[str], None] | None = None,
              cache_dir: Path | None = None) -> WrittenRun:
    """Write ``run``'s outputs into ``folder``, whole: built in a sibling folder and swapped in.

    An interruption leaves the previous result (or none), never files of two runs side by side.
    ``locks`` (taken before the work) are checked again at the swap. ``latest``: point
    ``folder.parent/latest`` at it.
    """
    files, metrics, warnings = run_files(run, progress, cache_dir)
    with atomic_directory(folder, force=True, locks=locks) as tmp:
        for name, text in files.items():
            atomic_write_text(tmp / name, text)
    if latest:
        atomic_symlink(folder.parent / "latest", folder.name)
    return WrittenRun(folder, metrics, warnings, with_verdict(run.calibration, metrics))
