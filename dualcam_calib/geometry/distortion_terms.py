"""The distortion terms :class:`.camera.CameraModel` is built from: Brown's tangential and
thin-prism terms with their Jacobians, the tilted sensor's projective map (OpenCV's
``computeTiltProjectionMatrix``), and the damped Newton iteration that inverts a distortion.
The pixel and coordinate conventions are :mod:`.camera`'s."""

from __future__ import annotations

from typing import Any

import numpy as np

_NEWTON_MAX_ITER = 60
_NEWTON_TOL = 1e-13  # normalized units: 2e-10 px at f = 2000 px, far below any need

def _newton(x: np.ndarray, target: np.ndarray, forward: Any, step_fn: Any, norm: Any,
            tol: float) -> np.ndarray:
    """Solve ``forward(x) = target`` elementwise by Newton's method.

    A full step is tried first; points where it does not decrease ``norm(residual)`` backtrack
    by halving. A point stops when its residual is below ``tol`` or no step decreases it (float64
    precision reached, or a fold of a non-monotonic lens polynomial).
    """
    res = forward(x) - target
    err = norm(res)
    active = np.nonzero(np.isfinite(err) & (err > tol))[0]
    for _ in range(_NEWTON_MAX_ITER):
        if active.size == 0:
            break
        step = step_fn(x[active], res[active])
        lam = 1.0
        todo = np.arange(active.size)
        moved = np.zeros(active.size, dtype=bool)
        for _ in range(20):
            idx = active[todo]
            cand = x[idx] - lam * step[todo]
            cres = forward(cand) - target[idx]
            cerr = norm(cres)
            ok = cerr < err[idx]
            x[idx[ok]], res[idx[ok]], err[idx[ok]] = cand[ok], cres[ok], cerr[ok]
            moved[todo[ok]] = True
            todo = todo[~ok]
            if todo.size == 0:
                break
            lam *= 0.5
        active = active[moved]
        active = active[err[active] > tol]
    return x


def _brown(x: np.ndarray, y: np.ndarray, g: Any, dg: Any, p1: float, p2: float,
           prism: np.ndarray | None, jac: bool = True) -> tuple[np.ndarray, ...]:
    """Radial factor ``g``, Brown's tangential and the thin-prism terms (module docstring).

    Returns ``(x', y')`` and, with ``jac``, ``d(x', y')/d(x, y)`` as ``j11, j12, j21, j22``
    (``dg`` is ``dg/d(r^2)``; ``j21`` is ``j12`` itself without prism terms).
    """
    r2 = x * x + y * y
    xd = x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    if prism is not None:
        s1, s2, s3, s4 = prism
        xd = xd + r2 * (s1 + s2 * r2)
        yd = yd + r2 * (s3 + s4 * r2)
    if not jac:
        return xd, yd
    j11 = g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x
    j12 = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y
    j22 = g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x
    j21 = j12
    if prism is not None:
        cx, cy = 2 * (s1 + 2 * s2 * r2), 2 * (s3 + 2 * s4 * r2)  # d(prism)/d(r^2) times 2
        j11, j12, j21, j22 = j11 + cx * x, j12 + cx * y, j21 + cy * x, j22 + cy * y
    return xd, yd, j11, j12, j21, j22


def _brown_coefficient_jacobian(x: np.ndarray, y: np.ndarray, prism: bool
                                ) -> tuple[np.ndarray, ...]:
    """d(x', y')/d(p1, p2[, s1..s4]) of :func:`_brown`: (N, 2, 2) or (N, 2, 6)."""
    r2 = x * x + y * y
    cols = [(2 * x * y, r2 + 2 * y * y), (r2 + 2 * x * x, 2 * x * y)]
    if prism:
        zero = np.zeros_like(r2)
        cols += [(r2, zero), (r2 * r2, zero), (zero, r2), (zero, r2 * r2)]
    return np.stack([np.stack(c, axis=1) for c in cols], axis=2)


