"""Bundle adjustment of one camera's intrinsics and board poses (Levenberg-Marquardt).

The residual is the reprojection error in pixels of every observed board corner,
``camera.project(R_v @ X + t_v) - observed`` for view ``v``; its Jacobian is analytic, the chain
rule through :meth:`CameraModel.project_with_jacobians` and the rotation's derivative
(:func:`..geometry.poses.rotated_jacobian`): one projection per Jacobian where central
differences cost ``2 * (n_intrinsics + 6)`` (tests check it against them).
The Jacobian is kept in block form (:class:`BlockJacobian`) and the normal equations are
solved by eliminating the poses (the Schur complement; Triggs et al., "Bundle adjustment - a
modern synthesis", 2000, sec. 6.1), so memory and time grow linearly with the number of views:
a dense Jacobian of 500 views is ~2.4 GB and its ``J^T J`` minutes per iteration.

Parameters are ``[fx, fy, cx, cy, distortion...]`` followed by ``[rvec, tvec]`` per view
(Rodrigues vectors, metres). Skew is fixed at zero.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import CalibrationError
from ..geometry.board import sag_basis
from ..geometry.camera import DISTORTION_NAMES, CameraModel
from ..geometry.poses import rotated_jacobian, rotation_from_rotvec

#: residual given to a point that cannot be projected (behind a perspective camera)
_INVALID_RESIDUAL_PX = 1e3


def intrinsic_names(model: str) -> tuple[str, ...]:
    """Names of the intrinsic parameters in solver order."""
    return ("fx", "fy", "cx", "cy", *DISTORTION_NAMES[model])


#: intrinsic parameters (indices into ``fx, fy, cx, cy, distortion``) a model's fit holds at
#: the start's values: OpenCV's rational terms k4..k6 beside the thin prism, which a lens of
#: moderate field cannot tell from k1..k3 (the normalised information's condition number is
#: ~1e10 with them, ~1e2 without: the fit then wanders along them, measured) - OpenCV's own
#: CALIB_THIN_PRISM_MODEL without CALIB_RATIONAL_MODEL. A file may carry them; it maps so.
_HELD = {"opencv-thinprism": (9, 10, 11), "opencv-tilted": (9, 10, 11)}


def free_intrinsics(model: str) -> np.ndarray:
    """Indices of the intrinsic parameters a fit of ``model`` solves (the others are held)."""
    n = 4 + len(DISTORTION_NAMES[model])
    return np.array([i for i in range(n) if i not in _HELD.get(model, ())], dtype=np.intp)


def embed_covariance(cov: np.ndarray, free: np.ndarray, n: int) -> np.ndarray:
    """(n, n): a covariance over the ``free`` parameters, zero rows and columns for the held."""
    out = np.zeros((n, n))
    out[np.ix_(free, free)] = cov
    return out


def _filled(theta0: np.ndarray, free: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``theta0`` with its ``free`` entries set to ``values``."""
    theta = theta0.copy()
    theta[free] = values
    return theta


def camera_from_params(model: str, size: tuple[int, int], theta: np.ndarray) -> CameraModel:
    """CameraModel from the solver's intrinsic vector ``[fx, fy, cx, cy, D...]``."""
    K = np.array([[theta[0], 0.0, theta[2]], [0.0, theta[1], theta[3]], [0.0, 0.0, 1.0]])
    return CameraModel(model, size[0], size[1], K, theta[4:])


def params_from_camera(camera: CameraModel) -> np.ndarray:
    return np.concatenate([[camera.fx, camera.fy, camera.cx, camera.cy], camera.distortion])


