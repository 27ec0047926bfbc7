"""What a calibration says about a camera: coverage, projection uncertainty, projection
differences, and conversion between lens models.

Projection uncertainty follows mrcal's reasoning: a calibration is free to trade a small
rotation of the camera against its intrinsics, and a rotation changes nothing that matters, so
the covariance is propagated to pixels *after* removing the best-fit rotation (the same
measure :func:`projection_diff` applies to two models).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from ..geometry.camera import FISHEYE_MODELS, MODEL_N_COEFFS, CameraModel
from ..geometry.poses import rotation_from_rotvec
from .bundle import camera_from_params, params_from_camera

COVERAGE_GRID = (9, 16)  # rows, cols


def count_cells(points: np.ndarray, image_size: tuple[int, int],
                grid: tuple[int, int] = COVERAGE_GRID) -> np.ndarray:
    """Counts of points (N, 2) per cell of a (rows, cols) grid over a (width, height) image."""
    rows, cols = grid
    width, height = image_size
    c = np.clip((points[:, 0] + 0.5) / width * cols, 0, cols - 1e-9).astype(int)
    r = np.clip((points[:, 1] + 0.5) / height * rows, 0, rows - 1e-9).astype(int)
    counts = np.zeros(grid, dtype=int)
    np.add.at(counts, (r, c), 1)
    return counts


def coverage_grid(camera: CameraModel, points: np.ndarray,
                  grid: tuple[int, int] = COVERAGE_GRID) -> np.ndarray:
    """Counts of points per cell of a (rows, cols) grid over the camera's image."""
    return count_cells(points, (camera.width, camera.height), grid)


def corners_covered(counts: np.ndarray) -> bool:
    """Whether each image corner (its 2 x 2 block of cells) holds observations."""
    blocks = [counts[:2, :2], counts[:2, -2:], counts[-2:, :2], counts[-2:, -2:]]
    return all(b.sum() > 0 for b in blocks)


def _rotation_jacobian(camera: CameraModel, rays: np.ndarray) -> np.ndarray:
    """d project(R(w) ray)/dw at w = 0, (2G, 3), by central differences."""
    cols = []
    for k in range(3):
        w = np.zeros(3)
        w[k] = 1e-6
        a = camera.project(rays @ rotation_from_rotvec(w)[0].T)
        b = camera.project(rays @ rotation_from_rotvec(-w)[0].T)
        cols.append(((a - b) / 2e-6).ravel())
    return np.stack(cols, axis=1)


