"""The uncertainty of the narrow -> wide mapping, in wide pixels, propagated to first order.

Two forms, one per homography calib.yaml may carry: the SIFT homography's
(:func:`chain_mapping_uncertainty`: the match noise, through the refinement's covariance
[Hartley & Zisserman, 2nd ed., sec. 5.2], and both cameras' intrinsics, H's own response to
them included), and the plane-induced homography's (:func:`plane_mapping_uncertainty`: both
cameras' intrinsics and the rig's extrinsics). Derivatives are central differences.
"""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from ..geometry.camera import CameraModel
from ..runtime.mapping import apply_homography, map_at_depth, map_narrow_to_wide
from .bundle import camera_from_params, params_from_camera
from .homography import HomographyResult, Refinement


def mapping_uncertainty(narrow: CameraModel, wide: CameraModel, ref: Refinement,
                        pixels: np.ndarray) -> np.ndarray:
    """RMS length (px) of the mapped wide pixel's error at each narrow pixel:
    ``sqrt(var_x + var_y)`` from the covariance of H."""
    p = ref.params()
    cols = []
    for j in range(8):
        e = np.zeros(8)
        e[j] = 1e-7 * max(abs(p[j]), 1e-3)
        a = map_narrow_to_wide(narrow, wide, ref.homography(p + e), pixels)
        b = map_narrow_to_wide(narrow, wide, ref.homography(p - e), pixels)
        cols.append(((a - b) / (2 * e[j])).ravel())
    J = np.stack(cols, axis=1)
    var = np.sum((J @ ref.covariance) * J, axis=1).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def _fd_steps(v: np.ndarray) -> np.ndarray:
    """Central-difference steps for parameters ``v``: relative, with a floor."""
    return 1e-6 * np.maximum(np.abs(v), 1e-2)


def _perturbed_cameras(cam: CameraModel) -> Iterator[tuple[float, CameraModel, CameraModel]]:
    """``(step, camera + step, camera - step)`` for each intrinsics parameter of ``cam`` in the
    solver's order (``fx, fy, cx, cy, distortion``)."""
    theta = params_from_camera(cam)
    ht = _fd_steps(theta)
    for j in range(theta.size):
        e = np.zeros_like(theta)
        e[j] = ht[j]
        yield (ht[j], camera_from_params(cam.model, cam.image_size, theta + e),
               camera_from_params(cam.model, cam.image_size, theta - e))


