"""Live capture: keep board views from two sources as ``extract`` would, and say what is missing.

:func:`run_capture` reads pairs from two :class:`~..io.video.FrameSource` s, detects the target
in both (side by side), and hands every ``stride``-th pair to the one board selector
``extract`` uses (:class:`~..calib.selection.BoardSelector`): kept images are written into
``CAPTURE/boards/<camera>/`` as they are kept, each file atomically, so the capture is valid at
any moment (Ctrl-C included). A capture already holding board views is resumed: its views are
detected once and seeded into the selector, so novelty and coverage count them.

What the person holding the board sees is :class:`LiveStatus` (plain data, served as JSON to
the page of :mod:`..report.live_page`) and one hint at a time from :func:`next_hint`, derived
from what the calibration still lacks, in a fixed order: a board at all, stillness, instants
both cameras share, the narrow camera seeing the whole board, the image corners of each camera
(the calibration's own coverage grid), the spread of the views (ROS's x / y / size / skew bars
and our two tilt directions), and the number of views.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..calib.analysis import COVERAGE_GRID
from ..calib.detect import detect_file
from ..calib.selection import PARAM_NAMES, BoardSelection, BoardSelector, detect_pair
from ..errors import CaptureError, DualcamError, OutputExistsError
from ..io.capture import CAMERAS, RIG_FILE, RigConfig, load_capture, load_rig, rig_to_text, scan_images
from ..io.fileio import (
    atomic_write_bytes,
    atomic_write_text,
    check_link,
    lock_new_folder,
    lock_outputs,
    utc_stamp,
)
from ..io.targets import TargetSpec
from ..io.video import FrameSource, Pairing, source_pairs

REPORT_FILE = "capture.json"
_RUN = re.compile(r"^r(\d+)-")


@dataclass(frozen=True)
class CaptureGoals:
    """When a capture is enough (guidance only: ``calibrate`` decides what it accepts)."""

    views: int = 20  # per camera; the split-half check wants 2 x 4 at the very least
    shared: int = 10  # instants both cameras kept (the rig's extrinsics; 3 is the minimum)
    bars: float = 1.0  # every ROS-style bar full


@dataclass(frozen=True)
class CaptureOptions:
    """How a live capture runs; ``max_views``: stop once both cameras hold that many views."""

    pairing: Pairing = field(default_factory=Pairing)
    selection: BoardSelection = field(default_factory=BoardSelection)
    goals: CaptureGoals = field(default_factory=CaptureGoals)
    max_seconds: float | None = None
    max_views: int | None = None
    replay_speed: float = 0.0  # recordings: 1 = their own frame rate, 0 = as fast as they go
    preview_width: int = 640
    jpeg_quality: int = 70

    def __post_init__(self) -> None:
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise CaptureError(f"--max-seconds must be positive, not {self.max_seconds:g}")
        if self.max_views is not None and self.max_views < 1:
            raise CaptureError(f"--max-views must be >= 1, not {self.max_views}")
        if not (np.isfinite(self.replay_speed) and self.replay_speed >= 0):
            raise CaptureError(f"--speed must be >= 0, not {self.replay_speed:g}")
        if not 64 <= self.preview_width <= 4096 or not 10 <= self.jpeg_quality <= 100:
            raise CaptureError("preview width must be 64-4096 px and JPEG quality 10-100")


# ------------------------------------------------------------------ hints
_CORNER_NAMES = {(0, 0): "top-left", (0, 1): "top-right", (1, 0): "bottom-left", (1, 1): "bottom-right"}


def empty_corners(grid: list[list[int]]) -> list[str]:
    """The image corners (each its 2 x 2 block of cells, as the calibration's coverage check
    reads them) without observations, in reading order."""
    g = np.asarray(grid)
    blocks = {(0, 0): g[:2, :2], (0, 1): g[:2, -2:], (1, 0): g[-2:, :2], (1, 1): g[-2:, -2:]}
    return [name for key, name in _CORNER_NAMES.items() if blocks[key].sum() == 0]


def emptiest_corner(grid: list[list[int]]) -> str | None:
    """The first image corner without observations (:func:`empty_corners`), or None."""
    empty = empty_corners(grid)
    return empty[0] if empty else None


def _range_m(cam: dict[str, Any]) -> str:
    d = cam.get("distance_m")
    if not d:
        return ""
    lo, hi = d
    digits = 0 if lo >= 3 else 1
    return f" to {lo:.{digits}f}-{hi:.{digits}f} m"


_BAR_HINTS = {
    "x": "move the board across the view, from the left edge to the right",
    "y": "move the board up and down, from the top edge to the bottom",
    "size": "vary the distance: some views close, some farther away",
    "skew": "turn the board about its centre, like a diamond",
    "tilt_x": "turn the board to face left, then right",
    "tilt_y": "tilt the board forward, then back",
}


def next_hint(status: dict[str, Any]) -> dict[str, str]:
    """One plain-language hint ``{"key", "camera", "text"}`` from a status (see the module
    docstring for the order); ``status`` is :meth:`LiveStatus.data`'s shape."""
    cams, goals = status["cameras"], status["goals"]
    recent = {c: cams[c]["recent"] for c in CAMERAS}
    seen = {c: [r for r in recent[c] if r not in ("no target", "unreadable")] for c in CAMERAS}
    views = {c: cams[c]["views"] for c in CAMERAS}
    enough = all(views[c] >= goals["views"] for c in CAMERAS)
    # the last three looks of both cameras found no board (a finished capture may rest)
    if not enough and all(len(recent[c]) >= 3 and not any(r in seen[c] for r in recent[c][-3:])
                          for c in CAMERAS):
        return {"key": "no_board", "camera": "both",
                "text": "hold the board up in front of the rig, facing both cameras"}
    for c in CAMERAS:
        # a board on its way to the next pose moves: only a board that stays unusable for
        # most of the last looks asks for stillness
        shaky = [r for r in recent[c][-4:] if r in ("moving", "blurred", "motion unknown")]
        if len(shaky) >= 3:
            extra = " (the board is blurred: more light helps)" if shaky[-1] == "blurred" else ""
            return {"key": "hold_still", "camera": c, "text": f"{c} camera: hold still{extra}"}
    shared = status["shared_instants"]
    if shared < goals["shared"] and max(views.values()) >= 5 and shared < 0.5 * max(views.values()):
        return {"key": "shared", "camera": "both",
                "text": f"both cameras: hold the board where both see it, in the middle of the "
                        f"narrow view{_range_m(cams['narrow'])} ({shared} of {goals['shared']} "
                        "shared instants)"}
    n = cams["narrow"]
    if n["cut_by_frame"] or ("no target" in recent["narrow"][-2:] and seen["wide"][-2:]
                             and views["narrow"] < goals["views"]):
        return {"key": "narrow_step_back", "camera": "narrow",
                "text": f"narrow camera: step back{_range_m(n) or ' (about 1.5x farther)'} so the "
                        "whole board is in view"}
    for c, how in (("wide", "bring the board closer, into the {} corner"),
                   ("narrow", "move the board into the {} corner of the narrow view")):
        corner = emptiest_corner(cams[c]["coverage"]["grid"])
        if corner is not None and views[c] >= 3:
            return {"key": f"{c}_corner", "camera": c, "text": f"{c} camera: {how.format(corner)}"}
    for c in CAMERAS:
        bars = cams[c]["bars"]
        low = min(PARAM_NAMES, key=lambda k: bars[k])
        if bars[low] < goals["bars"] and views[c] >= 3:
            text = _BAR_HINTS[low]
            if c == "narrow" and low == "size" and _range_m(n):
                text = f"vary the distance{_range_m(n)}"
            return {"key": f"{c}_{low}", "camera": c, "text": f"{c} camera: {text}"}
    for c in CAMERAS:
        if views[c] < goals["views"]:
            return {"key": f"{c}_views", "camera": c,
                    "text": f"{c} camera: keep moving the board to new places ({views[c]} of "
                            f"{goals['views']} views)"}
    return {"key": "done", "camera": "both",
            "text": "enough views in both cameras: press Calibrate (or keep adding views)"}