def projection_uncertainty(camera: CameraModel, covariance: np.ndarray, pixels: np.ndarray
                           ) -> np.ndarray:
    """Predicted RMS projection error (px) at each pixel, after the best-fit rotation is removed.

    A ray fixed in the camera frame is projected with intrinsics ``theta + d``; the error map
    ``J d`` is projected off the space a rotation of the camera can explain (the rotation is fit
    over all ``pixels`` at once, as :func:`projection_diff` does), and its covariance is
    propagated from ``covariance`` [Hartley & Zisserman, 2nd ed., sec. 5.2].
    """
    rays = camera.unproject(pixels)
    theta = params_from_camera(camera)
    cols = []
    for j in range(theta.size):
        h = 1e-6 * max(abs(theta[j]), 1e-2)
        e = np.zeros_like(theta)
        e[j] = h
        a = camera_from_params(camera.model, camera.image_size, theta + e).project(rays)
        b = camera_from_params(camera.model, camera.image_size, theta - e).project(rays)
        cols.append(((a - b) / (2 * h)).ravel())
    J = np.stack(cols, axis=1)
    Jr = _rotation_jacobian(camera, rays)
    Q, _ = np.linalg.qr(Jr)
    A = J - Q @ (Q.T @ J)
    var = np.sum((A @ covariance) * A, axis=1).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def projection_diff(camera: CameraModel, reference: CameraModel, pixels: np.ndarray,
                    fit_rotation: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """How far ``reference`` moves the pixels ``camera`` sees, after the best-fit rotation.

    Each pixel is unprojected with ``camera``, rotated by R and projected with ``reference``;
    R minimises the squared differences over ``pixels`` (mrcal's projection diff). Returns
    (differences (N, 2) px, R (3, 3)).
    """
    rays = camera.unproject(pixels)

    def fun(w: np.ndarray) -> np.ndarray:
        r = reference.project(rays @ rotation_from_rotvec(w)[0].T) - pixels
        r[~np.isfinite(r)] = 1e3
        return r.ravel()

    w = least_squares(fun, np.zeros(3), method="lm").x if fit_rotation else np.zeros(3)
    return fun(w).reshape(-1, 2), rotation_from_rotvec(w)[0]


def observed_pixels(camera: CameraModel, counts: np.ndarray, step_px: float = 40.0) -> np.ndarray:
    """A regular pixel grid restricted to the coverage cells that hold observations."""
    g = camera.pixel_grid(step_px)
    rows, cols = counts.shape
    c = np.clip((g[:, 0] + 0.5) / camera.width * cols, 0, cols - 1e-9).astype(int)
    r = np.clip((g[:, 1] + 0.5) / camera.height * rows, 0, rows - 1e-9).astype(int)
    return g[counts[r, c] > 0]


@dataclass(frozen=True, eq=False)
class ProjectionUncertainty:
    """Projection uncertainty over the observed part of an image (:func:`uncertainty_summary`):
    ``pixels`` (G, 2), their 1-sigma ``sigma_px`` (G,), and its RMS and maximum, px."""

    pixels: np.ndarray
    sigma_px: np.ndarray
    rms_px: float
    max_px: float

    def to_dict(self) -> dict[str, Any]:
        """The form of ``intrinsics_<camera>.json`` (pixels to 0.01 px, sigmas to 1e-5 px)."""
        return {"pixels": np.round(self.pixels, 2).tolist(), "sigma_px": np.round(self.sigma_px, 5).tolist(),
                "rms_px": self.rms_px, "max_px": self.max_px}


def uncertainty_summary(camera: CameraModel, covariance: np.ndarray, counts: np.ndarray
                        ) -> ProjectionUncertainty:
    """Projection uncertainty on the observed part of the image (coverage cells with corners):
    the pixels, their 1-sigma (px) and its RMS and maximum."""
    pix = observed_pixels(camera, counts)
    sig = projection_uncertainty(camera, covariance, pix)
    return ProjectionUncertainty(pix, sig, float(np.sqrt(np.mean(sig**2))), float(sig.max()))


def refit_model(camera: CameraModel, model: str, rays: np.ndarray, theta0: np.ndarray,
                fixed: dict[int, float] | None = None, max_nfev: int | None = None,
                target_px: np.ndarray | None = None) -> CameraModel:
    """The ``model`` camera closest to ``camera`` in projection of ``rays`` (least squares).

    Parameters are ``fx, fy, cx, cy`` and the distortion in OpenCV's order, started at
    ``theta0``; ``fixed`` holds some of them (index -> value) out of the fit. The target is
    ``camera``'s projection of the rays, or ``target_px`` (e.g. the pixels the rays came from).
    """
    target = camera.project(rays) if target_px is None else np.asarray(target_px, dtype=np.float64)
    fixed = fixed or {}
    free = np.array([i for i in range(theta0.size) if i not in fixed], dtype=int)

    def full(th: np.ndarray) -> np.ndarray:
        out = np.array(theta0, dtype=np.float64)
        out[free] = th
        for i, v in fixed.items():
            out[i] = v
        return out

    def fun(th: np.ndarray) -> np.ndarray:
        try:
            cam = camera_from_params(model, camera.image_size, full(th))
        except Exception:
            return np.full(target.size, 1e3)
        r = cam.project(rays) - target
        r[~np.isfinite(r)] = 1e3
        return r.ravel()

    kw = {} if max_nfev is None else {"max_nfev": max_nfev}
    sol = least_squares(fun, np.asarray(theta0, dtype=np.float64)[free], method="lm", x_scale="jac", **kw)
    return camera_from_params(model, camera.image_size, full(sol.x))


def convert_model(camera: CameraModel, model: str, max_angle_deg: float | None = None
                  ) -> CameraModel:
    """The ``model`` camera closest to ``camera`` in projection over its image (least squares)."""
    grid = camera.pixel_grid(max(camera.width, camera.height) / 40.0)
    rays = camera.unproject(grid)
    if max_angle_deg is not None:
        rays = rays[rays[:, 2] > np.cos(np.radians(max_angle_deg))]
    if model not in FISHEYE_MODELS:  # a perspective model cannot reach 90 deg
        rays = rays[rays[:, 2] > 0.2]
    theta0 = np.concatenate([[camera.fx, camera.fy, camera.cx, camera.cy],
                             np.zeros(MODEL_N_COEFFS[model])])
    return refit_model(camera, model, rays, theta0, max_nfev=400)
