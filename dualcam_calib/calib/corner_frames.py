"""Each corner's local board frame, from its neighbours in the board grid.

The symmetry cost of :mod:`.corners` samples a window laid out in board squares around each
corner; these functions give the warp from board squares to pixels that lays it out, fitted to
the detected (first pass) or refined (second pass) neighbouring corners, and on a ChArUco board
which sample pairs of the window are symmetric at all.
"""

from __future__ import annotations

import contextlib

import numpy as np

from ..io.targets import CharucoSpec, TargetSpec
from .corner_symmetry import solve_batched

#: grid offsets (du, dv) of the 8-neighbourhood, board squares
_OFFSETS = np.array([(du, dv) for dv in (-1, 0, 1) for du in (-1, 0, 1) if du or dv], dtype=np.float64)


#: grid offsets of the 5x5 neighbourhood without the centre, board squares
OFFSETS2 = np.array([(du, dv) for dv in range(-2, 3) for du in range(-2, 3) if du or dv], dtype=np.float64)


def neighbours(ids: np.ndarray, target: TargetSpec, offsets: np.ndarray = _OFFSETS) -> np.ndarray:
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


def white_quadrant(ids: np.ndarray, target: CharucoSpec) -> np.ndarray:
    """(N,) True where the quadrant u > 0, v > 0 of the corner (a square of the board) is white.

    The white squares are those holding markers; their parity is read off marker 0.
    """
    obj = np.asarray(target.board().getObjPoints()[0], dtype=np.float64).reshape(-1, 3)
    centre = obj[:, :2].mean(axis=0) / target.square_size_m
    parity = int(np.floor(centre[0]) + np.floor(centre[1])) % 2
    nx = target.inner_corners[0]
    # inner corner (i, j) sits at board point (i + 1, j + 1) squares: that square is its u, v > 0
    return ((ids % nx + ids // nx) % 2) == parity


def homography_frames(points: np.ndarray, nb: np.ndarray | None, spacing: np.ndarray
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
    sol = solve_batched(AtA[good], np.matmul(np.transpose(A[good], (0, 2, 1)), y[good][..., None])[..., 0])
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


def quadratic_frames(points: np.ndarray, nb: np.ndarray, usable: np.ndarray,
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
        o = OFFSETS2.astype(np.int64)

        def side(du: int, dv: int) -> np.ndarray:
            i1 = np.nonzero((o[:, 0] == du) & (o[:, 1] == dv))[0][0]
            i2 = np.nonzero((o[:, 0] == 2 * du) & (o[:, 1] == 2 * dv))[0][0]
            return have2[:, i1] & have2[:, i2]

        axis_u = edge4 | side(1, 0) | side(-1, 0) | (have2[:, 11] & have2[:, 12])
        axis_v = edge4 | side(0, 1) | side(0, -1) | (have2[:, 7] & have2[:, 16])
        border = ~edge4 & axis_u & axis_v & usable
        sol[border] = fit(nb2, OFFSETS2, border)[border]
    fitted = np.all(np.isfinite(sol), axis=(1, 2))
    M = np.transpose(sol[:, 0:2, :], (0, 2, 1))  # (N, 2, 2): column j = d x / d s_j
    Q = np.transpose(sol[:, 2:5, :], (0, 2, 1))  # (N, 2, 3)
    return M, Q, fitted


def charuco_mask(s: np.ndarray, quadrant_white: np.ndarray, target: CharucoSpec,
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
