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
from scipy.optimize import least_squares

from .bundle import (
    BundleResult,
    Observations,
    bundle_adjust,
    camera_from_params,
    intrinsic_names,
    intrinsics_covariance,
    params_from_camera,
    project_views,
    rig_bundle_adjust,
    rotation_matrices,
)
from .camera import MODEL_N_COEFFS, CameraModel, check_monotonic
from .detect import (
    DEFAULT_REFINEMENT,
    MIN_VIEW_CORNERS,
    REFINE_FACTORS,
    Detection,
    refuse_unusable,
    view_problem,
)
from .errors import CalibrationError, CaptureError
from .extrinsics import initial_rig, instant_poses

#: Candidate models of ``auto``, in tie-break order (see ``parsimony``).
AUTO_MODELS = ("opencv-radtan", "opencv-fisheye", "opencv-rational")
_FOV_SEEDS_DEG = (90.0, 125.0, 60.0, 160.0, 40.0, 190.0)
_COVERAGE_GRID = (9, 16)  # rows, cols
_START_MAX_VIEWS = 60


@dataclass(frozen=True)
class IntrinsicsOptions:
    """Options of :func:`calibrate_intrinsics` (defaults suit a 1-2 px detector noise floor)."""

    model: str = "auto"
    outlier_sigma: float = 4.0  # corners beyond this many robust sigmas are outliers
    view_rms_factor: float = 3.0  # views whose RMS exceeds this times the median are dropped
    max_outlier_rounds: int = 6
    folds: int = 5
    min_corners_per_view: int = 8
    min_views: int = 4
    seed: int = 0
    parsimony: float = 0.02  # a simpler model within 2% of the best held-out error wins
    # degenerate captures are refused, not fitted (see check_coverage, check_tilt)
    min_tilt_deg: float = 5.0
    min_coverage: float = 0.08

    def __post_init__(self) -> None:
        if self.model != "auto" and self.model not in MODEL_N_COEFFS:
            raise CalibrationError(f"unknown lens model {self.model!r}")
        if self.outlier_sigma <= 1 or self.view_rms_factor <= 1:
            raise CalibrationError("outlier_sigma and view_rms_factor must be > 1")
        if self.folds < 2:
            raise CalibrationError("folds must be >= 2")
        if not (0 <= self.min_tilt_deg < 90 and 0 <= self.min_coverage < 1):
            raise CalibrationError("min_tilt_deg must be in [0, 90) and min_coverage in [0, 1)")


