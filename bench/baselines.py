"""The baselines every benchmark measures against, and the few numbers they are all scored by.

- *Plain OpenCV*, what a careful user writes with OpenCV alone: the detector's own corners
  (:func:`plain_corners`: ``CharucoDetector.detectBoard`` with its defaults, or
  ``findChessboardCornersSB`` with the accuracy flags), the views whose corners span the board
  (:func:`spans_plane`), then ``calibrateCamera`` / ``fisheye.calibrate`` started from the
  nominal field of view (:func:`plain_calibration`); the narrow -> wide homography from SIFT,
  2-NN ``BFMatcher`` with Lowe's ratio 0.75 on the undistorted keypoints of every scene pair and
  ``findHomography`` RANSAC at 1 px (:func:`plain_homography`), mapped through OpenCV's own
  undistortion and distortion (:func:`plain_map`).
- *The research approach* the project started from: SIFT + FLANN, ratio 0.7, RANSAC at 5 px on
  the raw distorted pixels of one scene pair, i.e. both cameras taken as pinhole cameras
  (:func:`research_homography`).

numpy and OpenCV only, never the package: a baseline shares no code with what it is compared
with, and the robustness sweep's harness (``sweep_lib.py``) uses it without the package.
Units: pixels in OpenCV's convention (centre of the top-left pixel at (0, 0)), metres, degrees
where a name says ``_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

#: the DualCam rig's nominal horizontal fields of view (data sheet), degrees
NOMINAL_HFOV_DEG = {"narrow": 48.0, "wide": 125.0}
#: findChessboardCornersSB flags of the package's detector (calib/detect.py)
CHESSBOARD_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
#: undistortion as a careful user asks for it (OpenCV's default stops after 5 iterations)
STRICT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class BaselineError(RuntimeError):
    """OpenCV refused the baseline's input; the message says what it refused."""


def rms(errors: Any) -> float:
    """Root mean square length of error vectors (N, 2), or of scalars (N,); NaN rows ignored
    (a point that maps behind a camera or outside its model's domain)."""
    e = np.asarray(errors, dtype=np.float64)
    sq = e * e if e.ndim == 1 else np.sum(e * e, axis=1)
    return float(np.sqrt(np.nanmean(sq)))


def focal_from_hfov(width_px: float, hfov_deg: float, projection: str = "pinhole") -> float:
    """Focal length (px) of a lens whose image ``width_px`` wide spans ``hfov_deg``.

    ``pinhole``: r = f tan(theta); ``equidistant`` (a fisheye, Kannala-Brandt without its
    polynomial): r = f theta; ``stereographic`` (mrcal's seed for wide lenses): r = 2 f tan(theta / 2).
    """
    half = math.radians(hfov_deg) / 2
    r = width_px / 2
    if projection == "pinhole":
        return r / math.tan(half)
    if projection == "equidistant":
        return r / half
    if projection == "stereographic":
        return r / (2 * math.tan(half / 2))
    raise ValueError(f"unknown projection {projection!r}")


# ------------------------------------------------------------------ plain OpenCV: corners
def charuco_board(target: dict[str, Any]) -> cv2.aruco.CharucoBoard:
    """The OpenCV board of a rig.yaml ChArUco target (``squares_x`` ... ``dictionary``)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, target.get("dictionary", "DICT_5X5_250")))
    return cv2.aruco.CharucoBoard((target["squares_x"], target["squares_y"]), float(target["square_size_m"]),
                                  float(target["marker_size_m"]), d)


def object_points(target: dict[str, Any]) -> np.ndarray:
    """Board coordinates (N, 3) of a rig.yaml target's corners, metres; index = corner id
    (ChArUco id, or chessboard row-major from the board's top-left)."""
    if target["type"] == "charuco":
        return np.asarray(charuco_board(target).getChessboardCorners(), np.float64).reshape(-1, 3)
    nx, ny, s = target["squares_x"] - 1, target["squares_y"] - 1, float(target["square_size_m"])
    jj, ii = np.mgrid[0:ny, 0:nx]
    xy = np.stack([(ii + 1) * s, (jj + 1) * s], -1).reshape(-1, 2)
    return np.concatenate([xy, np.zeros((nx * ny, 1))], axis=1)


def plain_corners(image: np.ndarray, target: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,), pixels (N, 2)) by bare OpenCV: ``CharucoDetector.detectBoard`` with default
    parameters, or ``findChessboardCornersSB`` with the package's flags (whole board only)."""
    if target["type"] == "charuco":
        corners, ids, _, _ = cv2.aruco.CharucoDetector(charuco_board(target)).detectBoard(image)
        if ids is None or len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return ids.reshape(-1).astype(np.int64), corners.reshape(-1, 2).astype(np.float64)
    pattern = (target["squares_x"] - 1, target["squares_y"] - 1)
    ok, corners = cv2.findChessboardCornersSB(image, pattern, flags=CHESSBOARD_FLAGS)
    if not ok:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    pts = corners.reshape(-1, 2).astype(np.float64)
    return np.arange(len(pts), dtype=np.int64), pts


