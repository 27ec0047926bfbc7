"""Synchronised frame pairs of a rig's two recordings (reading and pairing only).

The two videos are read frame by frame (never held in memory) and paired by frame index
(``offset_frames``: wide frame ``i + offset`` goes with narrow frame ``i``) or by timestamp
(``offset_ms`` added to the narrow timestamps; nearest wide frame within half a frame period).
Both streams must have the same frame rate, and by index the same length once offset. Which
pairs to keep is decided in :mod:`dualcam_calib.calib.selection`.

``capture`` reads the same way from any :class:`FrameSource`: a video file, a folder of images
replayed in name order (timestamps ``k / fps``), or a camera device. Two devices are read in
lockstep (``grab`` both, then ``retrieve`` both, as OpenCV advises for cameras without a shared
trigger) by a thread that keeps only the newest pair, so a slow consumer drops pairs instead of
falling behind; their pairs are numbered as grabbed.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import CaptureError
from .capture import IMAGE_SUFFIXES
from .images import read_grey


@dataclass(frozen=True)
class VideoInfo:
    """What a video file says about itself."""

    path: Path
    fps: float
    frames: int
    width: int
    height: int


def probe_video(path: str | Path) -> VideoInfo:
    """Open a video and read its frame rate, frame count and size (CaptureError if unreadable)."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError("video not found", path)
    # FFmpeg would print its own complaint beside ours; a value the user set wins
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise CaptureError("cannot open as a video (unknown container or codec)", path)
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        n = round(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if not (np.isfinite(fps) and fps > 0) or n <= 0 or w <= 0 or h <= 0:
        raise CaptureError(f"video reports no usable frame rate / length / size "
                           f"({fps:g} fps, {n} frames, {w}x{h})", path)
    return VideoInfo(path, fps, n, w, h)


@dataclass(frozen=True)
class Pairing:
    """How frames of the two videos are paired."""

    by: str = "index"  # "index" or "timestamp"
    offset_frames: int = 0  # by index: wide frame i + offset_frames pairs narrow frame i
    offset_ms: float = 0.0  # by timestamp: wide time = narrow time + offset_ms
    fps_tolerance: float = 1e-3  # relative

    def __post_init__(self) -> None:
        if self.by not in ("index", "timestamp"):
            raise CaptureError(f"pairing must be 'index' or 'timestamp', not {self.by!r}")
        if not np.isfinite(self.offset_ms):
            raise CaptureError("offset_ms must be finite")


def _check_rates(narrow: tuple[str, float], wide: tuple[str, float], pairing: Pairing,
                 where: str | Path) -> None:
    """The two streams' (name, fps) agree within the pairing's tolerance."""
    (n_name, n_fps), (w_name, w_fps) = narrow, wide
    if abs(n_fps - w_fps) > pairing.fps_tolerance * max(n_fps, w_fps):
        raise CaptureError(f"frame rates differ: {n_name} is {n_fps:g} fps, {w_name} is {w_fps:g} fps "
                           "(re-encode one, or record both at one rate)", where)


def _check_lengths(narrow: tuple[str, int], wide: tuple[str, int], pairing: Pairing,
                   where: str | Path) -> int:
    """By index, the two streams' (name, frame count) agree once offset; returns the pair count."""
    (n_name, n_frames), (w_name, w_frames) = narrow, wide
    if pairing.by == "index":
        if w_frames - pairing.offset_frames != n_frames:
            raise CaptureError(
                f"lengths differ: {n_name} has {n_frames} frames, {w_name} {w_frames} (offset "
                f"{pairing.offset_frames}); trim the recordings or give --offset-frames / "
                "--pair-by timestamp", where)
        return n_frames
    return min(n_frames, w_frames)


def check_streams(narrow: VideoInfo, wide: VideoInfo, pairing: Pairing) -> int:
    """Two recordings (not one file twice), the same frame rate, and (by index) the same length
    once offset; returns the pair count."""
    with contextlib.suppress(OSError):
        if os.path.samefile(narrow.path, wide.path):
            raise CaptureError(f"is also the narrow video ({narrow.path}): give each camera's own "
                               "recording", wide.path)
    _check_rates((narrow.path.name, narrow.fps), (wide.path.name, wide.fps), pairing, wide.path)
    return _check_lengths((narrow.path.name, narrow.frames), (wide.path.name, wide.frames), pairing,
                          wide.path)


def _frames(path: Path) -> Iterator[tuple[int, float, np.ndarray]]:
    """(index, timestamp ms, grey frame), streamed."""
    cap = cv2.VideoCapture(str(path))
    try:
        k = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            t = float(cap.get(cv2.CAP_PROP_POS_MSEC))
            grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            yield k, t, grey
            k += 1
    finally:
        cap.release()


def paired_frames(narrow: VideoInfo, wide: VideoInfo, pairing: Pairing
                  ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(narrow frame index, narrow grey, wide grey) for every synchronised pair, streamed."""
    return pair_streams(_frames(narrow.path), _frames(wide.path), pairing, narrow.fps)


Frames = Iterator[tuple[int, float, "np.ndarray | None"]]  # (index, timestamp ms, grey or None)


def pair_streams(fn: Frames, fw: Frames, pairing: Pairing, fps: float) -> Iterator[tuple[int, Any, Any]]:
    """Pairs of two (index, timestamp ms, image) streams by ``pairing``; ``fps``: the narrow
    stream's rate (half a period is the timestamp tolerance)."""
    if pairing.by == "index":
        # a negative offset means the narrow recording started first
        skip_n, skip_w = max(-pairing.offset_frames, 0), max(pairing.offset_frames, 0)
        for _ in range(skip_w):
            next(fw, None)
        for (i, _, a), (_, _, b) in zip(fn, fw, strict=False):
            if i >= skip_n:
                yield i, a, b
        return
    half = 500.0 / fps
    w = next(fw, None)
    for i, t, a in fn:
        target = t + pairing.offset_ms
        while w is not None and w[1] < target - half:
            w = next(fw, None)
        if w is None:
            return
        if abs(w[1] - target) <= half:
            yield i, a, w[2]


# ------------------------------------------------------------------ board frames


# ------------------------------------------------------------------ live sources (capture)
@dataclass(frozen=True)
class FrameSource:
    """Where one camera's frames come from: ``kind`` is "video", "folder" or "device"."""

    spec: str  # as the user gave it
    kind: str
    path: Path | None = None  # video file or image folder
    device: int | str | None = None  # index or /dev/videoN
    fps: float = 30.0  # the video's own rate; for a folder, the replay rate
    files: tuple[Path, ...] = ()  # a folder's images, in name order
    frames: int = 0  # a recording's frame count (a folder's image count); 0 for a device

    @property
    def live(self) -> bool:
        return self.kind == "device"

    @property
    def name(self) -> str:
        return self.path.name if self.path is not None else str(self.device)


def open_source(spec: str | Path, fps: float = 30.0) -> FrameSource:
    """A camera device (an index such as ``0``, or ``/dev/video2``), a video file, or a folder of
    images; CaptureError naming it when it is none of these."""
    text = str(spec)
    if not (np.isfinite(fps) and fps > 0):
        raise CaptureError(f"frame rate must be positive, not {fps:g}", text)
    if text.isdigit():
        return FrameSource(text, "device", device=int(text), fps=fps)
    path = Path(text)
    if text.startswith("/dev/"):
        if not path.exists():
            raise CaptureError("no such camera device", path)
        return FrameSource(text, "device", device=text, fps=fps)
    if path.is_dir():
        files = tuple(sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")
                             and p.suffix.lower() in IMAGE_SUFFIXES))
        if not files:
            raise CaptureError("no images (.png, .jpg) to replay", path)
        return FrameSource(text, "folder", path=path, fps=fps, files=files, frames=len(files))
    if not path.exists():
        raise CaptureError("not a camera device, a video file or a folder of images", path)
    info = probe_video(path)
    return FrameSource(text, "video", path=path, fps=info.fps, frames=info.frames)


def source_frames(src: FrameSource) -> Frames:
    """(index, timestamp ms, grey) of a video or folder, streamed; a folder's unreadable image
    comes as None (the caller skips and counts it). Devices: :class:`LivePairs`."""
    if src.kind == "video":
        yield from _frames(src.path)
    elif src.kind == "folder":
        for k, p in enumerate(src.files):
            try:
                grey = read_grey(p)
            except CaptureError:
                grey = None
            yield k, 1000.0 * k / src.fps, grey
    else:
        raise CaptureError("a camera device is read through LivePairs", src.spec)


def _open_device(src: FrameSource) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(src.device)
    if not cap.isOpened():
        raise CaptureError("cannot open the camera device (in use, or no permission?)", src.spec)
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
    return cap


class LivePairs:
    """Two camera devices read in lockstep by a background thread; ``pairs()`` yields the newest
    pair each time (older ones are dropped: the consumer decides its own pace)."""

    def __init__(self, narrow: FrameSource, wide: FrameSource, offset_frames: int = 0) -> None:
        self._caps = (_open_device(narrow), _open_device(wide))
        self._srcs = (narrow, wide)
        self._skip = offset_frames
        self._cond = threading.Condition()
        self._pair: tuple[int, np.ndarray, np.ndarray] | None = None
        self._error: CaptureError | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dualcam-grab", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        n = 0
        try:
            for _ in range(abs(self._skip)):  # a recording started early on one side
                self._caps[0 if self._skip < 0 else 1].grab()
            while not self._stop.is_set():
                for cap, src in zip(self._caps, self._srcs, strict=True):
                    if not cap.grab():
                        raise CaptureError("the camera stopped delivering frames", src.spec)
                frames = []
                for cap, src in zip(self._caps, self._srcs, strict=True):
                    ok, frame = cap.retrieve()
                    if not ok or frame is None:
                        raise CaptureError("the camera delivered a frame that cannot be decoded",
                                           src.spec)
                    frames.append(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
                with self._cond:
                    self._pair = (n, frames[0], frames[1])
                    self._cond.notify_all()
                n += 1
        except CaptureError as exc:
            with self._cond:
                self._error = exc
                self._cond.notify_all()

    def pairs(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        last = -1
        while True:
            with self._cond:
                while (self._pair is None or self._pair[0] == last) and self._error is None:
                    self._cond.wait(timeout=1.0)
                if self._error is not None:
                    raise self._error
                pair = self._pair
            last = pair[0]
            yield pair

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for cap in self._caps:
            cap.release()


def check_sources(narrow: FrameSource, wide: FrameSource, pairing: Pairing) -> None:
    """Whether two sources can be paired, before anything is read: two devices (by index), or
    two recordings or folders with one frame rate and, by index, one length once offset (the
    check ``extract`` makes of its videos)."""
    if narrow.live or wide.live:
        if not (narrow.live and wide.live):
            raise CaptureError("give two camera devices, or two recordings: a live camera cannot be "
                               "paired with a recording", wide.spec if narrow.live else narrow.spec)
        if pairing.by != "index":
            raise CaptureError("camera devices are paired as grabbed (--pair-by index)", narrow.spec)
        return
    _check_rates((narrow.name, narrow.fps), (wide.name, wide.fps), pairing, wide.spec)
    _check_lengths((narrow.name, narrow.frames), (wide.name, wide.frames), pairing, wide.spec)


def source_pairs(narrow: FrameSource, wide: FrameSource, pairing: Pairing
                 ) -> tuple[Iterator[tuple[int, Any, Any]], Any]:
    """(pairs, close) of two sources (:func:`check_sources` first): files and folders paired
    as ``extract`` pairs videos (every pair, in order), devices in lockstep (the newest pair, by
    index and offset only)."""
    check_sources(narrow, wide, pairing)
    if narrow.live:
        lp = LivePairs(narrow, wide, pairing.offset_frames)
        return lp.pairs(), lp.close
    return pair_streams(source_frames(narrow), source_frames(wide), pairing, narrow.fps), lambda: None
