"""Model-based sub-pixel refinement of chessboard / ChArUco corners, with a per-corner sigma.

The method is the symmetry refinement of Schöps et al., "Why having 10,000 parameters in your
camera model is better than twelve", CVPR 2020, sec. 4.2: a checkerboard corner is point
symmetric in the board plane, so under the local board-to-image warp ``y(s)`` whose centre
``y(0)`` is the corner, ``I(y(s)) = I(y(-s))`` for every board offset ``s`` in a window. The
corner is the centre of the warp that minimises

    C = sum_k w_k (I(y(s_k)) - I(y(-s_k)))^2                                            (1)

over sample pairs ``+-s_k`` on a grid in board units (squares). Any point-symmetric blur keeps
the symmetry (no PSF model), a contrast change scales both terms of a pair alike (no contrast
model either). A linear shading term ``- b . (M s)`` in (1) is available (``shading``) but off:
on rendered boards with 25% vignetting its two parameters cost more variance than the shading
bias they remove (see ``python bench/corners.py --ablation``).

Warp. ``y(s) = c + (M s + Q q(s)) / (1 + p . s)``, ``q = (u^2, u v, v^2)``: ``c`` the corner (px),
``M`` (2x2) the image of one square step along the board's x and y axes (px per square), ``p`` a
homography's perspective part, ``Q`` the lens's bending of the board lines. (1) is invariant to
``y -> y o A`` for any linear ``A`` (a symmetric pattern stays symmetric under a linear change of
board coordinates), a 4-dof gauge; ``M`` is kept at its value from the neighbouring corners, which
fixes it (each gauge orbit meets ``M = const`` once). Odd (cubic) terms of the warp keep the
symmetry; the even, quadratic ones break it and bias the centre by about ``Q <u^2>``. A homography
keeps lines straight, so its quadratic terms (``p``) miss the bending that matters (the ``u^2``
term of the edge along ``u``, the ``v^2`` term of the edge along ``v``), and a fisheye bends lines.

Two passes, all corners of an image at once as (N, samples) arrays:
  1. coarse: a grid of ~2 px steps on the image blurred to sigma 1 px (a symmetric blur keeps the
     symmetry, and a grid's finite differences need edges as wide as its step), Gauss-Newton on
     ``(c, p)`` from the detector's corners, to ~0.005 px;
  2. fine: ~1 px steps on the image upsampled by pyrUp (see Sampling); where the four edge
     neighbours came through pass 1, ``M`` and ``Q`` are fitted to them (the bending is smooth over
     a board and the refined neighbours pin it to ~0.01 px, so it needs no free parameters) and
     only ``c`` is solved for; elsewhere the homography of pass 1 again.
At the fisheye edge the bending cuts the RMS error by a quarter (``--ablation``: no bending pass).

ChArUco. The markers sit in the white squares with a margin ``(square - marker) / 2``: in a
white quadrant only ``min(|u|, |v|) < margin`` is the same in the two opposite white squares;
pairs landing beyond it (less a guard band for blur) get weight 0, the black quadrants are
symmetric out to a full square. The marker's black border ring is nominally the same in every
marker too, but OpenCV's generator rounds marker positions to whole texels (rigsim's texture
breaks the symmetry right at the margin), so it is not used: including it more than doubled
the RMS error on rigsim's boards (0.0146 against 0.0053 px in the base cell).

Sampling. OpenCV's bicubic interpolation (Keys' kernel, a = -0.75) is not second-order
accurate: it returns a linear ramp shifted by ``t (t - 1/2)(t - 1)`` px (``t`` the sub-pixel phase;
up to 0.048 px, measured on ramps and equal to the kernel's first moment), which moved corners by
0.05 px on an axis-aligned board. Bilinear interpolation has no such shift but a phase-dependent
blur. The fine pass therefore samples the image upsampled by ``cv2.pyrUp`` (its 5-tap binomial
kernel puts every output sample exactly on a whole or half pixel and blurs by sigma 0.5 px, a
symmetric blur) bilinearly on the half-pixel grid: on analytic boards without noise this has
0.0005-0.003 px RMS error against 0.0008-0.012 for phase-corrected bicubic and 0.0024-0.007 for
bilinear on the pixels, and it is cheaper. No further smoothing by default (0.5 px more was ~10%
more accurate on sharp renders but correlates the noise, and its sigma came out low). Gradients
by central differences along the sample grid, mapped to image axes by ``M^-1``.

Uncertainty. The sandwich ``A^-1 B A^-1`` of the Gauss-Newton normal matrix ``A = J^T W J`` with
the score covariance ``B`` estimated from the corner's own residuals and their correlation over
~2 px (a 2-D Bartlett-kernel HAC estimate, Newey & West 1987; the pairs that read the same pixels
across the window's centre line included). With independent residuals this is the
``s^2 (J^T W J)^-1`` with the per-corner residual variance ``s^2`` that Schöps et al. use; the
correlation term covers samples that share pixels (interpolation, pyrUp) and misfit correlated
along an edge (aliasing, JPEG blocks). A smooth shading ramp is regressed out of the residuals
first (it is no noise and barely moves the centre). Residuals at the optimum are orthogonal to
the Jacobian, which biases such an estimate low: over 24 noise seeds on analytic boards (12-32 px
squares, blur 0-1.5 px, noise 1-4 DN) the scatter of the refined corners was 1.13-1.31 times the
estimate (1.42 at 55% foreshortening), so the reported sigma is scaled by ``sigma_scale = 1.25``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CalibrationError
from ..io.targets import CharucoSpec, ChessboardSpec

TargetSpec = CharucoSpec | ChessboardSpec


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


#: grid offsets (du, dv) of the 8-neighbourhood, board squares
_OFFSETS = np.array([(du, dv) for dv in (-1, 0, 1) for du in (-1, 0, 1) if du or dv], dtype=np.float64)


#: grid offsets of the 5x5 neighbourhood without the centre, board squares
_OFFSETS2 = np.array([(du, dv) for dv in range(-2, 3) for du in range(-2, 3) if du or dv], dtype=np.float64)


def _neighbours(ids: np.ndarray, target: TargetSpec, offsets: np.ndarray = _OFFSETS) -> np.ndarray:
    """(N, len(offsets)) index of each corner's neighbour at ``offsets`` in the board grid, -1 if absent.

    Corner ids are row-major over the inner corners (ChArUco ids, OpenCV's chessboard order).
    """
    nx = target.inner_corners[0]
    grid = np.stack([ids % nx, ids // nx], axis=1)
    lo = grid.min(axis=0)
    pad = int(np.abs(offsets).max())
    gi = grid - lo + pad
    shape = gi.max(axis=0) + pad + 1
    index = np.full((shape[1], shape[0]), -1, dtype=np.int64)
    index[gi[:, 1], gi[:, 0]] = np.arange(ids.size)
    off = offsets.astype(np.int64)
    return index[gi[:, 1, None] + off[None, :, 1], gi[:, 0, None] + off[None, :, 0]]


def _white_quadrant(ids: np.ndarray, target: CharucoSpec) -> np.ndarray:
    """(N,) True where the quadrant u > 0, v > 0 of the corner (a square of the board) is white.

    The white squares are those holding markers; their parity is read off marker 0.
    """
    obj = np.asarray(target.board().getObjPoints()[0], dtype=np.float64).reshape(-1, 3)
    centre = obj[:, :2].mean(axis=0) / target.square_size_m
    parity = int(np.floor(centre[0]) + np.floor(centre[1])) % 2
    nx = target.inner_corners[0]
    # inner corner (i, j) sits at board point (i + 1, j + 1) squares: that square is its u, v > 0
    return ((ids % nx + ids // nx) % 2) == parity


def _solve_batched(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-row solutions of the small systems ``A x = y`` ((n, k, k), (n, k)); NaN where singular."""
    out = np.full(y.shape, np.nan)
    try:
        return np.linalg.solve(A, y[..., None])[..., 0]
    except np.linalg.LinAlgError:
        for k in range(A.shape[0]):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[k] = np.linalg.solve(A[k], y[k])
        return out


def _homography_frames(points: np.ndarray, nb: np.ndarray | None, spacing: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local board-to-image frames from the neighbouring corners (first pass).

    Returns ``M`` (N, 2, 2) px per square along the board axes, ``p`` (N, 2) perspective part and
    ``framed`` (N,) bool. ``x = c + M s / (1 + p . s)`` is fitted to the corner's detected
    8-neighbours (linear once multiplied out: ``M s - (x - c)(p . s) = x - c``); a ridge on ``p``
    keeps corners with few neighbours affine. Without neighbours ``M = spacing * I``, ``p = 0``.
    """
    n = points.shape[0]
    M = spacing[:, None, None] * np.eye(2)[None]
    p = np.zeros((n, 2))
    framed = np.zeros(n, dtype=bool)
    if nb is None:
        return M, p, framed
    have = nb >= 0
    d = np.where(have[..., None], points[np.maximum(nb, 0)] - points[:, None, :], 0.0)  # (N, 8, 2)
    s = _OFFSETS[None]
    A = np.zeros((n, 8, 2, 6))
    A[..., 0, 0:2] = s
    A[..., 1, 2:4] = s
    A[..., 0, 4:6] = -d[..., 0:1] * s
    A[..., 1, 4:6] = -d[..., 1:2] * s
    A = (A * have[..., None, None]).reshape(n, 16, 6)
    y = d.reshape(n, 16)
    scale = np.maximum(spacing, 1.0) ** 2
    AtA = np.matmul(np.transpose(A, (0, 2, 1)), A)
    AtA[:, 4, 4] += 4.0 * scale  # |p| ~ 1/2 per square costs as much as a square of misfit
    AtA[:, 5, 5] += 4.0 * scale
    AtA[:, [0, 1, 2, 3], [0, 1, 2, 3]] += 1e-9 * scale[:, None]
    # an affine frame needs neighbours along two independent directions
    cross = np.abs(_OFFSETS[:, 0, None] * _OFFSETS[None, :, 1] - _OFFSETS[:, 1, None] * _OFFSETS[None, :, 0])
    h = have.astype(np.float64)
    good = np.einsum("ni,ij,nj->n", h, cross, h) > 0
    if not good.any():
        return M, p, framed
    sol = _solve_batched(AtA[good], np.matmul(np.transpose(A[good], (0, 2, 1)), y[good][..., None])[..., 0])
    Mg = sol[:, :4].reshape(-1, 2, 2)
    fin = np.all(np.isfinite(sol), axis=1)
    Mg[~fin] = np.eye(2)
    sv = np.linalg.svd(Mg, compute_uv=False)
    sane = fin & (sv[:, 1] > 1.0) & (sv[:, 1] > 0.15 * sv[:, 0]) & (np.abs(sol[:, 4:6]).max(axis=1) < 0.5)
    idx = np.nonzero(good)[0][sane]
    M[idx] = Mg[sane]
    p[idx] = sol[sane, 4:6]
    framed[idx] = True
    lone = np.nonzero(~framed)[0]
    if idx.size and lone.size:
        # neighbours along one board axis only (a row at the edge of a partial view): the frame
        # of the nearest framed corner (frames vary slowly over a board), with the measured axis
        near = idx[np.argmin(np.linalg.norm(points[lone, None] - points[None, idx], axis=2), axis=1)]
        M[lone] = M[near]
        for axis, (lo, hi) in enumerate(((3, 4), (1, 6))):  # (-1, 0), (1, 0); (0, -1), (0, 1)
            both = have[lone, lo] & have[lone, hi]
            one_hi = have[lone, hi] & ~have[lone, lo]
            one_lo = have[lone, lo] & ~have[lone, hi]
            col = np.full((lone.size, 2), np.nan)
            col[both] = 0.5 * (d[lone[both], hi] - d[lone[both], lo])
            col[one_hi] = d[lone[one_hi], hi]
            col[one_lo] = -d[lone[one_lo], lo]
            got = np.all(np.isfinite(col), axis=1)
            M[lone[got], :, axis] = col[got]
        framed[lone] = np.abs(np.linalg.det(M[lone])) > 1.0
    return M, p, framed


def _quadratic_frames(points: np.ndarray, nb: np.ndarray, usable: np.ndarray,
                      nb2: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local quadratic warps ``x = c + M s + Q q(s)``, ``q = (u^2, u v, v^2)``, from neighbours.

    ``points`` (N, 2) refined corners, ``usable`` (N,) which of them to trust, ``nb`` (N, 8) the
    8-neighbourhood, ``nb2`` (N, 24) the 5x5 one. Returns ``M`` (N, 2, 2), ``Q`` (N, 2, 3) and
    ``fitted`` (N,). The quadratic part is the lens's bending of the board lines and its change
    of scale across the window (a homography has neither at second order); it is what breaks
    the point symmetry at second order (cubic terms are odd and keep it). A corner whose four
    edge neighbours are usable gets the symmetric 3x3 fit (cubic terms then only alias into
    ``M``). A corner on the border of the detected grid has them on one side only: its warp is
    fitted to the 5x5 neighbourhood, which needs two usable corners along each board axis on
    the same side (a second difference); without ``Q`` there, a border corner's window centre is
    pulled towards the side the lens magnifies, by an amount that grows with the window's area.
    A weak ridge holds the cross term ``u v`` where no diagonal neighbour pins it.
    """
    n = points.shape[0]
    M = np.full((n, 2, 2), np.nan)
    Q = np.full((n, 2, 3), np.nan)

    def fit(nbk: np.ndarray, offsets: np.ndarray, rows: np.ndarray) -> np.ndarray:
        have = (nbk >= 0) & usable[np.maximum(nbk, 0)] & usable[:, None]
        d = np.where(have[..., None], points[np.maximum(nbk, 0)] - points[:, None, :], 0.0)
        u, v = offsets[:, 0], offsets[:, 1]
        X = np.stack([u, v, u * u, u * v, v * v], axis=1)
        Xw = X[None] * have[..., None]
        A = np.matmul(np.transpose(Xw, (0, 2, 1)), X[None])
        A[:, 3, 3] += 1e-3
        A[:, [0, 1, 2, 4], [0, 1, 2, 4]] += 1e-9
        rhs = np.matmul(np.transpose(Xw, (0, 2, 1)), d)
        sol = np.full((n, 5, 2), np.nan)
        if rows.any():
            with contextlib.suppress(np.linalg.LinAlgError):
                sol[rows] = np.linalg.solve(A[rows], rhs[rows])
        return sol

    have8 = (nb >= 0) & usable[np.maximum(nb, 0)] & usable[:, None]
    edge4 = have8[:, [1, 3, 4, 6]].all(axis=1)  # (0, -1), (-1, 0), (1, 0), (0, 1)
    sol = fit(nb, _OFFSETS, edge4)
    if nb2 is not None:
        have2 = (nb2 >= 0) & usable[np.maximum(nb2, 0)] & usable[:, None]
        o = _OFFSETS2.astype(np.int64)

        def side(du: int, dv: int) -> np.ndarray:
            i1 = np.nonzero((o[:, 0] == du) & (o[:, 1] == dv))[0][0]
            i2 = np.nonzero((o[:, 0] == 2 * du) & (o[:, 1] == 2 * dv))[0][0]
            return have2[:, i1] & have2[:, i2]

        axis_u = edge4 | side(1, 0) | side(-1, 0) | (have2[:, 11] & have2[:, 12])
        axis_v = edge4 | side(0, 1) | side(0, -1) | (have2[:, 7] & have2[:, 16])
        border = ~edge4 & axis_u & axis_v & usable
        sol[border] = fit(nb2, _OFFSETS2, border)[border]
    fitted = np.all(np.isfinite(sol), axis=(1, 2))
    M = np.transpose(sol[:, 0:2, :], (0, 2, 1))  # (N, 2, 2): column j = d x / d s_j
    Q = np.transpose(sol[:, 2:5, :], (0, 2, 1))  # (N, 2, 3)
    return M, Q, fitted


def _charuco_mask(s: np.ndarray, quadrant_white: np.ndarray, target: CharucoSpec,
                  guard_sq: np.ndarray) -> np.ndarray:
    """Weights (N, P) of the sample pairs ``+-s`` (N, P, 2) (board squares) that are symmetric.

    In a white quadrant only the margin around the marker, ``min(|u|, |v|) < margin``, is the
    same in the two opposite white squares (less ``guard_sq`` for the blur). The marker's black
    border ring is nominally the same in every marker too, but its edges need not sit exactly
    where the square's drawing puts them (OpenCV's generator rounds marker positions to whole
    texels; a print has tolerances), so it is left out; the black quadrants are symmetric.
    """
    margin = 0.5 * (target.square_size_m - target.marker_size_m) / target.square_size_m
    u, v = s[..., 0], s[..., 1]
    white = (u * v > 0) == quadrant_white[:, None]
    inner = np.minimum(np.abs(u), np.abs(v)) > (margin - guard_sq[:, None])
    return (~(white & inner)).astype(np.float64)


@dataclass(frozen=True, eq=False)
class _Fit:
    c: np.ndarray  # (n, 2) crop pixels
    p: np.ndarray  # (n, 2)
    converged: np.ndarray  # (n,)
    normal: np.ndarray  # (n, P, P) J^T W J
    score: np.ndarray  # (n, P, half) per-sample w r J (last iteration)
    residual: np.ndarray  # (n,) RMS residual
    contrast: np.ndarray  # (n,) variance of the samples over half the residual variance
    used: np.ndarray  # (n,) number of pairs with weight
    iterations: int


def _sample_bilinear(image: np.ndarray, scale: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples (exactly first-order: a linear ramp comes back unshifted at every phase) of
    ``image`` at ``(scale x, scale y)``; ``x``, ``y`` float32 arrays of one shape."""
    if scale != 1.0:
        x, y = x * np.float32(scale), y * np.float32(scale)
    return cv2.remap(image, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _gauss_newton(crop: np.ndarray, scale: float, c0: np.ndarray, M: np.ndarray, p0: np.ndarray,
                  Q: np.ndarray,
                  s_all: np.ndarray, weight: np.ndarray, K: int, step: np.ndarray, free_p: np.ndarray,
                  tolerance: float, max_iterations: int, shading: bool = True) -> _Fit:
    """Minimise (1) over ``c``, ``b`` (and ``p`` where ``free_p`` (n,)) for all corners at once.

    ``crop`` is sampled bilinearly at ``scale`` times the crop coordinates (2 for its pyrUp).
    The warp is ``y(s) = c + (M s + Q q(s)) / (1 + p . s)``; ``s_all`` (n, K*K, 2) the sample grid
    (its second half mirrors the first), ``weight`` (n, K*K/2) per pair, ``step`` (n,) grid step.
    The parameters are ``(c, p, b)``; where ``p`` is fixed its Jacobian rows are zero and its
    block of the normal equations the identity. Per-sample arrays are float32 and planar (one
    (n, samples) array per coordinate; positions within 1e-4 px in any image OpenCV can remap),
    the normal equations float64.
    """
    n = c0.shape[0]
    half = K * K // 2
    c, p, b = c0.copy(), p0.copy(), np.zeros((n, 2))
    su = s_all[..., 0].astype(np.float32)
    sv = s_all[..., 1].astype(np.float32)
    M32 = M.astype(np.float32)
    Q32 = Q.astype(np.float32)
    # linear part M s over the full grid and the even part Q q(s) (the same for s and -s)
    lx = M32[:, 0, 0, None] * su + M32[:, 0, 1, None] * sv
    ly = M32[:, 1, 0, None] * su + M32[:, 1, 1, None] * sv
    quad = (su * su, su * sv, sv * sv)
    ex = sum(Q32[:, 0, j, None] * quad[j] for j in range(3))
    ey = sum(Q32[:, 1, j, None] * quad[j] for j in range(3))
    offx, offy = lx + ex, ly + ey
    # dI/ds = (dy/ds)^T grad I with dy/ds ~ M / w: the grid's finite differences, per square,
    # map to image gradients by M^-T (the warp's curvature only changes the Jacobian at second
    # order, and the Jacobian only the path to the minimum of (1), not the minimum)
    Minv = (np.linalg.inv(M) / step[:, None, None]).astype(np.float32)
    fixed_p = (~free_p).astype(np.float64)[:, None, None] * np.diag([0, 0, 1, 1, 0, 0.0])[None]
    if not shading:
        fixed_p = fixed_p + np.diag([0, 0, 0, 0, 1, 1.0])[None]
    limit = ((crop.shape[1] - 1) / scale - 1, (crop.shape[0] - 1) / scale - 1)
    active = np.ones(n, dtype=bool)
    converged = np.zeros(n, dtype=bool)
    normal = np.zeros((n, 6, 6))
    score = np.zeros((n, 6, half), dtype=np.float32)
    residual = np.full(n, np.nan)
    contrast = np.zeros(n)
    used = np.zeros(n)
    idx = np.arange(n)
    gathered: tuple | None = None
    it = 0
    for it in range(1, max_iterations + 1):
        if gathered is None or gathered[0].size != idx.size:
            # the per-corner constants of the corners still iterating, gathered once per change
            Jc = np.zeros((idx.size, 6, half), dtype=np.float32)
            if shading:
                Jc[:, 4] = -lx[idx, :half]
                Jc[:, 5] = -ly[idx, :half]
            gathered = (idx, su[idx], sv[idx], offx[idx], offy[idx], ex[idx, :half], ey[idx, :half],
                        Minv[idx], weight[idx].astype(np.float32), free_p[idx], fixed_p[idx], Jc)
        _, su_i, sv_i, ox, oy, eqx, eqy, minv, wt, fp, fixp, J = gathered
        m = idx.size
        anyp = bool(fp.any())
        cx = c[idx, 0, None].astype(np.float32)
        cy = c[idx, 1, None].astype(np.float32)
        if anyp:
            pi = p[idx].astype(np.float32)
            wv = np.maximum(1.0 + pi[:, 0, None] * su_i + pi[:, 1, None] * sv_i, 0.2)
            yx, yy = ox / wv + cx, oy / wv + cy
        else:
            yx, yy = ox + cx, oy + cy
        inb = (yx >= 1) & (yy >= 1) & (yx <= limit[0]) & (yy <= limit[1])
        values = _sample_bilinear(crop, scale, yx, yy)
        gv = values.reshape(m, K, K)  # [v index, u index]
        du = np.empty_like(gv)
        du[:, :, 1:-1] = 0.5 * (gv[:, :, 2:] - gv[:, :, :-2])
        du[:, :, 0] = gv[:, :, 1] - gv[:, :, 0]
        du[:, :, -1] = gv[:, :, -1] - gv[:, :, -2]
        dv = np.empty_like(gv)
        dv[:, 1:-1] = 0.5 * (gv[:, 2:] - gv[:, :-2])
        dv[:, 0] = gv[:, 1] - gv[:, 0]
        dv[:, -1] = gv[:, -1] - gv[:, -2]
        du, dv = du.reshape(m, -1), dv.reshape(m, -1)
        gx = du * minv[:, 0, 0, None] + dv * minv[:, 1, 0, None]
        gy = du * minv[:, 0, 1, None] + dv * minv[:, 1, 1, None]
        if anyp:
            gx *= wv
            gy *= wv
        gpx, gmx = gx[:, :half], gx[:, half:][:, ::-1]
        gpy, gmy = gy[:, :half], gy[:, half:][:, ::-1]
        w = wt * (inb[:, :half] & inb[:, half:][:, ::-1])
        bb = b[idx].astype(np.float32)
        r = values[:, :half] - values[:, half:][:, ::-1] + J[:, 4] * bb[:, 0, None] + J[:, 5] * bb[:, 1, None]
        np.subtract(gpx, gmx, out=J[:, 0])
        np.subtract(gpy, gmy, out=J[:, 1])
        if anyp:
            # d y(+-s) / d p = -(+-M s + Q q) (+-s)^T / w^2
            wp, wm = wv[:, :half], wv[:, half:][:, ::-1]
            msx, msy = -J[:, 4], -J[:, 5]
            dp = ((gpx * (msx + eqx) + gpy * (msy + eqy)) / (wp * wp)
                  - (gmx * (msx - eqx) + gmy * (msy - eqy)) / (wm * wm)) * -fp[:, None].astype(np.float32)
            np.multiply(dp, su_i[:, :half], out=J[:, 2])
            np.multiply(dp, sv_i[:, :half], out=J[:, 3])
        Jw = J * w[:, None, :]
        A = np.matmul(Jw, np.transpose(J, (0, 2, 1))).astype(np.float64)
        g = np.matmul(Jw, r[..., None])[..., 0].astype(np.float64)
        tr = np.trace(A, axis1=1, axis2=2)
        delta = -_solve_batched(A + (1e-9 * tr + 1e-12)[:, None, None] * np.eye(6)[None]
                                + tr[:, None, None] * fixp, g)
        # a step of more than half a pixel is cut to it: far from the optimum the linearisation
        # of a sharp edge holds over about a pixel
        norm = np.linalg.norm(delta[:, :2], axis=1)
        fin = np.all(np.isfinite(delta), axis=1)
        cut = np.where(fin, np.minimum(1.0, 0.5 / np.maximum(norm, 1e-12)), 0.0)
        delta = np.where(fin[:, None], delta * cut[:, None], 0.0)
        c[idx] += delta[:, :2]
        p[idx] += delta[:, 2:4]
        b[idx] += delta[:, 4:6]
        done = fin & (norm * cut < tolerance)
        converged[idx[done]] = True
        last = done | ~fin | (it == max_iterations)
        if last.any():
            # the statistics of the fit at its final linearisation, for the covariance
            k, wl = idx[last], w[last]
            # residuals after this step by the linear model (r + J delta): the fit stops one step
            # short of re-evaluating, and a residual 0.01 px off the optimum carries J times that
            rl = r[last] + np.einsum("npk,np->nk", J[last], delta[last].astype(np.float32))
            if not shading:
                # a shading ramp across the window (vignetting) leaves an odd, smooth residual that
                # hardly moves the centre but is no noise: regressed out of the residuals the
                # uncertainty is estimated from (with c held), not fitted with c
                rl = _without_ramp(rl, wl, lx[k, :half], ly[k, :half])
            nw = wl.sum(axis=1).astype(np.float64)
            dof = np.maximum(nw - 4 - 2 * fp[last], 1.0)
            normal[k] = A[last] + tr[last, None, None] * fixp[last]
            residual[k] = np.sqrt((wl * rl * rl).sum(axis=1) / dof)
            # the window's own contrast against the residual: a corner is far more varied than
            # the asymmetry left by noise; a blank or noisy patch is not
            vpl, vml = values[last, :half], values[last, half:][:, ::-1]
            mu = (wl * (vpl + vml)).sum(axis=1) / np.maximum(2 * nw, 1.0)
            spread = (wl * ((vpl - mu[:, None]) ** 2 + (vml - mu[:, None]) ** 2)).sum(axis=1) / np.maximum(
                2 * nw, 1.0)
            contrast[k] = spread / np.maximum(0.5 * residual[k] ** 2, 1e-12)
            score[k] = Jw[last] * (rl * np.sqrt(nw / dof).astype(np.float32)[:, None])[:, None, :]
            used[k] = nw
            active[k] = False
            idx = np.nonzero(active)[0]
            if idx.size == 0:
                break
    return _Fit(c, p, converged, normal, score, residual, contrast, used, it)


def _without_ramp(r: np.ndarray, w: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Residuals (n, P) less their weighted least-squares fit ``b . (mx, my)`` (the pair offsets)."""
    wx, wy = w * mx, w * my
    a11, a12, a22 = (wx * mx).sum(axis=1), (wx * my).sum(axis=1), (wy * my).sum(axis=1)
    g1, g2 = (wx * r).sum(axis=1), (wy * r).sum(axis=1)
    det = a11 * a22 - a12 * a12
    ok = det > 1e-12 * np.maximum(a11 * a22, 1e-30)
    det = np.where(ok, det, 1.0)
    b1 = np.where(ok, (a22 * g1 - a12 * g2) / det, 0.0)
    b2 = np.where(ok, (a11 * g2 - a12 * g1) / det, 0.0)
    return (r - b1[:, None] * mx - b2[:, None] * my).astype(np.float32)


def _hac(g: np.ndarray, lag_v: int, lag_u: int) -> np.ndarray:
    """``sum_ij k(i - j) g_i g_j^T`` over grid samples within ``lag_v`` rows and ``lag_u`` columns,
    Bartlett weights ``k = (1 - |du| / (lag_u + 1)) (1 - |dv| / (lag_v + 1))`` (positive
    semi-definite); ``g`` (n, 2, rows, columns) -> (n, 2, 2).

    As ``sum_x g(x) (k * g)(x)^T`` with the separable triangle ``k`` applied by shifted sums
    (zero beyond the grid, as the pairs of samples it counts)."""
    sm = g.astype(np.float64)
    for axis, lag in ((3, lag_u), (2, lag_v)):
        acc = sm.copy()
        for d in range(1, lag + 1):
            w = 1.0 - d / (lag + 1)
            lo = [slice(None)] * 4
            hi = [slice(None)] * 4
            lo[axis], hi[axis] = slice(None, -d), slice(d, None)
            acc[tuple(lo)] += w * sm[tuple(hi)]
            acc[tuple(hi)] += w * sm[tuple(lo)]
        sm = acc
    n = g.shape[0]
    return np.matmul(g.reshape(n, 2, -1).astype(np.float64), np.transpose(sm.reshape(n, 2, -1), (0, 2, 1)))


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
    nb = nb2 = None
    ids_arr = None
    if ids is not None and target is not None:
        ids_arr = np.asarray(ids, dtype=np.int64).reshape(-1)
        if ids_arr.size != n:
            raise CalibrationError(f"refine_corners_model: {ids_arr.size} ids for {n} points")
        nb = _neighbours(ids_arr, target)
        nb = np.where((nb >= 0) & finite[np.maximum(nb, 0)], nb, -1)
        nb2 = _neighbours(ids_arr, target, _OFFSETS2)
        nb2 = np.where((nb2 >= 0) & finite[np.maximum(nb2, 0)], nb2, -1)
    M, p, framed = _homography_frames(p0, nb, spacing)

    # window: half-size W (squares) along both board axes, at most window_max_px along the longer
    # local axis and at least window_min_px along the shorter one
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
    extent = float(np.percentile(W * sv[:, 0], 90))  # px, the longer half-axis of most windows
    K = _grid_size(2 * extent / opt.sample_step_px, opt)
    Kc = _grid_size(2 * extent / opt.coarse_step_px, opt)
    white = _white_quadrant(ids_arr, target) if (charuco and ids_arr is not None) else None
    guard_sq = np.zeros(n)
    if white is not None:
        margin_px = 0.5 * (1 - target.marker_size_m / target.square_size_m) * sv[:, 1]
        guard_sq = np.minimum(opt.guard_px, 0.5 * margin_px) / sv[:, 1]

    def windows(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample grid (N, k*k, 2) squares, grid step (N,) squares and pair weights (N, k*k/2)."""
        g = (np.arange(k) + 0.5) / k * 2 - 1
        gu, gv = np.meshgrid(g, g)  # (k, k): rows along v, columns along u
        # the first k/2 rows are one sample of each pair: the flattened grid reversed is its mirror
        s_all = W[:, None, None] * np.stack([gu.ravel(), gv.ravel()], axis=1)[None]
        weight = np.ones((n, k * k // 2))
        if white is not None:
            mask = _charuco_mask(s_all[:, : k * k // 2], white, target, guard_sq)
            weight = np.where(framed[:, None], mask, weight)
        weight[~finite] = 0.0
        return s_all, (g[1] - g[0]) * W, weight

    # the crop of the image that the windows cover (the float copy and the smoothing cost in
    # proportion to it)
    reach = np.abs(M).sum(axis=2) * W[:, None] * 1.5 + 6.0
    sel = finite
    x0 = int(max(np.floor(np.min(p0[sel, 0] - reach[sel, 0])), 0))
    y0 = int(max(np.floor(np.min(p0[sel, 1] - reach[sel, 1])), 0))
    x1 = int(min(np.ceil(np.max(p0[sel, 0] + reach[sel, 0])) + 1, img.shape[1]))
    y1 = int(min(np.ceil(np.max(p0[sel, 1] + reach[sel, 1])) + 1, img.shape[0]))
    if x1 - x0 < 8 or y1 - y0 < 8:
        return empty
    crop = _grey_float(img[y0:y1, x0:x1])
    if crop.ndim != 2:
        return empty
    if opt.smooth_px > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), opt.smooth_px, borderType=cv2.BORDER_REPLICATE)
    origin = np.array([x0, y0], dtype=np.float64)
    c_start = p0 - origin

    # coarse pass: a sparser grid on a blurrier image (a symmetric blur keeps the symmetry, and
    # the finite-difference gradients of a grid need edges at least as wide as its step), the
    # local homography free, to about a hundredth of a pixel
    s_c, step_c, weight_c = windows(Kc)
    extra = np.sqrt(max((0.5 * opt.coarse_step_px) ** 2 - opt.smooth_px**2, 0.0))
    crop_c = cv2.GaussianBlur(crop, (0, 0), extra, borderType=cv2.BORDER_REPLICATE) if extra > 0.1 else crop
    coarse = _gauss_newton(crop_c, 1.0, c_start, M, p, np.zeros((n, 2, 3)), s_c, weight_c, Kc, step_c,
                           np.ones(n, dtype=bool), opt.coarse_tolerance_px, opt.max_iterations, opt.shading)
    c = coarse.c.copy()
    moved = np.linalg.norm(c - c_start, axis=1)
    # a coarse fit that did not settle (tiny squares blur away on its image) or wandered hands
    # its corner on to the fine pass from the start; only settled ones feed the bending fit
    wandered = ~np.isfinite(moved) | (moved >= opt.max_move * sv[:, 1])
    c[wandered] = c_start[wandered]
    settled = finite & coarse.converged & ~wandered
    # fine pass at full density: where the four edge neighbours came through the coarse pass, with
    # the lens's bending of the board lines fitted to them (c only); elsewhere the homography
    s_f, step_f, weight_f = windows(K)
    converged = np.zeros(n, dtype=bool)
    residual = np.full(n, np.nan)
    contrast = np.zeros(n)
    used = np.zeros(n)
    cov = np.full((n, 2, 2), np.inf)
    iterations = coarse.iterations
    k = np.nonzero(finite)[0]
    if k.size:
        Mf, Qf, pf = M.copy(), np.zeros((n, 2, 3)), np.where(settled[:, None], coarse.p, p)
        bend = np.zeros(n, dtype=bool)
        if nb is not None and opt.bending:
            Mq, Qq, bend = _quadratic_frames(c, nb, settled, nb2)
            Mf[bend], Qf[bend], pf[bend] = Mq[bend], Qq[bend], 0.0
        # the fine pass samples the crop upsampled by pyrUp: its 5-tap binomial kernel puts every
        # sample exactly at a half or whole pixel (no phase shift) and blurs by sigma 0.5 px, and
        # bilinear interpolation on the half-pixel grid is a quarter as wrong as on the pixels
        # (on 8-bit input in 8 bits, 6x faster; its rounding adds 0.3 DN RMS, below the input's own)
        raw = img[y0:y1, x0:x1]
        if raw.dtype == np.uint8 and raw.ndim == 2 and opt.smooth_px <= 0:
            fine_img = cv2.pyrUp(np.ascontiguousarray(raw)).astype(np.float32)
        else:
            fine_img = cv2.pyrUp(crop)
        fit = _gauss_newton(fine_img, 2.0, c[k], Mf[k], pf[k], Qf[k], s_f[k], weight_f[k], K, step_f[k],
                            ~bend[k], opt.tolerance_px, opt.max_iterations, opt.shading)
        c[k], converged[k], residual[k], used[k] = fit.c, fit.converged, fit.residual, fit.used
        contrast[k] = fit.contrast
        # the residuals' correlation length is set in pixels (smoothing, interpolation, pixel
        # sharing), the grid's steps along u and v differ on a tilted board
        steps_px = step_f[k, None] * np.linalg.norm(Mf[k], axis=1)  # (k, 2): along u, along v
        lags = np.clip(np.round(opt.hac_lag_px / np.median(steps_px, axis=0)), 0, 6).astype(int)
        cov[k] = _covariance(fit.normal, fit.score, K, int(lags[1]), int(lags[0]))
        iterations += fit.iterations
    cov = cov * opt.sigma_scale**2
    cov = np.where(np.all(np.isfinite(cov), axis=(1, 2))[:, None, None], cov, np.inf)
    sigma = np.sqrt(np.maximum(np.trace(cov, axis1=1, axis2=2) / 2, 0.0))
    moved = np.linalg.norm(c - c_start, axis=1)
    ok = (finite & converged & np.isfinite(sigma) & (sigma < opt.max_sigma_px)
          & (moved < opt.max_move * sv[:, 1]) & (used >= _MIN_PAIRS) & np.all(np.isfinite(c), axis=1)
          & (contrast > opt.min_contrast))
    out = np.where(ok[:, None], c + origin, pts)
    cov[~ok] = np.inf
    return CornerRefinement(out, np.where(ok, sigma, np.inf), cov, ok, residual, iterations)


def _grid_size(k: float, opt: ModelRefineOptions) -> int:
    """Samples per side of a window grid: ``k`` rounded up to even, within the option's bounds."""
    out = int(np.clip(np.ceil(k), opt.grid_min, opt.grid_max))
    return out + out % 2


def _covariance(normal: np.ndarray, score: np.ndarray, K: int, lag_v: int, lag_u: int) -> np.ndarray:
    """Sandwich covariance ``A^-1 B A^-1`` of the corner position, (n, 2, 2).

    ``A = J^T W J``; ``B`` the covariance of the score ``J^T W r`` estimated from the residuals
    themselves with their correlation between neighbouring samples (a 2-D Bartlett-kernel HAC
    estimate, Newey & West 1987): samples closer than a pixel share pixels, and misfit (aliasing,
    JPEG blocks) is correlated along the edges. With independent residuals it is the usual
    ``s^2 (J^T W J)^-1`` with the corner's own residual variance ``s^2``. Only the rows of
    ``A^-1`` for the position are needed: the per-sample scores are projected on them first.
    """
    n, npar, _ = score.shape
    eye = np.eye(npar)[None]
    tr = np.trace(normal, axis1=1, axis2=2)[:, None, None]
    inv = np.full_like(normal, np.nan)
    good = np.all(np.isfinite(normal), axis=(1, 2)) & (tr[:, 0, 0] > 0)
    if good.any():
        try:
            inv[good] = np.linalg.inv(normal[good] + 1e-12 * tr[good] * eye)
        except np.linalg.LinAlgError:
            inv[good] = np.linalg.pinv(normal[good])
    h = np.matmul(inv[:, :2].astype(np.float32), score)  # (n, 2, half): position part of each score
    # each residual reads the image at s and at -s: scores whose samples sit across the centre line
    # from each other share pixels too (the rows next to v = 0, along an edge). On the full grid,
    # with every score also at its mirror position, all such pairs are neighbours, each counted
    # twice
    h = h.reshape(n, 2, K // 2, K)
    full = np.concatenate([h, h[:, :, ::-1, ::-1]], axis=2)
    return 0.5 * _hac(full, lag_v, lag_u)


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
