"""Levenberg-Marquardt on a bundle-adjustment Jacobian kept in block form.

A bundle adjustment's Jacobian is kept in block form (:class:`BlockJacobian`: dense columns of
the global parameters, one 6-column pose block per row) and the normal equations are solved by
eliminating the poses (the Schur complement; Triggs et al., "Bundle adjustment - a modern
synthesis", 2000, sec. 6.1), so memory and time grow linearly with the number of views: a
dense Jacobian of 500 views is ~2.4 GB and its ``J^T J`` minutes per iteration. The solves are
:func:`.bundle.bundle_adjust` (one camera) and :func:`.rig_bundle.rig_bundle_adjust` (the rig).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

#: residual given to a point that cannot be projected (behind a perspective camera)
_INVALID_RESIDUAL_PX = 1e3


@dataclass(frozen=True, eq=False)
class BlockJacobian:
    """A bundle-adjustment Jacobian: dense global columns, one 6-column pose block per row.

    ``globals_`` (R, G): derivatives of every residual row by the G global parameters (the
    first G entries of the parameter vector: intrinsics, rig); ``blocks`` (R, 6): by the six
    pose parameters of the row's own block ``row_block[i]`` (a view or an instant), whose
    columns in the parameter vector are ``cols[b]``; every other entry of J is zero.
    """

    globals_: np.ndarray
    blocks: np.ndarray
    row_block: np.ndarray
    cols: np.ndarray  # (B, 6) int
    n_params: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.globals_.shape[0], self.n_params

    def _sorted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        order = np.argsort(self.row_block, kind="stable")
        bounds = np.searchsorted(self.row_block[order], np.arange(self.cols.shape[0] + 1))
        return order, bounds[:-1], bounds[1:]

    def normal_equations(self, r: np.ndarray) -> _BlockSystem:
        """The blocks of ``J^T J`` and ``J^T r``."""
        order, lo, hi = self._sorted()
        G, P, rs = self.globals_[order], self.blocks[order], r[order]
        n_b, n_g = self.cols.shape[0], G.shape[1]
        W = np.zeros((n_b, n_g, 6))
        V = np.zeros((n_b, 6, 6))
        g_b = np.zeros((n_b, 6))
        for b in range(n_b):  # a few matrix products per view: linear in the views
            sl = slice(lo[b], hi[b])
            W[b] = G[sl].T @ P[sl]
            V[b] = P[sl].T @ P[sl]
            g_b[b] = P[sl].T @ rs[sl]
        return _BlockSystem(G.T @ G, W, V, G.T @ rs, g_b, self.cols)

    def marginal_information(self) -> np.ndarray:
        """``J^T J`` of the global parameters with the poses marginalised (Schur complement)."""
        sys_ = self.normal_equations(np.zeros(self.globals_.shape[0]))
        return sys_.U - np.einsum("bij,bkj->ik", sys_.W @ np.linalg.inv(sys_.V), sys_.W)

    def block_evidence(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What each block (a board view, an instant) says about the global parameters, its
        own pose eliminated: ``(A_b (B, G, G), g_b (B, G))``, the block's marginal information
        ``G_b^T G_b - W_b V_b^-1 W_b^T`` and score ``G_b^T r_b - W_b V_b^-1 P_b^T r_b`` at the
        residual rows ``r`` (their sums over the blocks are :meth:`marginal_information` and
        the marginal gradient)."""
        order, lo, hi = self._sorted()
        G, P, rs = self.globals_[order], self.blocks[order], r[order]
        n_b, n_g = self.cols.shape[0], G.shape[1]
        A, g = np.zeros((n_b, n_g, n_g)), np.zeros((n_b, n_g))
        for b in range(n_b):
            sl = slice(lo[b], hi[b])
            Gb, Pb = G[sl], P[sl]
            WVi = (Gb.T @ Pb) @ np.linalg.pinv(Pb.T @ Pb)  # a pose the block cannot fix: pinv
            A[b] = Gb.T @ Gb - WVi @ (Pb.T @ Gb)
            g[b] = Gb.T @ rs[sl] - WVi @ (Pb.T @ rs[sl])
        return A, g


@dataclass(frozen=True, eq=False)
class _BlockSystem:
    """``J^T J = [[U, W], [W^T, diag(V_b)]]`` and ``J^T r = [g_g, g_b]`` of a BlockJacobian."""

    U: np.ndarray
    W: np.ndarray
    V: np.ndarray
    g_g: np.ndarray
    g_b: np.ndarray
    cols: np.ndarray

    def diagonal(self) -> tuple[np.ndarray, np.ndarray]:
        return np.diag(self.U).copy(), np.diagonal(self.V, axis1=1, axis2=2).copy()

    def step(self, lam: float, d_g: np.ndarray, d_b: np.ndarray, n: int) -> np.ndarray:
        """``dx`` solving ``(J^T J + lam diag(d)) dx = -J^T r``, the poses eliminated first."""
        Vd = self.V + lam * (d_b[:, :, None] * np.eye(6)[None])
        Vi = np.linalg.inv(Vd)  # LinAlgError for a singular block, as np.linalg.solve
        dx = np.zeros(n)
        n_g = self.U.shape[0]
        if n_g:
            WVi = self.W @ Vi
            S = self.U + lam * np.diag(d_g) - np.einsum("bij,bkj->ik", WVi, self.W)
            rhs = -self.g_g + np.einsum("bij,bj->i", WVi, self.g_b)
            dg = np.linalg.solve(S, rhs)
            dx[:n_g] = dg
            dp = -np.einsum("bij,bj->bi", Vi, self.g_b + np.einsum("bij,i->bj", self.W, dg))
        else:
            dp = -np.einsum("bij,bj->bi", Vi, self.g_b)
        dx[self.cols] = dp
        return dx


