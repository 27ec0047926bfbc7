"""Synchronised frame pairs of a rig's two recordings (reading and pairing only).

The two videos are read frame by frame (never held in memory) and paired by frame index
(``offset_frames``: wide frame ``i + offset`` goes with narrow frame ``i``) or by timestamp
(``offset_ms`` added to the narrow timestamps; nearest wide frame within half a frame period).
Both streams must have the same frame rate, and by index the same length once offset. Which
pairs to keep is decided in :mod:`dualcam_calib.calib.selection`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CaptureError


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


def check_streams(narrow: VideoInfo, wide: VideoInfo, pairing: Pairing) -> int:
    """Same frame rate, and (by index) the same length once offset; returns the pair count."""
    if abs(narrow.fps - wide.fps) > pairing.fps_tolerance * max(narrow.fps, wide.fps):
        raise CaptureError(f"frame rates differ: {narrow.path.name} is {narrow.fps:g} fps, "
                           f"{wide.path.name} is {wide.fps:g} fps (re-encode one, or record both at "
                           "one rate)", wide.path)
    if pairing.by == "index":
        n_w = wide.frames - pairing.offset_frames
        if n_w != narrow.frames:
            raise CaptureError(
                f"lengths differ: {narrow.path.name} has {narrow.frames} frames, {wide.path.name} "
                f"{wide.frames} (offset {pairing.offset_frames}); trim the recordings or give "
                "--offset-frames / --pair-by timestamp", wide.path)
        return narrow.frames
    return min(narrow.frames, wide.frames)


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
    fn, fw = _frames(narrow.path), _frames(wide.path)
    if pairing.by == "index":
        # a negative offset means the narrow recording started first
        skip_n, skip_w = max(-pairing.offset_frames, 0), max(pairing.offset_frames, 0)
        for _ in range(skip_w):
            next(fw, None)
        for (i, _, a), (_, _, b) in zip(fn, fw, strict=False):
            if i >= skip_n:
                yield i, a, b
        return
    half = 500.0 / narrow.fps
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
