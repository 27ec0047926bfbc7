"""Model-based sub-pixel refinement of chessboard / ChArUco corners, with a per-corner sigma.

The method is the symmetry refinement of Schöps et al., "Why having 10,000 parameters in your
camera model is better than twelve", CVPR 2020, sec. 4.2: a checkerboard corner is point
symmetric in the board plane, so under the local board-to-image warp ``y(s)`` whose centre
``y(0)`` is the corner, ``I(y(s)) = I(y(-s))`` for every board offset ``s`` in a window. The
corner is the centre of the warp that minimises

    C = sum_k w_k (I(y(s_k)) - I(y(-s_k)))^2                                            (1)

over sample pairs ``+-s_k`` on a grid in board units (squares). Any point-symmetric blur keeps
the symmetry (no PSF model), a contrast change scales both terms of a pair alike (no contrast
model either). A linear shading term ``- b . (M s)`` in (1) is available (``shading``) but off
by default (see ``bench/RESULTS.md``).

Warp. ``y(s) = c + (M s + Q q(s)) / (1 + p . s)``, ``q = (u^2, u v, v^2)``: ``c`` the corner (px),
``M`` (2x2) the image of one square step along the board's x and y axes (px per square), ``p`` a
homography's perspective part, ``Q`` the lens's bending of the board lines. (1) is invariant to
``y -> y o A`` for any linear ``A`` (a symmetric pattern stays symmetric under a linear change of
board coordinates), a 4-dof gauge; ``M`` is kept at its value from the neighbouring corners, which
fixes it (each gauge orbit meets ``M = const`` once). Odd (cubic) terms of the warp keep the
symmetry; the even, quadratic ones break it and bias the centre by about ``Q <u^2>``. A homography
keeps lines straight, so its quadratic terms (``p``) miss the bending that matters (the ``u^2``
term of the edge along ``u``, the ``v^2`` term of the edge along ``v``), and a fisheye bends lines.
The frames come from :mod:`.corner_frames`.

Two passes, all corners of an image at once as (N, samples) arrays (:mod:`.corner_symmetry`):
  1. coarse: a grid of ~2 px steps on the image blurred to sigma 1 px (a symmetric blur keeps the
     symmetry, and a grid's finite differences need edges as wide as its step), Gauss-Newton on
     ``(c, p)`` from the detector's corners, to ~0.005 px;
  2. fine: ~1 px steps on the image upsampled by pyrUp (see :mod:`.corner_symmetry`); where the
     four edge neighbours came through pass 1, ``M`` and ``Q`` are fitted to them (the bending is
     smooth over a board and the refined neighbours pin it, so it needs no free parameters) and
     only ``c`` is solved for; elsewhere the homography of pass 1 again.

ChArUco. The markers sit in the white squares with a margin ``(square - marker) / 2``: in a
white quadrant only ``min(|u|, |v|) < margin`` is the same in the two opposite white squares;
pairs landing beyond it (less a guard band for blur) get weight 0, the black quadrants are
symmetric out to a full square. The marker's black border ring is nominally the same in every
marker too, but OpenCV's generator rounds marker positions to whole texels (rigsim's texture
breaks the symmetry right at the margin), so it is not used.

Uncertainty: the sandwich covariance of each position (:func:`.corner_symmetry.symmetry_covariance`,
a HAC estimate of the residuals' correlation, Newey & West 1987), scaled by ``sigma_scale``.
What each choice above measured (the ablations, the samplers, the sigma scale) is in
``bench/RESULTS.md``, section "The corner refiner's design measurements".
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CalibrationError
from ..io.targets import CharucoSpec, ChessboardSpec, TargetSpec
from .corner_frames import (
    OFFSETS2,
    charuco_mask,
    homography_frames,
    neighbours,
    quadratic_frames,
    white_quadrant,
)
from .corner_symmetry import SymmetryFit, gauss_newton, symmetry_covariance


@dataclass(frozen=True, eq=False)
class CornerRefinement:
    """Refined corners of one image.

    ``points_px`` (N, 2) float64 pixels (the input point where ``ok`` is False);
    ``sigma_px`` (N,) isotropic 1-sigma position uncertainty, px (``sqrt(trace(cov) / 2)``;
    inf where not ``ok``); ``cov_px`` (N, 2, 2) covariance of the position, px^2;
    ``ok`` (N,) converged and plausible; ``residual_dn`` (N,) RMS of the symmetry residual (1),
    grey levels of the input image; ``iterations`` Gauss-Newton iterations run.
    """

    points_px: np.ndarray
    sigma_px: np.ndarray
    cov_px: np.ndarray
    ok: np.ndarray
    residual_dn: np.ndarray
    iterations: int


@dataclass(frozen=True)
class ModelRefineOptions:
    """Tuning of :func:`refine_corners_model` (defaults chosen in ``bench/corners.py``).

    Window: half-size in board squares, at most ``window_max`` (ChArUco), ``window_max_chessboard``
    (a chessboard corner on the board's border) or ``window_max_chessboard_inner`` (a surrounded
    one), at most ``window_max_px`` along the board's longer local axis and at least
    ``window_min_px`` along the shorter one. Sampling: ``sample_step_px`` / ``coarse_step_px``
    target grid steps of the fine / coarse pass along the longer axis, within ``grid_min`` ..
    ``grid_max`` samples a side; ``smooth_px`` Gaussian pre-smoothing (0: none); ``guard_px``
    band kept clear of a ChArUco marker (at most half the margin). Iterations: ``max_iterations``
    per pass, which stops a corner once its step is below ``coarse_tolerance_px`` /
    ``tolerance_px``. Acceptance: a corner is ``ok`` if it moved less than ``max_move`` squares
    (of the shorter local axis), its sigma is below ``max_sigma_px``, and its window's variance is
    ``min_contrast`` times half its residual variance. ``hac_lag_px``: reach of the residual
    correlation counted in the covariance, px; ``shading``: fit a linear intensity ramp too;
    ``bending``: the fine pass's line bending from the neighbours (off: the coarse pass's homography
    throughout); ``sigma_scale``: factor on the reported sigma. The fine pass usually stops after
    one step from the coarse result (``tolerance_px`` 0.01: a tighter 0.003 costs a second step for
    under 4% lower RMS error).
    """

    window_max: float = 0.5
    window_max_chessboard: float = 0.75
    window_max_chessboard_inner: float = 1.0
    window_max_px: float = 10.0
    window_min_px: float = 4.0
    sample_step_px: float = 1.0
    coarse_step_px: float = 2.0
    coarse_tolerance_px: float = 0.005
    grid_min: int = 8
    grid_max: int = 20
    smooth_px: float = 0.0
    guard_px: float = 2.5
    max_iterations: int = 10
    tolerance_px: float = 0.01
    max_move: float = 0.3
    max_sigma_px: float = 0.5
    min_contrast: float = 10.0
    hac_lag_px: float = 2.0
    shading: bool = False
    bending: bool = True
    sigma_scale: float = 1.25


DEFAULT_OPTIONS = ModelRefineOptions()
_MIN_PAIRS = 18  # fewer usable sample pairs than this is no window


def _grey_float(image: np.ndarray) -> np.ndarray:
    """Single-channel float32 copy of ``image`` (any depth; colour is converted to grey)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_BGR2GRAY if img.shape[2] == 3
                           else cv2.COLOR_BGRA2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    out = np.asarray(img, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def _nearest_spacing(points: np.ndarray) -> np.ndarray:
    """Distance from each point to its nearest neighbour, px (10 when alone)."""
    n = points.shape[0]
    if n < 2:
        return np.full(n, 10.0)
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def refine_corners_model(
    image: np.ndarray,
    points: np.ndarray,
    spacing_px: np.ndarray | None = None,
    *,
    ids: np.ndarray | None = None,
    target: TargetSpec | None = None,
    options: ModelRefineOptions = DEFAULT_OPTIONS,
) -> CornerRefinement:
    """Refine chessboard / ChArUco corners by the local point symmetry of the board.

    ``image`` (H, W) grey (uint8, uint16 or float; colour is converted); ``points`` (N, 2)
    initial corners, px; ``spacing_px`` (N,) local square size, px (default: nearest-neighbour
    distance; only used without ``ids``). With ``ids`` (N,) corner ids and ``target`` the board,
    each window follows the corner's local board axes (fitted to its detected neighbours), leaves
    out the markers' data bits on a ChArUco board, and a second pass models the lens's bending of
    the board lines from the refined neighbours. Without them the window is an axis-aligned square
    of the spacing, small enough to stay inside a ChArUco margin. Never raises on bad image data:
    corners that do not converge, move more than ``options.max_move`` squares, or have no usable
    window come back unchanged with ``ok`` False. Raises :class:`CalibrationError` only when
    ``ids`` and ``points`` differ in length.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    opt = options
    empty = CornerRefinement(pts.copy(), np.full(n, np.inf), np.full((n, 2, 2), np.inf),
                             np.zeros(n, dtype=bool), np.full(n, np.nan), 0)
    if n == 0:
        return empty
    img = np.asarray(image)
    finite = np.all(np.isfinite(pts), axis=1)
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 8 or not finite.any() or img.dtype == object:
        return empty
    p0 = np.where(finite[:, None], pts, 0.0)
    spacing = (np.asarray(spacing_px, dtype=np.float64).reshape(n) if spacing_px is not None
               else _nearest_spacing(np.where(finite[:, None], pts, 1e9)))
    spacing = np.where(np.isfinite(spacing) & (spacing > 1.0), spacing, 10.0)
    ids_arr, nb, nb2 = _board_neighbours(ids, target, finite)
    M, p, framed = homography_frames(p0, nb, spacing)
    win = _windows(M, framed, finite, nb, ids_arr, target, opt)
    cropped = _crop(img, p0, finite, M, win.W, opt)
    if cropped is None:
        return empty
    raw, crop, origin = cropped
    c_start = p0 - origin
    coarse, c, settled = _coarse_pass(crop, c_start, M, p, win, opt)
    fine = _fine_pass(raw, crop, c, settled, coarse, M, p, nb, nb2, win, opt)
    return _accept(pts, c_start, origin, fine, coarse.iterations + fine.iterations, win, opt)


def _board_neighbours(ids: np.ndarray | None, target: TargetSpec | None, finite: np.ndarray
                      ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(ids (N,), 8-neighbours (N, 8), 5x5 neighbours (N, 24)) of each corner in the board
    grid (:func:`.corner_frames.neighbours`; -1 where absent or not finite), all None without
    ``ids`` and ``target``."""
    if ids is None or target is None:
        return None, None, None
    n = finite.size
    ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids_arr.size != n:
        raise CalibrationError(f"refine_corners_model: {ids_arr.size} ids for {n} points")
    nb = neighbours(ids_arr, target)
    nb = np.where((nb >= 0) & finite[np.maximum(nb, 0)], nb, -1)
    nb2 = neighbours(ids_arr, target, OFFSETS2)
    nb2 = np.where((nb2 >= 0) & finite[np.maximum(nb2, 0)], nb2, -1)
    return ids_arr, nb, nb2


@dataclass(frozen=True, eq=False)
class _Windows:
    """The corners' sample windows: half-size ``W`` (N,) board squares along both board axes,
    the local frames' singular values ``sv`` (N, 2) px per square (longer first), which corners
    have a board frame and finite input, and on a ChArUco board with ids each corner's white
    quadrant (N,) and the band ``guard_sq`` (N,) squares kept clear of the markers."""

    W: np.ndarray
    sv: np.ndarray
    framed: np.ndarray
    finite: np.ndarray
    white: np.ndarray | None
    guard_sq: np.ndarray
    target: TargetSpec | None

    def samples_per_side(self, step_px: float, opt: ModelRefineOptions) -> int:
        """Grid size for steps of about ``step_px`` along the longer half-axis of most windows."""
        extent = float(np.percentile(self.W * self.sv[:, 0], 90))  # px
        return _grid_size(2 * extent / step_px, opt)

    def grid(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample grid (N, k*k, 2) squares, grid step (N,) squares and pair weights (N, k*k/2)."""
        n = self.W.size
        g = (np.arange(k) + 0.5) / k * 2 - 1
        gu, gv = np.meshgrid(g, g)  # (k, k): rows along v, columns along u
        # the first k/2 rows are one sample of each pair: the flattened grid reversed is its mirror
        s_all = self.W[:, None, None] * np.stack([gu.ravel(), gv.ravel()], axis=1)[None]
        weight = np.ones((n, k * k // 2))
        if self.white is not None:
            mask = charuco_mask(s_all[:, : k * k // 2], self.white, self.target, self.guard_sq)
            weight = np.where(self.framed[:, None], mask, weight)
        weight[~self.finite] = 0.0
        return s_all, (g[1] - g[0]) * self.W, weight


def _windows(M: np.ndarray, framed: np.ndarray, finite: np.ndarray, nb: np.ndarray | None,
             ids: np.ndarray | None, target: TargetSpec | None, opt: ModelRefineOptions) -> _Windows:
    """Each corner's window from its frame ``M`` (N, 2, 2): half-size W (squares) along both
    board axes, at most ``window_max_px`` along the longer local axis and at least
    ``window_min_px`` along the shorter one."""
    n = framed.size
    sv = np.linalg.svd(M, compute_uv=False)  # (N, 2) px per square, longer first
    charuco = isinstance(target, CharucoSpec)
    # a plain chessboard is point symmetric about every corner out to the next squares and
    # beyond; a ChArUco board only inside the margin band of its white squares
    wmax = np.full(n, opt.window_max)
    if isinstance(target, ChessboardSpec):
        # out to the neighbouring corners where the corner is surrounded; a border corner's window
        # stops short of the board's outer edge, one square away
        inner = np.all(nb >= 0, axis=1) if nb is not None else np.zeros(n, dtype=bool)
        wmax = np.where(inner, opt.window_max_chessboard_inner, opt.window_max_chessboard)
    W = np.minimum(wmax, np.maximum(opt.window_max_px / sv[:, 0], opt.window_min_px / sv[:, 1]))
    if not framed.all():
        # no board frame, so no orientation: a square that stays inside a ChArUco margin whatever
        # its orientation (the margin's inscribed circle, 0.13 of a square for 50/37 mm)
        cap = opt.window_max
        if charuco or target is None:
            cap = 0.13 if target is None else 0.5 * (1 - target.marker_size_m / target.square_size_m)
            cap /= np.sqrt(2)
        W = np.where(framed, W, np.minimum(W, cap))
    white = white_quadrant(ids, target) if (charuco and ids is not None) else None
    guard_sq = np.zeros(n)
    if white is not None:
        margin_px = 0.5 * (1 - target.marker_size_m / target.square_size_m) * sv[:, 1]
        guard_sq = np.minimum(opt.guard_px, 0.5 * margin_px) / sv[:, 1]
    return _Windows(W, sv, framed, finite, white, guard_sq, target)


def _crop(img: np.ndarray, p0: np.ndarray, finite: np.ndarray, M: np.ndarray, W: np.ndarray,
          opt: ModelRefineOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(the raw crop, its grey float copy smoothed by ``opt.smooth_px``, its origin (2,) px) of
    the part of the image the windows cover (the float copy and the smoothing cost in proportion
    to it), or None when it is too small or not one channel."""
    reach = np.abs(M).sum(axis=2) * W[:, None] * 1.5 + 6.0
    sel = finite
    x0 = int(max(np.floor(np.min(p0[sel, 0] - reach[sel, 0])), 0))
    y0 = int(max(np.floor(np.min(p0[sel, 1] - reach[sel, 1])), 0))
    x1 = int(min(np.ceil(np.max(p0[sel, 0] + reach[sel, 0])) + 1, img.shape[1]))
    y1 = int(min(np.ceil(np.max(p0[sel, 1] + reach[sel, 1])) + 1, img.shape[0]))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    raw = img[y0:y1, x0:x1]
    crop = _grey_float(raw)
    if crop.ndim != 2:
        return None
    if opt.smooth_px > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), opt.smooth_px, borderType=cv2.BORDER_REPLICATE)
    return raw, crop, np.array([x0, y0], dtype=np.float64)