@dataclass(frozen=True, eq=False)
class Fit:
    """One model fitted with outlier rejection."""

    camera: CameraModel
    rvecs: np.ndarray  # (V, 3) for every view; NaN for views that were dropped
    tvecs: np.ndarray
    inlier: np.ndarray  # (M,) corner mask over all observations
    view_used: np.ndarray  # (V,)
    residuals: np.ndarray  # (M, 2) px, every corner (dropped views: NaN)
    sigma_px: float  # per-axis noise estimate from the inliers
    bundle: BundleResult


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """Everything the intrinsics stage found; plain data via :meth:`summary` and :meth:`report`."""

    camera: CameraModel
    fit: Fit
    observations: Observations
    view_names: tuple[str, ...]
    covariance: np.ndarray
    param_names: tuple[str, ...]
    model_selection: dict[str, dict[str, float]]
    coverage: np.ndarray  # (rows, cols) inlier corner counts
    corners_covered: bool
    monotonic: dict[str, Any]
    uncertainty: dict[str, Any]
    skipped: Mapping[str, str]  # image name -> why it was not used (see detect.view_problem)
    warnings: tuple[str, ...] = field(default=())
    joint: dict[str, Any] | None = None  # set when refined jointly with the other camera
    refinement: dict[str, Any] | None = None  # the corner refinement chosen (choose_refinement)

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

    def summary(self) -> dict[str, Any]:
        """The camera block of the calibration file."""
        block = self.camera.to_dict()
        block.update({
            "rms_px": self.rms_px,
            "sigma_px": float(self.fit.sigma_px),
            "views_used": int(self.fit.view_used.sum()),
            "views_total": len(self.view_names) + len(self.undetected),
            "corners_used": int(self.fit.inlier.sum()),
            "outlier_share": self.outlier_share,
            "std": self.std(),
            "heldout_rms_px": float(self.model_selection[self.camera.model]["heldout_rms_px"]),
            "projection_uncertainty_rms_px": float(self.uncertainty["rms_px"]),
            "corners_covered": bool(self.corners_covered),
            "distortion_monotonic": bool(self.monotonic["ok"]),
            "joint_refinement": self.joint,
            "corner_refinement": self.refinement,
            "warnings": list(self.warnings),
        })
        return block

    def report(self) -> dict[str, Any]:
        """Per-view and per-corner data for plots and the report (JSON-ready)."""
        obs, fit = self.observations, self.fit
        views = []
        for v, name in enumerate(self.view_names):
            sel = obs.view == v
            inl = sel & fit.inlier
            r = fit.residuals[inl]
            views.append({
                "name": name, "corners": int(sel.sum()), "inliers": int(inl.sum()),
                "used": bool(fit.view_used[v]),
                "rms_px": float(np.sqrt(np.mean(np.sum(r * r, 1)))) if r.size else None,
                "cam_from_board": None if not fit.view_used[v] else {
                    "rvec": [float(x) for x in fit.rvecs[v]],
                    "t_m": [float(x) for x in fit.tvecs[v]]},
            })
        corners = {
            "view": [int(v) for v in obs.view],
            "id": [int(i) for i in obs.corner_id],
            "observed_px": np.round(obs.image_points, 4).tolist(),
            "residual_px": np.round(np.nan_to_num(fit.residuals, nan=0.0), 5).tolist(),
            "inlier": [bool(b) for b in fit.inlier],
        }
        return {
            "camera": self.summary(),
            "model_selection": self.model_selection,
            "views": views,
            "undetected": list(self.undetected),
            "skipped": [{"name": n, "reason": r} for n, r in self.skipped.items()],
            "corners": corners,
            "coverage": {"grid": self.coverage.tolist(), "corners_covered": self.corners_covered},
            "monotonic": self.monotonic,
            "uncertainty": self.uncertainty,
            "covariance": {"names": list(self.param_names), "matrix": self.covariance.tolist()},
        }


# ------------------------------------------------------------------ initialisation
def _pnp_poses(camera: CameraModel, obs: Observations) -> tuple[np.ndarray, np.ndarray]:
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
        if model == "opencv-fisheye":
            K0 = guess.camera_matrix.copy() if guess is not None else None
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            if K0 is not None:
                flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            _, K, D, _, _ = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3).astype(np.float64) for o in objs],
                [i.reshape(-1, 1, 2).astype(np.float64) for i in imgs],
                size, K0, np.zeros(4), flags=flags, criteria=crit)
            D = D.ravel()
        else:
            flags = cv2.CALIB_RATIONAL_MODEL if model == "opencv-rational" else 0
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


def convert_model(camera: CameraModel, model: str, max_angle_deg: float | None = None
                  ) -> CameraModel:
    """The ``model`` camera closest to ``camera`` in projection over its image (least squares)."""
    grid = camera.pixel_grid(max(camera.width, camera.height) / 40.0)
    rays = camera.unproject(grid)
    if max_angle_deg is not None:
        rays = rays[rays[:, 2] > np.cos(np.radians(max_angle_deg))]
    if model != "opencv-fisheye":
        rays = rays[rays[:, 2] > 0.2]
    target = camera.project(rays)
    theta0 = np.concatenate([[camera.fx, camera.fy, camera.cx, camera.cy],
                             np.zeros(MODEL_N_COEFFS[model])])

    def fun(th: np.ndarray) -> np.ndarray:
        try:
            cam = camera_from_params(model, camera.image_size, th)
        except Exception:
            return np.full(target.size, 1e3)
        r = cam.project(rays) - target
        r[~np.isfinite(r)] = 1e3
        return r.ravel()

    sol = least_squares(fun, theta0, method="lm", x_scale="jac", max_nfev=400)
    return camera_from_params(model, camera.image_size, sol.x)