@dataclass(frozen=True, eq=False)
class Observations:
    """All corners of all views of one camera, flattened.

    ``view`` (M,) view index of each corner; ``object_points`` (M, 3) board coordinates (m);
    ``image_points`` (M, 2) detected pixels; ``corner_id`` (M,) target corner ids;
    ``sigma_px`` (M,) each corner's standard deviation per axis from the detector (None when
    the detector gave none: every corner then counts alike); ``sag_basis`` (M, 2) the board
    shape's two parabolas at each corner (:func:`..geometry.board.sag_basis`; None when the
    board's size is not known: it is then flat).
    """

    view: np.ndarray
    object_points: np.ndarray
    image_points: np.ndarray
    corner_id: np.ndarray
    n_views: int
    sigma_px: np.ndarray | None = None
    sag_basis: np.ndarray | None = None

    @classmethod
    def from_views(cls, object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray],
                   corner_ids: Sequence[np.ndarray] | None = None,
                   sigmas: Sequence[np.ndarray | None] | None = None,
                   board_size_m: tuple[float, float] | None = None) -> Observations:
        if len(object_points) != len(image_points):
            raise CalibrationError("object and image point lists differ in length")
        views = [np.full(len(p), i) for i, p in enumerate(image_points)]
        ids = corner_ids if corner_ids is not None else [np.arange(len(p)) for p in image_points]
        sigma = None
        if sigmas is not None and all(sg is not None for sg in sigmas) and len(sigmas) == len(image_points):
            sigma = np.concatenate([np.asarray(sg, np.float64).reshape(-1) for sg in sigmas])
        obj = np.concatenate([np.asarray(o, np.float64).reshape(-1, 3) for o in object_points])
        return cls(
            np.concatenate(views).astype(np.int64),
            obj,
            np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]),
            np.concatenate([np.asarray(i).reshape(-1) for i in ids]).astype(np.int64),
            len(image_points),
            sigma,
            None if board_size_m is None else sag_basis(obj, board_size_m),
        )

    def subset(self, keep: np.ndarray) -> Observations:
        """Corners where ``keep`` (M,) is true; views are renumbered 0..V'-1 in order."""
        used = np.unique(self.view[keep])
        remap = np.full(self.n_views, -1)
        remap[used] = np.arange(used.size)
        return Observations(remap[self.view[keep]], self.object_points[keep],
                            self.image_points[keep], self.corner_id[keep], used.size,
                            None if self.sigma_px is None else self.sigma_px[keep],
                            None if self.sag_basis is None else self.sag_basis[keep])

    def board_points(self, sag_m: np.ndarray | None) -> np.ndarray:
        """(M, 3) each corner on the board bent by ``sag_m`` (2,) metres (flat: None or 0)."""
        if sag_m is None or self.sag_basis is None or not np.any(sag_m):
            return self.object_points
        pts = self.object_points.copy()
        pts[:, 2] += self.sag_basis @ np.asarray(sag_m, dtype=np.float64)
        return pts


def project_views(camera: CameraModel, rvecs: np.ndarray, tvecs: np.ndarray,
                  obs: Observations, sag_m: np.ndarray | None = None) -> np.ndarray:
    """Projected pixels (M, 2) of every observed corner (on the board bent by ``sag_m``)."""
    R = rotation_from_rotvec(rvecs)
    X = np.einsum("mij,mj->mi", R[obs.view], obs.board_points(sag_m)) + tvecs[obs.view]
    return camera.project(X)


@dataclass(frozen=True, eq=False)
class BundleResult:
    """Solution of :func:`bundle_adjust`; ``jac`` is the (2M, n) Jacobian at the solution (block form)."""

    camera: CameraModel
    rvecs: np.ndarray
    tvecs: np.ndarray
    residuals: np.ndarray  # (M, 2) projected - observed, px; NaN where a corner cannot project
    jac: BlockJacobian
    n_intrinsics: int
    cost: float
    success: bool
    #: (2M,) the weighted residual rows the solve minimised, in ``jac``'s row order (0 where a
    #: corner cannot project: its Jacobian rows are 0 too)
    weighted: np.ndarray | None = None
    #: (2,) the board's sag (m), fitted (``jac``'s two global columns after the intrinsics) or
    #: held; None: flat
    sag_m: np.ndarray | None = None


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