def focal_estimate_px(views: list[tuple[np.ndarray, np.ndarray]], spec: TargetSpec,
                      image_size: tuple[int, int]) -> float | None:
    """A pinhole focal length from the views kept so far (principal point at the centre, no
    distortion, square pixels [Zhang 2000]); enough to say how far away the board should be."""
    obj = spec.corner_points_m()
    use = [(ids, pts) for ids, pts in views[-12:] if ids.size >= 6]
    if len(use) < 3:
        return None
    w, h = image_size
    K = np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1.0]])
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO
             | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3)
    try:
        _, K, _, _, _ = cv2.calibrateCamera([obj[ids].astype(np.float32) for ids, _ in use],
                                            [pts.astype(np.float32) for _, pts in use],
                                            (w, h), K, np.zeros(5), flags=flags)
    except cv2.error:
        return None
    f = float(K[0, 0])
    return f if np.isfinite(f) and 0.05 * w < f < 50 * w else None


def whole_board_distance_m(focal_px: float, spec: TargetSpec, image_size: tuple[int, int]
                           ) -> tuple[float, float]:
    """Distances at which the board fills 80 % and 40 % of the image's tighter dimension: near
    enough to be seen well, far enough to be seen whole (pinhole: size_px = f * size_m / Z)."""
    bw, bh = spec.size_m
    z_whole = focal_px * max(bw / image_size[0], bh / image_size[1])
    return z_whole / 0.8, z_whole / 0.4