def _fov_seed(size: tuple[int, int], hfov_deg: float, model: str) -> CameraModel:
    half = np.radians(hfov_deg) / 2
    w, h = size
    f = (w / 2) / half if model == "opencv-fisheye" else (w / 2) / np.tan(min(half, 1.4))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    return CameraModel(model, w, h, K, np.zeros(MODEL_N_COEFFS[model]))


def _starts(model: str, obs: Observations, size: tuple[int, int],
            others: Sequence[CameraModel]) -> Iterator[CameraModel]:
    """Candidate starting cameras for ``model``, best guesses first (lazily: the caller stops
    at the first that converges, and each OpenCV start costs a solve)."""
    if model == "opencv-fisheye":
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
    """Median reprojection error after a short bundle adjustment from ``camera``."""
    try:
        rv, tv = _pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, max_nfev=30)
    except (CalibrationError, ValueError, np.linalg.LinAlgError):
        return float("inf"), None
    norm = np.linalg.norm(res.residuals, axis=1)
    return float(np.median(np.where(np.isfinite(norm), norm, np.inf))), res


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
        rv, tv = _pnp_poses(camera, sub)
        res = bundle_adjust(camera, rv, tv, sub, fix_intrinsics=True, max_nfev=50)
        rvecs[order], tvecs[order] = res.rvecs, res.tvecs
    except (CalibrationError, np.linalg.LinAlgError, ValueError):
        pass  # they stay set aside
    return rvecs, tvecs


def fit_model(model: str, obs: Observations, size: tuple[int, int], opt: IntrinsicsOptions,
              others: Sequence[CameraModel] = (), start: CameraModel | None = None) -> Fit:
    """Fit ``model`` to all views with iterative outlier rejection.

    Without ``start``, OpenCV's solvers and converted ``others`` are tried as starting points
    and the one with the lowest median error after a short bundle adjustment is kept.
    """
    best: tuple[float, BundleResult | None] = (float("inf"), None)
    for cand in [start] if start is not None else _starts(model, obs, size, others):
        cost, res = _quick_cost(cand, obs)
        if cost < best[0]:
            best = (cost, res)
        if best[0] < 0.5:  # converged to the detector's noise level: no better start needed
            break
    if best[1] is None or not np.isfinite(best[0]):
        raise CalibrationError(f"{model}: no starting point converged")
    camera, rvecs, tvecs = best[1].camera, best[1].rvecs.copy(), best[1].tvecs.copy()

    V, M = obs.n_views, obs.view.size
    inlier = np.ones(M, dtype=bool)
    view_used = np.ones(V, dtype=bool)
    converged = False
    for _round in range(opt.max_outlier_rounds + 1):
        keep = inlier & view_used[obs.view]
        used = np.nonzero(view_used)[0]
        result = bundle_adjust(camera, rvecs[used], tvecs[used], obs.subset(keep))
        camera = result.camera
        rvecs[used], tvecs[used] = result.rvecs, result.tvecs
        if converged or _round == opt.max_outlier_rounds:
            break
        # views set aside get a fresh pose from the current intrinsics, so that a view dropped
        # for a bad start (a flipped planar pose, say) can come back
        rvecs, tvecs = _refresh_dropped_poses(camera, obs, view_used, rvecs, tvecs)
        resid = project_views(camera, rvecs, tvecs, obs) - obs.image_points
        norm = np.linalg.norm(resid, axis=1)
        # per-axis robust sigma of the current inliers (MAD of the components)
        comp = resid[keep & np.isfinite(norm)].ravel()  # non-finite: behind the camera
        if comp.size < 8:
            raise CalibrationError(f"{model}: the solve diverged (no corner projects)")
        sigma = 1.4826 * float(np.median(np.abs(comp - np.median(comp))))
        new_inlier = np.isfinite(norm) & (norm <= opt.outlier_sigma * max(sigma, 1e-6))
        view_rms = np.array([_rms(resid[(obs.view == v) & new_inlier]) for v in range(V)])
        n_in = np.bincount(obs.view[new_inlier], minlength=V)
        med = float(np.nanmedian(view_rms[view_used]))
        with np.errstate(invalid="ignore"):
            new_used = (n_in >= opt.min_corners_per_view) & ~(view_rms > opt.view_rms_factor * med)
        if new_used.sum() < opt.min_views:
            raise CalibrationError(
                f"{model}: only {int(new_used.sum())} usable views after outlier rejection "
                f"(need {opt.min_views}); capture more views of the target")
        converged = np.array_equal(new_inlier, inlier) and np.array_equal(new_used, view_used)
        inlier, view_used = new_inlier, new_used
    resid = project_views(camera, rvecs, tvecs, obs) - obs.image_points
    resid[~view_used[obs.view]] = np.nan
    final = inlier & view_used[obs.view]
    m, n = 2 * int(final.sum()), result.jac.shape[1]
    sigma_px = float(np.sqrt(np.sum(resid[final] ** 2) / max(m - n, 1)))
    rvecs[~view_used], tvecs[~view_used] = np.nan, np.nan
    return Fit(camera, rvecs, tvecs, final, view_used, resid, sigma_px, result)