def bundle_adjust(camera0: CameraModel, rvecs0: np.ndarray, tvecs0: np.ndarray,
                  obs: Observations, fix_intrinsics: bool = False, max_nfev: int = 200,
                  weights: np.ndarray | None = None, sag_m: np.ndarray | None = None,
                  fit_sag: bool = False) -> BundleResult:
    """Minimise the squared reprojection error over intrinsics (unless fixed) and poses.

    ``weights`` (M,): each corner's residual is multiplied by its weight (1 / its standard
    deviation, times a robust factor), so the solve is the weighted least squares of
    maximum likelihood for Gaussian corner noise of those sizes; ``residuals`` stay in px.
    ``sag_m`` (2,): the board's shape (:mod:`..geometry.board`), held unless ``fit_sag``, which
    solves it too (from ``sag_m`` or flat; it needs ``obs.sag_basis``): two global parameters
    after the intrinsics, shared by every view (one physical board).
    """
    model, size = camera0.model, camera0.image_size
    theta0 = params_from_camera(camera0)
    free = np.arange(0) if fix_intrinsics else free_intrinsics(model)
    n_int = free.size
    if fit_sag and obs.sag_basis is None:
        raise CalibrationError("the board's shape cannot be fitted without its size")
    n_sag = 2 if fit_sag else 0
    sag0 = np.zeros(2) if sag_m is None else np.asarray(sag_m, dtype=np.float64).reshape(2)
    n_glob = n_int + n_sag
    V, M = obs.n_views, obs.view.size
    if M < 4 * V:
        raise CalibrationError(f"too few corners ({M}) for {V} views")
    x0 = np.concatenate([theta0[free], sag0[:n_sag], np.asarray(rvecs0).ravel(),
                         np.asarray(tvecs0).ravel()])
    w = None if weights is None else np.repeat(np.asarray(weights, dtype=np.float64).reshape(M), 2)

    def unpack(x: np.ndarray) -> tuple[CameraModel, np.ndarray, np.ndarray, np.ndarray]:
        cam = camera0 if fix_intrinsics else camera_from_params(model, size, _filled(theta0, free, x[:n_int]))
        sag = x[n_int:n_glob] if fit_sag else sag0
        rv = x[n_glob:n_glob + 3 * V].reshape(V, 3)
        tv = x[n_glob + 3 * V:].reshape(V, 3)
        return cam, sag, rv, tv

    def fun(x: np.ndarray) -> np.ndarray:
        try:
            cam, sag, rv, tv = unpack(x)
        except Exception:  # an invalid step (e.g. negative focal): make it expensive
            return np.full(2 * M, _INVALID_RESIDUAL_PX)
        r = (project_views(cam, rv, tv, obs, sag) - obs.image_points).ravel()
        if w is not None:
            r = r * w
        r[~np.isfinite(r)] = _INVALID_RESIDUAL_PX
        return r

    views = np.arange(V)
    pose_cols = n_glob + np.stack([3 * views, 3 * views + 1, 3 * views + 2, 3 * V + 3 * views,
                                   3 * V + 3 * views + 1, 3 * V + 3 * views + 2], axis=1)
    row_view = np.repeat(obs.view, 2)

    def jac(x: np.ndarray) -> BlockJacobian:
        cam, sag, rv, tv = unpack(x)
        R = rotation_from_rotvec(rv)
        RX = np.einsum("mij,mj->mi", R[obs.view], obs.board_points(sag))
        _, J_point, J_intr = cam.project_with_jacobians(RX + tv[obs.view])
        # a corner depends on its own view's pose only: (rvec, tvec) -> 6 columns per row
        J_pose = np.concatenate(
            [J_point @ rotated_jacobian(rv, R, RX, obs.view), J_point], axis=2)
        J_glob = J_intr[:, :, free]
        if fit_sag:  # d X / d sag_k = R_v e_z basis_k
            J_sag = (J_point @ R[obs.view][:, :, 2:3]) * obs.sag_basis[:, None, :]
            J_glob = np.concatenate([J_glob, J_sag], axis=2)
        return _block_jacobian(J_glob, J_pose, w, row_view, pose_cols, x.size)

    res = levenberg_marquardt(fun, jac, x0, max_iter=max_nfev)
    cam, sag, rv, tv = unpack(res.x)
    # the solver's stand-in for an unprojectable corner is not a residual: NaN, so that it
    # can never enter an RMS unnoticed
    resid = res.fun.reshape(-1, 2).copy()
    invalid = np.any(resid == _INVALID_RESIDUAL_PX, axis=1)
    if w is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            resid = resid / w.reshape(-1, 2)
    resid[invalid | ~np.all(np.isfinite(resid), axis=1)] = np.nan
    return BundleResult(cam, rv, tv, resid, res.jac, n_int, float(res.cost), bool(res.success),
                        _solved_rows(res.fun), None if sag_m is None and not fit_sag else sag.copy())


def _solved_rows(fun: np.ndarray) -> np.ndarray:
    """The weighted residual rows of a solve, with the stand-in of a corner that cannot
    project set to 0 (its Jacobian rows are 0: it carries no evidence)."""
    r = fun.reshape(-1, 2).copy()
    r[np.any(r == _INVALID_RESIDUAL_PX, axis=1) | ~np.all(np.isfinite(r), axis=1)] = 0.0
    return r.ravel()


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


