"""Rotations and poses: the one vocabulary of the package (numpy only).

A pose ``dst_from_src`` is ``(R, t)`` with ``X_dst = R @ X_src + t`` (metres). Rotation vectors
are axis times angle in radians (Rodrigues vectors, OpenCV's convention).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Pose = tuple[np.ndarray, np.ndarray]


def rotation_from_rotvec(rvecs: Any) -> np.ndarray:
    """Rodrigues' formula for rotation vectors (V, 3) -> rotation matrices (V, 3, 3).

    A single vector (3,) gives (1, 3, 3). Below 1e-12 rad the first-order form ``I + [w]x``
    is used, which keeps finite-difference Jacobians right near zero.
    """
    rvecs = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    k = rvecs / safe[:, None]
    Kx = np.zeros((rvecs.shape[0], 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(theta))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(theta))[:, None, None]
    R = np.eye(3)[None] + s * Kx + c * (Kx @ Kx)
    if small.any():
        r = rvecs[small]
        W = np.zeros((r.shape[0], 3, 3))
        W[:, 0, 1], W[:, 0, 2], W[:, 1, 0] = -r[:, 2], r[:, 1], r[:, 2]
        W[:, 1, 2], W[:, 2, 0], W[:, 2, 1] = -r[:, 0], -r[:, 1], r[:, 0]
        R[small] = np.eye(3)[None] + W
    return R


def rotated_jacobian(rvecs: Any, R: np.ndarray, rotated: np.ndarray,
                     index: np.ndarray | None = None) -> np.ndarray:
    """d(R(r) u)/dr (N, 3, 3) of rotated points ``rotated`` = ``R[index] @ u`` (N, 3), for the
    rotation vectors ``rvecs`` (V, 3) and their matrices ``R`` (V, 3, 3); ``index`` (N,) names
    each point's rotation (all the first one when None).

    Gallego & Yezzi, "A compact formula for the derivative of a 3-D rotation in exponential
    coordinates", JMIV 2015, eq. (9): ``-R [u]x (r r^T + (R^T - I) [r]x) / |r|^2`` (``-[u]x``
    at r = 0), written as ``-[R u]x A`` with ``A = R (r r^T + (R^T - I) [r]x) / |r|^2`` per
    rotation (``R [u]x = [R u]x R``), so that per point only a cross product remains.
    """
    r = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    n2 = np.sum(r * r, axis=1)
    small = n2 < 1e-24
    M = (r[:, :, None] * r[:, None, :] + (np.swapaxes(R, 1, 2) - np.eye(3)) @ skew(r))
    M = M / np.where(small, 1.0, n2)[:, None, None]
    M[small] = np.eye(3)
    A = R @ M
    A = A[np.zeros(rotated.shape[0], dtype=np.intp) if index is None else index]
    w = np.asarray(rotated, dtype=np.float64).reshape(-1, 1, 3)[:, 0]
    out = np.empty_like(A)
    out[:, 0] = w[:, 2:3] * A[:, 1] - w[:, 1:2] * A[:, 2]
    out[:, 1] = w[:, 0:1] * A[:, 2] - w[:, 2:3] * A[:, 0]
    out[:, 2] = w[:, 1:2] * A[:, 0] - w[:, 0:1] * A[:, 1]
    return out


def skew(v: Any) -> np.ndarray:
    """Cross-product matrices ``[v]x`` (N, 3, 3) of vectors (N, 3): ``[v]x w = v x w``."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def rotvec_from_rotation(R: Any) -> np.ndarray:
    """The rotation vector (3,) of a rotation matrix (3, 3): the log map, accurate at any angle.

    The angle comes from atan2 of sin (the skew part, ``R - R^T``) and cos (the trace), so
    small angles keep full relative precision (acos of the trace alone loses it, and OpenCV's
    Rodrigues returns exactly 0 below sin(angle) = 1e-5); near pi the axis is taken from the
    symmetric part.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = float(np.linalg.norm(w))
    c = (float(np.trace(R)) - 1.0) / 2.0
    angle = math.atan2(s, c)
    if s < 1e-12 and c > 0:
        return w  # the first order is exact to the float precision here
    if angle > math.pi - 1e-6:
        # sin ~ 0: the axis from R + I = 2 a a^T (up to terms of order pi - angle)
        B = (R + np.eye(3)) / 2.0
        j = int(np.argmax(np.diag(B)))
        axis = B[:, j] / math.sqrt(max(B[j, j], 1e-300))
        if w @ axis < 0:
            axis = -axis
        return axis / np.linalg.norm(axis) * angle
    return w * (angle / s)


def rotation_angle_deg(R: Any) -> float:
    """The angle of a rotation matrix in degrees (atan2 form, accurate at small angles)."""
    return math.degrees(float(np.linalg.norm(rotvec_from_rotation(R))))


def mean_rotation(Rs: Any) -> np.ndarray:
    """Chordal L2 mean of rotations (V, 3, 3): the rotation nearest to their sum (Hartley et
    al., "Rotation averaging", IJCV 2013)."""
    U, _, Vt = np.linalg.svd(np.asarray(Rs, dtype=np.float64).sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
