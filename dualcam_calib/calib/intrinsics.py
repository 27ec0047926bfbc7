"""Intrinsic calibration of one camera from board detections.

OpenCV's calibration is the engine that starts each lens model (``cv2.calibrateCamera`` for
radtan and rational, ``cv2.fisheye.calibrate`` for Kannala-Brandt, seeded from a range of
fields of view because the fisheye solver diverges from a poor start); our bundle adjustment
(:mod:`.bundle`) then refines it with the same lens-model code the rest of the tool uses, and
supplies what OpenCV does not: iterative outlier rejection, the full covariance, and held-out
model selection.

The model ``auto`` is chosen by k-fold cross-validation over views (held-out reprojection
error with the intrinsics fixed and only the pose fitted), not by training RMS, which always
favours the model with more parameters.

Projection uncertainty follows mrcal's reasoning: a calibration is free to trade a small
rotation of the camera against its intrinsics, and a rotation changes nothing that matters, so
the covariance is propagated to pixels *after* removing the best-fit rotation (the same
measure :func:`projection_diff` applies to two models).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from ..errors import CalibrationError, CaptureError
from ..geometry.camera import FISHEYE_MODELS, MODEL_N_COEFFS, CameraModel, check_monotonic
from .analysis import (
    convert_model,
    corners_covered,
    coverage_grid,
    observed_pixels,
    projection_diff,
    projection_uncertainty,
    uncertainty_summary,
)
from .bundle import (
    BundleResult,
    Observations,
    bundle_adjust,
    intrinsic_names,
    intrinsics_covariance,
    project_views,
    rotation_from_rotvec,
)
from .detect import (
    MIN_VIEW_CORNERS,
    Detection,
    refuse_unusable,
    view_problem,
)
from .workers import parallel_map

#: Candidate models of ``auto``, in tie-break order (see ``parsimony``).
AUTO_MODELS = ("opencv-radtan", "opencv-fisheye", "opencv-rational")
_FOV_SEEDS_DEG = (90.0, 125.0, 60.0, 160.0, 40.0, 190.0)
_START_MAX_VIEWS = 20
#: the order the quick costs of ``auto`` are taken in (see calibrate_intrinsics)
_QUICK_ORDER = {"opencv-fisheye": 0, "opencv-rational": 1, "opencv-radtan": 2}


@dataclass(frozen=True)
class IntrinsicsOptions:
    """Options of :func:`calibrate_intrinsics`.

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


@dataclass(frozen=True, eq=False)
class Fit:
    """One model fitted by weighted, robust least squares.

    ``inlier`` (M,): corners not rejected as gross misdetections, in a used view; ``weights``
    (M,): the final weight of each (1 / sigma times the Huber factor; 0 where not an inlier);
    ``scale``: the normalised residuals' standard deviation (1 when the detector's sigmas are
    right), the factor of the covariance; ``sigma_px``: the typical corner noise, px.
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


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """Everything the intrinsics stage found; plain data via :meth:`summary` and :meth:`report`."""

    camera: CameraModel
    fit: Fit
    observations: Observations
    view_names: tuple[str, ...]
    covariance: np.ndarray
    param_names: tuple[str, ...]
    model_selection: dict[str, dict[str, Any]]
    coverage: np.ndarray  # (rows, cols) inlier corner counts
    corners_covered: bool
    monotonic: dict[str, Any]
    uncertainty: dict[str, Any]
    skipped: Mapping[str, str]  # image name -> why it was not used (see detect.view_problem)
    warnings: tuple[str, ...] = field(default=())
    joint: dict[str, Any] | None = None  # set when refined jointly with the other camera
    #: two disjoint halves of the views calibrated apart and compared (:func:`cross_validation`)
    cross_validation: dict[str, Any] | None = None

    @property
    def headline_uncertainty_px(self) -> float:
        """The camera's projection uncertainty, RMS px over the observed image: the propagated
        one, scaled up by the cross-validation ratio when the two halves of the views differ
        more than their covariances predict (never below what the data themselves show)."""
        return float(self.uncertainty["rms_px"]) * max(1.0, self._cv_ratio)

    @property
    def headline_source(self) -> str:
        """Which estimate :attr:`headline_uncertainty_px` is: "propagated" or "cross-validation"."""
        return "cross-validation" if self._cv_ratio > 1.0 else "propagated"

    @property
    def _cv_ratio(self) -> float:
        """Measured over predicted difference of the two halves (0 when not cross-validated)."""
        ratio = (self.cross_validation or {}).get("ratio")
        return float(ratio) if ratio is not None and np.isfinite(ratio) else 0.0

    @property
    def views_set_aside(self) -> tuple[str, ...]:
        """Usable views the robust solve left out (their RMS far above the others')."""
        return tuple(n for n, used in zip(self.view_names, self.fit.view_used, strict=True) if not used)

    @property
    def undetected(self) -> tuple[str, ...]:
        """Names of the images not used (see ``skipped`` for why)."""
        return tuple(self.skipped)

    @property
    def rms_px(self) -> float:
        r = self.fit.residuals[self.fit.inlier]
        return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))

    @property
    def outlier_share(self) -> float:
        return float(1.0 - self.fit.inlier.mean())

    def std(self) -> dict[str, float]:
        return {n: float(s) for n, s in zip(self.param_names, np.sqrt(np.diag(self.covariance)),
                                            strict=True)}


