"""Intrinsic calibration against ground truth, on synthetic corners (projected, not rendered).

Board corners are projected with the true camera of a simulated rig, cut to the image, and
given Gaussian noise of known sigma, so every number the calibration reports (accuracy,
predicted uncertainty, outlier share, coverage) can be checked against the truth.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from dualcam_calib.calib.analysis import (
    corners_covered,
    coverage_grid,
    observed_pixels,
    projection_diff,
    projection_uncertainty,
)
from dualcam_calib.calib.covariance import intrinsics_covariance
from dualcam_calib.calib.detect import Detection
from dualcam_calib.calib.intrinsics import (
    IntrinsicsOptions,
    IntrinsicsResult,
    calibrate_intrinsics,
    observations_from_detections,
)
from dualcam_calib.calib.lens_fit import fit_model
from dualcam_calib.calib.model_choice import AUTO_MODELS, Candidate
from dualcam_calib.errors import CalibrationError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.monotonic import check_monotonic
from dualcam_calib.pipeline.metrics import camera_block, camera_report
from dualcam_calib.sim.render import DEFAULT_TARGET, board_poses, make_rig

# seeds of these tests; the sample capture uses 2026
RIG_SEED = 7
POSE_SEED = 5
NOISE_SEED = 9
SIGMA = 0.1  # per-axis corner noise, px
N_VIEWS = 25
MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}
#: absolute accuracy bound (px RMS over the observed image). The wide camera meets 0.05 px at
#: sigma 0.1; the 48 deg narrow camera cannot: its focal length is only known to ~1.2e-4
#: relative (std ~0.26 px of 2177 px, weak perspective), i.e. ~0.1 px at the image edge, and
#: the Monte-Carlo test below confirms that this predicted uncertainty is honest.
ACCURACY_BOUND_PX = {"wide": 0.05, "narrow": 0.15}

RIG = make_rig(RIG_SEED)
BOARD_POINTS = DEFAULT_TARGET.corner_points_m()

Pose = tuple[np.ndarray, np.ndarray]


# ------------------------------------------------------------------ synthetic detections
def camera_poses(name: str, n: int, seed: int = POSE_SEED) -> list[Pose]:
    """``camera_from_board`` poses of the simulator's capture plan, in camera ``name``'s frame.

    Plenty more than ``n`` are drawn (half of them are aimed at the other camera), so that
    ``n`` views with enough corners remain after cutting to the image.
    """
    poses = []
    for _aim, pose in board_poses(RIG, DEFAULT_TARGET, 4 * n, np.random.default_rng(seed)):
        poses.append(RIG.wide_from_narrow(pose) if name == "wide" else pose)
    return poses


def synthesize(camera: CameraModel, poses: list[Pose], sigma: float, seed: int,
               n_views: int | None = N_VIEWS, region: tuple[float, float, float, float] | None = None,
               min_corners: int = 8) -> list[Detection]:
    """Detections of the board corners: true projection + N(0, sigma^2) per axis.

    Corners must be in front of the camera and inside ``region`` (x0, y0, x1, y1) in pixels,
    by default the whole image (0..W-1, 0..H-1); views with fewer than ``min_corners`` are
    skipped, and at most ``n_views`` views are kept.
    """
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = region or (0.0, 0.0, camera.width - 1.0, camera.height - 1.0)
    detections: list[Detection] = []
    for R, t in poses:
        P = BOARD_POINTS @ R.T + t
        px = camera.project(P)
        with np.errstate(invalid="ignore"):
            keep = (P[:, 2] > 0) & np.all(np.isfinite(px), axis=1) & (px[:, 0] >= x0) & (
                px[:, 0] <= x1) & (px[:, 1] >= y0) & (px[:, 1] <= y1)
        if keep.sum() < min_corners:
            continue
        ids = np.nonzero(keep)[0]
        noisy = px[keep] + rng.normal(0.0, sigma, size=(ids.size, 2))
        detections.append(Detection(Path(f"view_{len(detections):03d}.png"), camera.image_size,
                                    ids, noisy, BOARD_POINTS[ids]))
        if n_views is not None and len(detections) >= n_views:
            break
    return detections


def with_gross_errors(detections: list[Detection], share: float, seed: int
                      ) -> tuple[list[Detection], list[np.ndarray]]:
    """Move ``share`` of all corners by 3-10 px in random directions; (detections, masks)."""
    rng = np.random.default_rng(seed)
    sizes = [d.ids.size for d in detections]
    total = sum(sizes)
    bad = np.zeros(total, dtype=bool)
    bad[rng.choice(total, size=round(share * total), replace=False)] = True
    angle = rng.uniform(0, 2 * np.pi, total)
    length = rng.uniform(3.0, 10.0, total)
    shift = np.stack([np.cos(angle), np.sin(angle)], axis=1) * (length * bad)[:, None]
    out, masks, start = [], [], 0
    for d, n in zip(detections, sizes, strict=True):
        sl = slice(start, start + n)
        out.append(Detection(d.path, d.image_size, d.ids, d.image_points + shift[sl], d.object_points))
        masks.append(bad[sl])
        start += n
    return out, masks


def rms(diff: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


def truth_error(result: IntrinsicsResult, truth: CameraModel) -> float:
    """RMS projection difference (px) to the truth over the observed part of the image."""
    diff, _ = projection_diff(result.camera, truth, observed_pixels(result.camera, result.coverage))
    return rms(diff)


def inside(px: list[float] | np.ndarray, camera: CameraModel) -> bool:
    x, y = px
    return bool(0 <= x <= camera.width - 1 and 0 <= y <= camera.height - 1)


@pytest.fixture(scope="module")
def full_detections() -> dict[str, list[Detection]]:
    """N_VIEWS full-coverage views of each camera, noise SIGMA."""
    out = {}
    for name in MODELS:
        out[name] = synthesize(RIG.camera(name), camera_poses(name, N_VIEWS), SIGMA, NOISE_SEED)
        assert len(out[name]) == N_VIEWS
    return out


@pytest.fixture(scope="module")
def explicit_fits(full_detections: dict) -> dict[str, tuple[CameraModel, IntrinsicsResult]]:
    """Each camera calibrated with its true lens model from ``full_detections``."""
    out = {}
    for name, model in MODELS.items():
        truth = RIG.camera(name)
        opt = IntrinsicsOptions(model=model)
        out[name] = truth, calibrate_intrinsics(full_detections[name], truth.image_size, opt)
    return out


# ------------------------------------------------------------------ 1. accuracy
@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_accuracy_against_ground_truth(explicit_fits: dict, name: str) -> None:
    truth, res = explicit_fits[name]
    assert res.camera.model == MODELS[name]
    # the residual is the noise: sigma * sqrt(2) for the 2-D RMS
    assert res.rms_px == pytest.approx(SIGMA * np.sqrt(2), rel=0.1)
    assert res.fit.sigma_px == pytest.approx(SIGMA, rel=0.1)
    assert res.outlier_share < 0.005
    assert res.warnings == ()
    err, pred = truth_error(res, truth), res.uncertainty.rms_px
    msg = f"{name}: error vs truth {err:.4f} px, predicted {pred:.4f} px"
    print(msg, f"fx {res.camera.fx - truth.fx:+.3f} px, std {res.std()['fx']:.3f}")
    assert err < 3 * pred, msg
    assert err < ACCURACY_BOUND_PX[name], msg
    std = res.std()
    for key, true_value in (("fx", truth.fx), ("fy", truth.fy)):
        got = getattr(res.camera, key)
        assert abs(got - true_value) < 5 * std[key], (
            f"{name}: {key} {got:.3f} vs truth {true_value:.3f}, std {std[key]:.3f}")


# ------------------------------------------------------------------ 2. Monte-Carlo honesty
MC_TRIALS = 50


@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_predicted_uncertainty_matches_monte_carlo(name: str) -> None:
    """Refit under fresh noise: the spread of the projection error is what was predicted."""
    truth, model = RIG.camera(name), MODELS[name]
    poses = camera_poses(name, N_VIEWS)
    clean = synthesize(truth, poses, 0.0, 0)
    obs_clean, _, _ = observations_from_detections(clean)
    pixels = observed_pixels(truth, coverage_grid(truth, obs_clean.image_points))
    assert pixels.shape[0] > 500
    opt = IntrinsicsOptions(model=model)
    measured, predicted = [], []
    for trial in range(MC_TRIALS):
        dets = synthesize(truth, poses, SIGMA, 500 + trial)
        # same views every trial: the noise is all that changes
        assert [d.ids.size for d in dets] == [d.ids.size for d in clean]
        obs, _, _ = observations_from_detections(dets)
        fit = fit_model(model, obs, truth.image_size, opt, start=truth)
        cov = intrinsics_covariance(fit.bundle, fit.sigma_px)
        sig = projection_uncertainty(fit.camera, cov, pixels)
        diff, _ = projection_diff(fit.camera, truth, pixels)
        measured.append(rms(diff))
        predicted.append(float(np.sqrt(np.mean(sig**2))))
    meas_rms = float(np.sqrt(np.mean(np.square(measured))))
    pred_mean = float(np.mean(predicted))
    ratio = meas_rms / pred_mean
    msg = (f"{name}: measured RMS projection error {meas_rms:.4f} px over {MC_TRIALS} trials, "
           f"mean predicted {pred_mean:.4f} px, ratio {ratio:.3f}")
    print(msg)
    assert 0.85 <= ratio <= 1.15, msg
    # the prediction itself is stable from trial to trial
    assert np.std(predicted) < 0.1 * pred_mean, msg


# ------------------------------------------------------------------ 3. model selection
def _check_selection_entries(selection: dict[str, Candidate]) -> None:
    for model, entry in selection.items():
        assert entry.error is None and np.isfinite(entry.quick_p90_px), (model, entry)
        if "dropped before its solve" in (entry.skipped or ""):  # no full solve, no errors
            assert entry.heldout_rms_px is None and entry.train_rms_px is None, (model, entry)
            assert "train_rms_px" not in entry.to_dict(), (model, entry)
            continue
        assert entry.train_rms_px is not None and np.isfinite(entry.train_rms_px), (model, entry)
        assert "heldout_rms_px" in entry.to_dict(), (model, entry)
        if entry.heldout_rms_px is None:
            assert entry.skipped, (model, entry)
        else:
            assert np.isfinite(entry.heldout_rms_px), (model, entry)
            # held-out error is not below the training error (up to solver noise)
            assert entry.heldout_rms_px >= 0.99 * entry.train_rms_px, (model, entry)


def test_auto_selects_a_fisheye_capable_model_for_the_wide_camera(full_detections: dict) -> None:
    truth = RIG.wide
    res = calibrate_intrinsics(full_detections["wide"], truth.image_size, IntrinsicsOptions(model="auto"))
    sel = res.model_selection
    print(res.camera.model, sel)
    _check_selection_entries(sel)
    assert set(sel) == set(AUTO_MODELS)
    assert res.camera.model in ("opencv-fisheye", "opencv-rational"), sel
    held = sel[res.camera.model].heldout_rms_px
    assert np.isfinite(held) and held < 1.5 * SIGMA * np.sqrt(2), sel
    # radtan cannot bend a 125 deg lens: its quick solve already leaves a tail of errors far
    # above the noise, so it is dropped before its full solve (the time goes to contenders)
    radtan = sel["opencv-radtan"]
    assert radtan.quick_p90_px > 2 * sel[res.camera.model].quick_p90_px, sel
    assert radtan.quick_p90_px > 3 * SIGMA * np.sqrt(2), sel
    assert radtan.heldout_rms_px is None and "dropped before its solve" in radtan.skipped, sel
    assert truth_error(res, truth) < ACCURACY_BOUND_PX["wide"]


def test_auto_selects_radtan_for_the_narrow_camera(full_detections: dict) -> None:
    """All three models fit a 48 deg radtan lens; parsimony must return the radtan itself."""
    truth = RIG.narrow
    res = calibrate_intrinsics(full_detections["narrow"], truth.image_size, IntrinsicsOptions(model="auto"))
    sel = res.model_selection
    print(res.camera.model, sel)
    _check_selection_entries(sel)
    held = sel[res.camera.model].heldout_rms_px
    assert held < 1.5 * SIGMA * np.sqrt(2), sel
    assert res.camera.model == "opencv-radtan", sel


# ------------------------------------------------------------------ 4. outliers
def test_two_percent_gross_errors_are_rejected(full_detections: dict, explicit_fits: dict) -> None:
    """Gross errors on the wide camera's views change nothing once rejected."""
    truth, clean = explicit_fits["wide"]
    dets, bad = with_gross_errors(full_detections["wide"], 0.02, seed=31)
    res = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model="opencv-fisheye"))
    err = truth_error(res, truth)
    pixels = observed_pixels(clean.camera, clean.coverage)
    shift = rms(projection_diff(res.camera, clean.camera, pixels)[0])
    msg = (f"2% gross errors: outlier share {res.outlier_share:.4f}, error vs truth {err:.4f} px "
           f"(clean data {truth_error(clean, truth):.4f}), shift from the clean fit {shift:.4f} px")
    print(msg)
    assert 0.015 <= res.outlier_share <= 0.03, msg
    assert not any("outlier" in w for w in res.warnings), res.warnings
    # every corner that was moved is among the rejected ones
    used = [m for d, m in zip(dets, bad, strict=True) if d.path.name not in res.undetected]
    assert not np.any(res.fit.inlier & np.concatenate(used))
    assert res.rms_px == pytest.approx(SIGMA * np.sqrt(2), rel=0.1)
    # the same fit as without the gross errors, less 2% of its corners
    assert shift < 0.3 * clean.uncertainty.rms_px, msg
    assert err < ACCURACY_BOUND_PX["wide"], msg


