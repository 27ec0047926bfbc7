"""Fitting one lens model to one camera's board observations.

OpenCV's calibration is the engine that starts each lens model (``cv2.calibrateCamera`` for
radtan and rational, ``cv2.fisheye.calibrate`` for Kannala-Brandt, seeded from a range of
fields of view because the fisheye solver diverges from a poor start); our bundle adjustment
(:mod:`.bundle`) then refines it with the same lens-model code the rest of the tool uses, and
supplies what OpenCV does not: per-corner weights, iterative outlier rejection and the full
covariance (:func:`fit_covariance`).

* starts: :func:`best_start` tries OpenCV's solvers, field-of-view seeds and converted fits of
  other models, and keeps the lowest quick cost (90th-percentile error after a short solve);
* the robust fit: :func:`fit_model`, weighted least squares with a Huber loss (IRLS), gross
  misdetections and far-off views set aside;
* the noise scale and the covariance of a fit: :func:`fit_covariance`;
* a subset of the views refitted from a full fit: :func:`refit_subset`.

Which model to fit is :mod:`.model_choice`'s question; the stage is :mod:`.intrinsics`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CalibrationError, CameraModelError
from ..geometry.camera import FISHEYE_MODELS, MODEL_N_COEFFS, CameraModel
from .analysis import convert_model
from .bundle import BundleResult, Observations, bundle_adjust, free_intrinsics, project_views
from .covariance import embed_covariance, intrinsics_covariance, scaled_inverse, solve_covariance

_FOV_SEEDS_DEG = (90.0, 125.0, 60.0, 160.0, 40.0, 190.0)
_START_MAX_VIEWS = 20


@dataclass(frozen=True)
class IntrinsicsOptions:
    """Options of the intrinsics stage, :func:`.intrinsics.calibrate_intrinsics` (defined here, in
    its lowest module: the fit, the model choice and the stage each read their part).

    Each corner is weighted by its own standard deviation (from the detector); a Huber loss
    (``huber_k`` normalised units) takes the tails and only gross misdetections, beyond
    ``gross_sigma`` robust standard deviations, are rejected. Views whose normalised RMS
    exceeds ``view_rms_factor`` times the median are set aside (a wrong pose, a moved board).
    """

    model: str = "auto"
    huber_k: float = 3.0
    gross_sigma: float = 12.0
    view_rms_factor: float = 3.0
    max_outlier_rounds: int = 6
    folds: int = 5
    cv_splits: int = 4  # balanced two-half splits pooled by cross_validation
    min_corners_per_view: int = 8
    min_views: int = 4
    seed: int = 0
    parsimony: float = 0.02  # a simpler model within 2% of the best held-out error wins
    #: model choice spends time on contenders only: a candidate whose quick cost (90th
    #: percentile error after a short solve) is above ``drop_factor`` times the best is
    #: dropped unfitted, and the candidates other than the quick leader are solved with at
    #: most ``loser_max_iter`` iterations per bundle adjustment (the chosen one is then
    #: solved in full)
    drop_factor: float = 2.0
    loser_max_iter: int = 25
    # degenerate captures are refused, not fitted (see check_coverage, check_tilt)
    min_tilt_deg: float = 5.0
    min_coverage: float = 0.08
    #: smallest corner sigma the weights believe, px: no corner outweighs the rest by more than
    #: the lens model's own accuracy allows
    sigma_floor_px: float = 0.005
    #: the board's physical size (W, H), m: its shape (:mod:`..geometry.board`) is estimated
    #: when the data support it (:mod:`.board_shape`); None: a plane, as with ``flat_board``
    board_size_m: tuple[float, float] | None = None
    #: the board is flat (rig.yaml ``target.flat: true``): no shape is estimated
    flat_board: bool = False

    def __post_init__(self) -> None:
        if self.model != "auto" and self.model not in MODEL_N_COEFFS:
            raise CalibrationError(f"unknown lens model {self.model!r}")
        if not (self.huber_k > 0 and self.gross_sigma > self.huber_k and self.view_rms_factor > 1):
            raise CalibrationError("need huber_k > 0, gross_sigma > huber_k and view_rms_factor > 1")
        if self.folds < 2 or self.cv_splits < 1:
            raise CalibrationError("folds must be >= 2 and cv_splits >= 1")
        if not (self.drop_factor > 1 and self.loser_max_iter >= 1):
            raise CalibrationError("need drop_factor > 1 and loser_max_iter >= 1")
        if not (0 <= self.min_tilt_deg < 90 and 0 <= self.min_coverage < 1):
            raise CalibrationError("min_tilt_deg must be in [0, 90) and min_coverage in [0, 1)")
        if not self.sigma_floor_px > 0:
            raise CalibrationError("sigma_floor_px must be positive")
        if self.board_size_m is not None and not (
                len(self.board_size_m) == 2 and all(np.isfinite(v) and v > 0 for v in self.board_size_m)):
            raise CalibrationError(f"board_size_m must be two positive sizes, got {self.board_size_m!r}")


@dataclass(frozen=True, eq=False)
class Fit:
    """One model fitted by weighted, robust least squares.

    ``inlier`` (M,): corners not rejected as gross misdetections, in a used view; ``weights``
    (M,): the final weight of each (1 / sigma times the Huber factor; 0 where not an inlier);
    ``scale``: the normalised residuals' standard deviation (1 when the detector's sigmas are
    right), the factor of the covariance (:func:`fit_covariance`); ``sigma_px``: the typical corner noise, px.
    """

    camera: CameraModel
    rvecs: np.ndarray  # (V, 3) for every view; NaN for views that were dropped
    tvecs: np.ndarray
    inlier: np.ndarray  # (M,) corner mask over all observations
    view_used: np.ndarray  # (V,)
    residuals: np.ndarray  # (M, 2) px, every corner (dropped views: NaN)
    sigma_px: float
    bundle: BundleResult
    weights: np.ndarray
    scale: float
    #: (2,) the board's sag (m) solved with the intrinsics (:mod:`..geometry.board`); None: flat
    sag_m: np.ndarray | None = None


# ------------------------------------------------------------------ starts
def pnp_poses(camera: CameraModel, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
    """Per-view board poses for a given camera: rays -> normalized points -> planar PnP."""
    rv = np.zeros((obs.n_views, 3))
    tv = np.zeros((obs.n_views, 3))
    rays = camera.unproject(obs.image_points)
    for v in range(obs.n_views):
        sel = (obs.view == v) & (rays[:, 2] > 0.05)
        if sel.sum() < 4:
            tv[v] = [0.0, 0.0, 1.0]
            continue
        xy = rays[sel, :2] / rays[sel, 2:3]
        ok, r, t = cv2.solvePnP(obs.object_points[sel], xy, np.eye(3), None,
                                flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            ok, r, t = cv2.solvePnP(obs.object_points[sel], xy, np.eye(3), None)
        rv[v], tv[v] = r.ravel(), t.ravel()
    return rv, tv


#: cv2.calibrateCamera's flags for the perspective models beyond radtan; thin prism and tilt
#: start with k4..k6 at zero (no CALIB_RATIONAL_MODEL: on a mild lens they are nearly
#: degenerate with k1..k3), which the bundle adjustment then frees
_OPENCV_FLAGS = {
    "opencv-rational": cv2.CALIB_RATIONAL_MODEL,
    "opencv-thinprism": cv2.CALIB_THIN_PRISM_MODEL,
    "opencv-tilted": cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL,
}


def _opencv_start(model: str, obs: Observations, size: tuple[int, int],
                  guess: CameraModel | None) -> CameraModel | None:
    """A first estimate from OpenCV's own calibration, or None when it fails.

    At most ``_START_MAX_VIEWS`` views, spread over the capture, are given to OpenCV: this is
    only the start of the bundle adjustment over all views, and OpenCV's solvers grow faster
    than linearly with the views (``cv2.fisheye.calibrate``: ~10 s on 450 views).
    """
    views = np.arange(obs.n_views)
    if views.size > _START_MAX_VIEWS:
        views = np.unique(np.round(np.linspace(0, obs.n_views - 1, _START_MAX_VIEWS)).astype(int))
    objs = [obs.object_points[obs.view == v].astype(np.float32) for v in views]
    imgs = [obs.image_points[obs.view == v].astype(np.float32) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 60, 1e-9)
    try:
        if model in FISHEYE_MODELS:  # fisheye-radtan-thinprism starts as a plain fisheye
            K0 = guess.camera_matrix.copy() if guess is not None else None
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            if K0 is not None:
                flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            _, K, D, _, _ = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3).astype(np.float64) for o in objs],
                [i.reshape(-1, 1, 2).astype(np.float64) for i in imgs],
                size, K0, np.zeros(4), flags=flags, criteria=crit)
            D = np.concatenate([D.ravel(), np.zeros(MODEL_N_COEFFS[model] - 4)])
        else:
            flags = _OPENCV_FLAGS.get(model, 0)
            K0 = None
            if guess is not None:
                K0 = guess.camera_matrix.copy()
                flags |= cv2.CALIB_USE_INTRINSIC_GUESS
            _, K, D, _, _ = cv2.calibrateCamera(objs, imgs, size, K0, None, flags=flags,
                                                criteria=crit)
            D = D.ravel()[: MODEL_N_COEFFS[model]]
        K[0, 1] = 0.0
        return CameraModel(model, size[0], size[1], K, D)
    except (cv2.error, ValueError, Exception):
        return None


def _fov_seed(size: tuple[int, int], hfov_deg: float, model: str) -> CameraModel:
    half = np.radians(hfov_deg) / 2
    w, h = size
    f = (w / 2) / half if model in FISHEYE_MODELS else (w / 2) / np.tan(min(half, 1.4))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    return CameraModel(model, w, h, K, np.zeros(MODEL_N_COEFFS[model]))


#: a model that extends another (its terms plus some; the extra ones zero: the other) -> that
#: other (:func:`extended`)
EXTENDS = {"opencv-thinprism": "opencv-radtan", "opencv-tilted": "opencv-thinprism",
           "fisheye-radtan-thinprism": "opencv-fisheye"}


def extended(camera: CameraModel, model: str) -> CameraModel:
    """``camera`` as the ``model`` that extends it (:data:`EXTENDS`): the same camera matrix and
    coefficients, the extra terms zero (each extension's coefficients begin with those of the
    model it extends, in OpenCV's order: radtan's 5 lead the thin prism's 12, those the tilted
    model's 14, KB4's 4 the decentred fisheye's 10)."""
    D = np.zeros(MODEL_N_COEFFS[model])
    D[:camera.distortion.size] = camera.distortion
    return CameraModel(model, camera.width, camera.height, camera.camera_matrix, D)


def _starts(model: str, obs: Observations, size: tuple[int, int],
            others: Sequence[CameraModel]) -> Iterator[CameraModel]:
    """Candidate starting cameras for ``model``, best guesses first (lazily: the caller stops
    at the first that converges, and each OpenCV start costs a solve)."""
    if (base := EXTENDS.get(model)) is not None:
        # the model it extends starts where it does (OpenCV's solver for it is the robust one)
        # and the extra terms start at zero
        yield from (extended(cam, model) for cam in _starts(base, obs, size, ()))
    elif model in FISHEYE_MODELS:
        for hfov in _FOV_SEEDS_DEG:
            cam = _opencv_start(model, obs, size, _fov_seed(size, hfov, model))
            if cam is not None:
                yield cam
            yield _fov_seed(size, hfov, model)
    else:
        cam = _opencv_start(model, obs, size, None)
        if cam is not None:
            yield cam
        # OpenCV's closed-form start fails on near-degenerate views: pinhole guesses as backup
        yield from (_fov_seed(size, hfov, model) for hfov in _FOV_SEEDS_DEG if hfov < 150)
    for other in others:  # a fitted camera of another model, converted
        with contextlib.suppress(CalibrationError, ValueError):
            yield convert_model(other, model)


# ------------------------------------------------------------------ robust fitting
def residual_rms(r: np.ndarray) -> float:
    """RMS length of residual vectors ``r`` (M, 2), px; NaN for none."""
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if r.size else float("nan")


def _quick_cost(camera: CameraModel, obs: Observations) -> tuple[float, BundleResult | None]:
    """90th percentile of the reprojection error after a short bundle adjustment from ``camera``.

    Not the median: a lens model that fits only the image centre (a perspective model on a
    fisheye) has a small median and a large tail.
    """
    try:
        rv, tv = pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, max_nfev=30)
    # CameraModelError: the short solve left no camera (a focal length below zero, say): a
    # failed start like any other
    except (CalibrationError, CameraModelError, ValueError, np.linalg.LinAlgError):
        return float("inf"), None
    norm = np.linalg.norm(res.residuals, axis=1)
    return float(np.percentile(np.where(np.isfinite(norm), norm, np.inf), 90)), res


