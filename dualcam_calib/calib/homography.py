"""``H_dst_from_src`` by a robust fit to SIFT matches: the rig's ``H_wide_from_narrow``, a plane's.

The rig's homography maps *ideal* narrow pixels to *ideal* wide pixels (see
:mod:`dualcam_calib.geometry.camera`): the keypoints are detected on the original images and
only their coordinates are undistorted, so no image is resampled.

One pair fit (:func:`fit_pair_homography`) serves the rig (:func:`fit_rig_homography`), two
images of a plane (:func:`fit_plane_pair`, ``match-plane``) and the held-out measurement
(:mod:`.heldout`): matching (unguided or guided), a robust fit (OpenCV's USAC with MAGSAC++,
Barath et al., CVPR 2020, or pycolmap's LO-RANSAC), the spread check, then a non-linear
refinement of the symmetric transfer error [Hartley & Zisserman, 2nd ed., eq. 4.7] with a
soft-L1 loss, in Hartley-normalised coordinates (sec. 4.4.4) so that the eight free parameters
are well conditioned. The refinement's Jacobian gives the covariance of H
(:mod:`.mapping_uncertainty` propagates it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from ..errors import EstimationError
from ..geometry.camera import CameraModel
from ..runtime.mapping import apply_homography, map_narrow_to_wide
from ..workers import parallel_map
from .features import Features, SiftOptions, detect_features, features_cached, match_features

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
        import pycolmap  # an optional dependency: imported only when asked for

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

    def params(self) -> np.ndarray:
        """H's 8 free parameters in the normalised coordinates (``H[2, 2] = 1`` there)."""
        Hn = self.T_dst @ self.H @ np.linalg.inv(self.T_src)
        return (Hn / Hn[2, 2]).ravel()[:8]

    def homography(self, p: np.ndarray) -> np.ndarray:
        """H (pixels) of the normalised parameters ``p`` (8,)."""
        return _h_from_params(p, self.T_src, self.T_dst)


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


# ------------------------------------------------------------------ the pair fit
class PairFitError(EstimationError):
    """A pair fit that failed after matching; ``matches``: how many matches it had."""

    def __init__(self, message: str, matches: int) -> None:
        super().__init__(message)
        self.matches = matches


@dataclass(frozen=True, eq=False)
class PairFit:
    """``H`` (``dst_from_src``, ideal pixels) fitted to the matches of one or more image pairs.

    ``src_px``/``dst_px`` (M, 2): the final pass's matches as detected (those both cameras can
    undistort), ``pair`` (M,) the image pair each comes from, ``transfer_px`` (M, 2) ``H``'s
    mapping of ``src_px`` minus ``dst_px`` in the destination image as detected, ``inlier`` (M,)
    its length below the threshold; ``matches``: the final pass's count before undistortion.
    """

    H: np.ndarray
    src_px: np.ndarray
    dst_px: np.ndarray
    pair: np.ndarray
    inlier: np.ndarray
    transfer_px: np.ndarray
    refinement: Refinement
    matches: int


Predict = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (H, source pixels) -> destination pixels