def test_six_percent_gross_errors_warn(full_detections: dict) -> None:
    dets, _ = with_gross_errors(full_detections["wide"], 0.06, seed=32)
    res = calibrate_intrinsics(dets, RIG.wide.image_size, IntrinsicsOptions(model="opencv-fisheye"))
    print(f"6% gross errors: outlier share {res.outlier_share:.4f}, warnings {res.warnings}")
    assert 0.05 <= res.outlier_share <= 0.07, res.outlier_share
    assert any("gross misdetections" in w for w in res.warnings), res.warnings


# ------------------------------------------------------------------ 5. coverage
def test_views_in_the_image_centre_only_do_not_cover_the_corners() -> None:
    truth = RIG.narrow
    W, H = truth.image_size
    centre = (0.25 * W, 0.25 * H, 0.75 * W, 0.75 * H)
    dets = synthesize(truth, camera_poses("narrow", N_VIEWS), SIGMA, NOISE_SEED, region=centre)
    assert len(dets) >= 15
    res = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model="opencv-radtan"))
    assert res.corners_covered is False
    assert res.coverage[:2, :2].sum() == res.coverage[-2:, -2:].sum() == 0
    assert any("image corners" in w for w in res.warnings), res.warnings


@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_full_coverage_covers_the_corners(explicit_fits: dict, name: str) -> None:
    _, res = explicit_fits[name]
    assert res.corners_covered is True
    assert corners_covered(res.coverage)
    assert res.coverage.sum() == res.fit.inlier.sum()
    assert not any("image corners" in w for w in res.warnings)