def _refresh_dropped_poses(camera: CameraModel, obs: Observations, view_used: np.ndarray,
                           rvecs: np.ndarray, tvecs: np.ndarray, sag_m: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Poses of the views not in the last solve, fitted with the intrinsics (and the board's
    sag) fixed."""
    dropped = np.nonzero(~view_used)[0]
    if dropped.size == 0:
        return rvecs, tvecs
    sel = np.isin(obs.view, dropped)
    sub = obs.subset(sel)
    order = np.unique(obs.view[sel])
    rvecs, tvecs = rvecs.copy(), tvecs.copy()
    try:
        rv, tv = pnp_poses(camera, sub)
        res = bundle_adjust(camera, rv, tv, sub, fix_intrinsics=True, max_nfev=50, sag_m=sag_m)
        rvecs[order], tvecs[order] = res.rvecs, res.tvecs
    except (CalibrationError, np.linalg.LinAlgError, ValueError):
        pass  # they stay set aside
    return rvecs, tvecs


def _noise_scale(resid: np.ndarray, weights: np.ndarray, base: np.ndarray, n_params: int
                 ) -> tuple[float, float]:
    """(scale, sigma_px) of a weighted solve over the corners ``resid`` (M, 2) px: the weighted
    residuals' standard deviation (chi^2 over its degrees of freedom; 1 when the corner sigmas
    are right) and the typical corner noise it implies, px (``base``: the corners' base
    weights, 1 / sigma)."""
    chi2 = float(np.sum((resid * weights[:, None]) ** 2))
    scale = float(np.sqrt(chi2 / max(2 * resid.shape[0] - n_params, 1)))
    return scale, scale * float(np.median(1.0 / base))


def corner_weights(obs: Observations, floor_px: float) -> np.ndarray:
    """(M,) base weights: 1 / each corner's sigma (floored), ones when the detector gave none."""
    if obs.sigma_px is None:
        return np.ones(obs.view.size)
    sigma = np.asarray(obs.sigma_px, dtype=np.float64)
    return 1.0 / np.maximum(np.where(np.isfinite(sigma), sigma, np.inf), floor_px)