def _spread(J: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """1-sigma (px) per pixel of a mapping with Jacobian ``J`` (2N, K) and covariance ``cov``."""
    J = np.nan_to_num(J)
    var = np.sum((J @ cov) * J, axis=1).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def chain_mapping_uncertainty(narrow: CameraModel, narrow_cov: np.ndarray, wide: CameraModel,
                              wide_cov: np.ndarray, res: HomographyResult, pixels: np.ndarray
                              ) -> dict[str, np.ndarray]:
    """1-sigma (px) of the whole narrow -> wide mapping at each narrow pixel, and its parts.

    Three independent sources: the narrow intrinsics (covariance ``narrow_cov`` over
    ``fx, fy, cx, cy, distortion``), the wide intrinsics, and the match noise of H
    (:func:`mapping_uncertainty`). H was fitted to matches undistorted with the intrinsics, so
    an intrinsics error moves H too: the total derivative of the mapping is taken, with H's
    response from the implicit function theorem at the fit's optimum [the Gauss-Newton form:
    ``dp/dtheta = -(J_p^T J_p)^-1 J_p^T dr/dtheta``]. Pixels where a camera was never observed
    get its extrapolated covariance: the uncertainty grows there.
    """
    ref = res.refinement
    p0 = ref.params()
    src_px, dst_px = res.narrow_px[res.inlier], res.wide_px[res.inlier]

    def resid(p: np.ndarray, cam_n: CameraModel, cam_w: CameraModel) -> np.ndarray:
        src, dst = cam_n.undistort_points(src_px), cam_w.undistort_points(dst_px)
        H = ref.homography(p)
        r = np.concatenate([apply_homography(H, src) - dst,
                            apply_homography(np.linalg.inv(H), dst) - src], 1)
        return np.nan_to_num(r, nan=0.0).ravel()

    hp = _fd_steps(p0)
    Jp = np.stack([(resid(p0 + e, narrow, wide) - resid(p0 - e, narrow, wide)) / (2 * h)
                   for e, h in ((np.eye(8)[j] * hp[j], hp[j]) for j in range(8))], axis=1)
    solve = np.linalg.pinv(Jp.T @ Jp) @ Jp.T
    parts = {}
    for name, cam, cov in (("narrow_intrinsics", narrow, narrow_cov), ("wide_intrinsics", wide, wide_cov)):
        cols = []
        for h, plus, minus in _perturbed_cameras(cam):
            args_p = (plus, wide) if name.startswith("narrow") else (narrow, plus)
            args_m = (minus, wide) if name.startswith("narrow") else (narrow, minus)
            dp = -solve @ ((resid(p0, *args_p) - resid(p0, *args_m)) / (2 * h))
            a = map_narrow_to_wide(*args_p, ref.homography(p0 + h * dp), pixels)
            b = map_narrow_to_wide(*args_m, ref.homography(p0 - h * dp), pixels)
            cols.append(((a - b) / (2 * h)).ravel())
        parts[name] = _spread(np.stack(cols, axis=1), cov)
    parts["matches"] = mapping_uncertainty(narrow, wide, ref, pixels)
    parts["total"] = np.sqrt(sum(v**2 for v in parts.values()))
    return parts


def plane_mapping_uncertainty(narrow: CameraModel, narrow_cov: np.ndarray, wide: CameraModel,
                              wide_cov: np.ndarray, R: np.ndarray, t: np.ndarray, rig_cov: np.ndarray,
                              depth_m: float, pixels: np.ndarray, joint_cov: np.ndarray | None = None
                              ) -> dict[str, np.ndarray]:
    """1-sigma (px) of the mapping through the plane-induced homography at ``depth_m``
    (:func:`~dualcam_calib.runtime.mapping.map_at_depth`), and its parts: the narrow and the
    wide intrinsics (covariances over ``fx, fy, cx, cy, distortion``) and the rig
    (``rig_cov`` (6, 6) over the rotation vector of ``R`` and ``t``), first order with central
    differences (each part alone). The total uses ``joint_cov`` when given (over the three
    together, cross terms included, from a joint solve: an intrinsics error the rig's rotation
    absorbs then cancels, as it does in the data). Without it (the rig solved with the
    intrinsics fixed) the parts are independent, but the part of an intrinsics error that a
    turn of the rig explains is removed first: the board views both cameras saw pull the rig's
    rotation to absorb it (the best-fit rotation the intrinsics' own uncertainty is stated
    after)."""
    rvec = cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()

    def mapped(cam_n: CameraModel, cam_w: CameraModel, rv: np.ndarray, tt: np.ndarray) -> np.ndarray:
        return map_at_depth(cam_n, cam_w, cv2.Rodrigues(rv)[0], tt, pixels, depth_m)

    parts = {}
    jac = []
    for name, cam, cov in (("narrow_intrinsics", narrow, narrow_cov), ("wide_intrinsics", wide, wide_cov)):
        cols = []
        for h, plus, minus in _perturbed_cameras(cam):
            a = mapped(plus, wide, rvec, t) if name.startswith("narrow") else mapped(narrow, plus, rvec, t)
            b = mapped(minus, wide, rvec, t) if name.startswith("narrow") else mapped(narrow, minus, rvec, t)
            cols.append(((a - b) / (2 * h)).ravel())
        jac.append(np.stack(cols, axis=1))
        parts[name] = _spread(jac[-1], cov)
    x0 = np.concatenate([rvec, t])
    hx = np.full(6, 1e-7)
    cols = []
    for j in range(6):
        e = np.zeros(6)
        e[j] = hx[j]
        xp, xm = x0 + e, x0 - e
        a, b = mapped(narrow, wide, xp[:3], xp[3:]), mapped(narrow, wide, xm[:3], xm[3:])
        cols.append(((a - b) / (2 * hx[j])).ravel())
    jac.append(np.stack(cols, axis=1))
    parts["extrinsics"] = _spread(jac[-1], rig_cov)
    J = np.concatenate(jac, axis=1)
    if joint_cov is not None and joint_cov.shape == (J.shape[1], J.shape[1]):
        parts["total"] = _spread(J, joint_cov)
    else:
        J_rot = np.nan_to_num(jac[2][:, :3])
        absorb = J_rot @ np.linalg.pinv(J_rot)  # projection onto what a rig rotation explains
        kept = [_spread(Jc - absorb @ np.nan_to_num(Jc), cov)
                for Jc, cov in ((jac[0], narrow_cov), (jac[1], wide_cov))]
        parts["total"] = np.sqrt(kept[0] ** 2 + kept[1] ** 2 + parts["extrinsics"] ** 2)
    return parts
