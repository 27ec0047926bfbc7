"""Target detection: sub-pixel corners with ids and a standard deviation each, in parallel, cached.

ChArUco boards are found with OpenCV's ``CharucoDetector`` (markers first, so partial views at
the edges of a 125 deg image work), chessboards with ``findChessboardCornersSB`` (exhaustive +
accuracy flags; whole board only). Every corner is then refined by the board's local point
symmetry under a warp that follows the lens (:func:`.corners.refine_corners_model`, Schops et
al., CVPR 2020), which also gives its standard deviation: the bundle adjustment weights each
corner by it. Measured against rendered truth (``bench/corners.py``, two renderers, blur, noise,
JPEG, tilt, square size, fisheye edge, ChArUco and chessboard) it has the lowest error of every
option in every cell, 0.16x the best cornerSubPix window at the median; a corner it cannot fit
(no convergence, a window without contrast) is dropped, not kept at a worse position.

The cache key is the SHA-256 of the image bytes plus the target spec and the detector version,
so a rerun on the same images skips detection and any change to either recomputes.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CaptureError
from ..io.cache import write_cache
from ..io.images import decode_grey, read_bytes
from ..io.targets import CharucoSpec, ChessboardSpec, TargetSpec, target_to_dict
from .corners import refine_corners_model

DETECTOR_VERSION = "4"
MIN_CORNERS = 6
#: corners a view needs to be calibrated from (and validated on): fewer fix no pose well
MIN_VIEW_CORNERS = 8
#: Below this local contrast (8-bit DN; see :func:`local_contrast`) an image shows nothing at
#: all: sensor noise of 8 DN measures ~25, the faintest board or scene photo seen ~700.
BLANK_CONTRAST_DN = 40.0


@dataclass(frozen=True, eq=False)
class Detection:
    """Corners found in one image.

    ``ids`` (N,) target corner ids; ``image_points`` (N, 2) float64 pixels; ``object_points``
    (N, 3) board coordinates in metres; ``sigma_px`` (N,) each corner's standard deviation per
    axis, px (None: unknown, e.g. the raw detector's corners). ``N == 0`` when the target was
    not found.
    """

    path: Path
    image_size: tuple[int, int]
    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    sigma_px: np.ndarray | None = None
    #: why the image holds no corners, when it is not simply "target not found": an
    #: unreadable file, a blank frame (see :func:`view_problem`)
    problem: str = ""

    @property
    def found(self) -> bool:
        return self.ids.size >= MIN_CORNERS


def spans_plane(object_points: np.ndarray) -> bool:
    """Whether board points (N, 3) spread in two directions (a homography needs a 2-D spread)."""
    if object_points.shape[0] < 3:
        return False
    xy = object_points[:, :2] - object_points[:, :2].mean(axis=0)
    s = np.linalg.svd(xy, compute_uv=False)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    np.fill_diagonal(d, np.inf)
    spacing = float(np.median(d.min(axis=1)))  # the board's corner pitch
    # spread across the best-fit line: two equal rows give half a pitch, one row 0, a row with
    # a single corner beside it ~0.3 pitch (its pose is then barely determined)
    return bool(s[-1] / np.sqrt(xy.shape[0]) > 0.35 * spacing)


def view_problem(detection: Detection, min_corners: int = MIN_VIEW_CORNERS) -> str:
    """Why a board view cannot be used, or "" when it can: the one view filter of the package.

    Calibration, validation and the extrinsics all use it, so a view one of them skips is
    never fitted by another.
    """
    if detection.problem:
        return detection.problem
    n = int(detection.ids.size)
    if n == 0:
        return "target not found"
    if n < min_corners:
        return f"too few corners ({n}, need {min_corners})"
    if not spans_plane(detection.object_points):
        return f"corners on one line ({n} corners: no pose from them)"
    return ""


def is_blank(reason: str) -> bool:
    """Whether a skip reason (of :func:`view_problem` or a scene pair) is a blank frame."""
    return reason.startswith("blank image")


def _by_reason(skipped: Mapping[str, str]) -> dict[str, list[str]]:
    """Skipped names grouped by the kind of reason (its text before any parenthesis)."""
    groups: dict[str, list[str]] = {}
    for name, reason in skipped.items():
        key = "blank image" if is_blank(reason) else reason.split(" (")[0]
        groups.setdefault(key, []).append(name)
    return dict(sorted(groups.items(), key=lambda kv: -len(kv[1])))


def skipped_summary(skipped: Mapping[str, str]) -> str:
    """"3 target not found (e.g. 0007.png); 1 blank image (e.g. 0001.png)": counts per reason."""
    return "; ".join(f"{len(v)} {k} (e.g. {v[0]})" for k, v in _by_reason(skipped).items())


def refuse_unusable(what: str, total: int, skipped: Mapping[str, str], need: int,
                    path: str | Path | None = None, hint: str = "") -> None:
    """The one rule for refusing a camera's frames (board views or scene pairs).

    Unusable frames are skipped and reported; the run is refused only when fewer than ``need``
    are usable, or when most are blank (a lens cap, a failed exposure: the capture itself went
    wrong, and a calibration from the rest would hide it). The message says which, with counts
    per reason and an example of each.
    """
    usable = total - len(skipped)
    by_reason = _by_reason(skipped)
    detail = skipped_summary(skipped)
    blank = len(by_reason.get("blank image", ()))
    if total and blank > total / 2:
        raise CaptureError(f"most {what} are blank ({blank} of {total}, e.g. "
                           f"{by_reason['blank image'][0]}): a lens cap or a failed exposure? "
                           "capture them again", path)
    if usable < need:
        raise CaptureError(f"only {usable} of {total} {what} usable (need {need})"
                           + (f"; skipped: {detail}" if detail else "") + (f"; {hint}" if hint else ""),
                           path)


def _detect_raw(image: np.ndarray, spec: TargetSpec) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(spec, CharucoSpec):
        detector = cv2.aruco.CharucoDetector(spec.board())
        corners, ids, _, _ = detector.detectBoard(image)
        if ids is None or len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        ids = ids.reshape(-1).astype(np.int64)
        pts = corners.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        return ids[order], pts[order]
    if isinstance(spec, ChessboardSpec):
        flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, corners = cv2.findChessboardCornersSB(image, spec.inner_corners, flags=flags)
        if not ok:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        pts = corners.reshape(-1, 2).astype(np.float64)
        return np.arange(pts.shape[0], dtype=np.int64), pts
    raise CaptureError(f"no detector for target type {type(spec).__name__}")


def detect_in_image(image: np.ndarray, spec: TargetSpec, refine: bool = True
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(ids (N,), pixels (N, 2), sigma (N,) px or None) of the target's corners in a grey image.

    With ``refine`` every corner is refined by :func:`.corners.refine_corners_model` and those it
    cannot fit are dropped; without, the detector's own corners (and no sigma), as frame
    selection wants them (fast, for stillness and novelty only).
    """
    ids, pts = _detect_raw(image, spec)
    if not refine or ids.size == 0:
        return ids, pts, None
    ref = refine_corners_model(image, pts, ids=ids, target=spec)
    ok = ref.ok
    return ids[ok], ref.points_px[ok], ref.sigma_px[ok]


def local_contrast(image: np.ndarray) -> float:
    """99.9th percentile of the gradient magnitude (Sobel) of the 4x-reduced image, DN.

    Reducing first averages sensor noise away while every printed edge survives, and the high
    percentile ignores a few hot pixels; vignetting and smooth shading barely register.
    """
    f = 4 if min(image.shape[:2]) >= 32 else 1
    small = cv2.resize(image, (image.shape[1] // f, image.shape[0] // f),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3)
    return float(np.percentile(np.hypot(gx, gy), 99.9))


def _cache_key(data: bytes, spec: TargetSpec, refine: bool) -> str:
    h = hashlib.sha256(data)
    # what the detector sees of the target: whether it is flat is the solver's business
    printed = {k: v for k, v in target_to_dict(spec).items() if k != "flat"}
    h.update(json.dumps([printed, refine, DETECTOR_VERSION, cv2.__version__],
                        sort_keys=True).encode())
    return h.hexdigest()


def detect_file(path: Path, spec: TargetSpec, cache_dir: Path | None, refine: bool = True
                ) -> tuple[Detection, bool]:
    """Detect in one file, via the cache; returns (detection, came_from_cache).

    A file that cannot be read or decoded, or a blank frame, is not an error here: it comes
    back as a detection without corners whose ``problem`` says why (the caller skips and
    reports it, and refuses a camera only when too few views remain).
    """
    path = Path(path)
    obj = spec.corner_points_m()
    try:
        data = read_bytes(path)
    except CaptureError as exc:
        return _empty(path, exc.detail, obj), False
    key = _cache_key(data, spec, refine)
    cache_file = cache_dir / "detections" / key[:2] / f"{key}.npz" if cache_dir else None
    if cache_file is not None and cache_file.exists():
        try:
            with np.load(cache_file) as z:
                ids, pts, size = z["ids"], z["points"], tuple(int(v) for v in z["size"])
                sigma = z["sigma"] if refine else None
                problem = str(z["problem"])
            return Detection(path, size, ids, pts, obj[ids], sigma, problem), True
        except (OSError, KeyError, ValueError):
            pass  # a damaged cache entry is recomputed
    try:
        image = decode_grey(data, path)
    except CaptureError as exc:
        return _empty(path, exc.detail, obj), False
    ids, pts, sigma = detect_in_image(image, spec, refine)
    problem = ""
    if ids.size == 0 and (contrast := local_contrast(image)) < BLANK_CONTRAST_DN:
        # not "target not found" but a frame that shows nothing (lens cap, failed exposure,
        # a plain wall): said so, since many of them mean the capture itself went wrong
        problem = f"blank image (no contrast: {contrast:.0f} DN edges)"
    size = (image.shape[1], image.shape[0])
    if cache_file is not None:
        buf = io.BytesIO()
        np.savez(buf, ids=ids, points=pts, size=np.array(size), problem=np.array(problem),
                 sigma=sigma if sigma is not None else np.zeros(0))
        write_cache(cache_file, buf.getvalue())
    return Detection(path, size, ids, pts, obj[ids], sigma, problem), False


def _empty(path: Path, problem: str, obj: np.ndarray) -> Detection:
    z = np.zeros(0, np.int64)
    return Detection(path, (0, 0), z, np.zeros((0, 2)), obj[z], None, problem)


def detect_images(paths: Sequence[Path], spec: TargetSpec, cache_dir: Path | None = None,
                  workers: int | None = None, refine: bool = True,
                  progress: Callable[[Path, bool], None] | None = None) -> list[Detection]:
    """Detect the target in every image, in parallel threads (OpenCV releases the GIL).

    ``progress(path, cached)`` is called as each image finishes. The result keeps the order of
    ``paths``. Each worker decodes one image at a time and keeps only its corners, so memory
    does not grow with the number of images. A failure (a bad image, an interruption) cancels
    the images not started yet instead of waiting for all of them.
    """
    workers = workers or min(os.cpu_count() or 1, 8)
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(detect_file, Path(p), spec, cache_dir, refine) for p in paths]
        out = []
        for p, fut in zip(paths, futures, strict=True):
            det, cached = fut.result()
            if progress is not None:
                progress(Path(p), cached)
            out.append(det)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out
