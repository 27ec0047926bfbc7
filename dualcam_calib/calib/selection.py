"""Which frames to keep from two recordings: board views and scene pairs.

Board frames are kept when the target is detected, sharp and still, and new
(:class:`BoardSelection`). Sharpness is the width of the board's own edges: at the midpoint of
each pair of neighbouring corners the intensity profile across the grid line is sampled and its
width measured as contrast / steepest slope (a Gaussian blur of sigma gives 2.5 sigma, a motion
blur of L px along the edge normal gives ~L). The blurrier of the board's two edge families
decides, so motion along either board axis is caught. Stillness is the corners' median motion
since the last processed frame. Novelty follows ROS's camera_calibration: a view is described by
position x, y, size and skew in [0, 1] and kept when its L1 distance to every kept view of that
camera exceeds ``novelty`` (ROS: 0.2); we add the board's tilt direction (which a skew angle misses).
Scene frames are kept for texture (SIFT keypoints in both images) and spread over the drive.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..errors import CaptureError
from ..io.capture import CAMERAS
from ..io.targets import CharucoSpec, TargetSpec
from ..io.video import Pairing, VideoInfo, check_streams, paired_frames
from .analysis import corners_covered, count_cells
from .detect import detect_in_image


@dataclass(frozen=True)
class BoardSelection:
    """Rules for keeping board frames (see the module docstring)."""

    stride: int = 3  # process every n-th pair (30 fps video: 10 Hz)
    min_corners: int = 12
    max_blur_px: float = 4.0  # edge width; sharp lenses give 1.5-3 px
    max_motion_px: float = 2.0  # median corner motion per frame
    novelty: float = 0.2  # L1 distance in (x, y, size, skew, tilt_x, tilt_y) to every kept view
    max_views: int = 100  # per camera

    def __post_init__(self) -> None:
        checks = [(self.stride >= 1, "stride must be >= 1"),
                  (self.min_corners >= 6, "min_corners must be >= 6"),
                  (self.max_blur_px > 0 and self.max_motion_px > 0, "limits must be positive"),
                  (0 <= self.novelty <= 5, "novelty must be in [0, 5]"),
                  (self.max_views >= 1, "max_views must be >= 1")]
        for ok, msg in checks:
            if not ok:
                raise CaptureError(f"board selection: {msg}")


def _grid_shape(spec: TargetSpec) -> tuple[int, int]:
    cols, rows = spec.inner_corners
    return int(cols), int(rows)


def edge_width_px(image: np.ndarray, ids: np.ndarray, points: np.ndarray, spec: TargetSpec
                  ) -> float:
    """Width of the board's edges (px): contrast / steepest slope across each grid line.

    Per edge family (segments along board x, along board y) the median over segments; the
    blurrier family is returned (NaN with fewer than 4 segments in a family).
    """
    cols, _ = _grid_shape(spec)
    where = {int(i): k for k, i in enumerate(ids)}
    widths = []
    for step in (1, cols):  # neighbour along board x, along board y
        a, b = [], []
        for i, k in where.items():
            j = i + step
            if (step == 1 and (i + 1) % cols == 0) or j not in where:
                continue
            a.append(k)
            b.append(where[j])
        if len(a) < 4:
            return float("nan")
        pa, pb = points[np.array(a)], points[np.array(b)]
        seg = pb - pa
        length = np.linalg.norm(seg, axis=1)
        u = seg / length[:, None]
        n = np.stack([-u[:, 1], u[:, 0]], axis=1)
        mid = 0.5 * (pa + pb)
        # stay within the white margin around a ChArUco marker (13 % of a square here)
        margin = 0.5 * (1 - spec.marker_size_m / spec.square_size_m) if isinstance(spec, CharucoSpec) \
            else 0.35
        half = np.minimum(0.9 * margin * length, 12.0)
        t = np.linspace(-1.0, 1.0, 33)  # along the normal, in units of half
        s = np.linspace(-0.15, 0.15, 5)  # a few parallel lines along the edge, averaged
        pts = (mid[:, None, None, :] + (t[None, None, :, None] * half[:, None, None, None])
               * n[:, None, None, :] + (s[None, :, None, None] * length[:, None, None, None])
               * u[:, None, None, :])
        flat = pts.reshape(-1, 1, 2).astype(np.float32)
        vals = cv2.remap(image, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        prof = vals.reshape(pts.shape[:3]).mean(axis=1)  # (segments, samples)
        dt = (t[1] - t[0]) * half
        contrast = np.abs(prof[:, -4:].mean(axis=1) - prof[:, :4].mean(axis=1))
        slope = np.abs(np.diff(prof, axis=1)).max(axis=1) / dt
        ok = contrast > 20  # a grid line between two squares of the same shade: skip
        if ok.sum() < 4:
            return float("nan")
        widths.append(float(np.median(contrast[ok] / slope[ok])))
    return max(widths)


def view_params(points: np.ndarray, image_size: tuple[int, int], ids: np.ndarray, spec: TargetSpec
                ) -> np.ndarray:
    """(x, y, size, skew, tilt_x, tilt_y) of a view, each in [0, 1].

    x, y, size and skew as ROS's calibrator defines them (centroid, sqrt of the covered area
    fraction, 2 |90 deg - angle between the board's axes|); tilt_x, tilt_y: the board normal's
    x and y components, (1 + n) / 2, from the board-to-image homography with a nominal focal
    length of one image width [Zhang 2000, sec. 3.1]. The focal length is unknown before
    calibration; a wrong one scales the tilt but keeps its sign and order, which is what telling
    a board tilted left from one tilted right needs (ROS's skew alone cannot).
    """
    w, h = image_size
    hull = cv2.convexHull(points.astype(np.float32))
    area = float(cv2.contourArea(hull))
    x = float(np.clip(points[:, 0].mean() / w, 0, 1))
    y = float(np.clip(points[:, 1].mean() / h, 0, 1))
    size = float(np.sqrt(area / (w * h)))
    cols, _ = _grid_shape(spec)
    obj = np.stack([ids % cols, ids // cols], axis=1).astype(np.float64)
    H, _ = cv2.findHomography(obj, points, 0)
    skew, tilt = 0.0, np.zeros(2)
    if H is not None and np.all(np.isfinite(H)):
        J = _homography_jacobian(H, obj.mean(axis=0))
        ax, ay = J[:, 0], J[:, 1]
        na, nb = np.linalg.norm(ax), np.linalg.norm(ay)
        if na > 0 and nb > 0:
            angle = np.arccos(np.clip(ax @ ay / (na * nb), -1, 1))
            skew = float(min(1.0, 2 * abs(np.pi / 2 - angle)))
        K = np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1.0]])
        M = np.linalg.solve(K, H)
        r1, r2 = M[:, 0], M[:, 1]
        n = np.cross(r1 / np.linalg.norm(r1), r2 / np.linalg.norm(r2))
        if np.linalg.norm(n) > 1e-9:
            n = n / np.linalg.norm(n) * np.sign(n[2] or 1.0)
            tilt = n[:2]
    return np.array([x, y, size, skew, (1 + tilt[0]) / 2, (1 + tilt[1]) / 2])


@dataclass(frozen=True)
class BoardExtent:
    """Where the whole board lies in an image, from the corners one detection found.

    ``outline_px`` (4, 2): the board's outer edge (one square beyond the outer inner corners),
    through the least-squares homography from the board's grid to the detected pixels (None
    with fewer than 6 corners); ``cut``: the image sides the board reaches past, in reading
    order; ``partial``: part of the board is outside the image (the outline crosses the border,
    or the corners found lie against it while some are missing); ``larger_than_image``: the
    outline is wider or taller than the image (too close: step back, not aside).
    """

    corners_seen: int
    corners_total: int
    outline_px: np.ndarray | None
    cut: tuple[str, ...]
    partial: bool
    larger_than_image: bool


_SIDES = ("top", "bottom", "left", "right")


def board_extent(ids: np.ndarray, points: np.ndarray, spec: TargetSpec, image_size: tuple[int, int]
                 ) -> BoardExtent:
    """The board's extent in the image (see :class:`BoardExtent`) from one detection.

    A ChArUco corner is found only with both markers beside it whole, so the corners of a board
    cut by the frame stop about a square short of the border: their own distance to it says
    little. The board's layout says more: the homography from the grid ids seen to their pixels
    places every corner and the outer edge, seen or not [Hartley & Zisserman, 2nd ed., 4.1].
    """
    cols, rows = _grid_shape(spec)
    total = cols * rows
    w, h = image_size
    n = int(ids.size)
    if n == 0:
        return BoardExtent(0, total, None, (), False, False)
    # the local size of a square (px): the detected corners' median nearest-neighbour distance
    if n >= 2:
        d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        square_px = float(np.median(d.min(axis=1)))
    else:
        square_px = 0.0
    cut: set[str] = set()
    outline = None
    grid = np.stack([ids % cols, ids // cols], axis=1).astype(np.float64)
    if n >= 6 and np.ptp(grid[:, 0]) > 0 and np.ptp(grid[:, 1]) > 0:  # not all on one line
        H, _ = cv2.findHomography(grid, points, 0)
        if H is not None and np.all(np.isfinite(H)):
            # corner (0, 0) is one square in from the board's edge on every side
            edge = np.array([[-1.0, -1.0], [cols, -1.0], [cols, rows], [-1.0, rows]])
            q = np.c_[edge, np.ones(4)] @ H.T
            if np.all(q[:, 2] > 0):
                outline = q[:, :2] / q[:, 2:]
    tol = 0.3 * square_px  # the outline's own uncertainty, extrapolated from the corners seen
    if outline is not None:
        x, y = outline[:, 0], outline[:, 1]
        for side, out in zip(_SIDES, (y < -0.5 - tol, y > h - 0.5 + tol, x < -0.5 - tol,
                                      x > w - 0.5 + tol), strict=True):
            if out.any():
                cut.add(side)
    elif n < total:
        # too few corners to place the board by: the corners found against the border, within
        # the square or two a ChArUco board loses there
        near = 1.5 * square_px
        x, y = points[:, 0], points[:, 1]
        for side, close in zip(_SIDES, (y.min() < near, y.max() > h - 1 - near, x.min() < near,
                                        x.max() > w - 1 - near), strict=True):
            if close:
                cut.add(side)
    big = bool(outline is not None and (np.ptp(outline[:, 0]) > w or np.ptp(outline[:, 1]) > h))
    # a few corners of many, and nothing to place them by: part of a board
    partial = bool(cut) or (outline is None and n < total)
    return BoardExtent(n, total, outline, tuple(s for s in _SIDES if s in cut), partial, big)


def _homography_jacobian(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d(H p) / dp at p (2, 2)."""
    q = H @ np.array([p[0], p[1], 1.0])
    return (H[:2, :2] * q[2] - np.outer(q[:2], H[2, :2])) / q[2] ** 2


