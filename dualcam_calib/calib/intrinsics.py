"""The intrinsics stage: one camera calibrated from its board detections.

:func:`calibrate_intrinsics` refuses what cannot be calibrated (too few usable views; corners
covering too little of the image, :func:`check_coverage`; every board head-on,
:func:`check_tilt`), fits the candidate lens models and chooses one (:mod:`.model_choice`; one
model's fit is :mod:`.lens_fit`), propagates the chosen fit's covariance to pixels, and checks
that covariance by calibrating two halves of the views apart (:func:`cross_validation`).

Projection uncertainty follows mrcal's reasoning: a calibration is free to trade a small
rotation of the camera against its intrinsics, and a rotation changes nothing that matters, so
the covariance is propagated to pixels *after* removing the best-fit rotation (the same
measure :func:`.analysis.projection_diff` applies to two models).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from ..errors import CalibrationError, CaptureError
from ..geometry.camera import CameraModel
from ..geometry.monotonic import Monotonicity, check_monotonic
from ..workers import parallel_map
from .analysis import (
    ProjectionUncertainty,
    corners_covered,
    coverage_grid,
    observed_pixels,
    projection_diff,
    projection_uncertainty,
    uncertainty_summary,
)
from .board_shape import FLAT, BoardShape, choose_on_the_bent_board, decide_board_shape
from .bundle import Observations, intrinsic_names, rotation_from_rotvec
from .detect import MIN_VIEW_CORNERS, Detection, refuse_unusable, view_problem
from .lens_fit import Fit, IntrinsicsOptions, fit_covariance, refit_subset
from .model_choice import Candidate, choose_model


@dataclass(frozen=True)
class CrossValidation:
    """Two disjoint halves of the views calibrated apart and compared (:func:`cross_validation`).

    ``skipped``: why they were not (too few views, a half that could not be calibrated); then
    nothing else is set. Otherwise ``views`` the two halves' sizes (of the first split),
    ``splits`` the balanced splits pooled, the halves' projection difference (RMS and maximum,
    px) and the RMS difference their covariances predict, ``ratio`` measured over predicted, and
    ``uncertainty_rms_px`` the propagated uncertainty scaled by that ratio.
    """

    skipped: str | None = None
    views: tuple[int, int] | None = None
    splits: int | None = None
    diff_rms_px: float | None = None
    diff_max_px: float | None = None
    predicted_diff_rms_px: float | None = None
    ratio: float | None = None
    uncertainty_rms_px: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The form of the report files: ``{"skipped"}`` or the figures."""
        if self.skipped is not None:
            return {"skipped": self.skipped}
        return {"views": list(self.views), "splits": self.splits, "diff_rms_px": self.diff_rms_px,
                "diff_max_px": self.diff_max_px, "predicted_diff_rms_px": self.predicted_diff_rms_px,
                "ratio": self.ratio, "uncertainty_rms_px": self.uncertainty_rms_px}


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """Everything the intrinsics stage found (the pipeline's metrics turn it into the report
    files' data, the parts through their ``to_dict``)."""

    camera: CameraModel
    fit: Fit
    observations: Observations
    view_names: tuple[str, ...]
    covariance: np.ndarray
    param_names: tuple[str, ...]
    model_selection: Mapping[str, Candidate]  # model -> what the model choice did with it
    coverage: np.ndarray  # (rows, cols) inlier corner counts
    corners_covered: bool
    monotonic: Monotonicity  # of the fitted distortion
    uncertainty: ProjectionUncertainty  # propagated from ``covariance``
    skipped: Mapping[str, str]  # image name -> why it was not used (see detect.view_problem)
    warnings: tuple[str, ...] = field(default=())
    joint: dict[str, Any] | None = None  # set when refined jointly with the other camera
    #: two disjoint halves of the views calibrated apart and compared (:func:`cross_validation`)
    cross_validation: CrossValidation | None = None
    #: the board's shape the fit used, and why (:mod:`.board_shape`)
    board_shape: BoardShape = FLAT

    @property
    def headline_uncertainty_px(self) -> float:
        """The camera's projection uncertainty, RMS px over the observed image: the propagated
        one, scaled up by the cross-validation ratio when the two halves of the views differ
        more than their covariances predict (never below what the data themselves show)."""
        return float(self.uncertainty.rms_px) * max(1.0, self._cv_ratio)

    @property
    def headline_source(self) -> str:
        """Which estimate :attr:`headline_uncertainty_px` is: "propagated" or "cross-validation"."""
        return "cross-validation" if self._cv_ratio > 1.0 else "propagated"

    @property
    def _cv_ratio(self) -> float:
        """Measured over predicted difference of the two halves (0 when not cross-validated)."""
        ratio = None if self.cross_validation is None else self.cross_validation.ratio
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