@dataclass(frozen=True, eq=False)
class RigBundleResult:
    """Solution of :func:`rig_bundle_adjust`.

    ``pose_rvecs``/``pose_tvecs`` (I, 3) are ``ref_from_board`` per instant; ``rig_rvec``,
    ``rig_t`` give ``cam1_from_ref``; ``residuals[c]`` (M_c, 2) px (unweighted);
    ``covariance`` is the covariance of the global parameters (``layout``'s ``cam0``, ``cam1``
    and ``rig``) with the poses marginalised (:func:`solve_covariance`: the spread of the
    instants' evidence, an instant being a board pose both cameras share, the unit whose
    errors are independent, shrunk towards ``model_covariance``, the weights' prediction
    ``s^2 (J^T W J)^-1`` at the weighted residuals' scale s);
    ``n_params`` counts every parameter.
    """

    cameras: tuple[CameraModel, CameraModel]
    rig_rvec: np.ndarray
    rig_t: np.ndarray
    pose_rvecs: np.ndarray
    pose_tvecs: np.ndarray
    residuals: tuple[np.ndarray, np.ndarray]
    covariance: np.ndarray
    layout: dict[str, slice]
    success: bool
    n_params: int
    model_covariance: np.ndarray | None = None
    sag_m: np.ndarray | None = None  # (2,) the board's sag (m), fitted or held; None: flat