@dataclass
class _CameraState:
    kept: list[np.ndarray] = field(default_factory=list)  # view parameters
    corners: list[np.ndarray] = field(default_factory=list)  # pixels of each kept view
    ids: list[np.ndarray] = field(default_factory=list)  # their corner ids

    def add(self, params: np.ndarray, ids: np.ndarray, points: np.ndarray) -> None:
        self.kept.append(params)
        self.corners.append(points.copy())
        self.ids.append(ids.copy())


def corner_motion_px(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], frames: int,
                     min_common: int) -> float | None:
    """Median motion (px per frame) of the corners two detections share; None if too few."""
    common, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
    if common.size < min_common:
        return None
    return float(np.median(np.linalg.norm(a[1][ia] - b[1][ib], axis=1)) / max(frames, 1))


def _board_verdict(state: _CameraState, frame: int, grey: np.ndarray,
                   det: tuple[np.ndarray, np.ndarray], after: tuple[np.ndarray, np.ndarray] | None,
                   gap: int, spec: TargetSpec, sel: BoardSelection) -> tuple[str, np.ndarray | None]:
    """(reason, view params or None) for one camera's frame; ``after``: the next processed one."""
    ids, pts = det
    if ids.size < sel.min_corners:
        return "no target", None
    # stillness from this frame to the next processed one: the first frame of a pause counts
    motion = corner_motion_px(det, after, gap, sel.min_corners // 2) if after is not None else None
    if motion is None:
        return "motion unknown", None
    if motion > sel.max_motion_px:
        return "moving", None
    blur = edge_width_px(grey, ids, pts, spec)
    if not np.isfinite(blur) or blur > sel.max_blur_px:
        return "blurred", None
    params = view_params(pts, (grey.shape[1], grey.shape[0]), ids, spec)
    if state.kept and min(np.abs(params - k).sum() for k in state.kept) <= sel.novelty:
        return "not new", params
    if len(state.kept) >= sel.max_views:
        return "enough views", None
    return "kept", params


@dataclass(frozen=True)
class ExtractionReport:
    """What an extraction read, kept and why it dropped the rest (plain data via ``data``)."""

    kind: str
    frames_read: int
    frames_processed: int
    kept: dict[str, list[int]]  # camera -> narrow frame indices written
    reasons: dict[str, dict[str, int]]  # camera -> reason -> count
    coverage: dict[str, Any]  # camera -> {"grid": [[...]], "corners_covered": bool, "cells": f}
    log: tuple[tuple[int, str, str], ...] = ()  # (frame, narrow reason, wide reason) per looked-at pair

    def data(self) -> dict[str, Any]:
        return {"kind": self.kind, "frames_read": self.frames_read,
                "frames_processed": self.frames_processed,
                "kept": {c: list(v) for c, v in self.kept.items()},
                "views": {c: len(v) for c, v in self.kept.items()},
                "reasons": self.reasons, "coverage": self.coverage,
                "frames": [{"frame": f, "narrow": n, "wide": w} for f, n, w in self.log]}


def _coverage(points: list[np.ndarray], size: tuple[int, int], grid: tuple[int, int] = (6, 8)
              ) -> dict[str, Any]:
    counts = count_cells(np.concatenate(points) if points else np.zeros((0, 2)), size, grid)
    return {"grid": counts.tolist(), "corners_covered": corners_covered(counts),
            "cells_covered": float((counts > 0).mean())}


Writer = Callable[[str, int, np.ndarray], None]  # (camera, narrow frame index, grey image)
Detections = dict[str, tuple[np.ndarray, np.ndarray]]  # camera -> (ids, pixels)

#: ROS camera_calibration's spans a camera's kept views must reach in x, y, size and skew
#: (``param_ranges``), and ours for the two tilt directions (+-24 deg of board normal)
PARAM_RANGES: tuple[float, ...] = (0.7, 0.7, 0.4, 0.5, 0.4, 0.4)
PARAM_NAMES: tuple[str, ...] = ("x", "y", "size", "skew", "tilt_x", "tilt_y")


def detect_pair(imgs: dict[str, np.ndarray | None], spec: TargetSpec,
                pool: Any = None) -> Detections:
    """Each camera's detector corners (no refinement: what selection needs); ``pool``: an
    executor to run the two cameras side by side (OpenCV releases the interpreter lock)."""
    def one(img: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if img is None:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return detect_in_image(img, spec, refine=False)[:2]

    if pool is None:
        return {cam: one(imgs[cam]) for cam in CAMERAS}
    futures = {cam: pool.submit(one, imgs[cam]) for cam in CAMERAS}
    return {cam: f.result() for cam, f in futures.items()}


class BoardSelector:
    """The board-frame rules of :class:`BoardSelection`, one processed pair at a time.

    :meth:`feed` takes a pair (every ``stride``-th, the caller's choice) with its detections and
    returns the verdict on the pair fed before it (stillness needs the next look), or None;
    :meth:`finish` decides the last one. ``write`` is called for every kept image. Views already
    in a capture enter through :meth:`seed`: novelty and coverage count them.
    """

    def __init__(self, spec: TargetSpec, write: Writer, sel: BoardSelection | None = None) -> None:
        self.spec, self.sel, self._write = spec, sel or BoardSelection(), write
        self.states = {c: _CameraState() for c in CAMERAS}
        self.reasons: dict[str, dict[str, int]] = {c: {} for c in CAMERAS}
        self.kept: dict[str, list[int]] = {c: [] for c in CAMERAS}
        self.log: list[tuple[int, str, str]] = []
        self._pending: tuple[int, dict[str, Any], Detections] | None = None

    def seed(self, cam: str, ids: np.ndarray, points: np.ndarray, image_size: tuple[int, int]) -> bool:
        """A view already kept (a resumed capture); False when it shows too little target."""
        if ids.size < self.sel.min_corners:
            return False
        self.states[cam].add(view_params(points, image_size, ids, self.spec), ids, points)
        return True

    def feed(self, i: int, imgs: dict[str, np.ndarray | None], dets: Detections
             ) -> tuple[int, dict[str, str]] | None:
        # taken off first: a pair whose decision was interrupted is never decided twice
        pending, self._pending = self._pending, None
        out = None if pending is None else self._decide(*pending, (i, dets))
        self._pending = (i, imgs, dets)
        return out

    def finish(self) -> tuple[int, dict[str, str]] | None:
        pending, self._pending = self._pending, None
        return None if pending is None else self._decide(*pending, None)

    def _decide(self, i: int, imgs: dict[str, Any], dets: Detections,
                after: tuple[int, Detections] | None) -> tuple[int, dict[str, str]]:
        sel = self.sel
        out = {}
        for cam in CAMERAS:
            if imgs[cam] is None:
                out[cam] = ("unreadable", None)
                continue
            out[cam] = _board_verdict(self.states[cam], i, imgs[cam], dets[cam],
                                      after[1][cam] if after else None,
                                      after[0] - i if after else 1, self.spec, sel)
        new = any(r == "kept" for r, _ in out.values())
        labels = {}
        for cam, (reason, params) in out.items():
            st = self.states[cam]
            # a view new to one camera is written for the other too when its frame is good
            # there (shared instants are what the rig's extrinsics are solved from), unless
            # that camera already holds this very view (a pause it saw first)
            shared = (new and reason == "not new" and params is not None
                      and min(np.abs(params - k).sum() for k in st.kept) > sel.novelty / 4)
            if reason == "kept" or shared:
                st.add(params, *dets[cam])
                self.kept[cam].append(i)
                self._write(cam, i, imgs[cam])
            label = "kept (shared instant)" if shared else reason
            self.reasons[cam][label] = self.reasons[cam].get(label, 0) + 1
            labels[cam] = label
        self.log.append((i, labels["narrow"], labels["wide"]))
        return i, labels

    def undo_last(self) -> tuple[int, tuple[str, ...]] | None:
        """Forget the newest instant kept (not a seeded view): (its frame, the cameras that kept
        it), or None when nothing was kept. Novelty, coverage and the bars no longer count it;
        the log and the reasons keep it (it was kept, then dropped)."""
        last = [k[-1] for k in self.kept.values() if k]
        if not last:
            return None
        frame = max(last)
        cams = tuple(c for c in CAMERAS if self.kept[c] and self.kept[c][-1] == frame)
        for c in cams:
            self.kept[c].pop()
            st = self.states[c]  # the newest entry of each camera is that frame's: undone in order
            st.kept.pop()
            st.corners.pop()
            st.ids.pop()
        return frame, cams

    def coverage(self, cam: str, image_size: tuple[int, int], grid: tuple[int, int] = (6, 8)
                 ) -> dict[str, Any]:
        """The camera's kept corners per cell of ``grid`` (rows, cols), and whether each image
        corner holds some."""
        return _coverage(self.states[cam].corners, image_size, grid)

    def views(self, cam: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(ids, pixels) of every view of ``cam`` kept or seeded so far."""
        st = self.states[cam]
        return list(zip(st.ids, st.corners, strict=True))

    def progress(self, cam: str) -> dict[str, float]:
        """ROS-style bars in [0, 1]: the span of each view parameter over the kept views, over
        the span wanted (:data:`PARAM_RANGES`) [ROS camera_calibration, calibrator.py]."""
        kept = self.states[cam].kept
        if not kept:
            return dict.fromkeys(PARAM_NAMES, 0.0)
        p = np.array(kept)
        span = p.max(axis=0) - p.min(axis=0)
        return {n: float(min(1.0, s / r)) for n, s, r in zip(PARAM_NAMES, span, PARAM_RANGES, strict=True)}


def select_board_frames(narrow: VideoInfo, wide: VideoInfo, spec: TargetSpec, write: Writer,
                        pairing: Pairing | None = None, sel: BoardSelection | None = None,
                        progress: Callable[[int], None] | None = None) -> ExtractionReport:
    """Stream both videos, keep sharp, still, new board views; ``write`` each kept image.

    A pair is written for every camera that sees the target sharp and still when either camera
    finds the view new, so that both cameras share instants (the rig extrinsics need them).
    One processed pair is held back until the next one tells whether the board was still: two
    pairs of images in memory at most.
    """
    pairing, sel = pairing or Pairing(), sel or BoardSelection()
    check_streams(narrow, wide, pairing)
    chooser = BoardSelector(spec, write, sel)
    read = processed = 0
    for i, a, b in paired_frames(narrow, wide, pairing):
        read += 1
        if progress is not None:
            progress(read)
        if i % sel.stride:
            continue
        processed += 1
        imgs = {"narrow": a, "wide": b}
        chooser.feed(i, imgs, detect_pair(imgs, spec))
    chooser.finish()
    if read == 0:
        raise CaptureError("no frame pairs could be read", narrow.path)
    sizes = {"narrow": (narrow.width, narrow.height), "wide": (wide.width, wide.height)}
    coverage = {c: chooser.coverage(c, sizes[c]) for c in CAMERAS}
    return ExtractionReport("boards", read, processed, chooser.kept, chooser.reasons, coverage,
                            tuple(chooser.log))


# ------------------------------------------------------------------ scene frames
@dataclass(frozen=True)
class SceneSelection:
    """Rules for keeping scene pairs: texture in both images, spread over the recording."""

    max_pairs: int = 10
    min_keypoints: int = 500  # SIFT keypoints at half resolution, in each image

    def __post_init__(self) -> None:
        if self.max_pairs < 1 or self.min_keypoints < 0:
            raise CaptureError("scene selection: max_pairs must be >= 1 and min_keypoints >= 0")


def texture_keypoints(grey: np.ndarray, cap: int = 4000) -> int:
    """SIFT keypoints of the half-resolution image (a quick texture measure)."""
    small = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return len(cv2.SIFT_create(nfeatures=cap).detect(small, None))


def select_scene_frames(narrow: VideoInfo, wide: VideoInfo, write: Writer,
                        pairing: Pairing | None = None, sel: SceneSelection | None = None,
                        progress: Callable[[int], None] | None = None) -> ExtractionReport:
    """One textured pair per equal slice of the recording (at most ``max_pairs``)."""
    pairing, sel = pairing or Pairing(), sel or SceneSelection()
    n = check_streams(narrow, wide, pairing)
    reasons: dict[str, dict[str, int]] = {c: {} for c in CAMERAS}
    kept: dict[str, list[int]] = {c: [] for c in CAMERAS}
    filled: set[int] = set()
    read = processed = 0
    for i, a, b in paired_frames(narrow, wide, pairing):
        read += 1
        if progress is not None:
            progress(read)
        slot = min(read - 1, n - 1) * sel.max_pairs // max(n, 1)
        if slot in filled:
            continue
        processed += 1
        counts = [texture_keypoints(a), texture_keypoints(b)]
        if min(counts) < sel.min_keypoints:
            for c in CAMERAS:
                reasons[c]["little texture"] = reasons[c].get("little texture", 0) + 1
            continue
        filled.add(slot)
        for cam, img in (("narrow", a), ("wide", b)):
            write(cam, i, img)
            kept[cam].append(i)
            reasons[cam]["kept"] = reasons[cam].get("kept", 0) + 1
    if read == 0:
        raise CaptureError("no frame pairs could be read", narrow.path)
    return ExtractionReport("scene", read, processed, kept, reasons,
                            {c: {"slots_filled": len(filled), "slots": sel.max_pairs} for c in CAMERAS})