@dataclass(frozen=True, eq=False)
class _LMResult:
    x: np.ndarray
    fun: np.ndarray
    jac: Any
    cost: float
    success: bool


def levenberg_marquardt(fun: Any, jac: Any, x0: np.ndarray, max_iter: int = 100,
                        rtol: float = 1e-12) -> _LMResult:
    """Levenberg-Marquardt on the normal equations with Marquardt's diagonal scaling.

    Bundle adjustment Jacobians are tall (thousands of residuals, hundreds of parameters):
    forming ``J^T J`` with BLAS costs a few milliseconds where MINPACK's unblocked QR of ``J``
    costs a few hundred (Marquardt 1963; Triggs et al., "Bundle adjustment - a modern
    synthesis", 2000, sec. 4).
    """
    # a few-hundred-parameter system: one BLAS thread is ~100x faster than several threads
    # fighting over two cores with the detection threads and OpenCV's own
    with threadpool_limits(limits=1, user_api="blas"):
        return _lm(fun, jac, x0, max_iter, rtol)


def _damped_solver(J: Any, r: np.ndarray) -> Callable[[float], np.ndarray]:
    """``lam -> dx`` solving ``(J^T J + lam diag(d)) dx = -J^T r``, ``d = diag(J^T J)``."""
    if isinstance(J, BlockJacobian):
        system = J.normal_equations(r)
        d_g, d_b = system.diagonal()
        floor = 1e-12 * max(float(max(d_g.max(initial=0.0), d_b.max(initial=0.0))), 1e-300)
        d_g, d_b = np.maximum(d_g, floor), np.maximum(d_b, floor)
        return lambda lam: system.step(lam, d_g, d_b, J.n_params)
    JtJ = J.T @ J
    g = J.T @ r
    d = np.maximum(np.diag(JtJ).copy(), 1e-12 * max(float(np.diag(JtJ).max()), 1e-300))
    return lambda lam: -np.linalg.solve(JtJ + lam * np.diag(d), g)


def _lm(fun: Any, jac: Any, x0: np.ndarray, max_iter: int, rtol: float) -> _LMResult:
    x = np.asarray(x0, dtype=np.float64).copy()
    r = fun(x)
    cost = float(r @ r)
    lam = 1e-4
    J = jac(x)
    success = False
    for _ in range(max_iter):
        solve = _damped_solver(J, r)
        improved = False
        while lam < 1e16:
            try:
                dx = solve(lam)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = x + dx
            r_new = fun(x_new)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                improved = True
                break
            lam *= 10
        if not improved:
            success = True  # no step decreases the cost: at the minimum to float precision
            break
        rel = (cost - c_new) / max(cost, 1e-300)
        step_small = float(np.linalg.norm(dx)) <= rtol * (float(np.linalg.norm(x)) + rtol)
        x, r, cost = x_new, r_new, c_new
        lam = max(lam / 10, 1e-12)
        J = jac(x)
        if rel < rtol or step_small:
            success = True
            break
    return _LMResult(x, r, J, 0.5 * cost, success)


def _block_jacobian(J_global: np.ndarray, J_pose: np.ndarray, row_weights: np.ndarray | None,
                    row_block: np.ndarray, cols: np.ndarray, n_params: int) -> BlockJacobian:
    """A :class:`BlockJacobian` from per-corner derivatives (M, 2, G) and (M, 2, 6): weighted
    like the residual rows, zero where a corner does not project (its residual is then the
    constant stand-in)."""
    G = J_global.reshape(2 * J_global.shape[0], J_global.shape[2])
    P = J_pose.reshape(2 * J_pose.shape[0], 6)
    if row_weights is not None:
        G, P = G * row_weights[:, None], P * row_weights[:, None]
    bad = ~(np.all(np.isfinite(G), axis=1) & np.all(np.isfinite(P), axis=1))
    bad = np.repeat(np.any(bad.reshape(-1, 2), axis=1), 2)
    G[bad], P[bad] = 0.0, 0.0
    return BlockJacobian(np.ascontiguousarray(G), np.ascontiguousarray(P), row_block, cols,
                         n_params)


def _solved_rows(fun: np.ndarray) -> np.ndarray:
    """The weighted residual rows of a solve, with the stand-in of a corner that cannot
    project set to 0 (its Jacobian rows are 0: it carries no evidence)."""
    r = fun.reshape(-1, 2).copy()
    r[np.any(r == _INVALID_RESIDUAL_PX, axis=1) | ~np.all(np.isfinite(r), axis=1)] = 0.0
    return r.ravel()
