"""``H_wide_from_narrow``: robust fit to SIFT matches, refinement, uncertainty, plane geometry.

The homography maps *ideal* narrow pixels to *ideal* wide pixels (see :mod:`.camera`): the
keypoints are detected on the original images and only their coordinates are undistorted, so
no image is resampled.

Estimation: OpenCV's USAC with MAGSAC++ (Barath et al., CVPR 2020) or pycolmap's LO-RANSAC,
then a non-linear refinement of the symmetric transfer error [Hartley & Zisserman, 2nd ed.,
eq. 4.7] with a soft-L1 loss, in Hartley-normalised coordinates (sec. 4.4.4) so that the
eight free parameters are well conditioned. The refinement's Jacobian gives the covariance of H,
propagated to the mapping's uncertainty in wide pixels.

Plane geometry: for ``X_wide = R X_narrow + t`` and the plane ``n . X_narrow = d`` the induced
homography is ``H = K_w (R + t n^T / d) K_n^-1`` (eq. 13.2); at d -> infinity it is the
rotation-only ``K_w R K_n^-1``. A point at depth Z off the plane is mapped with an error of about
``f_wide * |t| * |1/Z - 1/d|`` pixels (the parallax the plane does not explain).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..errors import EstimationError
from ..geometry.camera import CameraModel
from ..geometry.homography import plane_from_homography, plane_homography
from ..runtime.mapping import apply_homography, map_at_depth, map_narrow_to_wide
from .features import Features, SiftOptions, detect_features, features_cached, match_features
from .workers import parallel_map

ESTIMATORS = ("magsac", "pycolmap")


@dataclass(frozen=True)
class HomographyOptions:
    """Options of the robust fit. Thresholds are in (ideal) pixels of the target image."""

    estimator: str = "magsac"
    threshold_px: float = 1.0
    confidence: float = 0.99999
    max_iters: int = 20000
    seed: int = 0
    min_inliers: int = 40
    guided_radius_px: float = 8.0
    prior_radius_px: float = 40.0
    #: narrow keypoints of each pair the first (wide-radius or unguided) match uses, spread
    #: evenly over the list; the first estimate only has to guide the full guided match
    first_pass_keypoints: int = 3000
    sift: SiftOptions = field(default_factory=SiftOptions)

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise EstimationError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if not self.threshold_px > 0:
            raise EstimationError("threshold_px must be positive")
        if self.first_pass_keypoints < 100:
            raise EstimationError("first_pass_keypoints must be at least 100")


# ------------------------------------------------------------------ robust fit
def _normalizer(points: np.ndarray) -> np.ndarray:
    """Similarity moving the centroid to 0 and the mean distance to sqrt(2) (H&Z 4.4.4)."""
    c = points.mean(axis=0)
    s = np.sqrt(2) / max(float(np.mean(np.linalg.norm(points - c, axis=1))), 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def robust_homography(src: np.ndarray, dst: np.ndarray, opt: HomographyOptions,
                      what: str = "matches") -> tuple[np.ndarray, np.ndarray]:
    """(H_dst_from_src, inlier mask) by MAGSAC++ or LO-RANSAC; EstimationError on failure."""
    if src.shape[0] < max(opt.min_inliers, 4):
        raise EstimationError(f"{what}: only {src.shape[0]} matches (need {opt.min_inliers}); "
                              "the images share too little texture")
    if opt.estimator == "magsac":
        cv2.setRNGSeed(opt.seed)
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, opt.threshold_px,
                                     maxIters=opt.max_iters, confidence=opt.confidence)
        inl = mask.ravel().astype(bool) if mask is not None else np.zeros(src.shape[0], bool)
    else:
        import pycolmap

        ro = pycolmap.RANSACOptions()
        ro.max_error = opt.threshold_px
        ro.confidence = opt.confidence
        ro.max_num_trials = opt.max_iters
        ro.random_seed = opt.seed
        out = pycolmap.estimate_homography_matrix(src, dst, ro)
        H = None if out is None else np.asarray(out["H"], dtype=np.float64)
        inl = np.zeros(src.shape[0], bool) if out is None else np.asarray(out["inlier_mask"], bool)
    if H is None or not np.all(np.isfinite(H)) or inl.sum() < opt.min_inliers:
        raise EstimationError(f"{what}: no homography with {opt.min_inliers} inliers among "
                              f"{src.shape[0]} matches (found {int(inl.sum())})")
    return H / H[2, 2], inl


def check_spread(points: np.ndarray, extent: float, what: str) -> None:
    """Refuse inliers that lie (nearly) on one line: a homography is not determined by them."""
    c = points - points.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[-1] / np.sqrt(points.shape[0]) < 0.01 * extent:
        raise EstimationError(f"{what}: the matches lie on a line (spread {s[-1] / np.sqrt(len(c)):.1f}"
                              " px across it); capture a scene with texture over the whole image")


@dataclass(frozen=True, eq=False)
class Refinement:
    """Refined H with the covariance of its 8 free parameters (normalised coordinates)."""

    H: np.ndarray
    T_src: np.ndarray
    T_dst: np.ndarray
    covariance: np.ndarray  # (8, 8)
    sigma_px: float
    residuals: np.ndarray  # (N, 4): forward (dst px) and backward (src px) transfer errors


def _h_from_params(p: np.ndarray, T_src: np.ndarray, T_dst: np.ndarray) -> np.ndarray:
    Hn = np.append(p, 1.0).reshape(3, 3)
    H = np.linalg.inv(T_dst) @ Hn @ T_src
    return H / H[2, 2]


def refine_homography(H0: np.ndarray, src: np.ndarray, dst: np.ndarray, loss_scale_px: float
                      ) -> Refinement:
    """Minimise the symmetric transfer error (soft-L1 beyond ``loss_scale_px``)."""
    T_src, T_dst = _normalizer(src), _normalizer(dst)
    Hn = T_dst @ H0 @ np.linalg.inv(T_src)
    p0 = (Hn / Hn[2, 2]).ravel()[:8]

    def fun(p: np.ndarray) -> np.ndarray:
        H = _h_from_params(p, T_src, T_dst)
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return np.full(4 * src.shape[0], 1e3)
        r = np.concatenate([apply_homography(H, src) - dst, apply_homography(Hi, dst) - src], 1)
        r[~np.isfinite(r)] = 1e3
        return r.ravel()

    res = least_squares(fun, p0, method="trf", loss="soft_l1", f_scale=loss_scale_px,
                        x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=200)
    r = res.fun.reshape(-1, 4)
    # covariance from the inliers' Gauss-Newton information, noise from their residuals
    J = res.jac
    m = r.size
    sigma = float(np.sqrt(np.sum(r**2) / max(m - 8, 1)))
    cov = sigma**2 * np.linalg.pinv(J.T @ J)
    return Refinement(_h_from_params(res.x, T_src, T_dst), T_src, T_dst, cov, sigma, r)


def mapping_uncertainty(narrow: CameraModel, wide: CameraModel, ref: Refinement,
                        pixels: np.ndarray) -> np.ndarray:
    """RMS length (px) of the mapped wide pixel's error at each narrow pixel:
    ``sqrt(var_x + var_y)`` from the covariance of H."""
    Hn = ref.T_dst @ ref.H @ np.linalg.inv(ref.T_src)
    p = (Hn / Hn[2, 2]).ravel()[:8]
    cols = []
    for j in range(8):
        e = np.zeros(8)
        e[j] = 1e-7 * max(abs(p[j]), 1e-3)
        a = map_narrow_to_wide(narrow, wide, _h_from_params(p + e, ref.T_src, ref.T_dst), pixels)
        b = map_narrow_to_wide(narrow, wide, _h_from_params(p - e, ref.T_src, ref.T_dst), pixels)
        cols.append(((a - b) / (2 * e[j])).ravel())
    J = np.stack(cols, axis=1)
    var = np.sum((J @ ref.covariance) * J, axis=1).reshape(-1, 2).sum(axis=1)
    return np.sqrt(np.maximum(var, 0.0))


def _fd_steps(v: np.ndarray) -> np.ndarray:
    """Central-difference steps for parameters ``v``: relative, with a floor."""
    return 1e-6 * np.maximum(np.abs(v), 1e-2)


def _perturbed_cameras(cam: CameraModel) -> Any:
    """``(step, camera + step, camera - step)`` for each intrinsics parameter of ``cam`` in the
    solver's order (``fx, fy, cx, cy, distortion``)."""
    from .bundle import camera_from_params, params_from_camera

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
    Hn = ref.T_dst @ ref.H @ np.linalg.inv(ref.T_src)
    p0 = (Hn / Hn[2, 2]).ravel()[:8]
    src_px, dst_px = res.narrow_px[res.inlier], res.wide_px[res.inlier]

    def resid(p: np.ndarray, cam_n: CameraModel, cam_w: CameraModel) -> np.ndarray:
        src, dst = cam_n.undistort_points(src_px), cam_w.undistort_points(dst_px)
        H = _h_from_params(p, ref.T_src, ref.T_dst)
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
            a = map_narrow_to_wide(*args_p, _h_from_params(p0 + h * dp, ref.T_src, ref.T_dst), pixels)
            b = map_narrow_to_wide(*args_m, _h_from_params(p0 - h * dp, ref.T_src, ref.T_dst), pixels)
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


