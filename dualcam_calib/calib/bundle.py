"""Bundle adjustment of one camera's intrinsics and board poses (Levenberg-Marquardt).

The residual is the reprojection error in pixels of every observed board corner,
``camera.project(R_v @ X + t_v) - observed`` for view ``v``; its Jacobian is analytic, the chain
rule through :meth:`CameraModel.project_with_jacobians` and the rotation's derivative
(:func:`..geometry.poses.rotated_jacobian`): one projection per Jacobian where central
differences cost ``2 * (n_intrinsics + 6)`` (tests check it against them).
The Jacobian is kept in block form and the normal equations are solved with the poses
eliminated (:mod:`.block_solver`), so memory and time grow linearly with the number of views.
A solve's covariance is in :mod:`.covariance`, the two cameras' joint adjustment in
:mod:`.rig_bundle`.

Parameters are ``[fx, fy, cx, cy, distortion...]`` followed by ``[rvec, tvec]`` per view
(Rodrigues vectors, metres). Skew is fixed at zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import CalibrationError
from ..geometry.board import sag_basis
from ..geometry.camera import DISTORTION_NAMES, CameraModel
from ..geometry.poses import rotated_jacobian, rotation_from_rotvec
from .block_solver import (
    _INVALID_RESIDUAL_PX,
    BlockJacobian,
    _block_jacobian,
    _solved_rows,
    levenberg_marquardt,
)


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
