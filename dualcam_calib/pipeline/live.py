"""Live capture: keep board views from two sources as ``extract`` would, and say what is missing.

:func:`run_capture` reads pairs from two :class:`~..io.video.FrameSource` s, detects the target
in both (side by side), and hands every ``stride``-th pair to the one board selector
``extract`` uses (:class:`~..calib.selection.BoardSelector`): kept images are written into
``CAPTURE/boards/<camera>/`` as they are kept, each file atomically, so the capture is valid at
any moment (Ctrl-C included). A capture already holding board views is resumed: its views are
detected once and seeded into the selector, so novelty and coverage count them; what a killed
write left there is removed first. :func:`undo_last_view` moves the newest kept view aside into
``CAPTURE/undone/`` (never deletes it).

What the person holding the board sees is :class:`LiveStatus` (plain data, served as JSON to
the page of :mod:`..report.live_page`), with one hint at a time from the newest look of each
camera (:mod:`.hints`) and a preview per camera with the guidance drawn on it
(:mod:`..report.live_preview`). Times are the sources' own: a recording's frame times (so a
replay at any speed gets the hints it would get live), a camera's clock.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..calib.analysis import COVERAGE_GRID
from ..calib.detect import detect_file
from ..calib.intrinsics import IntrinsicsOptions
from ..calib.selection import PARAM_NAMES, BoardSelection, BoardSelector, detect_pair
from ..errors import CaptureError, OutputError, OutputExistsError
from ..io.capture import CAMERAS, RIG_FILE, RigConfig, load_rig, rig_to_text, scan_images
from ..io.fileio import atomic_write_bytes, atomic_write_text, lock_outputs, remove_stale_temporaries_in
from ..io.targets import TargetSpec
from ..io.video import FrameSource, Pairing, source_pairs
from ..report.live_preview import PreviewGuide, PreviewPainter
from .hints import HintEngine, HintTiming, Look, empty_corners, look_at, next_hint, progress_needs

REPORT_FILE = "capture.json"
UNDONE = "undone"  # CAPTURE/undone/boards/<camera>/: views dropped from the page, kept aside
_RUN = re.compile(r"^r(\d+)-")
KEPT_FLASH_S = 1.5  # how long a preview shows "kept" (wall clock: what the eye needs)


@dataclass(frozen=True)
class CaptureGoals:
    """When a capture is enough (guidance only: ``calibrate`` decides what it accepts)."""

    views: int = 20  # per camera; the split-half check wants 2 x 4 at the very least
    shared: int = 10  # instants both cameras kept (the rig's extrinsics; 3 is the minimum)
    bars: float = 1.0  # every ROS-style bar full


@dataclass(frozen=True)
class CaptureOptions:
    """How a live capture runs; ``max_views``: stop once both cameras hold that many views;
    ``mirror``: previews and directions as the holder, facing the cameras, sees them."""

    pairing: Pairing = field(default_factory=Pairing)
    selection: BoardSelection = field(default_factory=BoardSelection)
    goals: CaptureGoals = field(default_factory=CaptureGoals)
    timing: HintTiming = field(default_factory=HintTiming)
    max_seconds: float | None = None
    max_views: int | None = None
    replay_speed: float = 0.0  # recordings: 1 = their own frame rate, 0 = as fast as they go
    preview_width: int = 640
    jpeg_quality: int = 70
    mirror: bool = False

    def __post_init__(self) -> None:
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise CaptureError(f"--max-seconds must be positive, not {self.max_seconds:g}")
        if self.max_views is not None and self.max_views < 1:
            raise CaptureError(f"--max-views must be >= 1, not {self.max_views}")
        if not (np.isfinite(self.replay_speed) and self.replay_speed >= 0):
            raise CaptureError(f"--speed must be >= 0, not {self.replay_speed:g}")
        if not 64 <= self.preview_width <= 4096 or not 10 <= self.jpeg_quality <= 100:
            raise CaptureError("preview width must be 64-4096 px and JPEG quality 10-100")


class Stop:
    """A stop request and its reason (the first one given wins)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str = "stopped from the page") -> None:
        if not self._event.is_set():
            self.reason = reason
            self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


# ------------------------------------------------------------------ distances for the hints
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
    look: Look | None = None
    focal_px: float | None = None
    views_since_focal: int = 0
    kept_at: float = -1e9  # wall clock of the newest keep (the preview's flash)
    last_verdict: str = ""


_NO_COVERAGE = {"grid": np.zeros(COVERAGE_GRID, int).tolist(), "corners_covered": False,
                "cells_covered": 0.0}