# ------------------------------------------------------------------ rig homography
@dataclass(frozen=True, eq=False)
class PairImages:
    """One synchronised scene pair (grey images)."""

    stem: str
    narrow: np.ndarray
    wide: np.ndarray


@dataclass(frozen=True, eq=False)
class HomographyResult:
    """``H_wide_from_narrow`` and what it was fitted to.

    ``narrow_px``/``wide_px`` (M, 2): every pooled match in distorted pixels, ``pair`` (M,) its
    pair index, ``inlier`` (M,) the final inliers (transfer error in the distorted wide image
    below the threshold), ``transfer_px`` (M, 2) mapped minus observed wide pixel.
    """

    H_wide_from_narrow: np.ndarray
    narrow_px: np.ndarray
    wide_px: np.ndarray
    pair: np.ndarray
    inlier: np.ndarray
    transfer_px: np.ndarray
    refinement: Refinement
    stems: tuple[str, ...]
    options: HomographyOptions

    @property
    def inlier_rms_px(self) -> float:
        r = self.transfer_px[self.inlier]
        return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))

    def matches_data(self) -> dict[str, Any]:
        """Every pooled match as plain data (for the JSON beside the outputs, and plots)."""
        return {"narrow_px": np.round(self.narrow_px, 3).tolist(),
                "wide_px": np.round(self.wide_px, 3).tolist(),
                "pair": [self.stems[k] for k in self.pair], "inlier": self.inlier.tolist(),
                "transfer_px": np.round(self.transfer_px, 4).tolist()}

    def stats(self) -> dict[str, Any]:
        per_pair = {}
        for k, stem in enumerate(self.stems):
            sel = self.pair == k
            per_pair[stem] = {"matches": int(sel.sum()), "inliers": int((sel & self.inlier).sum())}
        return {"estimator": self.options.estimator, "threshold_px": self.options.threshold_px,
                "matches": int(self.inlier.size), "inliers": int(self.inlier.sum()),
                "inlier_rms_px": self.inlier_rms_px, "pairs": per_pair,
                "noise_sigma_px": self.refinement.sigma_px}