def _coarse_pass(crop: np.ndarray, c_start: np.ndarray, M: np.ndarray, p: np.ndarray, win: _Windows,
                 opt: ModelRefineOptions) -> tuple[SymmetryFit, np.ndarray, np.ndarray]:
    """Pass 1: (its fit, the corners (N, 2) crop px handed to the fine pass, which settled (N,)).

    A sparser grid on a blurrier image (a symmetric blur keeps the symmetry, and the
    finite-difference gradients of a grid need edges at least as wide as its step), the local
    homography free, to about a hundredth of a pixel.
    """
    n = c_start.shape[0]
    Kc = win.samples_per_side(opt.coarse_step_px, opt)
    s_c, step_c, weight_c = win.grid(Kc)
    extra = np.sqrt(max((0.5 * opt.coarse_step_px) ** 2 - opt.smooth_px**2, 0.0))
    crop_c = cv2.GaussianBlur(crop, (0, 0), extra, borderType=cv2.BORDER_REPLICATE) if extra > 0.1 else crop
    coarse = gauss_newton(crop_c, 1.0, c_start, M, p, np.zeros((n, 2, 3)), s_c, weight_c, Kc, step_c,
                          np.ones(n, dtype=bool), opt.coarse_tolerance_px, opt.max_iterations, opt.shading)
    c = coarse.c.copy()
    moved = np.linalg.norm(c - c_start, axis=1)
    # a coarse fit that did not settle (tiny squares blur away on its image) or wandered hands
    # its corner on to the fine pass from the start; only settled ones feed the bending fit
    wandered = ~np.isfinite(moved) | (moved >= opt.max_move * win.sv[:, 1])
    c[wandered] = c_start[wandered]
    settled = win.finite & coarse.converged & ~wandered
    return coarse, c, settled