def _robust_scale(z: np.ndarray) -> float:
    """Per-axis robust standard deviation (MAD) of normalised residual components."""
    comp = z[np.all(np.isfinite(z), axis=1)].ravel()
    if comp.size < 8:
        return float("nan")
    return max(1.4826 * float(np.median(np.abs(comp - np.median(comp)))), 1e-9)


def best_start(model: str, obs: Observations, size: tuple[int, int],
               others: Sequence[CameraModel] = (), start: CameraModel | None = None,
               give_up_above: float = float("inf")) -> tuple[float, BundleResult]:
    """(quick cost, short solve) of the best starting point of ``model``.

    Without ``start``, OpenCV's solvers and converted ``others`` are tried and the one with the
    lowest quick cost (:func:`_quick_cost`) is kept (the search stops at the first
    that reaches the detector's noise level, or when the best so far is above
    ``give_up_above``: another model is already far better). The quick cost also ranks the
    candidates of ``auto`` before any full solve.
    """
    best: tuple[float, BundleResult | None] = (float("inf"), None)
    for cand in [start] if start is not None else _starts(model, obs, size, others):
        cost, res = _quick_cost(cand, obs)
        if cost < best[0]:
            best = (cost, res)
        if best[0] < 1.0 or best[0] > give_up_above:  # converged, or hopeless: stop here
            break
    if best[1] is None or not np.isfinite(best[0]):
        raise CalibrationError(f"{model}: no starting point converged")
    return best[0], best[1]