class LiveStatus:
    """What the page and the terminal show, updated by the capture loop (thread-safe)."""

    def __init__(self, capture: Path, spec: TargetSpec, goals: CaptureGoals,
                 timing: HintTiming | None = None, mirror: bool = False, scene_pairs: int = 0) -> None:
        self.capture, self.spec, self.goals, self.mirror = capture, spec, goals, mirror
        self.scene_pairs = scene_pairs
        self.lock = threading.Lock()
        self.cams = {c: _CameraLive() for c in CAMERAS}
        self.stems: dict[str, set[str]] = {c: set() for c in CAMERAS}
        self.frames_read = self.frames_looked_at = 0
        self.resumed_views = {c: 0 for c in CAMERAS}
        self.started = time.monotonic()
        self.source_time_s = 0.0
        self.realtime_x: float | None = None  # a recording's time over the wall clock's, so far
        self.rate_window: deque = deque(maxlen=20)
        self.latency_ms: deque = deque(maxlen=20)
        self.previews: dict[str, tuple[int, bytes]] = {}
        self.preview_seq = 0
        self.running = True
        self.phase = "starting"  # "resuming" (detecting the views already there), "capturing", "ended"
        self.ended = ""
        self.end: dict[str, Any] = {}  # how it ended: reason, the camera concerned, the error
        self.calibration: dict[str, Any] = {"state": "idle"}
        self.selector: BoardSelector | None = None
        self.run_prefix = ""
        self.skipped: dict[str, int] = {c: 0 for c in CAMERAS}
        self.undone: list[dict[str, Any]] = []
        self.engine = HintEngine(timing, mirror)
        self.hint: dict[str, Any] | None = None
        self.painters = {c: PreviewPainter() for c in CAMERAS}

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
                       "coverage": cov, "bars": bars, "look": st.look.data() if st.look else None,
                       "last_verdict": st.last_verdict, "focal_px": st.focal_px,
                       "distance_m": list(dist) if dist else None,
                       "reasons": dict(sel.reasons[c]) if sel else {},
                       "resumed_views": self.resumed_views[c], "unreadable_frames": self.skipped[c],
                       "kept_s_ago": round(time.monotonic() - st.kept_at, 2)}
        t = self.rate_window
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0
        out = {"capture": str(self.capture), "running": self.running, "phase": self.phase,
               "ended": self.ended, "end": dict(self.end), "mirror": self.mirror,
               "elapsed_s": round(time.monotonic() - self.started, 3), "source_time_s": self.source_time_s,
               "realtime_x": self.realtime_x,
               "frames_read": self.frames_read,
               "frames_looked_at": self.frames_looked_at, "pairs_per_s": round(rate, 2),
               "latency_ms": round(float(np.median(self.latency_ms)), 1) if self.latency_ms else None,
               "views": {c: self.cams[c].views for c in CAMERAS},
               "shared_instants": len(self.stems["narrow"] & self.stems["wide"]),
               "cameras": cams, "preview_seq": self.preview_seq,
               "goals": {"views": self.goals.views, "shared": self.goals.shared, "bars": self.goals.bars},
               "calibration": dict(self.calibration), "undone": len(self.undone),
               "situation": self.engine.situation()}
        out["still_needed"] = progress_needs(out, self.mirror)
        out["calibrate_needs"] = calibrate_needs(out, self.scene_pairs)
        # while running, the steady hint of the newest look; once ended, what is still needed
        out["hint"] = (self.hint if self.running and self.hint is not None
                       else next_hint({**out, "situation": {"kind": "progress"}}, self.mirror))
        return out

    def preview(self, cam: str) -> bytes | None:
        with self.lock:
            p = self.previews.get(cam)
        return p[1] if p else None


def calibrate_needs(status: dict[str, Any], scene_pairs: int) -> dict[str, Any]:
    """What ``calibrate`` needs of the capture so far, said before the click: the views per
    camera (4, the solver's minimum), and the scene pairs or, without them (boards only: the
    homography from the extrinsics), 3 instants both cameras share."""
    least = IntrinsicsOptions().min_views
    views, shared = status["views"], status["shared_instants"]
    missing = [f"{least - views[c]} more {c} view{'s' if least - views[c] > 1 else ''}"
               for c in CAMERAS if views[c] < least]
    mode = f"{scene_pairs} scene pair{'s' if scene_pairs != 1 else ''}" if scene_pairs else "boards only"
    if not scene_pairs and shared < 3:  # boards only: the homography comes from the extrinsics
        missing.append(f"{3 - shared} more shared instant{'s' if 3 - shared > 1 else ''} (boards only)")
    have = f"{views['narrow']} narrow + {views['wide']} wide views, {shared} shared instants, {mode}"
    return {"ready": not missing, "mode": mode, "missing": missing, "have": have,
            "text": f"ready: {have}" if not missing else "needs " + ", ".join(missing)}