def heldout_error(obs: Observations, opt: IntrinsicsOptions, full_fit: Fit) -> float:
    """RMS reprojection error of held-out views (k-fold over views, intrinsics fixed).

    Each fold refits the model on the other views (one bundle adjustment from the full fit,
    on the full fit's inliers), then fits only the pose of each held-out view.
    """
    V = obs.n_views
    used = np.nonzero(full_fit.view_used)[0]
    order = np.random.default_rng(opt.seed).permutation(used)
    k = min(opt.folds, used.size // 2)
    errors = []
    for fold in range(k):
        test_views = order[fold::k]
        is_test = np.isin(obs.view, test_views)
        train_keep = ~is_test & full_fit.inlier
        train_views = np.unique(obs.view[train_keep])
        try:
            res = bundle_adjust(full_fit.camera, full_fit.rvecs[train_views],
                                full_fit.tvecs[train_views], obs.subset(train_keep))
            test_keep = is_test & full_fit.inlier
            test = obs.subset(test_keep)
            rv, tv = _pnp_poses(res.camera, test)
            held = bundle_adjust(res.camera, rv, tv, test, fix_intrinsics=True)
        except (CalibrationError, np.linalg.LinAlgError, ValueError):
            return float("inf")
        errors.append(held.residuals)
    del V
    return _rms(np.concatenate(errors)) if errors else float("inf")


# ------------------------------------------------------------------ diagnostics
def count_cells(points: np.ndarray, image_size: tuple[int, int],
                grid: tuple[int, int] = _COVERAGE_GRID) -> np.ndarray:
    """Counts of points (N, 2) per cell of a (rows, cols) grid over a (width, height) image."""
    rows, cols = grid
    width, height = image_size
    c = np.clip((points[:, 0] + 0.5) / width * cols, 0, cols - 1e-9).astype(int)
    r = np.clip((points[:, 1] + 0.5) / height * rows, 0, rows - 1e-9).astype(int)
    counts = np.zeros(grid, dtype=int)
    np.add.at(counts, (r, c), 1)
    return counts


def coverage_grid(camera: CameraModel, points: np.ndarray,
                  grid: tuple[int, int] = _COVERAGE_GRID) -> np.ndarray:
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
        a = camera.project(rays @ rotation_matrices(w)[0].T)
        b = camera.project(rays @ rotation_matrices(-w)[0].T)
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
        r = reference.project(rays @ rotation_matrices(w)[0].T) - pixels
        r[~np.isfinite(r)] = 1e3
        return r.ravel()

    w = least_squares(fun, np.zeros(3), method="lm").x if fit_rotation else np.zeros(3)
    return fun(w).reshape(-1, 2), rotation_matrices(w)[0]


def observed_pixels(camera: CameraModel, counts: np.ndarray, step_px: float = 40.0) -> np.ndarray:
    """A regular pixel grid restricted to the coverage cells that hold observations."""
    g = camera.pixel_grid(step_px)
    rows, cols = counts.shape
    c = np.clip((g[:, 0] + 0.5) / camera.width * cols, 0, cols - 1e-9).astype(int)
    r = np.clip((g[:, 1] + 0.5) / camera.height * rows, 0, rows - 1e-9).astype(int)
    return g[counts[r, c] > 0]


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
    normals_z = rotation_matrices(rv)[:, 2, 2]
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
                                  [d.image_points for d in found], [d.ids for d in found])
    return obs, tuple(d.path.name for d in found), skipped