# ------------------------------------------------------------------ 6. monotonicity
@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_true_cameras_are_monotonic(name: str) -> None:
    mono = check_monotonic(RIG.camera(name))
    assert mono.ok is True and mono.min_step_px > 0 and mono.fold_at_px is None, mono


def test_strong_barrel_radtan_folds_inside_the_image() -> None:
    truth = RIG.narrow
    cam = CameraModel("opencv-radtan", truth.width, truth.height, truth.camera_matrix,
                      [-0.6, 0.0, 0.0, 0.0, 0.0])
    # sample the radial profile towards the far image corner: r_d = r (1 - 0.6 r^2) peaks at
    # r = 1/sqrt(1.8) and turns back; the peak must be a pixel inside the image
    corner = np.array([truth.width - 1.0, truth.height - 1.0])
    d = corner - [cam.cx, cam.cy]
    d /= np.linalg.norm(d)
    r = np.linspace(0.0, 1.2, 4001)
    px = cam.project(np.stack([r * d[0], r * d[1], np.ones_like(r)], axis=1))
    radial = (px - [cam.cx, cam.cy]) @ d
    peak = int(np.argmax(radial))
    assert 0 < peak < r.size - 1 and radial[-1] < radial[peak]
    assert r[peak] == pytest.approx(1 / np.sqrt(1.8), abs=1e-3)
    assert inside(px[peak], cam), f"profile peaks at {px[peak]}, outside the image"

    mono = check_monotonic(cam)
    assert mono.ok is False and mono.min_step_px <= 0, mono
    assert mono.fold_at_px is not None and inside(mono.fold_at_px, cam), mono