@dataclass(frozen=True, eq=False)
class _FinePass:
    """Pass 2's corners ``c`` (N, 2) crop px and, per corner, whether it converged, its RMS
    residual, window contrast, pairs used and position covariance (N, 2, 2) px^2 (before
    ``sigma_scale``; inf where not fitted)."""

    c: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    contrast: np.ndarray
    used: np.ndarray
    cov: np.ndarray
    iterations: int


def _fine_pass(raw: np.ndarray, crop: np.ndarray, c0: np.ndarray, settled: np.ndarray,
               coarse: SymmetryFit, M: np.ndarray, p: np.ndarray, nb: np.ndarray | None,
               nb2: np.ndarray | None, win: _Windows, opt: ModelRefineOptions) -> _FinePass:
    """Pass 2 at full density from the corners ``c0`` (N, 2) of pass 1: where the four edge
    neighbours ``settled`` in pass 1, with the lens's bending of the board lines fitted to them
    (c only, :func:`.corner_frames.quadratic_frames`); elsewhere the homography of pass 1."""
    n = c0.shape[0]
    K = win.samples_per_side(opt.sample_step_px, opt)
    s_f, step_f, weight_f = win.grid(K)
    c = c0.copy()
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.nan)
    contrast = np.zeros(n)
    used = np.zeros(n)
    cov = np.full((n, 2, 2), np.inf)
    iterations = 0
    k = np.nonzero(win.finite)[0]
    if k.size:
        Mf, Qf, pf = M.copy(), np.zeros((n, 2, 3)), np.where(settled[:, None], coarse.p, p)
        bend = np.zeros(n, dtype=bool)
        if nb is not None and opt.bending:
            Mq, Qq, bend = quadratic_frames(c, nb, settled, nb2)
            Mf[bend], Qf[bend], pf[bend] = Mq[bend], Qq[bend], 0.0
        # the fine pass samples the crop upsampled by pyrUp: its 5-tap binomial kernel puts every
        # sample exactly at a half or whole pixel (no phase shift) and blurs by sigma 0.5 px, and
        # bilinear interpolation on the half-pixel grid is a quarter as wrong as on the pixels
        # (on 8-bit input in 8 bits, 6x faster; its rounding adds 0.3 DN RMS, below the input's own)
        if raw.dtype == np.uint8 and raw.ndim == 2 and opt.smooth_px <= 0:
            fine_img = cv2.pyrUp(np.ascontiguousarray(raw)).astype(np.float32)
        else:
            fine_img = cv2.pyrUp(crop)
        fit = gauss_newton(fine_img, 2.0, c[k], Mf[k], pf[k], Qf[k], s_f[k], weight_f[k], K, step_f[k],
                           ~bend[k], opt.tolerance_px, opt.max_iterations, opt.shading)
        c[k], converged[k], residual[k], used[k] = fit.c, fit.converged, fit.residual, fit.used
        contrast[k] = fit.contrast
        # the residuals' correlation length is set in pixels (smoothing, interpolation, pixel
        # sharing), the grid's steps along u and v differ on a tilted board
        steps_px = step_f[k, None] * np.linalg.norm(Mf[k], axis=1)  # (k, 2): along u, along v
        lags = np.clip(np.round(opt.hac_lag_px / np.median(steps_px, axis=0)), 0, 6).astype(int)
        cov[k] = symmetry_covariance(fit.normal, fit.score, K, int(lags[1]), int(lags[0]))
        iterations = fit.iterations
    return _FinePass(c, converged, residual, contrast, used, cov, iterations)