# ------------------------------------------------------------------ status
@dataclass
class _CameraLive:
    size: tuple[int, int] | None = None
    views: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=8))
    corners_seen: int = 0
    cut: deque = field(default_factory=lambda: deque(maxlen=3))  # board cut by the frame, per look
    focal_px: float | None = None
    views_since_focal: int = 0


_NO_COVERAGE = {"grid": np.zeros(COVERAGE_GRID, int).tolist(), "corners_covered": False,
                "cells_covered": 0.0}


class LiveStatus:
    """What the page and the terminal show, updated by the capture loop (thread-safe)."""

    def __init__(self, capture: Path, spec: TargetSpec, goals: CaptureGoals) -> None:
        self.capture, self.spec, self.goals = capture, spec, goals
        self.lock = threading.Lock()
        self.cams = {c: _CameraLive() for c in CAMERAS}
        self.stems: dict[str, set[str]] = {c: set() for c in CAMERAS}
        self.frames_read = self.frames_looked_at = 0
        self.resumed_views = {c: 0 for c in CAMERAS}
        self.started = time.monotonic()
        self.rate_window: deque = deque(maxlen=20)
        self.latency_ms: deque = deque(maxlen=20)
        self.previews: dict[str, tuple[int, bytes]] = {}
        self.preview_seq = 0
        self.running = True
        self.phase = "starting"  # "resuming" (detecting the views already there), "capturing", "ended"
        self.ended = ""
        self.calibration: dict[str, Any] = {"state": "idle"}
        self.selector: BoardSelector | None = None
        self.skipped: dict[str, int] = {c: 0 for c in CAMERAS}

    def data(self) -> dict[str, Any]:
        with self.lock:
            return self._data()

    def _data(self) -> dict[str, Any]:
        sel = self.selector
        cams = {}
        for c, st in self.cams.items():
            cov = _NO_COVERAGE if sel is None else sel.coverage(c, st.size or (1, 1), COVERAGE_GRID)
            dist = (whole_board_distance_m(st.focal_px, self.spec, st.size)
                    if st.focal_px and st.size else None)
            bars = sel.progress(c) if sel else dict.fromkeys(PARAM_NAMES, 0.0)
            cams[c] = {"views": st.views, "image_size": list(st.size) if st.size else None,
                       "coverage": cov, "bars": bars,
                       "recent": list(st.recent), "last": st.recent[-1] if st.recent else "",
                       "corners_seen": st.corners_seen, "cut_by_frame": sum(st.cut) >= 2,
                       "focal_px": st.focal_px, "distance_m": list(dist) if dist else None,
                       "reasons": dict(sel.reasons[c]) if sel else {},
                       "resumed_views": self.resumed_views[c], "unreadable_frames": self.skipped[c]}
        t = self.rate_window
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0
        out = {"capture": str(self.capture), "running": self.running, "phase": self.phase,
               "ended": self.ended,
               "elapsed_s": round(time.monotonic() - self.started, 3), "frames_read": self.frames_read,
               "frames_looked_at": self.frames_looked_at, "pairs_per_s": round(rate, 2),
               "latency_ms": round(float(np.median(self.latency_ms)), 1) if self.latency_ms else None,
               "views": {c: self.cams[c].views for c in CAMERAS},
               "shared_instants": len(self.stems["narrow"] & self.stems["wide"]),
               "cameras": cams, "preview_seq": self.preview_seq,
               "goals": {"views": self.goals.views, "shared": self.goals.shared, "bars": self.goals.bars},
               "calibration": dict(self.calibration)}
        out["hint"] = next_hint(out)
        return out

    def preview(self, cam: str) -> bytes | None:
        with self.lock:
            p = self.previews.get(cam)
        return p[1] if p else None