# ------------------------------------------------------------------ 7. too few views
def test_too_few_views_asks_for_more() -> None:
    truth = RIG.narrow
    dets = synthesize(truth, camera_poses("narrow", N_VIEWS), SIGMA, NOISE_SEED, n_views=3)
    assert len(dets) == 3
    with pytest.raises(CalibrationError, match="capture more views"):
        calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model="opencv-radtan"))


# ------------------------------------------------------------------ 8. plain data
@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_summary_and_report_are_plain_data(explicit_fits: dict, name: str) -> None:
    truth, res = explicit_fits[name]
    s = camera_block(res)
    for key in ("model", "image_size", "camera_matrix", "distortion", "rms_px"):
        assert key in s, key
    assert s["model"] == MODELS[name]
    assert s["image_size"] == {"width": truth.width, "height": truth.height}
    assert all(type(v) is int for v in s["image_size"].values())
    assert len(s["camera_matrix"]) == 3
    assert all(len(row) == 3 and all(type(v) is float for v in row) for row in s["camera_matrix"])
    assert all(type(v) is float for v in s["distortion"])
    assert len(s["distortion"]) == truth.distortion.size
    assert type(s["rms_px"]) is float and s["rms_px"] == pytest.approx(res.rms_px)
    assert CameraModel.from_dict(s) == res.camera
    text = json.dumps(camera_report(res), allow_nan=False)
    back = json.loads(text)
    assert back["camera"]["model"] == MODELS[name]
    # a view whose corners are a thin strip is set aside by the line test, not lost
    assert len(back["views"]) + len(back["undetected"]) == N_VIEWS == s["views_total"]
    assert s["views_used"] == sum(v["used"] for v in back["views"])
    assert back["undetected"] == list(res.undetected)
    # the parts the report and the verdict read by key, in the layout the files have always had
    assert list(back["monotonic"]) == ["ok", "min_step_px", "fold_at_px"]
    assert back["monotonic"]["ok"] is True and back["monotonic"]["fold_at_px"] is None
    assert list(back["uncertainty"]) == ["pixels", "sigma_px", "rms_px", "max_px"]
    assert back["uncertainty"]["rms_px"] == res.uncertainty.rms_px == s["propagated_uncertainty_rms_px"]
    assert len(back["uncertainty"]["pixels"]) == len(back["uncertainty"]["sigma_px"]) > 0
    assert list(s["cross_validation"]) == ["views", "splits", "diff_rms_px", "diff_max_px",
                                           "predicted_diff_rms_px", "ratio", "uncertainty_rms_px"]
    assert s["cross_validation"]["ratio"] == res.cross_validation.ratio > 0
    assert back["model_selection"] == {MODELS[name]: {
        "quick_p90_px": res.model_selection[MODELS[name]].quick_p90_px,
        "n_params": 4 + truth.distortion.size, "solve": "full",
        "train_rms_px": pytest.approx(res.rms_px), "outlier_share": res.outlier_share,
        "heldout_rms_px": s["heldout_rms_px"]}}
    assert list(back["model_selection"][MODELS[name]]) == [
        "quick_p90_px", "n_params", "solve", "train_rms_px", "outlier_share", "heldout_rms_px"]