def _ideal(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    return camera.undistort_points(px)


def fit_rig_homography(narrow: CameraModel, wide: CameraModel, pairs: Sequence[PairImages],
                       opt: HomographyOptions | None = None,
                       prior_H: np.ndarray | None = None,
                       cache_dir: Path | None = None,
                       features: Sequence[tuple[Features, Features]] | None = None
                       ) -> HomographyResult:
    """Fit ``H_wide_from_narrow`` to the SIFT matches pooled over all scene pairs.

    Keypoints come from :func:`.features.features_cached` (``cache_dir``: the run's cache),
    the images on both cores, unless ``features`` (per pair, narrow and wide) gives them.

    Matching is guided by ``prior_H`` when given (e.g. the rotation-only homography of the
    extrinsics), else by a first unguided fit; either way the final matches are guided by the
    first robust estimate with a radius of ``guided_radius_px``.
    """
    opt = opt or HomographyOptions()
    if not pairs:
        raise EstimationError("no scene pairs to fit the homography to (scene/ is empty)")
    if features is None:
        images = [img for p in pairs for img in (p.narrow, p.wide)]
        found = parallel_map(lambda img: features_cached(img, opt.sift, cache_dir)[0], images)
        features = list(zip(found[0::2], found[1::2], strict=True))
    if len(features) != len(pairs):
        raise EstimationError(f"{len(features)} feature pairs for {len(pairs)} scene pairs")
    feats = list(features)

    def pooled(H: np.ndarray | None, radius: float, first: bool = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ns, ws, ks = [], [], []
        for k, (fn, fw) in enumerate(feats):
            predict = None if H is None else (
                lambda px, H=H: map_narrow_to_wide(narrow, wide, H, px))
            if first and len(fn) > opt.first_pass_keypoints:
                # a wide search radius (or none) costs per candidate pair: an even subset is
                # plenty for the first estimate
                fn = fn.subset(np.linspace(0, len(fn) - 1, opt.first_pass_keypoints).astype(np.intp))
            m = match_features(fn, fw, opt.sift, predict=predict, radius_px=radius)
            ns.append(fn.points_px[m[:, 0]])
            ws.append(fw.points_px[m[:, 1]])
            ks.append(np.full(m.shape[0], k))
        return np.concatenate(ns), np.concatenate(ws), np.concatenate(ks)

    what = "scene pairs " + ", ".join(p.stem for p in pairs)
    n_px, w_px, k_pair = pooled(prior_H, opt.prior_radius_px, first=True)
    H0, _ = robust_homography(_ideal(narrow, n_px), _ideal(wide, w_px), opt, what)
    # guided rematch around the first estimate: more matches, fewer wrong ones
    n_px, w_px, k_pair = pooled(H0, opt.guided_radius_px)
    src, dst = _ideal(narrow, n_px), _ideal(wide, w_px)
    ok = np.all(np.isfinite(src), 1) & np.all(np.isfinite(dst), 1)
    n_px, w_px, k_pair, src, dst = n_px[ok], w_px[ok], k_pair[ok], src[ok], dst[ok]
    H1, inl = robust_homography(src, dst, opt, what)
    check_spread(n_px[inl], max(narrow.width, narrow.height), what)
    ref = refine_homography(H1, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
    H = ref.H
    transfer = map_narrow_to_wide(narrow, wide, H, n_px) - w_px
    inlier = np.linalg.norm(transfer, axis=1) < opt.threshold_px
    if inlier.sum() < opt.min_inliers:
        raise EstimationError(f"{what}: only {int(inlier.sum())} matches agree with the fitted "
                              "homography; is the scene planar and far enough?")
    # refit on the final inlier set so that the covariance describes exactly those
    ref = refine_homography(H, src[inlier], dst[inlier], loss_scale_px=opt.threshold_px / 2)
    transfer = map_narrow_to_wide(narrow, wide, ref.H, n_px) - w_px
    return HomographyResult(ref.H, n_px, w_px, k_pair, inlier, transfer, ref,
                            tuple(p.stem for p in pairs), opt)


def fit_plane_pair(image_a: np.ndarray, image_b: np.ndarray, opt: HomographyOptions | None = None,
                   what: str = "pair") -> tuple[np.ndarray, dict[str, Any]]:
    """``H_b_from_a`` (pixels to pixels) for two images of a plane, with no intrinsics."""
    opt = opt or HomographyOptions(threshold_px=2.0)
    fa, fb = detect_features(image_a, opt.sift), detect_features(image_b, opt.sift)
    m = match_features(fa, fb, opt.sift)
    H0, _ = robust_homography(fa.points_px[m[:, 0]], fb.points_px[m[:, 1]], opt, what)
    m = match_features(fa, fb, opt.sift, predict=lambda p: apply_homography(H0, p),
                       radius_px=max(opt.guided_radius_px, 4 * opt.threshold_px))
    src, dst = fa.points_px[m[:, 0]], fb.points_px[m[:, 1]]
    H1, inl = robust_homography(src, dst, opt, what)
    check_spread(src[inl], max(image_a.shape), what)
    ref = refine_homography(H1, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
    err = np.linalg.norm(apply_homography(ref.H, src) - dst, axis=1)
    inlier = err < opt.threshold_px
    stats = {"keypoints_a": len(fa), "keypoints_b": len(fb), "matches": int(src.shape[0]),
             "inliers": int(inlier.sum()),
             "inlier_rms_px": float(np.sqrt(np.mean(err[inlier] ** 2))) if inlier.any() else None}
    return ref.H, stats


# ------------------------------------------------------------------ plane geometry
def depth_budget(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                 H: np.ndarray, plane_depth_m: float, depths_m: np.ndarray,
                 step_px: float = 60.0) -> dict[str, Any]:
    """Mapping error for points at depth Z (along the narrow axis) mapped with ``H``.

    Exact: a point at depth Z on the ray of each narrow pixel of a grid is projected into the
    wide camera through the extrinsics and compared with ``H``'s mapping of that pixel.
    Approximate: ``f_wide |t| |1/Z - 1/d|``.
    """
    pix = narrow.pixel_grid(step_px)
    rays = narrow.unproject(pix)
    mapped = map_narrow_to_wide(narrow, wide, H, pix)
    rows = []
    b = float(np.linalg.norm(t))
    for Z in np.asarray(depths_m, dtype=np.float64):
        X = rays * (Z / rays[:, 2:3])
        truth = wide.project(X @ R.T + t)
        err = np.linalg.norm(mapped - truth, axis=1)
        rows.append({"depth_m": float(Z), "rms_px": float(np.sqrt(np.nanmean(err**2))),
                     "max_px": float(np.nanmax(err)),
                     "approx_px": float(wide.fx * b * abs(1.0 / Z - 1.0 / plane_depth_m))})
    return {"plane_depth_m": float(plane_depth_m), "baseline_m": b, "rows": rows}


# ------------------------------------------------------------------ the homography written
#: ``HomographyChoice.source`` values
PLANE_AT_BEST_DEPTH, SIFT = "plane_at_best_depth", "sift"


def frame_grid(camera: CameraModel, step_px: float = 40.0) -> np.ndarray:
    """Pixels over the whole image, its outer edges included (convention: :mod:`.camera`)."""
    nx = max(int(np.ceil(camera.width / step_px)), 1) + 1
    ny = max(int(np.ceil(camera.height / step_px)), 1) + 1
    gx, gy = np.meshgrid(np.linspace(-0.5, camera.width - 0.5, nx),
                         np.linspace(-0.5, camera.height - 0.5, ny))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def worst_error_over_depths(narrow: CameraModel, wide: CameraModel, H: np.ndarray, R: np.ndarray,
                            t: np.ndarray, depths_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(D,) the largest distance (wide px) over ``grid`` between ``H``'s mapping of a narrow
    pixel and the exact wide pixel of the point at depth ``depths_m[k]`` on its ray."""
    mapped = map_narrow_to_wide(narrow, wide, H, grid)
    out = np.empty(len(depths_m))
    for k, z in enumerate(np.asarray(depths_m, dtype=np.float64)):
        err = np.hypot(*(mapped - map_at_depth(narrow, wide, R, t, grid, z)).T)
        out[k] = float(np.nanmax(err)) if np.isfinite(err).any() else np.inf
    return out


def depth_samples(depth_range_m: tuple[float, float], n: int = 25, also: Sequence[float] = ()) -> np.ndarray:
    """Depths over the range, even in 1/Z (where the parallax is linear), ends included."""
    z0, z1 = depth_range_m
    s = np.linspace(1.0 / z1, 1.0 / z0, n)
    extra = [z for z in also if z0 <= z <= z1]
    return np.unique(np.concatenate([1.0 / s, extra, [z0, z1]]))


def best_depth_homography(narrow: CameraModel, wide: CameraModel, R: np.ndarray, t: np.ndarray,
                          depth_range_m: tuple[float, float], grid: np.ndarray
                          ) -> tuple[float, np.ndarray, float]:
    """``(d, H, worst)``: the plane ``Z = d`` (normal the narrow optical axis) whose induced
    homography has the smallest worst-case mapping error over the depth range and ``grid``,
    found over ``1/d`` (bounded scalar search; the error is ~ ``|1/Z - 1/d|``, so the optimum
    is near the harmonic midpoint of the range, :func:`~.geometry.homography.best_plane_depth`,
    but lens distortion moves it), and that worst case."""
    from scipy.optimize import minimize_scalar

    z0, z1 = depth_range_m
    coarse = grid[:: max(1, grid.shape[0] // 400)]
    ends = np.array([z0, z1])
    e3 = np.array([0.0, 0.0, 1.0])

    def worst(s: float) -> float:
        H = plane_homography(narrow, wide, R, t, e3, 1.0 / s)
        return float(worst_error_over_depths(narrow, wide, H, R, t, ends, coarse).max())

    res = minimize_scalar(worst, bounds=(1.0 / z1, 1.0 / z0), method="bounded",
                          options={"xatol": 1e-4 * (1.0 / z0 - 1.0 / z1)})
    d = 1.0 / float(res.x)
    H = plane_homography(narrow, wide, R, t, e3, d)
    full = worst_error_over_depths(narrow, wide, H, R, t, depth_samples(depth_range_m, also=[d]), grid)
    return d, H, float(full.max())


@dataclass(frozen=True, eq=False)
class HomographyChoice:
    """The homography ``calib.yaml`` carries, and why.

    With extrinsics, the plane-induced homography at the best depth
    (:func:`best_depth_homography`) is written when its worst-case error over the depth range,
    plus the rotation check, is no larger than the SIFT homography's worst case over the range
    (the parallax of its scene plane, through the extrinsics). The rotation check
    (``rotation_check_px``) is what the extrinsics and the SIFT homography disagree on: the
    largest pixel distance over the narrow frame between the SIFT homography and the
    extrinsics' homography of the plane SIFT saw (the plane fitted with the extrinsics' R and
    t, :func:`~dualcam_calib.geometry.homography.plane_from_homography`). A wrong rotation moves
    every mapped pixel, and the plane cannot absorb it, except the part about the axis across
    the baseline, which looks like a change of the plane's depth from one plane (and is then
    a shift of the best depth, not a test failure). Otherwise, and without extrinsics, the
    SIFT homography.
    """

    H_wide_from_narrow: np.ndarray
    source: str
    reason: str
    depth_range_m: tuple[float, float]
    plane_depth_m: float | None = None
    worst_px_sift: float | None = None
    worst_px_plane: float | None = None
    rotation_check_px: float | None = None

    @property
    def worst_px_written(self) -> float | None:
        return self.worst_px_plane if self.source == PLANE_AT_BEST_DEPTH else self.worst_px_sift

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "reason": self.reason,
                "depth_range_m": [float(v) for v in self.depth_range_m],
                "plane_depth_m": self.plane_depth_m, "worst_px_written": self.worst_px_written,
                "worst_px_sift": self.worst_px_sift, "worst_px_plane_at_best_depth": self.worst_px_plane,
                "rotation_check_px": self.rotation_check_px,
                "H_wide_from_narrow": [[float(v) for v in row] for row in self.H_wide_from_narrow]}


def choose_homography(narrow: CameraModel, wide: CameraModel, H_sift: np.ndarray,
                      R: np.ndarray | None, t: np.ndarray | None, depth_range_m: tuple[float, float],
                      grid_step_px: float = 40.0) -> HomographyChoice:
    """The homography to write (see :class:`HomographyChoice`), over the whole narrow frame."""
    if R is None or t is None:
        return HomographyChoice(H_sift, SIFT, "no extrinsics (no board view both cameras saw): "
                                "the SIFT homography of the scene pairs", tuple(depth_range_m))
    grid = frame_grid(narrow, grid_step_px)
    plane = plane_from_homography(H_sift, narrow, wide, R, t)
    n = None if plane["normal"] is None else np.array(plane["normal"])
    H_seen = plane_homography(narrow, wide, R, t, n, plane["distance_m"])
    diff = np.hypot(*(map_narrow_to_wide(narrow, wide, H_seen, grid)
                      - map_narrow_to_wide(narrow, wide, H_sift, grid)).T)
    rot_px = float(np.nanmax(diff))
    d, H_best, worst_plane = best_depth_homography(narrow, wide, R, t, depth_range_m, grid)
    worst_sift = float(worst_error_over_depths(narrow, wide, H_sift, R, t, depth_samples(depth_range_m),
                                               grid).max())
    z0, z1 = depth_range_m
    common = dict(depth_range_m=(float(z0), float(z1)), plane_depth_m=d, worst_px_sift=worst_sift,
                  worst_px_plane=worst_plane, rotation_check_px=rot_px)
    if worst_plane + rot_px <= worst_sift:
        return HomographyChoice(H_best, PLANE_AT_BEST_DEPTH,
                                f"plane at {d:.1f} m from the extrinsics: worst {worst_plane:.3f} px over "
                                f"{z0:g}-{z1:g} m (+ {rot_px:.3f} px disagreement with SIFT) against "
                                f"{worst_sift:.3f} px for the SIFT homography", **common)
    return HomographyChoice(H_sift, SIFT,
                            f"SIFT homography: worst {worst_sift:.3f} px over {z0:g}-{z1:g} m; the plane "
                            f"at {d:.1f} m from the extrinsics would be {worst_plane:.3f} px, but the "
                            f"extrinsics disagree with SIFT by {rot_px:.3f} px", **common)