# ------------------------------------------------------------------ cross-validation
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


def cross_validation(result: IntrinsicsResult, opt: IntrinsicsOptions) -> CrossValidation:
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
        return CrossValidation(skipped=f"{used.size} views: too few to split into two halves of "
                                       f"{opt.min_views}")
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
        return CrossValidation(skipped=f"a half could not be calibrated ({bad})")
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
            projection_uncertainty(f.camera, fit_covariance(f), pixels) ** 2
            for f in fits))))
        views.append([int(h.size) for h in halves])
    rms, predicted = float(np.sqrt(np.mean(diff2))), float(np.sqrt(np.mean(pred2)))
    ratio = rms / predicted if predicted > 0 else float("inf")
    return CrossValidation(views=(views[0][0], views[0][1]), splits=len(views), diff_rms_px=rms,
                           diff_max_px=worst, predicted_diff_rms_px=predicted, ratio=ratio,
                           uncertainty_rms_px=ratio * float(result.uncertainty.rms_px))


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
                                 min_corners: int = MIN_VIEW_CORNERS,
                                 board_size_m: tuple[float, float] | None = None
                                 ) -> tuple[Observations, tuple[str, ...], dict[str, str]]:
    """Observations of the usable views; (obs, view names, skipped: name -> reason).

    Usable is decided by :func:`.detect.view_problem`, the package's one view filter.
    ``board_size_m``: the board's physical size, for its shape (:mod:`.board_shape`).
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
                                  [d.sigma_px for d in found], board_size_m)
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
    obs, names, skipped = observations_from_detections(detections, opt.min_corners_per_view,
                                                       opt.board_size_m)
    check_coverage(obs, image_size, opt.min_coverage)
    choice = choose_model(obs, image_size, opt,
                          check_first_fit=lambda fit: check_tilt(fit, opt.min_tilt_deg))
    fit, shape = decide_board_shape(obs, image_size, opt, choice)
    choice, fit, shape = choose_on_the_bent_board(obs, image_size, opt, choice, fit, shape)
    cov = fit_covariance(fit)
    counts = coverage_grid(fit.camera, obs.image_points[fit.inlier])
    mono = choice.monotonic if fit is choice.fit else check_monotonic(fit.camera)
    result = IntrinsicsResult(fit.camera, fit, obs, names, cov, intrinsic_names(choice.model),
                              choice.candidates, counts, corners_covered(counts), mono,
                              uncertainty_summary(fit.camera, cov, counts), skipped,
                              board_shape=shape)
    cv = cross_validation(result, opt)
    return replace(result, cross_validation=cv, warnings=_warnings(result, cv))


def _warnings(result: IntrinsicsResult, cv: CrossValidation) -> tuple[str, ...]:
    """What a user should know of a calibration that was not refused."""
    warnings = []
    share = float(1 - result.fit.inlier.mean())
    if share > 0.03:
        warnings.append(f"{share:.1%} of corners rejected as gross misdetections (more than 3%)")
    if not result.corners_covered:
        warnings.append("image corners not covered by observations: add views with the board "
                        "in each corner of the image")
    if not result.monotonic.ok:
        warnings.append(f"fitted distortion is not monotonic over the image (folds near "
                        f"{result.monotonic.to_dict()['fold_at_px']}); capture views closer to the "
                        "image edges")
    # 2.5: beyond the pooled ratio's spread on a right covariance (<= 2.2)
    if cv.ratio is not None and cv.ratio > 2.5:
        warnings.append(f"two halves of the views differ by {cv.diff_rms_px:.3f} px RMS, "
                        f"{cv.ratio:.1f}x what their covariances predict: the headline "
                        f"uncertainty is the propagated one scaled by that "
                        f"({cv.uncertainty_rms_px:.3f} px); the lens model or the corners "
                        "carry errors the residual does not show")
    return tuple(warnings)