def _accept(pts: np.ndarray, c_start: np.ndarray, origin: np.ndarray, fine: _FinePass, iterations: int,
            win: _Windows, opt: ModelRefineOptions) -> CornerRefinement:
    """The result: a corner is ``ok`` when it converged and moved less than ``max_move``
    squares, with a sigma below ``max_sigma_px``, enough sample pairs and its window's contrast
    above ``min_contrast``; the others keep their input ``pts`` and an infinite sigma."""
    c = fine.c
    cov = fine.cov * opt.sigma_scale**2
    cov = np.where(np.all(np.isfinite(cov), axis=(1, 2))[:, None, None], cov, np.inf)
    sigma = np.sqrt(np.maximum(np.trace(cov, axis1=1, axis2=2) / 2, 0.0))
    moved = np.linalg.norm(c - c_start, axis=1)
    ok = (win.finite & fine.converged & np.isfinite(sigma) & (sigma < opt.max_sigma_px)
          & (moved < opt.max_move * win.sv[:, 1]) & (fine.used >= _MIN_PAIRS) & np.all(np.isfinite(c), axis=1)
          & (fine.contrast > opt.min_contrast))
    out = np.where(ok[:, None], c + origin, pts)
    cov[~ok] = np.inf
    return CornerRefinement(out, np.where(ok, sigma, np.inf), cov, ok, fine.residual, iterations)