def fit_model(model: str, obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
              others: Sequence[CameraModel] = (), start: CameraModel | None = None,
              initial: BundleResult | Fit | None = None, max_iter: int = 200,
              fit_sag: bool = False) -> Fit:
    """Fit ``model`` to all views by weighted, robust least squares (IRLS with a Huber loss).

    The solve starts from ``initial`` (a short solve of :func:`best_start`), else from the
    best start found from ``start`` or, without it, from OpenCV's solvers and ``others``. Each
    corner counts by 1 / its sigma; residuals beyond ``huber_k`` robust sigmas are down-weighted
    (Huber, IRLS: Holland & Welsch 1977), beyond ``gross_sigma`` rejected as misdetections
    (:func:`_reweight`). ``max_iter`` caps the Levenberg-Marquardt iterations of each bundle
    adjustment. ``fit_sag``: the board's shape is solved too (two parabolas,
    :mod:`..geometry.board`; from ``initial``'s when it is a fit that had one, else flat).
    ``initial`` may be another :class:`Fit` (of this model: a refit with the shape, say).
    """
    if initial is None:
        initial = best_start(model, obs, size, others, start)[1]
    camera, rvecs, tvecs = initial.camera, initial.rvecs.copy(), initial.tvecs.copy()
    sag = None if not fit_sag else np.zeros(2) if initial.sag_m is None else initial.sag_m.copy()
    if isinstance(initial, Fit):  # its set-aside views have no pose: fresh ones
        rvecs, tvecs = _refresh_dropped_poses(camera, obs, initial.view_used, rvecs, tvecs, sag)

    V, M = obs.n_views, obs.view.size
    base = corner_weights(obs, opt.sigma_floor_px)
    inlier = np.ones(M, dtype=bool)
    view_used = np.ones(V, dtype=bool)
    huber = np.ones(M)
    converged = False
    for _round in range(opt.max_outlier_rounds + 1):
        keep = inlier & view_used[obs.view]
        used = np.nonzero(view_used)[0]
        result = bundle_adjust(camera, rvecs[used], tvecs[used], obs.subset(keep),
                               weights=(base * np.sqrt(huber))[keep], max_nfev=max_iter,
                               sag_m=sag, fit_sag=fit_sag)
        camera, sag = result.camera, result.sag_m
        rvecs[used], tvecs[used] = result.rvecs, result.tvecs
        if converged or _round == opt.max_outlier_rounds:
            break
        # views set aside get a fresh pose from the current intrinsics, so that a view dropped
        # for a bad start (a flipped planar pose, say) can come back
        rvecs, tvecs = _refresh_dropped_poses(camera, obs, view_used, rvecs, tvecs, sag)
        resid = project_views(camera, rvecs, tvecs, obs, sag) - obs.image_points
        z = resid * base[:, None]  # normalised: unit variance where the sigmas are right
        new_inlier, new_huber, new_used = _reweight(model, z, keep, view_used, obs.view, opt)
        converged = (np.array_equal(new_inlier, inlier) and np.array_equal(new_used, view_used)
                     and float(np.max(np.abs(new_huber - huber))) < 0.02)
        inlier, view_used, huber = new_inlier, new_used, new_huber
    resid = project_views(camera, rvecs, tvecs, obs, sag) - obs.image_points
    resid[~view_used[obs.view]] = np.nan
    final = inlier & view_used[obs.view]
    weights = np.where(final, base * np.sqrt(huber), 0.0)
    scale, sigma_px = _noise_scale(resid[final], weights[final], base[final], result.jac.shape[1])
    rvecs[~view_used], tvecs[~view_used] = np.nan, np.nan
    return Fit(camera, rvecs, tvecs, final, view_used, resid, sigma_px, result, weights, scale, sag)