def draw_preview(grey: np.ndarray | None, ids: np.ndarray, points: np.ndarray, width: int, quality: int,
                 kept: bool) -> bytes:
    """A small JPEG of the frame with the detected corners drawn (orange), framed in green when
    the camera's last verdict kept a view (the verdict on a pair comes with the next look)."""
    if grey is None:
        grey = np.zeros((360, 640), np.uint8)
    scale = width / grey.shape[1]
    small = cv2.resize(grey, (width, max(1, round(grey.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    for x, y in points * scale:
        cv2.circle(img, (round(float(x)), round(float(y))), 3, (0, 160, 255), -1, cv2.LINE_AA)
    if kept:
        cv2.rectangle(img, (2, 2), (img.shape[1] - 3, img.shape[0] - 3), (60, 200, 60), 5)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise CaptureError("could not encode a preview image")
    return buf.tobytes()


# ------------------------------------------------------------------ the capture
@dataclass(frozen=True)
class CaptureResult:
    """What a capture run did: why it stopped, and the selection's report (plain data)."""

    capture: Path
    stop_reason: str
    report: dict[str, Any]
    error: str = ""


def prepare_capture(out: Path, rig: Path | None) -> RigConfig:
    """The rig of CAPTURE ``out``: ``rig`` written there (a different rig.yaml already there is
    refused: its views were taken with another target), or ``out/rig.yaml`` as it is."""
    existing = out / RIG_FILE
    if rig is None:
        if not existing.is_file():
            raise CaptureError("no rig.yaml: give --rig (the rig's name and target)", existing)
        return load_rig(existing)
    cfg = load_rig(rig)
    if existing.is_file():
        if load_rig(existing) != cfg:
            raise OutputExistsError("a different rig.yaml is already there (its views were taken "
                                    "for another rig or target): give a new CAPTURE", existing)
        return cfg
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(existing, rig_to_text(cfg))
    return cfg


def _existing_boards(out: Path) -> dict[str, dict[str, Path]]:
    """The board images already in the capture, by camera and stem (the layout's own scan)."""
    return {c: scan_images(out / "boards" / c) if (out / "boards" / c).is_dir() else {} for c in CAMERAS}


def run_capture(narrow: FrameSource, wide: FrameSource, out: Path, rig: RigConfig,
                opt: CaptureOptions | None = None, status: LiveStatus | None = None,
                stop: threading.Event | None = None, cache_dir: Path | None = None,
                on_update: Callable[[LiveStatus], None] | None = None) -> CaptureResult:
    """Capture board views into ``out`` until a source ends, a bound is reached or ``stop`` is
    set; a KeyboardInterrupt ends it the same way (the views kept stay, the report is written).

    A source that fails mid-run stops the capture with its one-line message in ``error``.
    """
    opt = opt or CaptureOptions()
    stop = stop or threading.Event()
    status = status or LiveStatus(out, rig.target, opt.goals)
    spec = rig.target
    with lock_outputs([out / "boards", out / REPORT_FILE]):
        existing = _existing_boards(out)
        runs = [int(m.group(1)) for c in CAMERAS for s in existing[c] if (m := _RUN.match(s))]
        prefix = f"r{max(runs, default=0) + 1:02d}-"

        def write(cam: str, frame: int, image: np.ndarray) -> None:
            ok, buf = cv2.imencode(".png", image)
            if not ok:
                raise CaptureError(f"could not encode frame {frame}", out / "boards" / cam)
            folder = out / "boards" / cam
            folder.mkdir(parents=True, exist_ok=True)
            stem = f"{prefix}{frame:06d}"
            atomic_write_bytes(folder / f"{stem}.png", buf.tobytes())
            status.cams[cam].views += 1
            status.stems[cam].add(stem)

        selector = BoardSelector(spec, write, opt.selection)
        # a resumed capture: its views count for novelty, coverage, the bars and the shared count
        status.phase = "resuming"
        for c in CAMERAS:
            for stem, path in existing[c].items():
                det, _ = detect_file(path, spec, cache_dir, refine=False)
                status.cams[c].size = status.cams[c].size or (det.image_size if det.image_size[0] else None)
                if det.image_size[0]:
                    selector.seed(c, det.ids, det.image_points, det.image_size)
                status.cams[c].views += 1
                status.stems[c].add(stem)
            status.resumed_views[c] = len(existing[c])
        with status.lock:
            status.selector = selector
            status.phase = "capturing"
        pairs, close = source_pairs(narrow, wide, opt.pairing)
        pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dualcam-detect")
        total = len(spec.corner_points_m())
        reason, error = "", ""
        pace = 0.0 if narrow.live or opt.replay_speed == 0 else 1.0 / (narrow.fps * opt.replay_speed)
        t_first = time.monotonic()
        try:
            for k, (i, a, b) in enumerate(pairs):
                if pace and (wait := t_first + k * pace - time.monotonic()) > 0:
                    stop.wait(wait)  # a recording replayed at its own pace; never faster
                t_read = time.monotonic()
                status.frames_read += 1
                if stop.is_set():
                    reason = "stopped from the page"
                    break
                if opt.max_seconds is not None and t_read - status.started >= opt.max_seconds:
                    reason = f"--max-seconds {opt.max_seconds:g} reached"
                    break
                if i % opt.selection.stride and not (narrow.live or wide.live):
                    continue
                imgs = {"narrow": a, "wide": b}
                dets = detect_pair(imgs, spec, pool)
                with status.lock:
                    status.frames_looked_at += 1
                    decided = selector.feed(i, imgs, dets)
                    _after_decision(status, selector, decided, opt, rig)
                    for c, img in imgs.items():
                        st = status.cams[c]
                        if img is not None:
                            st.size = (img.shape[1], img.shape[0])
                        else:
                            status.skipped[c] += 1
                        ids, pts = dets[c]
                        st.corners_seen = int(ids.size)
                        # two of the last three looks: one odd frame does not turn the hint
                        st.cut.append(bool(0 < ids.size < 0.8 * total and _at_border(pts, st.size)))
                # the preview shows the newest pair (its verdict follows with the next look)
                kept = {c: bool(decided) and decided[1][c].startswith("kept") for c in CAMERAS}
                previews = {c: draw_preview(imgs[c], *dets[c], opt.preview_width, opt.jpeg_quality, kept[c])
                            for c in CAMERAS}
                now = time.monotonic()
                with status.lock:
                    status.preview_seq += 1
                    for c in CAMERAS:
                        status.previews[c] = (status.preview_seq, previews[c])
                    status.rate_window.append(now)
                    status.latency_ms.append(1000.0 * (now - t_read))
                if on_update is not None:
                    on_update(status)
                if opt.max_views is not None and all(status.cams[c].views >= opt.max_views for c in CAMERAS):
                    reason = f"--max-views {opt.max_views} reached in both cameras"
                    break
            else:
                reason = "a source ended"
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
        except CaptureError as exc:
            reason, error = "a source failed", str(exc)
        finally:
            close()
            with status.lock:
                # the last pair looked at cannot be judged still without a next one; a stop
                # decides it as the end of a recording does (motion unknown)
                _after_decision(status, selector, selector.finish(), opt, rig)
                status.running = False
                status.phase = "ended"
                status.ended = reason + (f": {error}" if error else "")
            pool.shutdown(wait=True)
        report = _report(status, selector, reason, error)
        _write_report(out, report)
    if on_update is not None:
        on_update(status)
    return CaptureResult(out, reason, report, error)


def _at_border(pts: np.ndarray, size: tuple[int, int] | None, margin: float = 0.03) -> bool:
    if size is None or pts.size == 0:
        return False
    w, h = size
    m = margin * min(w, h)
    return bool(np.any((pts[:, 0] < m) | (pts[:, 1] < m) | (pts[:, 0] > w - 1 - m) | (pts[:, 1] > h - 1 - m)))


def _after_decision(status: LiveStatus, selector: BoardSelector,
                    decided: tuple[int, dict[str, str]] | None, opt: CaptureOptions, rig: RigConfig) -> None:
    if decided is None:
        return
    _, labels = decided
    for c, label in labels.items():
        st = status.cams[c]
        st.recent.append(label)
        # the narrow focal estimate (for the distances in the hints) follows the kept views; a
        # pinhole says nothing useful of the wide lens, whose hints stay relative
        if c == "narrow" and label.startswith("kept") and st.size is not None \
                and st.views - st.views_since_focal >= 3:
            st.focal_px = focal_estimate_px(selector.views(c), rig.target, st.size) or st.focal_px
            st.views_since_focal = st.views


def _report(status: LiveStatus, selector: BoardSelector, reason: str, error: str) -> dict[str, Any]:
    data = status.data()
    return {"kind": "capture", "stop_reason": reason, "error": error,
            "frames_read": data["frames_read"], "frames_processed": data["frames_looked_at"],
            "views": data["views"], "shared_instants": data["shared_instants"],
            "resumed_views": {c: status.resumed_views[c] for c in CAMERAS},
            "kept": {c: list(selector.kept[c]) for c in CAMERAS},
            "reasons": selector.reasons,
            "coverage": {c: data["cameras"][c]["coverage"] for c in CAMERAS},
            "bars": {c: data["cameras"][c]["bars"] for c in CAMERAS},
            "hint": data["hint"],
            "frames": [{"frame": f, "narrow": n, "wide": w} for f, n, w in selector.log]}


def _write_report(out: Path, report: dict[str, Any]) -> None:
    path = out / REPORT_FILE
    runs = []
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
            runs = old.get("runs", []) if isinstance(old, dict) else []
        except (OSError, ValueError):
            runs = []
    runs.append({k: report[k] for k in ("stop_reason", "error", "frames_read", "frames_processed",
                                        "views", "shared_instants")})
    atomic_write_text(path, json.dumps({**report, "runs": runs}, indent=1))


# ------------------------------------------------------------------ the page's calibrate action
def calibrate_capture(status: LiveStatus, outputs: Path, cache_dir: Path | None,
                      say: Callable[[str], None] | None = None) -> None:
    """Run ``calibrate`` on the capture so far into ``outputs/<rig>/<UTC time>`` (with
    ``latest``), recording its state, verdict and report in ``status.calibration``."""
    from .calibrate import run_calibration, write_run

    say = say or (lambda _m: None)

    def state(**kw: Any) -> None:
        with status.lock:
            status.calibration = {**status.calibration, **kw}

    state(state="running", message="loading the capture", verdict=None, report=None, folder=None)
    try:
        cap = load_capture(status.capture, require_scene=True)
        created, stamp = utc_stamp()
        folder, locks = lock_new_folder(outputs / cap.rig.name, stamp)
        with locks:
            check_link(folder.parent / "latest")  # before the work: latest must be ours
            def progress(stage: str, msg: str, _frac: float) -> None:
                state(message=f"{stage}: {msg}")

            run = run_calibration(cap, cache_dir, created, progress)
            state(message="writing the report")
            written = write_run(run, folder, locks, latest=True, cache_dir=cache_dir)
        state(state="done", verdict=written.verdict, folder=str(folder), report="/calibration/report.html",
              message=f"verdict {written.verdict.upper()}: {folder / 'report.html'}")
        say(f"calibrate: verdict {written.verdict.upper()} (report: {folder / 'report.html'})")
    except DualcamError as exc:
        state(state="failed", message=str(exc))
        say(f"calibrate failed: {exc}")
