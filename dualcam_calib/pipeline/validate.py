"""Validation of a calibration on a held-out capture: the checks, and the run that makes them.

The measurements are :mod:`dualcam_calib.calib.heldout`'s (board views with the intrinsics
fixed, scene transfer through the file's geometry, the extrinsics solved again); here they are
judged: each camera's board RMS and the pooled scene transfer RMS against ``--max-error-px``
(:func:`validate_calibration` passes iff all are within it), the rest reported (``info``). The
extrinsics comparison is a diagnostic, not judged.

Metrics are data (:meth:`ValidationResult.data`); :func:`render_validation_html` draws them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from ..calib.detect import Detection, refuse_unusable, skipped_summary
from ..calib.heldout import (
    BoardResult,
    ExtrinsicsComparison,
    PairResult,
    compare_extrinsics,
    measure_pair,
    pooled_stats,
    unmeasured_pair,
    validate_boards,
)
from ..errors import CalibrationError, CaptureError, FailedCalibrationError
from ..io.capture import CAMERAS, Capture
from ..io.fileio import OutputLocks, atomic_write_files
from ..report.validation import render_validation_html
from ..runtime.calibfile import CalibrationFile
from ..verdict import Check, grade, worst
from .calibrate import detect_boards, read_scene_pairs
from .checks import ReportThresholds

SCHEMA = "dualcam-calib-validation/1"


def check_max_error_px(value: Any) -> float:
    """``value`` as a positive finite threshold in pixels; CalibrationError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise CalibrationError(f"--max-error-px must be a positive finite number of pixels, "
                               f"got {value!r}")
    return float(value)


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
    does not say): what a scene off the homography's plane may show without anything wrong;
    at most what a calibration may plan and still not fail (ReportThresholds' parallax warn
    limit), so that a broken file cannot excuse its own homography (a 42 m baseline plans
    500 px)."""
    worst = cal.quality.get("worst_mapping_px_over_depth_range")
    value = worst.get("written") if isinstance(worst, dict) else None
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        return 0.0
    return min(float(value), ReportThresholds().parallax_worst_px[1])


def _baseline_check(cal: CalibrationFile) -> Check | None:
    """The file's own baseline, plausible for a two-camera rig (checks.ReportThresholds'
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
    (:class:`~..errors.FailedCalibrationError`) unless ``allow_failed``.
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
    pairs += [unmeasured_pair(stem, 0, f"skipped: {reason}") for stem, reason in skipped.items()]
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