def _reweight(model: str, z: np.ndarray, keep: np.ndarray, view_used: np.ndarray, view: np.ndarray,
              opt: IntrinsicsOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One IRLS round's new weights from the normalised residuals ``z`` (M, 2) of every corner:
    (inlier (M,), Huber factor (M,), view used (V,)).

    The residuals are measured in robust standard deviations (:func:`_robust_scale` over the
    corners ``keep`` of the last solve); beyond ``gross_sigma`` a corner is rejected, beyond
    ``huber_k`` its squared weight is ``huber_k / u`` (Huber's loss); a view whose normalised RMS
    exceeds ``view_rms_factor`` times the median of the views in use (``view_used`` (V,)), or
    with fewer than ``min_corners_per_view`` inliers, is set aside.
    """
    V = view_used.size
    scale = _robust_scale(z[keep])
    if not np.isfinite(scale):
        raise CalibrationError(f"{model}: the solve diverged (no corner projects)")
    with np.errstate(invalid="ignore"):
        u = np.linalg.norm(z, axis=1) / scale
    finite = np.isfinite(u)
    new_inlier = finite & (u <= opt.gross_sigma)
    new_huber = np.where(finite & (u > opt.huber_k), opt.huber_k / np.where(finite, u, 1.0), 1.0)
    zz = np.where(new_inlier[:, None], z, 0.0)
    n_in = np.bincount(view[new_inlier], minlength=V)
    view_ms = np.bincount(view, weights=np.sum(zz * zz, axis=1), minlength=V) / np.maximum(n_in, 1)
    view_rms = np.where(n_in > 0, np.sqrt(view_ms), np.nan)
    med = float(np.nanmedian(view_rms[view_used]))
    with np.errstate(invalid="ignore"):
        new_used = (n_in >= opt.min_corners_per_view) & ~(view_rms > opt.view_rms_factor * med)
    if new_used.sum() < opt.min_views:
        raise CalibrationError(
            f"{model}: only {int(new_used.sum())} usable views after outlier rejection "
            f"(need {opt.min_views}); capture more views of the target")
    return new_inlier, new_huber, new_used


def fit_covariance(fit: Fit) -> np.ndarray:
    """Covariance (K, K) of a fit's intrinsics, in :func:`.bundle.intrinsic_names` order: every
    covariance of a fitted camera is formed here (the board poses, and the board's shape when
    it was solved, marginalised).

    The weights' prediction ``scale^2 (J^T W J)^-1`` (:func:`model_covariance`) is right only
    when every corner's noise is its detector sigma times one common factor. Real corners are
    not so: their scatter is flatter than the detector's sigmas (the weights favour corners
    that are not that much better), and with wrong weights an estimator's covariance is the
    sandwich, not the inverse information [White, Econometrica 1980]. So the views' own spread
    (:func:`.covariance.cluster_covariance`, each view a unit) is taken, shrunk towards the weights'
    prediction as views are few (:func:`.covariance.solve_covariance`). Measured on exact corners
    whose true scatter is flat while the detector's sigmas spread by 2x (tests/mc.py, 60
    draws): the weights' prediction is 1.30x too small in RMS projection error.
    """
    return _intrinsics_block(fit, _globals_covariance(fit))


def _globals_covariance(fit: Fit) -> np.ndarray:
    """Covariance over the fit's solved globals (free intrinsics, then the sag when solved)."""
    return solve_covariance(fit.bundle.jac, fit.bundle.weighted,
                            fit.scale**2 * scaled_inverse(fit.bundle.jac.marginal_information()))


