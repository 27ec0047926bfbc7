"""Lens models: one camera-model type for all of them.

Pixel convention (the whole package uses it):
    A pixel position is ``(x, y) = (column, row)`` in float64, with the *centre* of the top-left
    pixel at ``(0, 0)`` (OpenCV's convention; COLMAP puts its origin at that pixel's corner, so a
    COLMAP coordinate is ours + 0.5). Point arrays are ``(N, 2)`` (pixels) or ``(N, 3)``
    (camera-frame points, metres, x right, y down, z forward); boxes are ``(N, 4)`` as
    ``x0, y0, x1, y1``.

Three spaces appear for every camera:
    * *distorted pixels*: where a point appears in the real image;
    * *normalized coordinates* ``(X/Z, Y/Z)`` of a camera-frame point (the undistorted ray);
    * *ideal pixels*: ``K @ (X/Z, Y/Z, 1)`` with the camera's own ``camera_matrix`` K, i.e. the
      pinhole image the camera would take without distortion. Homographies between cameras map
      ideal pixels to ideal pixels.

Models (distortion in OpenCV's coefficient order):
    * ``opencv-radtan``: ``k1 k2 p1 p2 k3`` (Brown-Conrady, ``cv2.projectPoints`` with 5 terms);
    * ``opencv-rational``: ``k1 k2 p1 p2 k3 k4 k5 k6`` (rational radial, 8 terms);
    * ``opencv-thinprism``: ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4`` (12 terms,
      ``cv2.CALIB_THIN_PRISM_MODEL``);
    * ``opencv-tilted``: ``k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tauX tauY`` (14 terms,
      ``cv2.CALIB_TILTED_MODEL``: a sensor tilted against the lens);
    * ``opencv-fisheye``: ``k1 k2 k3 k4`` (Kannala-Brandt equidistant polynomial,
      ``cv2.fisheye``): ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``
      [Kannala & Brandt, PAMI 2006, eq. 6];
    * ``fisheye-radtan-thinprism``: ``k1 k2 k3 k4 p1 p2 s1 s2 s3 s4``, a decentred fisheye:
      Kannala-Brandt as ``opencv-fisheye``, then Brown's tangential and the thin-prism terms on
      the Kannala-Brandt point. It is COLMAP's ``RAD_TAN_THIN_PRISM_FISHEYE`` (Meta's Project
      Aria "Fisheye624") with its radial terms k4, k5 zero; COLMAP's ``k0..k3, p0, p1, s0..s3``
      are our ``k1..k4, p2, p1, s1..s4`` (COLMAP's p0 multiplies ``r^2 + 2 x^2``, as OpenCV's p2
      does). With ``s = 0`` it is the ``fisheye_t`` lens of ``shared/tools/rigsim``. It is *not*
      COLMAP's ``THIN_PRISM_FISHEYE``, which applies its tangential and prism terms to the
      equidistant point ``theta (x, y) / r`` before the radial polynomial, not after it.

With ``(x, y) = (X/Z, Y/Z)`` and ``r^2 = x^2 + y^2``, the perspective models are [OpenCV,
``cv::projectPoints``]::

    g  = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x' = x g + 2 p1 x y + p2 (r^2 + 2 x^2) + s1 r^2 + s2 r^4
    y' = y g + p1 (r^2 + 2 y^2) + 2 p2 x y + s3 r^2 + s4 r^4
    (u, v, w) = T(tauX, tauY) (x', y', 1);   x_d = u / w,  y_d = v / w

(coefficients a model does not have are zero; ``T`` is the identity unless tilted:
``T = [[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]] R`` with ``R = R_y(tauY) R_x(tauX)``,
``R_x(a) = [[1, 0, 0], [0, cos a, sin a], [0, -sin a, cos a]]``,
``R_y(b) = [[cos b, 0, -sin b], [0, 1, 0], [sin b, 0, cos b]]``, OpenCV's
``computeTiltProjectionMatrix``). The fisheye models take ``theta = atan2(sqrt(X^2 + Y^2), Z)``,
``(x', y') = theta_d (X, Y) / sqrt(X^2 + Y^2)`` and, for ``fisheye-radtan-thinprism``, the same
tangential and prism terms on ``(x', y')`` with ``g = 1`` and ``r^2 = x'^2 + y'^2``. Pixels are
``K (x_d, y_d, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import CameraModelError
from .distortion_terms import (
    _NEWTON_TOL,
    _apply_tilt,
    _brown,
    _brown_coefficient_jacobian,
    _newton,
    _solve2,
    _sqnorm,
    _tilt_with_jacobians,
    tilt_matrices,
)

#: Lens-model name -> number of distortion coefficients.
MODEL_N_COEFFS: dict[str, int] = {
    "opencv-radtan": 5,
    "opencv-rational": 8,
    "opencv-fisheye": 4,
    "opencv-thinprism": 12,
    "opencv-tilted": 14,
    "fisheye-radtan-thinprism": 10,
}
MODELS = tuple(MODEL_N_COEFFS)
#: The models that map the angle from the axis (Kannala-Brandt): they project rays at and
#: beyond 90 deg, and their undistortion returns NaN there.
FISHEYE_MODELS = frozenset({"opencv-fisheye", "fisheye-radtan-thinprism"})
_RATIONAL = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_PRISM = ("s1", "s2", "s3", "s4")
#: Lens-model name -> names of its distortion coefficients, in order.
DISTORTION_NAMES: dict[str, tuple[str, ...]] = {
    "opencv-radtan": _RATIONAL[:5],
    "opencv-rational": _RATIONAL,
    "opencv-fisheye": ("k1", "k2", "k3", "k4"),
    "opencv-thinprism": (*_RATIONAL, *_PRISM),
    "opencv-tilted": (*_RATIONAL, *_PRISM, "tauX", "tauY"),
    "fisheye-radtan-thinprism": ("k1", "k2", "k3", "k4", "p1", "p2", *_PRISM),
}



def as_points(points: Any, dim: int, name: str = "points") -> np.ndarray:
    """Validate and return ``points`` as a float64 ``(N, dim)`` array (a single point is allowed)."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.size == 0 and arr.ndim <= 2:  # no points: (0,), (0, dim) and [] alike
        arr = arr.reshape(0, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise CameraModelError(f"{name} must have shape (N, {dim}), got {np.shape(points)}")
    return arr


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera: lens model, image size, camera matrix and distortion.

    Attributes:
        model: one of :data:`MODELS`.
        width, height: image size in pixels.
        camera_matrix: (3, 3) float64, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        distortion: float64 vector in OpenCV order, length :data:`MODEL_N_COEFFS` [model].
    """

    model: str
    width: int
    height: int
    camera_matrix: np.ndarray
    distortion: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in MODEL_N_COEFFS:
            raise CameraModelError(f"unknown lens model {self.model!r} (expected one of {MODELS})")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise CameraModelError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        K = np.array(self.camera_matrix, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CameraModelError(f"camera_matrix must be a finite 3x3 matrix, got {K.tolist()}")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise CameraModelError("camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise CameraModelError(f"focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        D = np.array(self.distortion, dtype=np.float64).reshape(-1)
        n = MODEL_N_COEFFS[self.model]
        if D.shape != (n,):
            raise CameraModelError(
                f"{self.model} needs {n} distortion coefficients, got {D.shape[0]}"
            )
        if not np.all(np.isfinite(D)):
            raise CameraModelError(f"distortion coefficients must be finite, got {D.tolist()}")
        K.flags.writeable = False
        D.flags.writeable = False
        object.__setattr__(self, "camera_matrix", K)
        object.__setattr__(self, "distortion", D)

    # ------------------------------------------------------------------ basics
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            self.model == other.model
            and self.image_size == other.image_size
            and np.array_equal(self.camera_matrix, other.camera_matrix)
            and np.array_equal(self.distortion, other.distortion)
        )

    def __hash__(self) -> int:
        return hash((self.model, self.image_size, self.camera_matrix.tobytes(),
                     self.distortion.tobytes()))

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def is_fisheye(self) -> bool:
        """A Kannala-Brandt model (:data:`FISHEYE_MODELS`): angle-mapping, rays beyond 90 deg."""
        return self.model in FISHEYE_MODELS

    @property
    def _prism(self) -> np.ndarray | None:
        """s1..s4 of the models that have them, else None."""
        n = self.distortion.shape[0]
        if self.model == "fisheye-radtan-thinprism":
            return self.distortion[6:10]
        return self.distortion[8:12] if n >= 12 and not self.is_fisheye else None

    @property
    def _tilt(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """:func:`tilt_matrices` of the tilted model, else None."""
        return tilt_matrices(*self.distortion[12:14]) if self.model == "opencv-tilted" else None

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    def opencv_distortion(self) -> np.ndarray:
        """Distortion as OpenCV wants it: (1, n) for cv2.*, (4,) for cv2.fisheye.*.

        ``fisheye-radtan-thinprism`` has no OpenCV equivalent (cv2.fisheye has no tangential
        terms): a :class:`CameraModelError`; refit it to ``opencv-fisheye`` instead
        (:func:`dualcam_calib.calib.analysis.convert_model`).
        """
        if self.model == "fisheye-radtan-thinprism":
            raise CameraModelError(f"{self.model} has no OpenCV equivalent (cv2.fisheye has no "
                                   "tangential or thin-prism terms)")
        return self.distortion.copy() if self.is_fisheye else self.distortion[None, :].copy()

    # ------------------------------------------------ ideal pixels <-> normalized
    def normalized_from_ideal(self, ideal_px: Any) -> np.ndarray:
        """Ideal pixels (N, 2) -> normalized coordinates (N, 2)."""
        p = as_points(ideal_px, 2, "ideal_px")
        K = self.camera_matrix
        y = (p[:, 1] - K[1, 2]) / K[1, 1]
        x = (p[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=1)

    def ideal_from_normalized(self, xy: Any) -> np.ndarray:
        """Normalized coordinates (N, 2) -> ideal pixels (N, 2)."""
        n = as_points(xy, 2, "normalized")
        K = self.camera_matrix
        return np.stack(
            [K[0, 0] * n[:, 0] + K[0, 1] * n[:, 1] + K[0, 2], K[1, 1] * n[:, 1] + K[1, 2]], axis=1
        )

    # ------------------------------------------------------------ distortion maps
    def _distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Normalized undistorted (N, 2) -> normalized distorted (N, 2)."""
        x, y = xy[:, 0], xy[:, 1]
        D = self.distortion
        if self.is_fisheye:
            r = np.hypot(x, y)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (D[0] + t2 * (D[1] + t2 * (D[2] + t2 * D[3]))))
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 1e-12, theta_d / r, 1.0)
            return self._decentre(xy * scale[:, None])
        out = self._lens_normalized(xy)
        return out if self._tilt is None else _apply_tilt(self._tilt[0], out)

    def _decentre(self, xy: np.ndarray) -> np.ndarray:
        """The tangential and prism terms of ``fisheye-radtan-thinprism`` on Kannala-Brandt
        points (N, 2); other fisheyes: unchanged."""
        if self.model != "fisheye-radtan-thinprism":
            return xy
        D = self.distortion
        return np.stack(_brown(xy[:, 0], xy[:, 1], 1.0, 0.0, D[4], D[5], D[6:10], jac=False),
                        axis=1)

    def _lens_normalized(self, xy: np.ndarray) -> np.ndarray:
        """The perspective models before the sensor tilt: normalized (N, 2) -> (x', y')."""
        D = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        g, _ = self._radial(x * x + y * y)
        return np.stack(_brown(x, y, g, 0.0, D[2], D[3], self._prism, jac=False), axis=1)

    def _radial(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radial factor g(r^2) of the perspective models and dg/d(r^2)."""
        D = self.distortion
        k1, k2, k3 = D[0], D[1], D[4]
        k4, k5, k6 = (D[5], D[6], D[7]) if D.shape[0] >= 8 else (0.0, 0.0, 0.0)
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        return num / den, (dnum * den - num * dden) / (den * den)

    def _undistort_normalized_radtan(self, xyd: np.ndarray) -> np.ndarray:
        """Invert the perspective models by 2-D Newton, backtracking where a step overshoots
        (the sensor tilt, a homography, first and in closed form)."""
        D = self.distortion
        p1, p2, prism = D[2], D[3], self._prism
        if self._tilt is not None:
            xyd = _apply_tilt(np.linalg.inv(self._tilt[0]), xyd)

        def newton_step(xy: np.ndarray, res: np.ndarray) -> np.ndarray:
            x, y = xy[:, 0], xy[:, 1]
            g, dg = self._radial(x * x + y * y)
            return _solve2(_brown(x, y, g, dg, p1, p2, prism)[2:], res)

        return _newton(xyd.copy(), xyd, self._lens_normalized, newton_step, _sqnorm,
                       _NEWTON_TOL**2)

    def _undecentre(self, xyd: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`_decentre` by 2-D Newton (the terms are small: a few steps)."""
        if self.model != "fisheye-radtan-thinprism":
            return xyd
        D = self.distortion

        def newton_step(xy: np.ndarray, res: np.ndarray) -> np.ndarray:
            return _solve2(_brown(xy[:, 0], xy[:, 1], 1.0, 0.0, D[4], D[5], D[6:10])[2:], res)

        return _newton(xyd.copy(), xyd, self._decentre, newton_step, _sqnorm, _NEWTON_TOL**2)

    def _theta_from_theta_d(self, theta_d: np.ndarray) -> np.ndarray:
        """Invert the Kannala-Brandt polynomial by 1-D Newton on theta, kept in [0, pi]."""
        k1, k2, k3, k4 = self.distortion[:4]

        def forward(t: np.ndarray) -> np.ndarray:
            t = np.clip(t, 0.0, np.pi)
            t2 = t * t
            return t * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

        def newton_step(t: np.ndarray, res: np.ndarray) -> np.ndarray:
            t2 = t * t
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            with np.errstate(invalid="ignore", divide="ignore"):
                step = res / df
            step[~np.isfinite(step)] = 0.0
            return step

        theta = _newton(np.clip(theta_d, 0.0, np.pi), theta_d, forward, newton_step, np.abs,
                        _NEWTON_TOL)
        return np.clip(theta, 0.0, np.pi)

    # ----------------------------------------------------------------- public
    def distort_points(self, ideal_px: Any) -> np.ndarray:
        """Ideal pixels (N, 2) -> distorted pixels (N, 2)."""
        xy = self.normalized_from_ideal(ideal_px)
        return self.ideal_from_normalized(self._distort_normalized(xy))

    def undistort_points(self, pixels: Any) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal pixels (N, 2).

        For a fisheye camera, a pixel whose ray is at or beyond 90 deg from the optical axis has
        no ideal pixel and comes back as NaN.
        """
        return self.ideal_from_normalized(self._normalized_from_pixels(pixels))

    def _normalized_from_pixels(self, pixels: Any) -> np.ndarray:
        xyd = self.normalized_from_ideal(as_points(pixels, 2, "pixels"))
        if not self.is_fisheye:
            return self._undistort_normalized_radtan(xyd)
        xyd = self._undecentre(xyd)
        theta_d = np.hypot(xyd[:, 0], xyd[:, 1])
        theta = self._theta_from_theta_d(theta_d)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(theta_d > 1e-12, np.tan(theta) / theta_d, 1.0)
        scale = np.where(theta < np.pi / 2, scale, np.nan)
        return xyd * scale[:, None]

    def project(self, points_cam: Any) -> np.ndarray:
        """Camera-frame points (N, 3) -> distorted pixels (N, 2).

        Points with z <= 0 are NaN for the perspective models; the fisheye models project any
        direction off the backward axis (theta = atan2(r, z) in [0, pi)).
        """
        P = as_points(points_cam, 3, "points_cam")
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        if self.is_fisheye:
            r = np.hypot(X, Y)
            theta = np.arctan2(r, Z)
            k1, k2, k3, k4 = self.distortion[:4]
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 0, theta_d / r, 0.0)
            xyd = np.stack([X * scale, Y * scale], axis=1)
            xyd[(r == 0) & (Z <= 0)] = np.nan  # the backward axis and the centre itself
            return self.ideal_from_normalized(self._decentre(xyd))
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = np.stack([X / Z, Y / Z], axis=1)
        xy[Z <= 0] = np.nan
        return self.ideal_from_normalized(self._distort_normalized(xy))

    def project_with_jacobians(self, points_cam: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`project` with its analytic derivatives, for the bundle adjustment.

        Returns ``pixels`` (N, 2), ``d_pixels/d_point`` (N, 2, 3) and ``d_pixels/d_intrinsics``
        (N, 2, 4 + n) for the intrinsics ``(fx, fy, cx, cy, *distortion)`` (the solver's order;
        skew held fixed). Rows of points that do not project are NaN. The derivatives are the
        chain rule through the model's formulas (module docstring); tests check them against
        central differences of :meth:`project`.
        """
        P = as_points(points_cam, 3, "points_cam")
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        N, D = P.shape[0], self.distortion
        J_pt = np.zeros((N, 2, 3))
        J_d = np.zeros((N, 2, D.shape[0]))  # d(xd, yd)/d distortion, normalised units
        with np.errstate(invalid="ignore", divide="ignore"):
            if self.is_fisheye:
                # Kannala-Brandt: xd = X s, yd = Y s with s = theta_d(theta) / r
                r2 = X * X + Y * Y
                r = np.sqrt(r2)
                theta = np.arctan2(r, Z)
                t2 = theta * theta
                k1, k2, k3, k4 = D[:4]
                theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
                dtd = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                rho2 = r2 + Z * Z
                tiny = r < 1e-12 * np.maximum(np.abs(Z), 1e-300)
                rs = np.where(tiny, 1.0, r)
                s = np.where(tiny, 1.0 / Z, theta_d / rs)
                # ds/dr / r, the limit at the axis is finite: 0 to first order
                a = np.where(tiny, 0.0, (dtd * Z / rho2 - s) / (rs * rs))
                ds_dz = -dtd / rho2
                xd, yd = X * s, Y * s
                J_pt[:, 0, 0] = s + a * X * X
                J_pt[:, 0, 1] = a * X * Y
                J_pt[:, 0, 2] = X * ds_dz
                J_pt[:, 1, 0] = a * X * Y
                J_pt[:, 1, 1] = s + a * Y * Y
                J_pt[:, 1, 2] = Y * ds_dz
                power = np.where(tiny, 0.0, theta / rs)  # theta^(2i+1) / r
                for i in range(4):
                    power = power * t2
                    J_d[:, 0, i], J_d[:, 1, i] = X * power, Y * power
                if self.model == "fisheye-radtan-thinprism":
                    # then (x', y') = B(xd, yd): chain B's 2x2 Jacobian onto the KB part
                    qx, qy = xd, yd
                    xd, yd, *jb = _brown(qx, qy, 1.0, 0.0, D[4], D[5], D[6:10])
                    J_b = np.stack([np.stack(jb[:2], axis=1), np.stack(jb[2:], axis=1)], axis=1)
                    J_pt = J_b @ J_pt
                    J_d[:, :, :4] = J_b @ J_d[:, :, :4]
                    J_d[:, :, 4:] = _brown_coefficient_jacobian(qx, qy, prism=True)
                bad = (r == 0) & (Z <= 0)
            else:
                x, y = X / Z, Y / Z
                r2 = x * x + y * y
                g, dg = self._radial(r2)
                prism = self._prism
                xd, yd, j11, j12, j21, j22 = _brown(x, y, g, dg, D[2], D[3], prism)
                iz = 1.0 / Z
                # d(xd, yd)/d(x, y) times d(x, y)/d(X, Y, Z) = [[1, 0, -x], [0, 1, -y]] / Z
                J_pt[:, 0, 0], J_pt[:, 0, 1] = j11 * iz, j12 * iz
                J_pt[:, 0, 2] = -(j11 * x + j12 * y) * iz
                J_pt[:, 1, 0], J_pt[:, 1, 1] = j21 * iz, j22 * iz
                J_pt[:, 1, 2] = -(j21 * x + j22 * y) * iz
                k4, k5, k6 = (D[5], D[6], D[7]) if D.shape[0] >= 8 else (0.0, 0.0, 0.0)
                den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
                num = g * den
                radial = [(0, r2), (1, r2 * r2), (4, r2 * r2 * r2)]
                for i, pw in radial:
                    J_d[:, 0, i], J_d[:, 1, i] = x * pw / den, y * pw / den
                J_d[:, 0, 2], J_d[:, 1, 2] = 2 * x * y, r2 + 2 * y * y
                J_d[:, 0, 3], J_d[:, 1, 3] = r2 + 2 * x * x, 2 * x * y
                if D.shape[0] >= 8:
                    for i, pw in ((5, r2), (6, r2 * r2), (7, r2 * r2 * r2)):
                        f = -num * pw / (den * den)
                        J_d[:, 0, i], J_d[:, 1, i] = x * f, y * f
                if prism is not None:
                    J_d[:, :, 8:12] = _brown_coefficient_jacobian(x, y, prism=True)[:, :, 2:]
                if self._tilt is not None:
                    xd, yd, J_pt, J_d = _tilt_with_jacobians(self._tilt, xd, yd, J_pt, J_d)
                bad = Z <= 0
        K = self.camera_matrix
        fx, skew, fy = K[0, 0], K[0, 1], K[1, 1]
        pixels = np.stack([fx * xd + skew * yd + K[0, 2], fy * yd + K[1, 2]], axis=1)
        # pixels = [[fx, s], [0, fy]] @ (xd, yd) + (cx, cy)
        J_point = np.empty_like(J_pt)
        J_point[:, 0] = fx * J_pt[:, 0] + skew * J_pt[:, 1]
        J_point[:, 1] = fy * J_pt[:, 1]
        J_intr = np.zeros((N, 2, 4 + D.shape[0]))
        J_intr[:, 0, 0], J_intr[:, 1, 1] = xd, yd
        J_intr[:, 0, 2], J_intr[:, 1, 3] = 1.0, 1.0
        J_intr[:, 0, 4:] = fx * J_d[:, 0] + skew * J_d[:, 1]
        J_intr[:, 1, 4:] = fy * J_d[:, 1]
        pixels[bad] = np.nan
        J_point[bad] = np.nan
        J_intr[bad] = np.nan
        return pixels, J_point, J_intr

    def unproject(self, pixels: Any) -> np.ndarray:
        """Distorted pixels (N, 2) -> unit rays in the camera frame (N, 3)."""
        xyd = self.normalized_from_ideal(as_points(pixels, 2, "pixels"))
        if self.is_fisheye:
            xyd = self._undecentre(xyd)
            theta_d = np.hypot(xyd[:, 0], xyd[:, 1])
            theta = self._theta_from_theta_d(theta_d)
            with np.errstate(invalid="ignore", divide="ignore"):
                s = np.where(theta_d > 1e-12, np.sin(theta) / theta_d, 1.0)
            return np.stack([xyd[:, 0] * s, xyd[:, 1] * s, np.cos(theta)], axis=1)
        xy = self._undistort_normalized_radtan(xyd)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixel_grid(self, step_px: float = 1.0, margin_px: float = 0.0) -> np.ndarray:
        """A regular grid of pixel positions over the image, (N, 2), rows then columns."""
        xs = np.arange(-margin_px, self.width - 1 + margin_px + 1e-9, step_px)
        ys = np.arange(-margin_px, self.height - 1 + margin_px + 1e-9, step_px)
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def horizontal_fov_deg(self) -> float:
        """Angle between the rays through the left and right image edges at the centre row."""
        rays = self.unproject([[-0.5, self.cy], [self.width - 0.5, self.cy]])
        return float(np.degrees(np.arccos(np.clip(rays[0] @ rays[1], -1.0, 1.0))))

    # ------------------------------------------------------------- plain data
    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (the camera block of the calibration file)."""
        return {
            "model": self.model,
            "image_size": {"width": self.width, "height": self.height},
            "camera_matrix": [[float(v) for v in row] for row in self.camera_matrix],
            "distortion": [float(v) for v in self.distortion],
        }

    @classmethod
    def from_dict(cls, data: Any) -> CameraModel:
        """Inverse of :meth:`to_dict`; extra keys (e.g. ``rms_px``) are ignored here."""
        if not isinstance(data, dict):
            raise CameraModelError("camera block must be a mapping")
        missing = [k for k in ("model", "image_size", "camera_matrix", "distortion")
                   if k not in data]
        if missing:
            raise CameraModelError(f"camera block is missing {missing}")
        size = data["image_size"]
        if not isinstance(size, dict) or set(size) != {"width", "height"}:
            raise CameraModelError("image_size must be {width: W, height: H}")
        try:
            K = np.array(data["camera_matrix"], dtype=np.float64)
            D = np.array(data["distortion"], dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise CameraModelError(f"camera_matrix/distortion are not numeric: {exc}") from None
        return cls(data["model"], size["width"], size["height"], K, D)