# ------------------------------------------------------------------ the capture folder
def check_rig(out: Path, rig: Path | None) -> RigConfig:
    """The rig of CAPTURE ``out``: ``rig`` (a different rig.yaml already there is refused: its
    views were taken with another target), or ``out/rig.yaml`` as it is. Writes nothing
    (:func:`write_rig` does, once the sources and the page are up)."""
    existing = out / RIG_FILE
    if rig is None:
        if not existing.is_file():
            raise CaptureError("no rig.yaml: give --rig (the rig's name and target)", existing)
        return load_rig(existing)
    cfg = load_rig(rig)
    if existing.is_file() and load_rig(existing) != cfg:
        raise OutputExistsError("a different rig.yaml is already there (its views were taken "
                                "for another rig or target): give a new CAPTURE", existing)
    return cfg


def write_rig(out: Path, cfg: RigConfig) -> None:
    """``out/rig.yaml`` from ``cfg`` unless it is there already (:func:`check_rig` compared it)."""
    if not (out / RIG_FILE).is_file():
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / RIG_FILE, rig_to_text(cfg))


def _existing_boards(out: Path) -> dict[str, dict[str, Path]]:
    """The board images already in the capture, by camera and stem (the layout's own scan);
    what a killed write left beside them is removed (the capture's lock is held)."""
    found = {}
    for c in CAMERAS:
        folder = out / "boards" / c
        if folder.is_dir():
            remove_stale_temporaries_in(folder)
        found[c] = scan_images(folder) if folder.is_dir() else {}
    return found


def _camera_of(exc: CaptureError, narrow: FrameSource, wide: FrameSource) -> str:
    """Which camera a source's error is about ("" when it names neither)."""
    where = str(exc.path) if exc.path is not None else ""
    for c, src in (("narrow", narrow), ("wide", wide)):
        if where and where in (src.spec, str(src.path), str(src.device)):
            return c
    return ""


# ------------------------------------------------------------------ the capture
@dataclass(frozen=True)
class CaptureResult:
    """What a capture run did: why it stopped, and the selection's report (plain data)."""

    capture: Path
    stop_reason: str
    report: dict[str, Any]
    error: str = ""


Pairs = tuple[Iterator[tuple[int, Any, Any]], Callable[[], None]]