def sag_covariance(fit: Fit) -> np.ndarray | None:
    """(2, 2) covariance (m^2) of the board's sag solved with the intrinsics (their
    :func:`fit_covariance`'s other block), or None for a flat board."""
    if fit.sag_m is None or fit.bundle.jac.globals_.shape[1] <= fit.bundle.n_intrinsics:
        return None
    k = fit.bundle.n_intrinsics
    return _globals_covariance(fit)[k:k + 2, k:k + 2]


def _intrinsics_block(fit: Fit, cov: np.ndarray) -> np.ndarray:
    """The intrinsics' block of a covariance over the solve's globals (the sag, when solved,
    marginalised: it is the block of the joint covariance), over every intrinsic parameter
    (zeros for those the model's fit holds, :func:`.bundle.free_intrinsics`)."""
    k = fit.bundle.n_intrinsics
    free = free_intrinsics(fit.camera.model)
    return embed_covariance(cov[:k, :k], free, 4 + fit.camera.distortion.size)


def model_covariance(fit: Fit) -> np.ndarray:
    """The covariance the weights predict: ``scale^2 (J^T W J)^-1`` with the poses marginalised
    (:func:`.covariance.intrinsics_covariance`; ``fit.scale`` the weighted residuals' standard
    deviation, :func:`_noise_scale`). Reported beside :func:`fit_covariance` for comparison."""
    return _intrinsics_block(fit, intrinsics_covariance(fit.bundle, fit.scale))


def refit_subset(fit: Fit, obs: Observations, keep: np.ndarray) -> Fit:
    """``fit``'s model refitted to the corners ``keep`` (M,) of ``obs``: one weighted bundle
    adjustment from the full solution, with its inliers and weights (the robust rounds were
    the full fit's; a subset only has to move the parameters)."""
    keep = keep & fit.inlier
    views = np.unique(obs.view[keep])
    sub = obs.subset(keep)
    res = bundle_adjust(fit.camera, fit.rvecs[views], fit.tvecs[views], sub,
                        weights=fit.weights[keep], sag_m=fit.sag_m, fit_sag=fit.sag_m is not None)
    w = fit.weights[keep]
    scale, sigma_px = _noise_scale(res.residuals, w, w[w > 0], res.jac.shape[1])
    V = obs.n_views
    rvecs, tvecs = np.full((V, 3), np.nan), np.full((V, 3), np.nan)
    rvecs[views], tvecs[views] = res.rvecs, res.tvecs
    used = np.zeros(V, dtype=bool)
    used[views] = True
    resid = np.full((obs.view.size, 2), np.nan)
    resid[keep] = res.residuals
    weights = np.where(keep, fit.weights, 0.0)
    return Fit(res.camera, rvecs, tvecs, keep, used, resid, sigma_px, res, weights, scale, res.sag_m)