def _grid_size(k: float, opt: ModelRefineOptions) -> int:
    """Samples per side of a window grid: ``k`` rounded up to even, within the option's bounds."""
    out = int(np.clip(np.ceil(k), opt.grid_min, opt.grid_max))
    return out + out % 2


# ------------------------------------------------------------------ the classic baseline
#: half-windows of :func:`subpix_baseline` as fractions of the local square size (0: the
#: detector's own corner): the options this refiner replaced, kept to measure it against
SUBPIX_FACTORS = (0.0, 0.08, 0.12, 0.16, 0.2)


def subpix_baseline(image: np.ndarray, points: np.ndarray, factor: float) -> np.ndarray:
    """``cv2.cornerSubPix`` per corner, half-window ``factor`` x the local square size (2..8 px):
    the refinement the package used before :func:`refine_corners_model`, for benchmarks and
    tests. A corner that wandered off by more than half its window keeps its input position."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if factor <= 0 or pts.shape[0] == 0:
        return pts.copy()
    spacing = _nearest_spacing(pts) if pts.shape[0] > 1 else np.full(pts.shape[0], 10.0)
    half = np.clip(np.round(factor * spacing), 2, 8).astype(int)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    out = pts.astype(np.float32).copy()
    for w in np.unique(half):
        sel = np.nonzero(half == w)[0]
        q = out[sel].reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(image, q, (int(w), int(w)), (-1, -1), crit)
        out[sel] = q.reshape(-1, 2)
    moved = np.linalg.norm(out - pts, axis=1)
    keep = moved <= np.maximum(0.5 * half, 1.0)
    return np.where(keep[:, None], out.astype(np.float64), pts)