def rig_bundle_adjust(cameras: tuple[CameraModel, CameraModel],
                      obs: tuple[Observations, Observations],
                      instant_of_view: tuple[np.ndarray, np.ndarray],
                      pose_rvecs0: np.ndarray, pose_tvecs0: np.ndarray,
                      rig_rvec0: np.ndarray, rig_t0: np.ndarray,
                      sigma_px: tuple[float | np.ndarray, float | np.ndarray], max_nfev: int = 100,
                      fix_intrinsics: bool = False, sag_m: np.ndarray | None = None,
                      fit_sag: bool = False) -> RigBundleResult:
    """Joint bundle adjustment of two rigidly mounted cameras that see the same boards.

    A board at instant i has one pose ``ref_from_board`` (the reference is camera 0); camera 1
    sees it through the rig, ``X_1 = R_rig (R_i X + t_i) + t_rig``. Both cameras' intrinsics,
    the rig and every instant pose are refined; each camera's residuals are weighted by
    ``1 / sigma_px[c]`` (a number, or one per corner (M_c,)) so that the covariance is the
    maximum-likelihood one for independent corner noise of those sizes. With ``fix_intrinsics``
    only the rig and the poses move (the ``cam0``/``cam1`` blocks of ``layout`` are then empty).
    ``sag_m`` / ``fit_sag``: the board's shape, one for both cameras (one physical board), held
    or solved as :func:`bundle_adjust` does (``layout["sag"]``, empty when held).
    """
    free = [np.arange(0) if fix_intrinsics else free_intrinsics(c.model) for c in cameras]
    theta0 = [params_from_camera(c) for c in cameras]
    n0, n1 = free[0].size, free[1].size
    if fit_sag and any(o.sag_basis is None for o in obs):
        raise CalibrationError("the board's shape cannot be fitted without its size")
    n_sag = 2 if fit_sag else 0
    sag0 = np.zeros(2) if sag_m is None else np.asarray(sag_m, dtype=np.float64).reshape(2)
    n_inst = pose_rvecs0.shape[0]
    n_global = n0 + n1 + 6 + n_sag
    layout = {"cam0": slice(0, n0), "cam1": slice(n0, n0 + n1),
              "rig": slice(n0 + n1, n0 + n1 + 6), "sag": slice(n0 + n1 + 6, n_global),
              "pose_r": slice(n_global, n_global + 3 * n_inst),
              "pose_t": slice(n_global + 3 * n_inst, n_global + 6 * n_inst)}
    x0 = np.concatenate([theta0[0][free[0]], theta0[1][free[1]],
                         rig_rvec0, rig_t0, sag0[:n_sag], pose_rvecs0.ravel(), pose_tvecs0.ravel()])

    def sag_of(x: np.ndarray) -> np.ndarray:
        return x[layout["sag"]] if fit_sag else sag0

    def cams_of(x: np.ndarray) -> list[CameraModel]:
        if fix_intrinsics:
            return list(cameras)
        return [camera_from_params(cameras[c].model, cameras[c].image_size,
                                   _filled(theta0[c], free[c], x[layout[f"cam{c}"]])) for c in (0, 1)]
    inst = [np.asarray(instant_of_view[c])[obs[c].view] for c in (0, 1)]
    M = [o.view.size for o in obs]
    weights = [1.0 / np.asarray(s, dtype=np.float64).reshape(-1, 1) if np.ndim(s) else 1.0 / float(s)
               for s in sigma_px]

    def residuals(x: np.ndarray) -> list[np.ndarray]:
        cams = cams_of(x)
        R = rotation_from_rotvec(x[layout["pose_r"]].reshape(-1, 3))
        t = x[layout["pose_t"]].reshape(-1, 3)
        rig = x[layout["rig"]]
        R_rig = rotation_from_rotvec(rig[:3])[0]
        out = []
        for c in (0, 1):
            X = np.einsum("mij,mj->mi", R[inst[c]], obs[c].board_points(sag_of(x))) + t[inst[c]]
            if c == 1:
                X = X @ R_rig.T + rig[3:]
            out.append(cams[c].project(X) - obs[c].image_points)
        return out

    def fun(x: np.ndarray) -> np.ndarray:
        try:
            r = residuals(x)
        except Exception:  # an invalid step: make it expensive
            return np.full(2 * sum(M), _INVALID_RESIDUAL_PX)
        flat = np.concatenate([(r[c] * weights[c]).ravel() for c in (0, 1)])
        flat[~np.isfinite(flat)] = _INVALID_RESIDUAL_PX
        return flat

    row_inst = np.repeat(np.concatenate(inst), 2)
    pose_cols = np.stack([(layout["pose_r"].start if k < 3 else layout["pose_t"].start)
                          + 3 * np.arange(n_inst) + (k % 3) for k in range(6)], axis=1)

    def jac(x: np.ndarray) -> BlockJacobian:
        cams = cams_of(x)
        r_pose = x[layout["pose_r"]].reshape(-1, 3)
        t_pose = x[layout["pose_t"]].reshape(-1, 3)
        rig = x[layout["rig"]]
        R_rig = rotation_from_rotvec(rig[:3])
        G_parts, P_parts = [], []
        for c in (0, 1):
            R = rotation_from_rotvec(r_pose)
            RX = np.einsum("mij,mj->mi", R[inst[c]], obs[c].board_points(sag_of(x)))
            X_ref = RX + t_pose[inst[c]]
            dX_dr = rotated_jacobian(r_pose, R, RX, inst[c])
            dX_dt = np.broadcast_to(np.eye(3), dX_dr.shape)
            dX_dz = R[inst[c]][:, :, 2:3]  # a board point's move along the board normal
            G = np.zeros((M[c], 2, n_global))
            if c == 1:  # X_1 = R_rig X_ref + t_rig
                RX_ref = X_ref @ R_rig[0].T
                d_rig_r = rotated_jacobian(rig[:3], R_rig, RX_ref)
                X_ref = RX_ref + rig[3:]
                dX_dr, dX_dt = R_rig @ dX_dr, np.broadcast_to(R_rig, dX_dr.shape)
                dX_dz = R_rig @ dX_dz
            _, J_point, J_intr = cams[c].project_with_jacobians(X_ref)
            if not fix_intrinsics:
                G[:, :, layout[f"cam{c}"]] = J_intr[:, :, free[c]]
            if c == 1:
                G[:, :, layout["rig"]] = np.concatenate([J_point @ d_rig_r, J_point], axis=2)
            if fit_sag:
                G[:, :, layout["sag"]] = (J_point @ dX_dz) * obs[c].sag_basis[:, None, :]
            G_parts.append(G)
            P_parts.append(np.concatenate([J_point @ dX_dr, J_point @ dX_dt], axis=2))
        w = np.concatenate([np.broadcast_to(np.asarray(weights[c], dtype=np.float64).reshape(-1, 1),
                                            (M[c], 1)) for c in (0, 1)])
        return _block_jacobian(np.concatenate(G_parts), np.concatenate(P_parts),
                               np.repeat(w.ravel(), 2), row_inst, pose_cols, x.size)

    res = levenberg_marquardt(fun, jac, x0, max_iter=max_nfev)
    x = res.x
    # the poses' blocks are marginalised in both; the weights' prediction at the weighted
    # residuals' own scale (1 when the corner sigmas are right)
    rows = _solved_rows(res.fun)
    scale2 = float(rows @ rows) / max(rows.size - x.size, 1)
    model = scale2 * np.linalg.pinv(res.jac.marginal_information())
    cov = solve_covariance(res.jac, rows, model)
    cams = tuple(cams_of(x))
    r = residuals(x)
    return RigBundleResult(cams, x[layout["rig"]][:3].copy(), x[layout["rig"]][3:].copy(),
                           x[layout["pose_r"]].reshape(-1, 3), x[layout["pose_t"]].reshape(-1, 3),
                           (r[0], r[1]), cov, layout, bool(res.success), x.size, model,
                           None if sag_m is None and not fit_sag else sag_of(x).copy())
