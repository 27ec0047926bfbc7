"""Covariances of a bundle adjustment's global parameters (intrinsics, rig), the poses
marginalised: the weights' prediction (:func:`intrinsics_covariance`, :func:`scaled_inverse`),
the cluster-robust one from the spread of the blocks' evidence (:func:`cluster_covariance`),
and the one a solve reports, the two mixed by the blocks' share of evidence
(:func:`solve_covariance`). :func:`embed_covariance` places one over the free parameters among
all of a model's (:func:`.bundle.free_intrinsics`).
"""

from __future__ import annotations

import numpy as np

from .block_solver import BlockJacobian
from .bundle import BundleResult


def embed_covariance(cov: np.ndarray, free: np.ndarray, n: int) -> np.ndarray:
    """(n, n): a covariance over the ``free`` parameters, zero rows and columns for the held."""
    out = np.zeros((n, n))
    out[np.ix_(free, free)] = cov
    return out


def cluster_covariance(jac: BlockJacobian, r: np.ndarray) -> np.ndarray:
    """Covariance (G, G) of a solve's global parameters from the spread of its blocks' evidence
    (cluster-robust, each block's leverage corrected for).

    Block b (a view of the board, or an instant of the rig: what has its own pose) brings the
    information ``A_b`` and the score ``g_b`` at the weighted residual rows ``r`` the solve
    minimised, its pose eliminated (:meth:`BlockJacobian.block_evidence`). The sandwich
    ``A^-1 (sum_b g_b g_b^T) A^-1`` [White, Econometrica 1980; Liang & Zeger, Biometrika 1986]
    assumes only that blocks are independent: not that the weights (the detector's corner
    sigmas) are right, nor one noise level for all corners, nor independent corners within a
    view, nor Gaussian tails (the Huber weights are in ``jac`` and ``r``); the residual's own
    scale is not used. A residual is smaller than the error it stands for by the block's
    share of the fit (its leverage, a few tenths with a dozen views), so each score is first
    scaled up by ``(I - H_b)^-1/2``, ``H_b`` the block's hat matrix: in the parameters,
    ``A^1/2 (I - B_b)^-1/2 A^-1/2`` with ``B_b = A^-1/2 A_b A^-1/2`` (the bias-reduced CR2
    estimator of Bell & McCaffrey, Surv. Methodol. 2002, unbiased when the weights are right).
    The delete-one jackknife (CR3, ``(I - B_b)^-1``) over-corrects wherever one block carries
    a direction nearly alone, as the rational model's nearly collinear coefficients do (3x too
    large there, measured).
    """
    return _cr2(*_informative(*jac.block_evidence(r)))


def _informative(A_b: np.ndarray, g_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The blocks that say something of the global parameters (an instant that only the
    camera without free globals saw is no sample of them)."""
    said = np.any(A_b != 0.0, axis=(1, 2))
    return A_b[said], g_b[said]


def _cr2(A_b: np.ndarray, g_b: np.ndarray) -> np.ndarray:
    """:func:`cluster_covariance` from the blocks' information and scores."""
    A = A_b.sum(axis=0)
    d = np.sqrt(np.clip(np.diag(A), 1e-300, None))  # Jacobi scaling, as scaled_inverse
    scale = np.outer(d, d)
    w, V = np.linalg.eigh(A / scale)
    w = np.clip(w, w.max() * 1e-15, None)
    root, inv_root = (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T
    meat = np.zeros_like(A)
    for Ab, gb in zip(A_b, g_b, strict=True):
        lev, U = np.linalg.eigh(inv_root @ (Ab / scale) @ inv_root)
        lev = np.clip(lev, 0.0, 1.0 - 1e-9)  # 1: a direction this block alone determines
        adj = root @ ((U / np.sqrt(1.0 - lev)) @ (U.T @ (inv_root @ (gb / d))))
        meat += np.outer(adj, adj)
    bread = inv_root @ inv_root
    return (bread @ meat @ bread) / scale


def solve_covariance(jac: BlockJacobian, r: np.ndarray, model: np.ndarray) -> np.ndarray:
    """The covariance a solve reports: the cluster-robust one (:func:`cluster_covariance`)
    shrunk towards ``model``, the one its weights predict, by the clusters' share of evidence.

    The cluster estimate is unbiased whatever the weights, but it is estimated from B blocks
    (views, instants) for G parameters: about ``B - G`` degrees of freedom, so with a dozen
    views it can be far too small in some direction (a real capture of 13 views: the principal
    point's 1-sigma halved, measured). The model's is exact when the weights are right and
    has the residual's many degrees of freedom. The report is
    ``w C_cluster + (1 - w) C_model``, ``w = (B - G) / B`` clipped to [0, 1]: with many views
    the data's own spread, with as few views as parameters the weights' prediction.
    """
    A_b, g_b = _informative(*jac.block_evidence(r))
    w = float(np.clip((A_b.shape[0] - model.shape[0]) / max(A_b.shape[0], 1), 0.0, 1.0))
    if w == 0.0:
        return model
    return w * _cr2(A_b, g_b) + (1.0 - w) * model


def intrinsics_covariance(result: BundleResult, sigma_px: float) -> np.ndarray:
    """Covariance of the intrinsics, ``sigma^2 (J^T J)^-1`` marginalised over the poses (the
    model's: right when each corner's noise is ``sigma_px`` over its weight)."""
    # Schur complement of the pose block: marginal information of the intrinsics
    info = result.jac.marginal_information()
    return sigma_px**2 * scaled_inverse(info)


def scaled_inverse(info: np.ndarray) -> np.ndarray:
    """``info^-1`` of a symmetric information matrix, inverted after Jacobi scaling.

    The parameters differ by orders of magnitude (fx ~ 2000 px, k6 ~ 1) and a rational model's
    coefficients are nearly collinear, so the raw matrix can be too ill-conditioned for float64;
    scaled to a unit diagonal it inverts accurately (the inverse is then scaled back).
    """
    d = np.sqrt(np.clip(np.diag(info), 1e-300, None))
    return np.linalg.inv(info / np.outer(d, d)) / np.outer(d, d)