def test_selection_entries_keep_the_files_layout() -> None:
    """Each kind of model-selection entry serialises with the keys, and the key order, of the
    files written before Candidate replaced the plain dicts."""
    dropped = Candidate(quick_p90_px=1.56, n_params=9, skipped="dropped before its solve")
    assert dropped.to_dict() == {"quick_p90_px": 1.56, "n_params": 9, "heldout_rms_px": None,
                                 "skipped": "dropped before its solve"}
    assert list(dropped.to_dict()) == ["quick_p90_px", "n_params", "heldout_rms_px", "skipped"]
    reserved = Candidate(0.011, 12, "capped at 25 iterations", 0.0075, 0.0, None, "it cannot win")
    assert list(reserved.to_dict()) == ["quick_p90_px", "n_params", "solve", "train_rms_px",
                                        "outlier_share", "heldout_rms_px", "skipped"]
    won = dataclasses.replace(reserved, solve="full (chosen)", heldout_rms_px=0.0076, skipped=None,
                              chosen_because="within the sampling noise")
    assert list(won.to_dict()) == ["quick_p90_px", "n_params", "solve", "train_rms_px",
                                   "outlier_share", "heldout_rms_px", "chosen_because"]
    assert won.to_dict()["solve"] == "full (chosen)" and won.to_dict()["heldout_rms_px"] == 0.0076
    assert Candidate(error="opencv-radtan: no starting point converged").to_dict() == {
        "error": "opencv-radtan: no starting point converged"}


