"""Joint bundle adjustment of two rigidly mounted cameras that see the same boards.

Both cameras' intrinsics, the rig (``cam1_from_ref``, the reference camera 0) and the board's
pose at every instant are solved together, as :func:`.bundle.bundle_adjust` solves one camera
(the same parameters, Jacobian and solver, :mod:`.block_solver`); the covariance is the one a
solve reports (:func:`.covariance.solve_covariance`), an instant the independent unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.poses import rotated_jacobian, rotation_from_rotvec
from .block_solver import (
    _INVALID_RESIDUAL_PX,
    BlockJacobian,
    _block_jacobian,
    _solved_rows,
    levenberg_marquardt,
)
from .bundle import Observations, _filled, camera_from_params, free_intrinsics, params_from_camera
from .covariance import solve_covariance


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
    or solved as :func:`.bundle.bundle_adjust` does (``layout["sag"]``, empty when held).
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