def run_capture(narrow: FrameSource, wide: FrameSource, out: Path, rig: RigConfig,
                opt: CaptureOptions | None = None, status: LiveStatus | None = None,
                stop: Stop | None = None, cache_dir: Path | None = None,
                on_update: Callable[[LiveStatus], None] | None = None,
                pairs: Pairs | None = None) -> CaptureResult:
    """Capture board views into ``out`` until a source ends, a bound is reached or ``stop`` is
    set; a KeyboardInterrupt ends it the same way (the views kept stay, the report is written).

    ``pairs``: the sources already opened (:func:`~..io.video.source_pairs`), else opened here.
    A source that fails mid-run stops the capture with its one-line message in ``error``.
    """
    opt = opt or CaptureOptions()
    stop = stop or Stop()
    status = status or LiveStatus(out, rig.target, opt.goals, opt.timing, opt.mirror)
    with lock_outputs([out / "boards", out / REPORT_FILE, out / UNDONE]):
        existing = _existing_boards(out)
        prefix = _run_prefix(out, existing)
        selector = BoardSelector(rig.target, _writer(out, prefix, status), opt.selection)
        _resume(status, selector, existing, rig.target, cache_dir)
        with status.lock:
            status.selector, status.run_prefix = selector, prefix
            status.phase = "capturing"
        source_iter, close = pairs if pairs is not None else source_pairs(narrow, wide, opt.pairing)
        pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dualcam-detect")
        reason, error, failed = "", "", ""
        live = narrow.live or wide.live
        pace = 0.0 if live or opt.replay_speed == 0 else 1.0 / (narrow.fps * opt.replay_speed)
        t_first = time.monotonic()
        previous: tuple[int, Detections] | None = None
        try:
            for k, (i, a, b) in enumerate(source_iter):
                if pace and (wait := t_first + k * pace - time.monotonic()) > 0:
                    stop.wait(wait)  # a recording replayed at its own pace; never faster
                t_read = time.monotonic()
                status.frames_read += 1
                if stop.is_set():
                    reason = stop.reason
                    break
                if opt.max_seconds is not None and t_read - status.started >= opt.max_seconds:
                    reason = f"--max-seconds {opt.max_seconds:g} reached"
                    break
                if i % opt.selection.stride and not live:
                    continue
                t_src = (t_read - t_first) if live else i / narrow.fps
                previous = _look(status, selector, rig, opt, pool, i, {"narrow": a, "wide": b}, previous,
                                 t_src, t_read, None if live else t_read - t_first)
                if on_update is not None:
                    on_update(status)
                if opt.max_views is not None and all(status.cams[c].views >= opt.max_views for c in CAMERAS):
                    reason = f"--max-views {opt.max_views} reached in both cameras"
                    break
            else:
                reason, failed = "a source ended", "both"
        except KeyboardInterrupt:
            reason = "interrupted (Ctrl-C)"
        except CaptureError as exc:
            reason, error = "a source failed", str(exc)
            failed = _camera_of(exc, narrow, wide) or "both"
        finally:
            close()
            with status.lock:
                # the last pair looked at cannot be judged still without a next one; a stop
                # decides it as the end of a recording does (motion unknown)
                _after_decision(status, selector, selector.finish(), rig)
                status.running = False
                status.phase = "ended"
                status.ended = reason + (f": {error}" if error else "")
                status.end = {"reason": reason, "camera": failed, "error": error,
                              "sources": {c: s.name for c, s in (("narrow", narrow), ("wide", wide))}}
            pool.shutdown(wait=True)
        report = _report(status, selector, reason, error)
        _write_report(out, report)
    if on_update is not None:
        on_update(status)
    return CaptureResult(out, reason, report, error)


Detections = dict[str, tuple[np.ndarray, np.ndarray]]


def _run_prefix(out: Path, existing: dict[str, dict[str, Path]]) -> str:
    """``r<run>-``: one more than any run whose views are in the capture or were undone."""
    folders = [out / UNDONE / "boards" / c for c in CAMERAS]
    undone = [scan_images(f) for f in folders if f.is_dir()]
    runs = [int(m.group(1)) for stems in (*existing.values(), *undone) for s in stems
            if (m := _RUN.match(s))]
    return f"r{max(runs, default=0) + 1:02d}-"


def _writer(out: Path, prefix: str, status: LiveStatus) -> Callable[[str, int, np.ndarray], None]:
    """The selector's writer: each kept image into ``boards/<camera>/``, atomically, counted."""
    def write(cam: str, frame: int, image: np.ndarray) -> None:
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise CaptureError(f"could not encode frame {frame}", out / "boards" / cam)
        folder = out / "boards" / cam
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"{prefix}{frame:06d}"
        atomic_write_bytes(folder / f"{stem}.png", buf.tobytes())
        st = status.cams[cam]
        st.views += 1
        st.kept_at = time.monotonic()
        status.stems[cam].add(stem)

    return write


def _resume(status: LiveStatus, selector: BoardSelector, existing: dict[str, dict[str, Path]],
            spec: TargetSpec, cache_dir: Path | None) -> None:
    """The capture's views already there: they count for novelty, coverage, the bars and the
    shared instants."""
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
        status.painters[c].set_views([pts for _, pts in selector.views(c)])


def _look(status: LiveStatus, selector: BoardSelector, rig: RigConfig, opt: CaptureOptions, pool: Any,
          i: int, imgs: dict[str, np.ndarray | None], previous: tuple[int, Detections] | None,
          t_src: float, t_read: float, replayed_s: float | None) -> tuple[int, Detections]:
    """One look at pair ``i``: detect, judge it (:func:`.hints.look_at`), feed the selector,
    the hint, the previews. ``replayed_s``: wall time since a recording began (None: live)."""
    spec = rig.target
    dets = detect_pair(imgs, spec, pool)
    before = {c: None if previous is None else (previous[1][c], i - previous[0]) for c in CAMERAS}
    looks = {c: look_at(t_src, dets[c], imgs[c], before[c], spec, opt.selection) for c in CAMERAS}
    with status.lock:
        status.frames_looked_at += 1
        status.source_time_s = round(t_src, 3)
        if replayed_s is not None and replayed_s > 1.0:
            status.realtime_x = round(t_src / replayed_s, 3)
        _after_decision(status, selector, selector.feed(i, imgs, dets), rig)
        for c, img in imgs.items():
            st = status.cams[c]
            if img is not None:
                st.size = (img.shape[1], img.shape[0])
            else:
                status.skipped[c] += 1
            st.look = looks[c]
        status.engine.look(looks)
        status.hint = status.engine.hint(status._data())
        guides = _guides(status, opt)
    previews = {c: status.painters[c].draw(imgs[c], dets[c][1], guides[c]) for c in CAMERAS}
    now = time.monotonic()
    with status.lock:
        status.preview_seq += 1
        for c in CAMERAS:
            status.previews[c] = (status.preview_seq, previews[c])
        status.rate_window.append(now)
        status.latency_ms.append(1000.0 * (now - t_read))
    return i, dets