def tilt_matrices(tau_x: float, tau_y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV's tilted-sensor projection ``T`` and ``dT/dtauX``, ``dT/dtauY`` (each 3x3).

    ``T = [[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]] R``, ``R = R_y(tauY) R_x(tauX)``
    (``computeTiltProjectionMatrix`` in OpenCV's calib3d/src/distortion_model.hpp).
    """
    cx, sx, cy, sy = np.cos(tau_x), np.sin(tau_x), np.cos(tau_y), np.sin(tau_y)
    rx = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    ry = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    drx = np.array([[0, 0, 0], [0, -sx, cx], [0, -cx, -sx]])
    dry = np.array([[-sy, 0, -cy], [0, 0, 0], [cy, 0, -sy]])

    def proj(R: np.ndarray, one: float) -> np.ndarray:  # linear in R but for the 1
        return np.array([[R[2, 2], 0, -R[0, 2]], [0, R[2, 2], -R[1, 2]], [0, 0, one]])

    R = ry @ rx
    dRx, dRy = ry @ drx, dry @ rx
    return (proj(R, 1.0) @ R, proj(dRx, 0.0) @ R + proj(R, 1.0) @ dRx,
            proj(dRy, 0.0) @ R + proj(R, 1.0) @ dRy)


def _solve2(j: tuple[np.ndarray, ...] | list[np.ndarray], res: np.ndarray) -> np.ndarray:
    """Newton step ``J^-1 res`` for per-point 2x2 Jacobians ``j = (j11, j12, j21, j22)``;
    0 where J is singular."""
    j11, j12, j21, j22 = j
    det = j11 * j22 - j12 * j21
    with np.errstate(invalid="ignore", divide="ignore"):
        step = np.stack([(j22 * res[:, 0] - j12 * res[:, 1]) / det,
                         (j11 * res[:, 1] - j21 * res[:, 0]) / det], axis=1)
    step[~np.isfinite(step)] = 0.0
    return step


def _sqnorm(r: np.ndarray) -> np.ndarray:
    return r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]


def _apply_tilt(T: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The homography ``T`` on normalized points (N, 2), as OpenCV applies it (``1 / w``,
    with w = 0 left unscaled)."""
    u = T[0, 0] * xy[:, 0] + T[0, 1] * xy[:, 1] + T[0, 2]
    v = T[1, 0] * xy[:, 0] + T[1, 1] * xy[:, 1] + T[1, 2]
    w = T[2, 0] * xy[:, 0] + T[2, 1] * xy[:, 1] + T[2, 2]
    with np.errstate(divide="ignore"):
        inv = np.where(w != 0, 1.0 / w, 1.0)
    return np.stack([u * inv, v * inv], axis=1)


def _tilt_with_jacobians(tilt: tuple[np.ndarray, np.ndarray, np.ndarray], xd: np.ndarray,
                         yd: np.ndarray, J_pt: np.ndarray, J_d: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sensor tilt after the lens terms, chained onto their Jacobians (N, 2, k); the last
    two columns of ``J_d`` (tauX, tauY) are filled."""
    T, dTx, dTy = tilt
    u = T[0, 0] * xd + T[0, 1] * yd + T[0, 2]
    v = T[1, 0] * xd + T[1, 1] * yd + T[1, 2]
    iw = 1.0 / (T[2, 0] * xd + T[2, 1] * yd + T[2, 2])
    xt, yt = u * iw, v * iw
    # d(u/w, v/w)/d(xd, yd) = ([[T00, T01], [T10, T11]] - (xt, yt) (T20, T21)) / w
    A = np.empty((xd.shape[0], 2, 2))
    A[:, 0, 0], A[:, 0, 1] = (T[0, 0] - xt * T[2, 0]) * iw, (T[0, 1] - xt * T[2, 1]) * iw
    A[:, 1, 0], A[:, 1, 1] = (T[1, 0] - yt * T[2, 0]) * iw, (T[1, 1] - yt * T[2, 1]) * iw
    J_pt, J_d = A @ J_pt, A @ J_d
    for col, dT in ((12, dTx), (13, dTy)):
        du = dT[0, 0] * xd + dT[0, 1] * yd + dT[0, 2]
        dv = dT[1, 0] * xd + dT[1, 1] * yd + dT[1, 2]
        dw = dT[2, 0] * xd + dT[2, 1] * yd + dT[2, 2]
        J_d[:, 0, col], J_d[:, 1, col] = (du - xt * dw) * iw, (dv - yt * dw) * iw
    return xt, yt, J_pt, J_d