def choose_refinement(detections: Sequence[Detection], image_size: tuple[int, int],
                      opt: IntrinsicsOptions) -> tuple[list[Detection], dict[str, Any]]:
    """Pick the corner refinement (see ``detect.REFINE_FACTORS``) that the calibration fits best.

    One lens model (the requested one; the fisheye model for ``auto``, which fits both
    perspective and wide lenses closely) is fitted to the default refinement; then each
    candidate set of corners is bundle-adjusted on the same inlier corners and the one with the
    lowest residual RMS wins. Corner noise that no camera model can absorb is what the residual
    measures, so this compares how consistently each window size locates the corners.
    """
    if not any(d.candidates is not None for d in detections):
        return list(detections), {"factor": None}
    model = opt.model if opt.model != "auto" else "opencv-fisheye"
    k0 = DEFAULT_REFINEMENT
    obs, _, _ = observations_from_detections([d.refined(k0) for d in detections],
                                             opt.min_corners_per_view)
    try:
        fit = fit_model(model, obs, image_size, opt)
    except CalibrationError:
        return [d.refined(k0) for d in detections], {"factor": REFINE_FACTORS[k0]}
    keep = fit.inlier & fit.view_used[obs.view]
    used = np.nonzero(fit.view_used)[0]
    scores = {}
    for k, factor in enumerate(REFINE_FACTORS):
        obs_k, _, _ = observations_from_detections([d.refined(k) for d in detections],
                                                   opt.min_corners_per_view)
        try:
            res = bundle_adjust(fit.camera, fit.rvecs[used], fit.tvecs[used], obs_k.subset(keep),
                                max_nfev=60)
            scores[factor] = _rms(res.residuals)
        except (CalibrationError, np.linalg.LinAlgError, ValueError):
            continue
    best = min(scores, key=scores.get)
    k_best = REFINE_FACTORS.index(best)
    return [d.refined(k_best) for d in detections], {
        "factor": best, "rms_px_by_factor": {str(f): float(v) for f, v in scores.items()}}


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
    detections, refinement = choose_refinement(detections, image_size, opt)
    obs, names, skipped = observations_from_detections(detections, opt.min_corners_per_view)
    models = AUTO_MODELS if opt.model == "auto" else (opt.model,)
    fits: dict[str, Fit] = {}
    selection: dict[str, dict[str, Any]] = {}
    for model in models:
        try:
            fits[model] = fit_model(model, obs, image_size, opt,
                                    others=tuple(f.camera for f in fits.values()))
        except CalibrationError as exc:
            if len(models) == 1:
                raise
            selection[model] = {"error": str(exc)}  # type: ignore[dict-item]
            continue
        if len(fits) == 1:  # the poses of the first fit tell; the other models would agree
            check_tilt(fits[model], opt.min_tilt_deg)
    if not fits:
        raise CalibrationError("no lens model could be fitted: " + "; ".join(
            str(v.get("error")) for v in selection.values()))
    # cross-validate the best-fitting model first; a model whose *training* error already
    # exceeds that held-out error cannot win (held-out error is not below training error)
    ranked = sorted(fits, key=lambda m: _rms(fits[m].residuals[fits[m].inlier]))
    best_held = float("inf")
    for model in ranked:
        fit = fits[model]
        train = _rms(fit.residuals[fit.inlier])
        entry: dict[str, Any] = {"train_rms_px": train, "n_params": 4 + MODEL_N_COEFFS[model],
                                 "outlier_share": float(1 - fit.inlier.mean())}
        if train > best_held * (1 + opt.parsimony):
            entry["heldout_rms_px"] = None
            entry["skipped"] = "training error above the best held-out error"
        else:
            entry["heldout_rms_px"] = heldout_error(obs, opt, fit)
            best_held = min(best_held, entry["heldout_rms_px"])
        selection[model] = entry
    fitted = [m for m in models if m in fits and selection[m]["heldout_rms_px"] is not None
              and np.isfinite(selection[m]["heldout_rms_px"])]
    if not fitted:
        raise CalibrationError("held-out validation failed for every model")
    best = min(selection[m]["heldout_rms_px"] for m in fitted)
    # parsimony: among models within (1 + parsimony) of the best, the first of AUTO_MODELS
    # (radtan, the conventional model of a perspective lens; then fisheye; then rational)
    chosen = next(m for m in models if m in fitted
                  and selection[m]["heldout_rms_px"] <= best * (1 + opt.parsimony))
    fit = fits[chosen]
    cam = fit.camera
    cov = intrinsics_covariance(fit.bundle, fit.sigma_px)
    counts = coverage_grid(cam, obs.image_points[fit.inlier])
    covered = corners_covered(counts)
    mono = check_monotonic(cam)
    pix = observed_pixels(cam, counts)
    sig = projection_uncertainty(cam, cov, pix)
    uncertainty = {"pixels": np.round(pix, 2).tolist(), "sigma_px": np.round(sig, 5).tolist(),
                   "rms_px": float(np.sqrt(np.mean(sig**2))), "max_px": float(sig.max())}
    warnings = []
    share = float(1 - fit.inlier.mean())
    if share > 0.03:
        warnings.append(f"{share:.1%} of corners rejected as outliers (more than 3%)")
    if not covered:
        warnings.append("image corners not covered by observations: add views with the board "
                        "in each corner of the image")
    if not mono["ok"]:
        warnings.append(f"fitted distortion is not monotonic over the image (folds near "
                        f"{mono['fold_at_px']}); capture views closer to the image edges")
    return IntrinsicsResult(cam, fit, obs, names, cov, intrinsic_names(chosen), selection,
                            counts, covered, mono, uncertainty, skipped, tuple(warnings),
                            refinement=refinement)