# ------------------------------------------------------------------ initialisation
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


def _starts(model: str, obs: Observations, size: tuple[int, int],
            others: Sequence[CameraModel]) -> Iterator[CameraModel]:
    """Candidate starting cameras for ``model``, best guesses first (lazily: the caller stops
    at the first that converges, and each OpenCV start costs a solve)."""
    if model in FISHEYE_MODELS:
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
def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if r.size else float("nan")


def _quick_cost(camera: CameraModel, obs: Observations) -> tuple[float, BundleResult | None]:
    """90th percentile of the reprojection error after a short bundle adjustment from ``camera``.

    Not the median: a lens model that fits only the image centre (a perspective model on a
    fisheye) has a small median and a large tail.
    """
    try:
        rv, tv = pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, max_nfev=30)
    except (CalibrationError, ValueError, np.linalg.LinAlgError):
        return float("inf"), None
    norm = np.linalg.norm(res.residuals, axis=1)
    return float(np.percentile(np.where(np.isfinite(norm), norm, np.inf), 90)), res


def _refresh_dropped_poses(camera: CameraModel, obs: Observations, view_used: np.ndarray,
                           rvecs: np.ndarray, tvecs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses of the views not in the last solve, fitted with the intrinsics fixed."""
    dropped = np.nonzero(~view_used)[0]
    if dropped.size == 0:
        return rvecs, tvecs
    sel = np.isin(obs.view, dropped)
    sub = obs.subset(sel)
    order = np.unique(obs.view[sel])
    rvecs, tvecs = rvecs.copy(), tvecs.copy()
    try:
        rv, tv = pnp_poses(camera, sub)
        res = bundle_adjust(camera, rv, tv, sub, fix_intrinsics=True, max_nfev=50)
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
              initial: BundleResult | None = None, max_iter: int = 200) -> Fit:
    """Fit ``model`` to all views by weighted, robust least squares (IRLS with a Huber loss).

    The solve starts from ``initial`` (a short solve of :func:`best_start`), else from the
    best start found from ``start`` or, without it, from OpenCV's solvers and ``others``. Each
    corner counts by 1 / its sigma; residuals beyond ``huber_k`` robust sigmas are down-weighted
    (Huber, IRLS: Holland & Welsch 1977), beyond ``gross_sigma`` rejected as misdetections.
    ``max_iter`` caps the Levenberg-Marquardt iterations of each bundle adjustment.
    """
    if initial is None:
        initial = best_start(model, obs, size, others, start)[1]
    camera, rvecs, tvecs = initial.camera, initial.rvecs.copy(), initial.tvecs.copy()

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
                               weights=(base * np.sqrt(huber))[keep], max_nfev=max_iter)
        camera = result.camera
        rvecs[used], tvecs[used] = result.rvecs, result.tvecs
        if converged or _round == opt.max_outlier_rounds:
            break
        # views set aside get a fresh pose from the current intrinsics, so that a view dropped
        # for a bad start (a flipped planar pose, say) can come back
        rvecs, tvecs = _refresh_dropped_poses(camera, obs, view_used, rvecs, tvecs)
        resid = project_views(camera, rvecs, tvecs, obs) - obs.image_points
        z = resid * base[:, None]  # normalised: unit variance where the sigmas are right
        scale = _robust_scale(z[keep])
        if not np.isfinite(scale):
            raise CalibrationError(f"{model}: the solve diverged (no corner projects)")
        with np.errstate(invalid="ignore"):
            u = np.linalg.norm(z, axis=1) / scale
        finite = np.isfinite(u)
        new_inlier = finite & (u <= opt.gross_sigma)
        new_huber = np.where(finite & (u > opt.huber_k), opt.huber_k / np.where(finite, u, 1.0), 1.0)
        zz = np.where(new_inlier[:, None], z, 0.0)
        n_in = np.bincount(obs.view[new_inlier], minlength=V)
        view_ms = np.bincount(obs.view, weights=np.sum(zz * zz, axis=1), minlength=V) / np.maximum(n_in, 1)
        view_rms = np.where(n_in > 0, np.sqrt(view_ms), np.nan)
        med = float(np.nanmedian(view_rms[view_used]))
        with np.errstate(invalid="ignore"):
            new_used = (n_in >= opt.min_corners_per_view) & ~(view_rms > opt.view_rms_factor * med)
        if new_used.sum() < opt.min_views:
            raise CalibrationError(
                f"{model}: only {int(new_used.sum())} usable views after outlier rejection "
                f"(need {opt.min_views}); capture more views of the target")
        converged = (np.array_equal(new_inlier, inlier) and np.array_equal(new_used, view_used)
                     and float(np.max(np.abs(new_huber - huber))) < 0.02)
        inlier, view_used, huber = new_inlier, new_used, new_huber
    resid = project_views(camera, rvecs, tvecs, obs) - obs.image_points
    resid[~view_used[obs.view]] = np.nan
    final = inlier & view_used[obs.view]
    weights = np.where(final, base * np.sqrt(huber), 0.0)
    scale, sigma_px = _noise_scale(resid[final], weights[final], base[final], result.jac.shape[1])
    rvecs[~view_used], tvecs[~view_used] = np.nan, np.nan
    return Fit(camera, rvecs, tvecs, final, view_used, resid, sigma_px, result, weights, scale)


def heldout_by_view(obs: Observations, opt: IntrinsicsOptions, full_fit: Fit,
                    max_iter: int = 200, tested: np.ndarray | None = None
                    ) -> dict[int, tuple[float, int]] | None:
    """Held-out reprojection error per view (k-fold over views, intrinsics fixed): view index
    -> (sum of squared corner errors, px^2; corners); None when a fold fails.

    Each fold refits the model on the other views (one bundle adjustment from the full fit,
    on the full fit's inliers and weights), then fits only the pose of each held-out view; the
    folds run on both cores. ``tested`` (M,): the corners scored (default: the fit's own
    inliers). Models are compared on the same corners, so that one which set aside the views
    it cannot fit (a perspective model on a fisheye's edges) is scored on them too.
    """
    tested = full_fit.inlier if tested is None else tested
    views = np.unique(obs.view[tested])
    order = np.random.default_rng(opt.seed).permutation(views)
    k = min(opt.folds, views.size // 2)
    if k < 2:
        return None

    def fold(i: int) -> dict[int, tuple[float, int]] | None:
        is_test = np.isin(obs.view, order[i::k])
        train_keep = ~is_test & full_fit.inlier
        train_views = np.unique(obs.view[train_keep])
        try:
            res = bundle_adjust(full_fit.camera, full_fit.rvecs[train_views],
                                full_fit.tvecs[train_views], obs.subset(train_keep),
                                weights=full_fit.weights[train_keep], max_nfev=max_iter)
            test_keep = is_test & tested
            test = obs.subset(test_keep)
            rv, tv = pnp_poses(res.camera, test)
            held = bundle_adjust(res.camera, rv, tv, test, fix_intrinsics=True,
                                 weights=corner_weights(obs, opt.sigma_floor_px)[test_keep])
        except (CalibrationError, np.linalg.LinAlgError, ValueError):
            return None
        views = obs.view[test_keep]
        sq = np.sum(held.residuals * held.residuals, axis=1)
        return {int(v): (float(sq[views == v].sum()), int((views == v).sum()))
                for v in np.unique(views)}

    parts = parallel_map(fold, list(range(k)))
    if not parts or any(p is None for p in parts):
        return None
    return {v: e for p in parts for v, e in p.items()}


def significantly_worse(a: dict[int, tuple[float, int]], b: dict[int, tuple[float, int]],
                        z: float = 2.0) -> bool:
    """Is held-out error ``a`` worse than ``b`` beyond its sampling noise?

    A paired comparison over the views both were tested on: per view, the difference of the
    mean squared errors; worse when their mean exceeds ``z`` standard errors (views, not
    corners, are the independent samples: a view's corners share its pose and its board).
    """
    common = sorted(set(a) & set(b))
    if len(common) < 4:
        return True
    d = np.array([a[v][0] / a[v][1] - b[v][0] / b[v][1] for v in common])
    return float(d.mean()) > z * float(d.std(ddof=1)) / np.sqrt(d.size)


def refit_subset(fit: Fit, obs: Observations, keep: np.ndarray) -> Fit:
    """``fit``'s model refitted to the corners ``keep`` (M,) of ``obs``: one weighted bundle
    adjustment from the full solution, with its inliers and weights (the robust rounds were
    the full fit's; a subset only has to move the parameters)."""
    keep = keep & fit.inlier
    views = np.unique(obs.view[keep])
    sub = obs.subset(keep)
    res = bundle_adjust(fit.camera, fit.rvecs[views], fit.tvecs[views], sub,
                        weights=fit.weights[keep])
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
    return Fit(res.camera, rvecs, tvecs, keep, used, resid, sigma_px, res, weights, scale)


def balanced_halves(obs: Observations, views: np.ndarray, camera: CameraModel, seed: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Split ``views`` into two halves that cover the image alike.

    A random split of a few views can leave one half without the image's edges, and the halves
    then differ by their extrapolation, not by their noise. The views are paired greedily by
    the similarity of their coverage (corner counts per cell, normalised), and the two views of
    each pair go to different halves at random (``seed``).
    """
    desc = np.stack([coverage_grid(camera, obs.image_points[obs.view == v]).ravel() for v in views])
    desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    dist = np.linalg.norm(desc[:, None] - desc[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    rng = np.random.default_rng(seed)
    a, b = [], []
    free = np.ones(views.size, dtype=bool)
    while free.sum() >= 2:
        sub = np.where(free[:, None] & free[None], dist, np.inf)
        i, j = np.unravel_index(np.argmin(sub), sub.shape)
        if rng.random() < 0.5:
            i, j = j, i
        a.append(views[i])
        b.append(views[j])
        free[[i, j]] = False
    if free.any():
        (a if len(a) <= len(b) else b).append(views[np.nonzero(free)[0][0]])
    return np.sort(np.array(a)), np.sort(np.array(b))


def cross_validation(result: IntrinsicsResult, opt: IntrinsicsOptions) -> dict[str, Any]:
    """Calibrate two disjoint halves of the views apart and compare their projections.

    The views are split into halves that cover the image alike (:func:`balanced_halves`), each
    half is fitted with the chosen model (:func:`refit_subset`, from the full solution; the
    halves run on both cores), and the two cameras are
    compared over the pixels both halves observed, after the best-fit rotation (mrcal's
    recommendation for real data: a difference that the covariance, which trusts the model,
    cannot see). The two halves are independent, so their difference should have the variance
    of both halves' propagated uncertainties added; ``ratio`` is the measured difference over
    that prediction (RMS over the pixels; ~1 when the covariance is right, its spread set by the
    few directions the intrinsics are least sure of). The covariance of the full solution is
    checked by that ratio: ``uncertainty_rms_px`` is its propagated uncertainty scaled by it,
    what the data show at the full capture's size (the halves need not carry half of the
    information each: a few views with the board at the edges can hold most of it). One split's
    ratio varies several-fold with the split alone (0.2-2.9 on one Gaussian-noise capture), so
    ``opt.cv_splits`` balanced splits are pooled (mean squared difference over mean predicted).
    """
    obs, fit = result.observations, result.fit
    used = np.nonzero(fit.view_used)[0]
    if used.size < 2 * opt.min_views:
        return {"skipped": f"{used.size} views: too few to split into two halves of "
                           f"{opt.min_views}"}
    splits = [balanced_halves(obs, used, result.camera, opt.seed + 1 + i)
              for i in range(opt.cv_splits)]

    def half_fit(half: np.ndarray) -> Fit | str:
        try:
            return refit_subset(fit, obs, np.isin(obs.view, half))
        except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
            return str(exc)

    fitted = parallel_map(half_fit, [h for pair in splits for h in pair])
    bad = next((f for f in fitted if isinstance(f, str)), None)
    if bad is not None:
        return {"skipped": f"a half could not be calibrated ({bad})"}
    diff2, pred2, views, worst = [], [], [], 0.0
    for i, halves in enumerate(splits):
        fits = fitted[2 * i: 2 * i + 2]
        counts = [coverage_grid(result.camera, obs.image_points[f.inlier]) for f in fits]
        both = np.minimum(counts[0], counts[1])
        pixels = observed_pixels(result.camera, both if both.any() else result.coverage)
        diff, _ = projection_diff(fits[0].camera, fits[1].camera, pixels)
        n2 = np.sum(diff * diff, axis=1)
        diff2.append(float(np.mean(n2)))
        worst = max(worst, float(np.sqrt(n2.max())))
        pred2.append(float(np.mean(sum(
            projection_uncertainty(f.camera, intrinsics_covariance(f.bundle, f.scale), pixels) ** 2
            for f in fits))))
        views.append([int(h.size) for h in halves])
    rms, predicted = float(np.sqrt(np.mean(diff2))), float(np.sqrt(np.mean(pred2)))
    ratio = rms / predicted if predicted > 0 else float("inf")
    return {"views": views[0], "splits": len(views), "diff_rms_px": rms, "diff_max_px": worst,
            "predicted_diff_rms_px": predicted, "ratio": ratio,
            "uncertainty_rms_px": ratio * float(result.uncertainty["rms_px"])}


# ------------------------------------------------------------------ degenerate captures
def check_coverage(obs: Observations, image_size: tuple[int, int], min_share: float) -> float:
    """Share of the image inside the convex hull of every observed corner; refuse below ``min_share``.

    Boards seen only near the image centre leave the distortion, which grows with the radius,
    unmeasured: a fit would extrapolate it to the edges. The share is returned.
    """
    w, h = image_size
    hull = cv2.convexHull(obs.image_points.astype(np.float32))
    share = float(cv2.contourArea(hull)) / (w * h)
    if share < min_share:
        raise CalibrationError(
            f"the board corners cover only {share:.1%} of the image (below {min_share:.0%}): the "
            "lens distortion cannot be measured; capture views with the board near every edge "
            "and corner of the image")
    return share


def check_tilt(fit: Fit, min_tilt_deg: float) -> float:
    """Largest angle between a board's normal and the optical axis; refuse below ``min_tilt_deg``.

    A board parallel to the image plane shows no perspective, so its image fixes only the ratio
    of focal length to distance (Zhang 2000, sec. 3.3): with every view head-on the focal length
    is unobservable and a fit returns whatever the start was. The largest tilt is returned.
    """
    rv = fit.rvecs[fit.view_used]
    normals_z = rotation_from_rotvec(rv)[:, 2, 2]
    tilt = float(np.degrees(np.arccos(np.clip(np.abs(normals_z), 0.0, 1.0))).max())
    if tilt < min_tilt_deg:
        raise CalibrationError(
            f"all {rv.shape[0]} board views are head-on (largest tilt {tilt:.1f} deg, below "
            f"{min_tilt_deg:g} deg): the focal length cannot be told from the distance; capture "
            "views with the board tilted 20-45 deg towards different sides")
    return tilt


# ------------------------------------------------------------------ the stage
def observations_from_detections(detections: Sequence[Detection],
                                 min_corners: int = MIN_VIEW_CORNERS
                                 ) -> tuple[Observations, tuple[str, ...], dict[str, str]]:
    """Observations of the usable views; (obs, view names, skipped: name -> reason).

    Usable is decided by :func:`.detect.view_problem`, the package's one view filter.
    """
    found, skipped = [], {}
    for d in detections:
        reason = view_problem(d, min_corners)
        if reason:
            skipped[d.path.name] = reason
        else:
            found.append(d)
    if not found:
        raise CalibrationError(f"the target is usable in none of the {len(detections)} images"
                               + (f" ({next(iter(skipped.values()))}, ...)" if skipped else ""))
    obs = Observations.from_views([d.object_points for d in found],
                                  [d.image_points for d in found], [d.ids for d in found],
                                  [d.sigma_px for d in found])
    return obs, tuple(d.path.name for d in found), skipped


def calibrate_intrinsics(detections: Sequence[Detection], image_size: tuple[int, int],
                         opt: IntrinsicsOptions | None = None) -> IntrinsicsResult:
    """Calibrate one camera from its detections (see the module docstring)."""
    opt = opt or IntrinsicsOptions()
    skipped = {d.path.name: r for d in detections if (r := view_problem(d, opt.min_corners_per_view))}
    try:
        refuse_unusable("images", len(detections), skipped, opt.min_views,
                        hint="capture more views covering the whole image, tilted up to ~45 deg")
    except CaptureError as exc:
        raise CalibrationError(exc.detail) from None
    obs, names, skipped = observations_from_detections(detections, opt.min_corners_per_view)
    check_coverage(obs, image_size, opt.min_coverage)
    models = AUTO_MODELS if opt.model == "auto" else (opt.model,)
    selection: dict[str, dict[str, Any]] = {}
    # every candidate's best start and quick cost first: they rank the candidates, and the
    # ones far behind are dropped before any full solve
    quick: dict[str, tuple[float, BundleResult]] = {}
    # the models that bend the most first: a perspective model is then tried past its first
    # start only while it is not far behind (on a fisheye it never converges, start after start)
    for model in sorted(models, key=lambda m: _QUICK_ORDER.get(m, len(_QUICK_ORDER))):
        best_so_far = min((c for c, _ in quick.values()), default=float("inf"))
        try:
            quick[model] = best_start(model, obs, image_size,
                                      others=tuple(r.camera for _, r in quick.values()),
                                      give_up_above=opt.drop_factor * best_so_far)
        except CalibrationError as exc:
            if len(models) == 1:
                raise
            selection[model] = {"error": str(exc)}
    if not quick:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(
            str(v.get("error")) for v in selection.values()))
    q_best = min(c for c, _ in quick.values())
    # the leader: the first model (tie-break order) whose quick cost is about the best; it is
    # solved in full, the other contenders with capped iterations
    lead = next(m for m in models if m in quick and quick[m][0] <= 1.1 * q_best)
    fits: dict[str, Fit] = {}
    for model in [lead] + [m for m in models if m in quick and m != lead]:
        entry: dict[str, Any] = {"quick_p90_px": quick[model][0],
                                 "n_params": 4 + MODEL_N_COEFFS[model]}
        selection[model] = entry
        if quick[model][0] > opt.drop_factor * q_best:
            entry["heldout_rms_px"] = None
            entry["skipped"] = (f"dropped before its solve: quick 90th-percentile error "
                                f"{quick[model][0]:.3g} px, above {opt.drop_factor:g}x the best "
                                f"({q_best:.3g} px)")
            continue
        try:
            fits[model] = fit_model(model, obs, image_size, opt, initial=quick[model][1],
                                    max_iter=200 if model == lead else opt.loser_max_iter)
        except CalibrationError as exc:
            if len(models) == 1:
                raise
            selection[model] = {"error": str(exc)}
            continue
        entry["solve"] = "full" if model == lead else f"capped at {opt.loser_max_iter} iterations"
        if len(fits) == 1:  # the poses of the first fit tell; the other models would agree
            check_tilt(fits[model], opt.min_tilt_deg)
    if not fits:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(
            str(v.get("error")) for v in selection.values() if "error" in v))
    # cross-validate in tie-break order: a later model wins only with a held-out error below
    # the best so far by the parsimony margin, so one whose *training* error is not below that
    # cannot win (held-out error is not below training error) and is not cross-validated
    ranked = [m for m in models if m in fits]
    best_held = float("inf")
    by_view: dict[str, dict[int, tuple[float, int]] | None] = {}
    reserve: list[str] = []  # not cross-validated (they cannot win), unless the winner folds

    def cross_validate(model: str) -> None:
        by_view[model] = held = heldout_by_view(
            obs, opt, fits[model], max_iter=200 if model == lead else opt.loser_max_iter,
            tested=fits[least].inlier)
        if held:
            sq, n = np.array(list(held.values())).T
            selection[model]["heldout_rms_px"] = float(np.sqrt(sq.sum() / n.sum()))
        else:
            selection[model]["heldout_rms_px"] = float("inf")
        selection[model].pop("skipped", None)
    shares = {m: float(1 - f.inlier.mean()) for m, f in fits.items()}
    least = min(shares, key=shares.__getitem__)
    for model in ranked:
        fit = fits[model]
        train = _rms(fit.residuals[fit.inlier])
        entry = selection[model]
        entry.update({"train_rms_px": train, "outlier_share": shares[model]})
        if train >= best_held / (1 + opt.parsimony):
            entry["heldout_rms_px"] = None
            entry["skipped"] = ("training error not below the best held-out error by the "
                                "parsimony margin: it cannot win")
            reserve.append(model)
        else:
            cross_validate(model)
            best_held = min(best_held, entry["heldout_rms_px"])
    fitted = [m for m in models if m in fits and selection[m]["heldout_rms_px"] is not None
              and np.isfinite(selection[m]["heldout_rms_px"])]
    if not fitted:
        raise CalibrationError("held-out validation failed for every model")
    while True:
        best_model = min(fitted, key=lambda m: selection[m]["heldout_rms_px"])
        best = selection[best_model]["heldout_rms_px"]
        # parsimony: the first of AUTO_MODELS (radtan, the conventional model of a perspective
        # lens; then fisheye; then rational) whose held-out error is within (1 + parsimony) of
        # the best, or not worse than it beyond the views' sampling noise (with few views a
        # model with more coefficients can win by chance, and then extrapolates what it cannot
        # identify)
        chosen = next(m for m in models if m in fitted and (
            selection[m]["heldout_rms_px"] <= best * (1 + opt.parsimony)
            or not significantly_worse(by_view[m], by_view[best_model])))
        if chosen != best_model and selection[chosen]["heldout_rms_px"] > best * (1 + opt.parsimony):
            selection[chosen]["chosen_because"] = (
                f"held-out error within the views' sampling noise of {best_model}'s, with fewer "
                "coefficients")
        if chosen != lead and selection[chosen].get("solve") != "full (chosen)":
            # it was solved with capped iterations: now in full
            fits[chosen] = fit_model(chosen, obs, image_size, opt, initial=quick[chosen][1])
            selection[chosen]["solve"] = "full (chosen)"
        # a real lens does not fold: a model whose fitted distortion folds inside the image
        # fits the corners by an extrapolation no lens makes (an over-parameterised rational
        # model on central views); the next candidate is taken while one is left
        mono = check_monotonic(fits[chosen].camera)
        if mono["ok"]:
            break
        for model in reserve:  # the winner is out: those left aside compete now
            cross_validate(model)
            if np.isfinite(selection[model]["heldout_rms_px"]):
                fitted.append(model)
        reserve.clear()
        if len(fitted) == 1:
            break
        selection[chosen]["skipped"] = (f"its distortion folds inside the image (near "
                                        f"{mono['fold_at_px']} px): no lens does")
        selection[chosen].pop("chosen_because", None)
        fitted.remove(chosen)
    fit = fits[chosen]
    cam = fit.camera
    cov = intrinsics_covariance(fit.bundle, fit.scale)
    counts = coverage_grid(cam, obs.image_points[fit.inlier])
    covered = corners_covered(counts)
    uncertainty = uncertainty_summary(cam, cov, counts)
    warnings = []
    share = float(1 - fit.inlier.mean())
    if share > 0.03:
        warnings.append(f"{share:.1%} of corners rejected as gross misdetections (more than 3%)")
    if not covered:
        warnings.append("image corners not covered by observations: add views with the board "
                        "in each corner of the image")
    if not mono["ok"]:
        warnings.append(f"fitted distortion is not monotonic over the image (folds near "
                        f"{mono['fold_at_px']}); capture views closer to the image edges")
    result = IntrinsicsResult(cam, fit, obs, names, cov, intrinsic_names(chosen), selection,
                              counts, covered, mono, uncertainty, skipped, tuple(warnings))
    cv = cross_validation(result, opt)
    if cv.get("ratio", 0.0) > 2.5:  # beyond the pooled ratio's spread on a right covariance (<= 2.2)
        warnings.append(f"two halves of the views differ by {cv['diff_rms_px']:.3f} px RMS, "
                        f"{cv['ratio']:.1f}x what their covariances predict: the headline "
                        f"uncertainty is the propagated one scaled by that "
                        f"({cv['uncertainty_rms_px']:.3f} px); the lens model or the corners "
                        "carry errors the residual does not show")
    return replace(result, cross_validation=cv, warnings=tuple(warnings))
