"""The symmetry corner refiner against known sub-pixel truth.

Boards are drawn analytically: a smooth checkerboard ``0.49 + 0.43 g(u) g(v)`` in board
coordinates (squares), ``g(u) = tanh(k sin(pi u)) / tanh(k)``, exactly point symmetric about
every corner, seen through a known homography and sampled at the pixel centres, then Gaussian
blur, noise and 8-bit quantisation; the true corners are the homography's images of the grid
points. (A box-filtered binary board point-sampled 8 x 8 per pixel is not exact enough: its
staircase edges move a corner by 0.012 px, halving with each doubling of the supersampling.)
One ChArUco view comes from the independent renderer in ``shared/tools/rigsim`` (skipped where
that folder is absent). The bands are ones that OpenCV's cornerSubPix, as ``detect.py`` runs
it, fails on the same images (asserted alongside, so a band that stops meaning anything shows).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dualcam_calib.calib import detect
from dualcam_calib.calib.corners import (
    CornerRefinement,
    refine_corners_model,
    subpix_baseline,
)
from dualcam_calib.io.targets import CharucoSpec, ChessboardSpec

CHESS = ChessboardSpec(10, 8, 0.03)  # 9 x 7 inner corners
# board (squares) -> image (px): 21 px squares, rotated, with a perspective part
H_BOARD = np.array([[20.0, 5.0, 30.0], [-4.0, 19.5, 60.0], [0.006, 0.004, 1.0]])


def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def _chessboard(H: np.ndarray, shape: tuple[int, int], blur: float, noise: float, seed: int,
                quantise: bool = True, sharpness: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """(image, true inner corners (N, 2) px in OpenCV's row-major order) of CHESS under ``H``."""
    h, w = shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    uv = _apply(np.linalg.inv(H), np.c_[gx.ravel(), gy.ravel()])

    def g(t: np.ndarray) -> np.ndarray:
        return np.tanh(sharpness * np.sin(np.pi * t)) / np.tanh(sharpness)

    img = (0.49 - 0.43 * g(uv[:, 0]) * g(uv[:, 1])).reshape(h, w) * 255.0
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    if quantise:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    nx, ny = CHESS.inner_corners
    jj, ii = np.mgrid[1:ny + 1, 1:nx + 1]
    truth = _apply(H, np.c_[ii.ravel(), jj.ravel()].astype(np.float64))
    return img, truth


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def _views(n: int, blur: float, noise: float, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` chessboard views (image, truth, start): homographies jittered per view; the start
    is the truth plus +-0.3 px, as a detector's corners are."""
    out = []
    rng = np.random.default_rng(seed)
    for k in range(n):
        H = H_BOARD.copy()
        H[:2, 2] += rng.uniform(-3, 3, 2)
        H[2, :2] *= rng.uniform(0.5, 1.5, 2)
        img, truth = _chessboard(H, (250, 280), blur, noise, seed + k)
        out.append((img, truth, truth + rng.uniform(-0.3, 0.3, truth.shape)))
    return out


def test_chessboard_accuracy_beats_cornersubpix() -> None:
    ids = np.arange(np.prod(CHESS.inner_corners))
    errs, old = [], []
    for img, truth, start in _views(3, blur=0.8, noise=2.0, seed=11):
        res = refine_corners_model(img, start, ids=ids, target=CHESS)
        assert isinstance(res, CornerRefinement)
        assert res.ok.all()
        errs.append(res.points_px - truth)
        old.append(subpix_baseline(img, start, 0.12) - truth)
    rms, rms_old = _rms(np.concatenate(errs)), _rms(np.concatenate(old))
    assert rms < 0.012, rms
    assert rms_old > 0.012, rms_old  # the band is one the cornerSubPix default does not meet
    bias = np.linalg.norm(np.concatenate(errs).mean(axis=0))
    assert bias < 0.004, bias


def test_sigma_is_calibrated() -> None:
    """Over many corners the errors divided by the predicted sigmas have an RMS near 1."""
    ids = np.arange(np.prod(CHESS.inner_corners))
    z = []
    for noise in (1.0, 4.0):
        for img, truth, start in _views(2, blur=0.7, noise=noise, seed=23):
            res = refine_corners_model(img, start, ids=ids, target=CHESS)
            e = np.linalg.norm(res.points_px - truth, axis=1)
            z.append(e[res.ok] / res.sigma_px[res.ok])
            assert res.cov_px.shape == (ids.size, 2, 2)
            assert np.allclose(res.sigma_px[res.ok] ** 2, np.trace(res.cov_px[res.ok], axis1=1, axis2=2) / 2)
    ratio = float(np.sqrt(np.mean(np.concatenate(z) ** 2) / 2))
    assert 0.5 < ratio < 2.0, ratio


def test_noise_free_truth_stays_put() -> None:
    ids = np.arange(np.prod(CHESS.inner_corners))
    img, truth = _chessboard(H_BOARD, (250, 280), blur=0.7, noise=0.0, seed=0, quantise=False)
    res = refine_corners_model(img, truth, ids=ids, target=CHESS)
    assert res.ok.all()
    assert np.abs(res.points_px - truth).max() < 0.01


def test_contrast_and_offset_do_not_matter() -> None:
    ids = np.arange(np.prod(CHESS.inner_corners))
    img, truth = _chessboard(H_BOARD, (250, 280), blur=0.8, noise=0.0, seed=0, quantise=False)
    a = refine_corners_model(img, truth + 0.2, ids=ids, target=CHESS)
    b = refine_corners_model(0.4 * img + 60.0, truth + 0.2, ids=ids, target=CHESS)
    assert np.abs(a.points_px - b.points_px).max() < 2e-3


def test_without_ids_still_refines() -> None:
    """No board frame: a small axis-aligned window, still better than the start."""
    img, truth = _chessboard(H_BOARD, (250, 280), blur=0.8, noise=1.0, seed=3)
    start = truth + np.random.default_rng(3).uniform(-0.3, 0.3, truth.shape)
    res = refine_corners_model(img, start)
    assert res.ok.mean() > 0.9
    assert _rms((res.points_px - truth)[res.ok]) < 0.5 * _rms(start - truth)


def test_blank_and_bad_inputs_fail_softly() -> None:
    rng = np.random.default_rng(5)
    blank = np.clip(128 + rng.normal(0, 1.0, (200, 200)), 0, 255).astype(np.uint8)
    pts = rng.uniform(30, 170, (12, 2))
    res = refine_corners_model(blank, pts, ids=np.arange(12), target=CHESS)
    assert not res.ok.any()
    assert np.array_equal(res.points_px, pts)
    assert np.all(np.isinf(res.sigma_px))
    # odd points and images never raise
    odd = np.array([[np.nan, 5.0], [1e9, -1e9], [100.0, 100.0]])
    for image in (blank, blank.astype(np.float32) * np.nan, np.zeros((3, 3), np.uint8),
                  np.dstack([blank] * 3)):
        out = refine_corners_model(image, odd)
        assert out.points_px.shape == (3, 2)
        assert not out.ok[:2].any()
    empty = refine_corners_model(blank, np.zeros((0, 2)))
    assert empty.points_px.shape == (0, 2)


RIGSIM = Path(__file__).resolve().parents[2] / "shared" / "tools" / "rigsim"


@pytest.mark.skipif(not (RIGSIM / "rigsim.py").exists(), reason="shared/tools/rigsim not present")
def test_rigsim_charuco_view() -> None:
    """A ChArUco view from the independent renderer (no mip-map: aliased edges), from the corners
    CharucoDetector returns."""
    sys.path.insert(0, str(RIGSIM))
    try:
        import rigsim
    finally:
        sys.path.remove(str(RIGSIM))
    spec = CharucoSpec(14, 10, 0.05, 0.037, "DICT_5X5_250")
    board = spec.board()
    f = 1100.0
    cam = rigsim.Cam("radtan", np.array([[f, 0, 230.0], [0, f, 170.0], [0, 0, 1]]),
                     np.array([-0.1, 0.05, 0.0, 0.0, 0.0]), (470, 350))
    R, _ = cv2.Rodrigues(np.array([0.35, -0.25, 0.2]))
    t = np.array([-0.35, -0.25, 1.6]) + R @ np.zeros(3)
    t = t - R @ np.array([0.0, 0.0, 0.0])
    tex, size = rigsim.board_texture(board, 3000)
    raw = rigsim.render_plane(cam, R, t, tex, size, ss=3, seed=1, noise=0.0, bg=128)
    img = rigsim.degrade(raw, np.random.default_rng(2), blur=(0.6, 0.6), noise=1.5)
    truth, _ = rigsim.corners_gt(cam, board, R, t)
    ids, pts = detect._detect_raw(img, spec)
    assert ids.size > 40
    res = refine_corners_model(img, pts, ids=ids, target=spec)
    rms = _rms((res.points_px - truth[ids])[res.ok])
    rms_old = _rms(subpix_baseline(img, pts, 0.12) - truth[ids])
    assert res.ok.mean() > 0.9
    assert rms < 0.02, rms
    assert rms < 0.5 * rms_old, (rms, rms_old)