def _guides(status: LiveStatus, opt: CaptureOptions) -> dict[str, PreviewGuide]:
    """What each preview draws beside the frame (the status's lock is held)."""
    out = {}
    bw, bh = status.spec.size_m
    now = time.monotonic()
    for c, st in status.cams.items():
        grid = (status.selector.coverage(c, st.size or (1, 1), COVERAGE_GRID)["grid"]
                if status.selector is not None and st.views >= 3 else None)
        band = (whole_board_distance_m(st.focal_px, status.spec, st.size)
                if c == "narrow" and st.focal_px and st.size else None)
        out[c] = PreviewGuide(tuple(empty_corners(grid)) if grid is not None else (), COVERAGE_GRID,
                              band, bw / bh, now - st.kept_at < KEPT_FLASH_S,
                              bool(st.look and st.look.usable), opt.mirror)
    return out


def _after_decision(status: LiveStatus, selector: BoardSelector,
                    decided: tuple[int, dict[str, str]] | None, rig: RigConfig) -> None:
    if decided is None:
        return
    _, labels = decided
    for c, label in labels.items():
        st = status.cams[c]
        st.last_verdict = label
        if label.startswith("kept"):
            status.painters[c].add_view(selector.views(c)[-1][1])
        # the narrow focal estimate (for the distances in the hints) follows the kept views; a
        # pinhole says nothing useful of the wide lens, whose hints stay relative
        if c == "narrow" and label.startswith("kept") and st.size is not None \
                and st.views - st.views_since_focal >= 3:
            st.focal_px = focal_estimate_px(selector.views(c), rig.target, st.size) or st.focal_px
            st.views_since_focal = st.views


def undo_last_view(status: LiveStatus) -> dict[str, Any]:
    """Move the newest view kept by this run (both cameras' images of that instant, if both
    kept it) aside into ``CAPTURE/undone/boards/<camera>/`` and forget it: novelty, coverage,
    the bars and the counts no longer include it. Refused (OutputError) once the capture ended."""
    with status.lock:
        sel = status.selector
        if sel is None or not status.running:
            raise OutputError("the capture is not running: nothing to undo", status.capture)
        done = sel.undo_last()
        if done is None:
            raise OutputError("no view kept in this run to undo", status.capture / "boards")
        frame, cams = done
        stem = f"{status.run_prefix}{frame:06d}"
        for c in cams:
            src = status.capture / "boards" / c / f"{stem}.png"
            dst = status.capture / UNDONE / "boards" / c / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            src.replace(dst)  # one rename: the view is in one of the two folders, never in none
            st = status.cams[c]
            st.views -= 1
            st.kept_at = -1e9
            status.stems[c].discard(stem)
            status.painters[c].set_views([pts for _, pts in sel.views(c)])
        entry = {"frame": frame, "stem": stem, "cameras": list(cams)}
        status.undone.append(entry)
    return {"undone": entry}


def _report(status: LiveStatus, selector: BoardSelector, reason: str, error: str) -> dict[str, Any]:
    data = status.data()
    return {"kind": "capture", "stop_reason": reason, "error": error,
            "frames_read": data["frames_read"], "frames_processed": data["frames_looked_at"],
            "views": data["views"], "shared_instants": data["shared_instants"],
            "resumed_views": {c: status.resumed_views[c] for c in CAMERAS},
            "kept": {c: list(selector.kept[c]) for c in CAMERAS},
            "undone": list(status.undone),
            "reasons": selector.reasons,
            "coverage": {c: data["cameras"][c]["coverage"] for c in CAMERAS},
            "bars": {c: data["cameras"][c]["bars"] for c in CAMERAS},
            "hint": data["hint"], "still_needed": data["still_needed"],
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