# ------------------------------------------------------------------ joint refinement
@dataclass(frozen=True, eq=False)
class JointRefinement:
    """Outcome of :func:`refine_jointly`: the rig found on the way, and how well it fits."""

    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray
    rig_covariance: np.ndarray  # (6, 6): rotation vector (rad), translation (m)
    shared_instants: int
    rms_px: dict[str, float]  # joint RMS per camera
    individual_rms_px: dict[str, float]


def _stem(name: str) -> str:
    return name.rsplit(".", 1)[0]


def _with_camera(result: IntrinsicsResult, camera: CameraModel, rvecs: np.ndarray,
                 tvecs: np.ndarray, covariance: np.ndarray, extra_warnings: Sequence[str]
                 ) -> IntrinsicsResult:
    """``result`` with a new camera, poses and covariance; residuals and maps recomputed."""
    fit, obs = result.fit, result.observations
    resid = project_views(camera, np.nan_to_num(rvecs), np.nan_to_num(tvecs), obs) - obs.image_points
    resid[~fit.view_used[obs.view]] = np.nan
    m = 2 * int(fit.inlier.sum())
    sigma = float(np.sqrt(np.sum(resid[fit.inlier] ** 2) / max(m - fit.bundle.jac.shape[1], 1)))
    new_fit = Fit(camera, rvecs, tvecs, fit.inlier, fit.view_used, resid, sigma, fit.bundle)
    pix = observed_pixels(camera, result.coverage)
    sig = projection_uncertainty(camera, covariance, pix)
    unc = {"pixels": np.round(pix, 2).tolist(), "sigma_px": np.round(sig, 5).tolist(),
           "rms_px": float(np.sqrt(np.mean(sig**2))), "max_px": float(sig.max())}
    mono = check_monotonic(camera)
    return IntrinsicsResult(camera, new_fit, obs, result.view_names, covariance,
                            result.param_names, result.model_selection, result.coverage,
                            result.corners_covered, mono, unc, result.skipped,
                            tuple(result.warnings) + tuple(extra_warnings),
                            refinement=result.refinement)


