"""The residuals of one camera's fit binned in cells, over the image (:func:`image_cells`,
:class:`ImageField`) and over the board (:func:`board_cells`, :class:`BoardField`): each
cell's estimate, its covariance and its significance, the fields that
:func:`.misfit.compute_misfit` checks.

Views are the independent units (a view's corners share its pose and its frame). Each cell's
covariance is the cluster-robust one over its views [Liang & Zeger, Biometrika 1986] shrunk
towards the corners' noise model as the views are few, as :func:`.covariance.solve_covariance`
does: ``w C_views + (1 - w) C_noise``, ``w = (G - p) / G`` for G views (their effective number,
``(sum n_v)^2 / sum n_v^2`` for n_v corners each) and p parameters. A cell's significance is
the normal deviate with the two-sided tail probability of ``m^T C^-1 m`` (``m`` its mean, p
components), referred to F(p, nu) with Satterthwaite's degrees of freedom of the shrunk
estimate under the null, where both parts estimate the same variance and only the views'
has sampling error: ``nu = (G - 1) / w^2`` [Satterthwaite, Biometrics Bulletin 1946] (its
sample form, with the estimated variances, lets a cell whose views agree by chance claim many
degrees of freedom, or a consistent pattern claim few: a 0.48 px pattern at 13 standard
errors read 2 sigma): so "3 sigma" aims at the false-alarm rate of a 1-D 3-sigma deviation
(0.27%) for a 2-vector and a 3-vector alike, and few views do not make a pattern of chance (a
chi-square reference made 3-sigma cells 5-10x too common with 3-10 views per cell on exact
corners). Measured on the sample capture's poses with 0.3 px white noise and the right model
(50 draws a camera): 0.04-0.07% of image cells past 3 sigma (a fit's residuals are a little
smaller than its noise), 0.46-0.63% of board cells (their tail is heavier: 0.1-0.2% past 3.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import f as f_dist
from scipy.stats import norm

from ..geometry.poses import rotation_from_rotvec
from .intrinsics import IntrinsicsResult


# ------------------------------------------------------------------ the corners
@dataclass(frozen=True, eq=False)
class Corners:
    """The corners one fit used (inliers of the views it kept), flattened: ``pixel`` (M, 2)
    detected, ``residual`` (M, 2) projected - detected px, ``view`` (M,), ``board`` (M, 3) the
    board point as fitted (m; on the fitted sag when the board was bent), ``sigma2`` (M,) each
    corner's noise variance per axis (px^2: the fit's scale over its weight), ``A`` (M, 2, 3)
    ``d pixel / d board point`` (px / m)."""

    pixel: np.ndarray
    residual: np.ndarray
    view: np.ndarray
    board: np.ndarray
    sigma2: np.ndarray
    A: np.ndarray
    #: (M, 2, 6) ``d pixel / d (view rotation, view translation)``, the rotation a small one
    #: about the camera's axes (px / rad, px / m)
    P: np.ndarray

    @classmethod
    def of(cls, result: IntrinsicsResult) -> Corners:
        fit, obs = result.fit, result.observations
        used = (fit.inlier & fit.view_used[obs.view] & np.all(np.isfinite(fit.residuals), axis=1)
                & (fit.weights > 0))
        view = obs.view[used]
        board = obs.board_points(fit.sag_m)[used]
        R = rotation_from_rotvec(np.nan_to_num(fit.rvecs))
        X = np.einsum("mij,mj->mi", R[view], board) + fit.tvecs[view]
        _, J_point, _ = result.camera.project_with_jacobians(X)
        cross = np.zeros((X.shape[0], 3, 3))  # d (w x X) / d w = -[X]x
        cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = X[:, 2], -X[:, 1], X[:, 0]
        cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = -X[:, 2], X[:, 1], -X[:, 0]
        return cls(obs.image_points[used], fit.residuals[used], view, board,
                   (fit.scale / fit.weights[used]) ** 2, J_point @ R[view],
                   np.concatenate([J_point @ cross, J_point], axis=2))


# ------------------------------------------------------------------ statistics per cell
@dataclass(frozen=True, eq=False)
class CellStats:
    """One estimate per cell (C cells) with its covariance and significance: ``mean`` (C, p),
    ``cov`` (C, p, p) the shrunk covariance (see the module docstring), ``sigma`` (C,) the
    equivalent normal deviate, ``corners`` and ``views`` (C,) counts; NaN where empty."""

    mean: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    corners: np.ndarray
    views: np.ndarray
    tail: np.ndarray  # (C,) two-sided tail probability of each cell (NaN where empty)


def _cluster_sums(cell: np.ndarray, view: np.ndarray, scores: np.ndarray, n_cells: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cell: ``sum_v s_v s_v^T`` of the scores summed over each view's corners in the cell
    (times ``G / (G - p)`` for the p components each cell estimates, the small-sample factor
    of a cluster-robust covariance: ``G / (G - 1)`` made 4-sigma board cells of noise), the
    views G and their effective number
    ``(sum n_v)^2 / sum n_v^2``."""
    n_views = int(view.max()) + 1
    pair, inv = np.unique(cell * n_views + view, return_inverse=True)
    s = np.zeros((pair.size, scores.shape[1]))
    np.add.at(s, inv, scores)
    pair_cell = pair // n_views
    meat = np.zeros((n_cells, scores.shape[1], scores.shape[1]))
    np.add.at(meat, pair_cell, s[:, :, None] * s[:, None, :])
    groups = np.bincount(pair_cell, minlength=n_cells)
    size = np.bincount(inv, minlength=pair.size).astype(np.float64)
    tot, sq = np.bincount(pair_cell, size, n_cells), np.bincount(pair_cell, size * size, n_cells)
    effective = np.where(sq > 0, tot * tot / np.maximum(sq, 1e-300), 0.0)
    g = groups.astype(np.float64)
    p = scores.shape[1]
    return meat * (g / np.maximum(g - p, 1))[:, None, None], groups, effective