# ------------------------------------------------------------------ 9. weights and the joint rule
@pytest.mark.slow  # the fast tier's budget: seconds of CPU each
def test_per_corner_sigmas_weight_the_solve(full_detections: dict) -> None:
    """Corners of known, unequal noise (half 0.1 px, half 0.6 px): weighting each by its sigma
    beats the plain least squares that treats all alike, as the theory says (for this mixture
    the weighted estimate's standard deviation is ~1/3 of the plain one's)."""
    truth = RIG.camera("wide")
    weighted_opt = IntrinsicsOptions(model="opencv-fisheye", cv_splits=1)
    plain_opt = IntrinsicsOptions(model="opencv-fisheye", cv_splits=1, huber_k=1e6, gross_sigma=1e7,
                                  view_rms_factor=1e6)
    sq_w, sq_p = [], []
    for seed in (21, 22, 23):
        rng = np.random.default_rng(seed)
        noisy, plain = [], []
        for d in full_detections["wide"]:
            sigma = np.where(rng.random(d.ids.size) < 0.5, 0.6, SIGMA)
            # the detections carry SIGMA noise already: add the rest
            extra = np.sqrt(sigma**2 - SIGMA**2)
            px = d.image_points + rng.normal(0.0, 1.0, (d.ids.size, 2)) * extra[:, None]
            noisy.append(dataclasses.replace(d, image_points=px, sigma_px=sigma))
            plain.append(dataclasses.replace(d, image_points=px, sigma_px=None))
        weighted = calibrate_intrinsics(noisy, truth.image_size, weighted_opt)
        unweighted = calibrate_intrinsics(plain, truth.image_size, plain_opt)
        sq_w.append(truth_error(weighted, truth) ** 2)
        sq_p.append(truth_error(unweighted, truth) ** 2)
        print(f"seed {seed}: weighted error {np.sqrt(sq_w[-1]):.4f} px (predicted "
              f"{weighted.uncertainty.rms_px:.4f}, noise scale {weighted.fit.scale:.2f}); plain "
              f"{np.sqrt(sq_p[-1]):.4f} px (predicted {unweighted.uncertainty.rms_px:.4f})")
        # the sigmas are right: the normalised residuals have unit scale, nothing is rejected
        assert 0.9 < weighted.fit.scale < 1.1
        assert weighted.outlier_share < 0.005
        assert weighted.uncertainty.rms_px < 0.45 * unweighted.uncertainty.rms_px
    # measured 0.065 against 0.115 px RMS over the three noise draws
    assert np.sqrt(np.mean(sq_w)) < 0.7 * np.sqrt(np.mean(sq_p))


def test_joint_consistency_refuses_a_projection_moved_beyond_the_uncertainties(explicit_fits: dict
                                                                               ) -> None:
    from dualcam_calib.calib.bundle import camera_from_params, params_from_camera
    from dualcam_calib.calib.rig import joint_consistency

    _, sep = explicit_fits["narrow"]
    cam = sep.camera
    unc = sep.headline_uncertainty_px
    pixels = observed_pixels(cam, sep.coverage)

    def moved_by(delta_f: float) -> IntrinsicsResult:
        theta = params_from_camera(cam)
        theta[:2] += delta_f
        return dataclasses.replace(sep, camera=camera_from_params(cam.model, cam.image_size, theta))

    # a focal-length change is no rotation: it moves the projection, RMS, in proportion
    per_px = rms(projection_diff(cam, moved_by(1.0).camera, pixels)[0])
    near = joint_consistency(sep, moved_by(0.5 * unc / per_px))
    far = joint_consistency(sep, moved_by(6.0 * unc / per_px))
    # allowed: 2x the combined uncertainty, sqrt(2) x this camera's (the same covariance here)
    assert near["allowed_rms_px"] == pytest.approx(2 * np.sqrt(2) * unc, rel=1e-6)
    assert near["consistent"] and near["moved_rms_px"] == pytest.approx(0.5 * unc, rel=0.05)
    assert not far["consistent"] and far["moved_rms_px"] == pytest.approx(6.0 * unc, rel=0.05)