def refine_jointly(narrow: IntrinsicsResult, wide: IntrinsicsResult, min_shared: int = 3
                   ) -> tuple[IntrinsicsResult, IntrinsicsResult, JointRefinement] | None:
    """Refine both cameras together: a board seen at one instant has one pose through the rig.

    Views with the same file stem in ``boards/narrow`` and ``boards/wide`` are one instant.
    A board pose that one camera sees well (the wide camera often sees the whole board where
    the narrow one sees a corner of it) then constrains the other camera's intrinsics. Returns
    None when fewer than ``min_shared`` instants are used by both cameras, or when the joint
    solution fits clearly worse than the separate ones (unsynchronised images or a non-rigid
    mount), in which case the separate calibrations stand.
    """
    results = (narrow, wide)
    stems = [[_stem(n) for n in r.view_names] for r in results]
    used = [{stems[c][v] for v in np.nonzero(r.fit.view_used)[0]} for c, r in enumerate(results)]
    shared = sorted(used[0] & used[1])
    if len(shared) < min_shared:
        return None
    instants = sorted(used[0] | used[1])
    index = {s: i for i, s in enumerate(instants)}
    poses = [{stems[c][v]: (rotation_matrices(r.fit.rvecs[v])[0], r.fit.tvecs[v])
              for v in np.nonzero(r.fit.view_used)[0]} for c, r in enumerate(results)]
    (R_rig, t_rig), _ = initial_rig(poses[0], poses[1])
    pose_r, pose_t = instant_poses(poses[0], poses[1], (R_rig, t_rig), instants)
    subs, inst_of_view = [], []
    for c, r in enumerate(results):
        keep = r.fit.inlier & r.fit.view_used[r.observations.view]
        subs.append(r.observations.subset(keep))
        kept_views = np.unique(r.observations.view[keep])
        inst_of_view.append(np.array([index[stems[c][v]] for v in kept_views]))
    sol = rig_bundle_adjust((narrow.camera, wide.camera), (subs[0], subs[1]),
                            (inst_of_view[0], inst_of_view[1]), pose_r, pose_t,
                            cv2.Rodrigues(R_rig)[0].ravel(), t_rig,
                            (narrow.fit.sigma_px, wide.fit.sigma_px))
    joint_rms = {n: _rms(sol.residuals[c]) for c, n in enumerate(("narrow", "wide"))}
    indiv_rms = {n: r.rms_px for n, r in zip(("narrow", "wide"), results, strict=True)}
    if any(joint_rms[n] > 1.25 * indiv_rms[n] + 0.01 for n in joint_rms):
        return None
    R_rig = rotation_matrices(sol.rig_rvec)[0]
    out = []
    for c, r in enumerate(results):
        rv = np.full_like(r.fit.rvecs, np.nan)
        tv = np.full_like(r.fit.tvecs, np.nan)
        for v in np.nonzero(r.fit.view_used)[0]:
            i = index[stems[c][v]]
            R = rotation_matrices(sol.pose_rvecs[i])[0]
            t = sol.pose_tvecs[i]
            if c == 1:
                R, t = R_rig @ R, R_rig @ t + sol.rig_t
            rv[v] = cv2.Rodrigues(R)[0].ravel()
            tv[v] = t
        cov = sol.covariance[sol.layout[f"cam{c}"], sol.layout[f"cam{c}"]]
        joint = {"with": ("wide", "narrow")[c], "shared_instants": len(shared),
                 "separate_rms_px": float(r.rms_px),
                 "separate_projection_uncertainty_rms_px": float(r.uncertainty["rms_px"])}
        out.append(replace(_with_camera(r, sol.cameras[c], rv, tv, cov, ()), joint=joint))
    info = JointRefinement(R_rig, sol.rig_t.copy(), sol.covariance[sol.layout["rig"], sol.layout["rig"]],
                           len(shared), joint_rms, indiv_rms)
    return out[0], out[1], info