def _quadratic(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``mean^T cov^-1 mean`` per cell (pseudo-inverse: a direction the cell does not measure
    says nothing); NaN for an empty cell."""
    out = np.full(mean.shape[0], np.nan)
    ok = np.all(np.isfinite(mean), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    if ok.any():
        out[ok] = np.einsum("ni,nij,nj->n", mean[ok], np.linalg.pinv(cov[ok], hermitian=True),
                            mean[ok])
    return out


def _stats(mean: np.ndarray, views_cov: np.ndarray, noise_cov: np.ndarray, corners: np.ndarray,
           groups: np.ndarray, effective: np.ndarray) -> CellStats:
    """The shrunk covariance and the significance of each cell (the module docstring)."""
    p = mean.shape[1]
    w = np.clip((effective - p) / np.maximum(effective, 1e-300), 0.0, 1.0)
    cov = w[:, None, None] * views_cov + (1.0 - w[:, None, None]) * noise_cov
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # the views' part carries all the sampling error: 2 E[C]^2 / Var(C) under the null
        # (both parts then estimate the same variance)
        nu = np.where(w > 0, np.minimum((effective - 1) / np.maximum(w * w, 1e-300), 1e9), 1e9)
        tail = f_dist.sf(_quadratic(mean, cov) / p, p, nu)
    sigma = normal_deviate(tail)
    empty = corners == 0
    mean, cov, tail = mean.copy(), cov.copy(), np.asarray(tail, dtype=np.float64).copy()
    mean[empty], cov[empty], sigma[empty], tail[empty] = np.nan, np.nan, np.nan, np.nan
    return CellStats(mean, cov, sigma, corners, groups, tail)


def normal_deviate(tail: np.ndarray) -> np.ndarray:
    """The normal deviate of a two-sided tail probability (NaN stays NaN)."""
    tail = np.asarray(tail, dtype=np.float64)
    return np.where(np.isfinite(tail), norm.isf(np.clip(tail, 1e-300, 1.0) / 2.0), np.nan)


def image_cells(c: Corners, residual: np.ndarray, cell: np.ndarray, n_cells: int) -> CellStats:
    """The mean residual (px) of each image cell (``cell`` (M,) each corner's)."""
    n = np.bincount(cell, minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.stack([np.bincount(cell, residual[:, k], n_cells) for k in (0, 1)], axis=1) / n[:, None]
        meat, groups, eff = _cluster_sums(cell, c.view, residual - np.nan_to_num(mean[cell]), n_cells)
        n2 = (n * n)[:, None, None].astype(np.float64)
        views_cov = meat / n2
        noise_cov = (np.bincount(cell, c.sigma2, n_cells)[:, None, None] / n2) * np.eye(2)
    return _stats(mean, views_cov, noise_cov, n, groups, eff)


def pinv3(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pseudo-inverse, unmeasured part) of each symmetric (3, 3) information: a direction it
    does not measure (below 1e-9 of its largest eigenvalue) gets no estimate and a variance of
    1 m^2 (unknown)."""
    w, V = np.linalg.eigh(H)
    measured = w > 1e-9 * np.maximum(w[:, -1:], 1e-300)
    inv_w = np.where(measured, 1.0 / np.maximum(w, 1e-300), 0.0)
    return (np.einsum("nik,nk,njk->nij", V, inv_w, V),
            np.einsum("nik,nk,njk->nij", V, (~measured).astype(np.float64), V))


def board_cells(c: Corners, residual: np.ndarray, cell: np.ndarray, n_cells: int
                ) -> tuple[CellStats, np.ndarray]:
    """The board displacement (m) that best explains each board cell, and the pixels it moves
    each corner (M, 2): least squares ``min sum |r + A delta|^2`` (a residual is projected -
    detected, so the true board point is at ``X + delta``)."""
    H = np.zeros((n_cells, 3, 3))
    np.add.at(H, cell, np.einsum("mki,mkj->mij", c.A, c.A))
    b = np.zeros((n_cells, 3))
    np.add.at(b, cell, np.einsum("mki,mk->mi", c.A, residual))
    Hi, unknown = pinv3(H)
    delta = -np.einsum("nij,nj->ni", Hi, b)
    moved = np.einsum("mij,mj->mi", c.A, delta[cell])
    meat, groups, eff = _cluster_sums(cell, c.view, np.einsum("mki,mk->mi", c.A, residual + moved),
                                      n_cells)
    noise = np.zeros((n_cells, 3, 3))
    np.add.at(noise, cell, c.sigma2[:, None, None] * np.einsum("mki,mkj->mij", c.A, c.A))
    n = np.bincount(cell, minlength=n_cells)
    return _stats(delta, Hi @ meat @ Hi + unknown, Hi @ noise @ Hi + unknown, n, groups, eff), moved


# ------------------------------------------------------------------ the fields
@dataclass(frozen=True, eq=False)
class ImageField:
    """The residuals binned over the image: cell centres ``x_px`` (C,), ``y_px`` (R,) and the
    cells' :class:`CellStats` as (R, C, ...) arrays: ``mean_px`` (R, C, 2) mean residual
    (projected - detected), ``cov_px2`` its covariance, ``sigma``, ``corners``, ``views``."""

    cell_px: tuple[float, float]
    x_px: np.ndarray
    y_px: np.ndarray
    mean_px: np.ndarray
    cov_px2: np.ndarray
    sigma: np.ndarray
    sigma_check: np.ndarray  # (R, C) the significance referred to the number of cells
    corners: np.ndarray
    views: np.ndarray

    @property
    def norm_px(self) -> np.ndarray:
        """(R, C) length of each cell's mean residual, px."""
        return np.linalg.norm(self.mean_px, axis=2)

    @property
    def se_px(self) -> np.ndarray:
        """(R, C) the mean's standard error per axis (RMS of the two), px."""
        return np.sqrt(np.trace(self.cov_px2, axis1=2, axis2=3) / 2.0)


@dataclass(frozen=True, eq=False)
class BoardField:
    """The residuals expressed on the board: the displacement of the board's points (true
    minus fitted, board axes: +z away from a camera that sees the print, as the sag of
    :mod:`..geometry.board`) that explains each cell of ``cell_m`` a side.

    Cell centres ``x_m`` (C,), ``y_m`` (R,) on the board (m); per cell (R, C): ``delta_mm``
    (R, C, 3), ``cov_mm2`` (R, C, 3, 3), ``sigma`` the significance of the whole displacement,
    ``px`` the pixels it moves (RMS over the cell's corners), ``px_z`` those of its z part,
    ``corners``, ``views``.
    """

    cell_m: float
    x_m: np.ndarray
    y_m: np.ndarray
    delta_mm: np.ndarray
    cov_mm2: np.ndarray
    sigma: np.ndarray
    sigma_check: np.ndarray  # (R, C) the significance referred to the number of cells
    px: np.ndarray
    px_z: np.ndarray
    corners: np.ndarray
    views: np.ndarray

    @property
    def std_mm(self) -> np.ndarray:
        """(R, C, 3) 1-sigma of each component, mm."""
        return np.sqrt(np.maximum(np.diagonal(self.cov_mm2, axis1=2, axis2=3), 0.0))


def image_grid(c: Corners, size: tuple[int, int], cell_px: float
                ) -> tuple[np.ndarray, tuple[int, int], tuple[float, float]]:
    """(each corner's cell, (rows, cols), (cell width, height) px) of cells of ~``cell_px``."""
    w, h = size
    cols, rows = max(1, round(w / cell_px)), max(1, round(h / cell_px))
    cw, ch = w / cols, h / rows
    ci = np.clip(((c.pixel[:, 0] + 0.5) / cw).astype(int), 0, cols - 1)
    ri = np.clip(((c.pixel[:, 1] + 0.5) / ch).astype(int), 0, rows - 1)
    return ri * cols + ci, (rows, cols), (cw, ch)


def square_size_m(points: np.ndarray) -> float:
    """A board's square size (m): the smallest spacing of its corners along x or y."""
    gaps = [np.diff(np.unique(np.round(points[:, k], 9))) for k in (0, 1)]
    gaps = np.concatenate([g[g > 1e-6] for g in gaps])
    return float(gaps.min()) if gaps.size else float("nan")


def board_grid(c: Corners, extent_m: np.ndarray, step_m: float
                ) -> tuple[np.ndarray, tuple[int, int]]:
    """(each corner's cell, (rows, cols)) of cells of ``step_m`` over the printed board."""
    cols, rows = (int(np.floor(extent_m[k] / step_m + 1e-6)) + 1 for k in (0, 1))
    ci = np.clip(np.floor(c.board[:, 0] / step_m + 1e-6).astype(int), 0, cols - 1)
    ri = np.clip(np.floor(c.board[:, 1] / step_m + 1e-6).astype(int), 0, rows - 1)
    return ri * cols + ci, (rows, cols)


def moved_rms(moved: np.ndarray, cell: np.ndarray, n_cells: int) -> np.ndarray:
    """(n_cells,) RMS length of the corners' (M, 2) pixel moves per cell (NaN where empty)."""
    n = np.bincount(cell, minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.bincount(cell, np.sum(moved * moved, axis=1), n_cells) / n)