def spans_plane(obj: np.ndarray, pitch_m: float, min_corners: int = 8) -> bool:
    """At least ``min_corners`` corners, not on one line (spread across the best-fit line):
    the views ``calibrateCamera`` accepts."""
    if len(obj) < min_corners:
        return False
    xy = obj[:, :2] - obj[:, :2].mean(axis=0)
    return bool(np.linalg.svd(xy, compute_uv=False)[-1] / np.sqrt(len(xy)) > 0.35 * pitch_m)


def plain_views(corners: Iterable[tuple[np.ndarray, np.ndarray]], target: dict[str, Any]
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(object points (N, 3) m, image points (N, 2) px) of the images whose corners (ids,
    pixels from :func:`plain_corners`) span the board (:func:`spans_plane`)."""
    obj = object_points(target)
    pitch = float(target["square_size_m"])
    return [(obj[ids], np.asarray(px, np.float64)) for ids, px in corners
            if len(ids) and spans_plane(obj[ids], pitch)]


# ------------------------------------------------------------------ plain OpenCV: intrinsics
@dataclass(frozen=True, eq=False)
class PlainCamera:
    """A lens in OpenCV's terms: ``opencv-radtan`` (k1 k2 p1 p2 k3), ``opencv-rational`` (8
    coefficients) or ``opencv-fisheye`` (Kannala-Brandt k1..k4); ``note`` says what OpenCV
    refused on the way, if anything."""

    model: str
    K: np.ndarray
    D: np.ndarray
    note: str = ""

    @property
    def fisheye(self) -> bool:
        return self.model == "opencv-fisheye"


def plain_calibration(views: Sequence[tuple[np.ndarray, np.ndarray]], model: str, size: tuple[int, int],
                      hfov_deg: float) -> PlainCamera:
    """``calibrateCamera`` / ``fisheye.calibrate`` on ``views`` (object points (N, 3) m, image
    points (N, 2) px, one pair per image), as a careful user writes them.

    The fisheye solve starts from the nominal field of view ``hfov_deg`` (equidistant focal,
    centred principal point: it diverges from OpenCV's own default start on a 125 deg lens);
    when OpenCV rejects a view it runs once more without the views of fewer than 20 corners.
    Raises :class:`BaselineError` when OpenCV cannot calibrate.
    """
    W, H = size
    if len(views) < 4:
        raise BaselineError(f"{len(views)} views")
    if model == "opencv-fisheye":
        f = focal_from_hfov(W, hfov_deg, "equidistant")
        K0 = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
        flags = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
                 | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS)
        note = ""
        for attempt in (views, [v for v in views if len(v[0]) >= 20]):
            try:
                _, K, D, _, _ = cv2.fisheye.calibrate(
                    [o.reshape(-1, 1, 3).astype(np.float64) for o, _ in attempt],
                    [i.reshape(-1, 1, 2).astype(np.float64) for _, i in attempt], size, K0.copy(),
                    np.zeros(4), flags=flags)
                return PlainCamera(model, K, D.ravel(), note)
            except cv2.error as exc:
                note = f"fisheye.calibrate failed ({str(exc).strip().splitlines()[-1][:60]}); retried"
        raise BaselineError(note.replace("; retried", ""))
    rational = model == "opencv-rational"
    try:
        _, K, D, _, _ = cv2.calibrateCamera([o.astype(np.float32) for o, _ in views],
                                            [i.astype(np.float32) for _, i in views], size, None, None,
                                            flags=cv2.CALIB_RATIONAL_MODEL if rational else 0)
    except cv2.error as exc:
        raise BaselineError(f"calibrateCamera failed ({str(exc).strip().splitlines()[-1][:60]})") from None
    return PlainCamera(model, K, D.ravel()[:8 if rational else 5])


# ------------------------------------------------------------------ plain OpenCV: mapping
def plain_undistort(cam: PlainCamera, px: np.ndarray) -> np.ndarray:
    """Distorted -> ideal pixels (``P = K``) with OpenCV and strict termination."""
    p = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 1, 2)
    if cam.fisheye:
        out = cv2.fisheye.undistortPoints(p, cam.K, cam.D, R=np.eye(3), P=cam.K, criteria=STRICT)
    else:
        out = cv2.undistortPoints(p, cam.K, cam.D, R=np.eye(3), P=cam.K, criteria=STRICT)
    return out.reshape(-1, 2)


def plain_distort(cam: PlainCamera, ideal: np.ndarray) -> np.ndarray:
    """Ideal -> distorted pixels with OpenCV."""
    xy = (np.asarray(ideal, np.float64) - cam.K[:2, 2]) / np.diag(cam.K)[:2]
    if cam.fisheye:
        return cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), cam.K, cam.D).reshape(-1, 2)
    pts = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.D)
    return out.reshape(-1, 2)


def plain_map(narrow: PlainCamera, wide: PlainCamera, H: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Distorted narrow pixels -> distorted wide pixels: undistortion, ``H``, distortion."""
    ideal = cv2.perspectiveTransform(plain_undistort(narrow, px).reshape(-1, 1, 2), np.asarray(H, np.float64))
    return plain_distort(wide, ideal.reshape(-1, 2))


def plain_homography(narrow: PlainCamera, wide: PlainCamera,
                     pairs: Sequence[tuple[np.ndarray, np.ndarray]], precise: bool = False,
                     seed: int = 0) -> tuple[np.ndarray, int]:
    """(H_wide_from_narrow on ideal pixels, RANSAC inliers) from grey scene image pairs
    (narrow, wide): SIFT (``precise``: ``enable_precise_upscale``) on every pair, 2-NN
    ``BFMatcher`` with Lowe's ratio 0.75, the matches undistorted and pooled,
    ``findHomography`` RANSAC at 1 px, 10,000 iterations, confidence 0.9999 (OpenCV refines
    the inliers by Levenberg-Marquardt); OpenCV's RNG seeded with ``seed``."""
    sift = cv2.SIFT_create(enable_precise_upscale=precise)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    src, dst = [], []
    for img_n, img_w in pairs:
        ka, da = sift.detectAndCompute(img_n, None)
        kb, db = sift.detectAndCompute(img_w, None)
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        src.append(np.array([ka[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2))
        dst.append(np.array([kb[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2))
    s = plain_undistort(narrow, np.concatenate(src))
    d = plain_undistort(wide, np.concatenate(dst))
    cv2.setRNGSeed(seed)
    H, mask = cv2.findHomography(s, d, cv2.RANSAC, 1.0, maxIters=10000, confidence=0.9999)
    if H is None:
        raise BaselineError(f"findHomography found no homography in {len(s)} matches")
    return H / H[2, 2], int(mask.sum())


# ------------------------------------------------------------------ the research approach
def research_homography(narrow: np.ndarray, wide: np.ndarray, seed: int = 0) -> np.ndarray:
    """H from the raw distorted pixels of one grey image pair (no intrinsics: both cameras
    taken as pinhole cameras): SIFT, FLANN (5 kd-trees, 50 checks) 2-NN with ratio 0.7,
    ``findHomography`` RANSAC at 5 px; OpenCV's RNG seeded with ``seed``."""
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(narrow, None)
    kb, db = sift.detectAndCompute(wide, None)
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
    good = [m for m, n in flann.knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
    if H is None:
        raise BaselineError(f"findHomography found no homography in {len(good)} matches")
    return H


def convex_region(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The convex hull of ``points`` clipped to an image of ``size`` (its pixel edges), by
    OpenCV: a baseline's R0 polygon (M, 2)."""
    hull = cv2.convexHull(np.asarray(points, np.float32))
    w, h = size[0] - 0.5, size[1] - 0.5
    rect = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]], np.float32)
    _, inter = cv2.intersectConvexConvex(hull, rect)
    return inter.reshape(-1, 2).astype(np.float64)