def _pooled_matches(features: Sequence[tuple[Features, Features]], opt: HomographyOptions,
                    transfer: Predict, H: np.ndarray | None, radius_px: float,
                    keypoints: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches of every pair, pooled: (source px, destination px, pair index); guided by ``H``
    within ``radius_px`` when given, on an even subset of ``keypoints`` source keypoints when
    given (a wide search radius, or none, costs per candidate pair: for a first estimate a
    subset is plenty)."""
    src, dst, pair = [], [], []
    for k, (fs, fd) in enumerate(features):
        predict = None if H is None else (lambda px, H=H: transfer(H, px))
        if keypoints is not None and len(fs) > keypoints:
            fs = fs.subset(np.linspace(0, len(fs) - 1, keypoints).astype(np.intp))
        m = match_features(fs, fd, opt.sift, predict=predict, radius_px=radius_px)
        src.append(fs.points_px[m[:, 0]])
        dst.append(fd.points_px[m[:, 1]])
        pair.append(np.full(m.shape[0], k))
    return np.concatenate(src), np.concatenate(dst), np.concatenate(pair)


def fit_pair_homography(features: Sequence[tuple[Features, Features]], opt: HomographyOptions,
                        what: str, extent_px: float,
                        cameras: tuple[CameraModel, CameraModel] | None = None,
                        prior_H: np.ndarray | None = None, first_keypoints: int | None = None,
                        rematch_radius_px: float | None = None, refit: bool = False) -> PairFit:
    """Matching -> robust fit -> spread check -> refinement, over the pairs' keypoints pooled.

    ``features``: per image pair, the source's and the destination's keypoints. ``cameras``
    (source, destination): H between their ideal pixels, transfer judged in the destination
    image as detected; None: between the pixels themselves. The first matching pass is guided
    by ``prior_H`` within ``opt.prior_radius_px`` when given, else unguided, on at most
    ``first_keypoints`` source keypoints per pair when given; ``rematch_radius_px``: a second
    pass guided by the first robust estimate within that radius (more matches, fewer wrong
    ones), else the first pass's matches are final. The robust fit's inliers must spread over
    the source image (``extent_px``: its larger side, :func:`check_spread`); the refinement
    starts from the robust estimate on its inliers; the inliers are then the matches whose
    transfer is below ``opt.threshold_px``. ``refit``: refine once more on exactly those (at
    least ``opt.min_inliers``), so that the covariance describes them. PairFitError (with the
    match count) when a step fails.
    """
    if cameras is None:
        def transfer(H: np.ndarray, px: np.ndarray) -> np.ndarray:
            return apply_homography(H, px)
    else:
        def transfer(H: np.ndarray, px: np.ndarray) -> np.ndarray:
            return map_narrow_to_wide(cameras[0], cameras[1], H, px)

    def usable(src_px: np.ndarray, dst_px: np.ndarray, pair: np.ndarray) -> tuple[np.ndarray, ...]:
        src = src_px if cameras is None else cameras[0].undistort_points(src_px)
        dst = dst_px if cameras is None else cameras[1].undistort_points(dst_px)
        ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
        return src_px[ok], dst_px[ok], pair[ok], src[ok], dst[ok]

    src_px, dst_px, pair = _pooled_matches(features, opt, transfer, prior_H, opt.prior_radius_px,
                                           first_keypoints)
    matches = src_px.shape[0]
    try:
        src_px, dst_px, pair, src, dst = usable(src_px, dst_px, pair)
        H, inl = robust_homography(src, dst, opt, what)
        if rematch_radius_px is not None:
            src_px, dst_px, pair = _pooled_matches(features, opt, transfer, H, rematch_radius_px, None)
            matches = src_px.shape[0]
            src_px, dst_px, pair, src, dst = usable(src_px, dst_px, pair)
            H, inl = robust_homography(src, dst, opt, what)
        check_spread(src_px[inl], extent_px, what)
        ref = refine_homography(H, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
        transfer_px = transfer(ref.H, src_px) - dst_px
        inlier = np.linalg.norm(transfer_px, axis=1) < opt.threshold_px
        if refit:
            if inlier.sum() < opt.min_inliers:
                raise EstimationError(f"{what}: only {int(inlier.sum())} matches agree with the "
                                      "fitted homography; is the scene planar and far enough?")
            ref = refine_homography(ref.H, src[inlier], dst[inlier], loss_scale_px=opt.threshold_px / 2)
            transfer_px = transfer(ref.H, src_px) - dst_px
    except PairFitError:
        raise
    except EstimationError as exc:
        raise PairFitError(exc.detail, matches) from None
    return PairFit(ref.H, src_px, dst_px, pair, inlier, transfer_px, ref, matches)


# ------------------------------------------------------------------ the rig and a plane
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
    extrinsics), else by a first unguided fit on a subset of the keypoints; either way the
    final matches are guided by the first robust estimate with a radius of
    ``guided_radius_px`` (:func:`fit_pair_homography`).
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
    what = "scene pairs " + ", ".join(p.stem for p in pairs)
    fit = fit_pair_homography(list(features), opt, what, max(narrow.width, narrow.height),
                              (narrow, wide), prior_H, first_keypoints=opt.first_pass_keypoints,
                              rematch_radius_px=opt.guided_radius_px, refit=True)
    return HomographyResult(fit.H, fit.src_px, fit.dst_px, fit.pair, fit.inlier, fit.transfer_px,
                            fit.refinement, tuple(p.stem for p in pairs), opt)


def fit_plane_pair(image_a: np.ndarray, image_b: np.ndarray, opt: HomographyOptions | None = None,
                   what: str = "pair") -> tuple[np.ndarray, dict[str, Any]]:
    """``H_b_from_a`` (pixels to pixels) for two images of a plane, with no intrinsics."""
    opt = opt or HomographyOptions(threshold_px=2.0)
    fa, fb = detect_features(image_a, opt.sift), detect_features(image_b, opt.sift)
    fit = fit_pair_homography([(fa, fb)], opt, what, max(image_a.shape),
                              rematch_radius_px=max(opt.guided_radius_px, 4 * opt.threshold_px))
    err = np.linalg.norm(fit.transfer_px, axis=1)
    stats = {"keypoints_a": len(fa), "keypoints_b": len(fb), "matches": int(fit.src_px.shape[0]),
             "inliers": int(fit.inlier.sum()),
             "inlier_rms_px": float(np.sqrt(np.mean(err[fit.inlier] ** 2))) if fit.inlier.any() else None}
    return fit.H, stats
