"""Misfit you can see: the residuals binned over the image and the board, the check "model
fits the data" and its diagnosis, and the systematic part added to the uncertainty.

Exact corners of the sample capture's boards (its true cameras and poses, no rendering) with
Gaussian noise: with the right model and a flat board the check must pass (few cells past 3
sigma, none past the check's look-elsewhere-corrected 3 sigma); a bent board fitted flat must
fail as "board", a lens outside the fitted family as "lens model"; the projection uncertainty
gains a systematic part only when the check fails.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mc import sample_detections, sample_truth

from dualcam_calib.calib.detect import Detection
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics
from dualcam_calib.calib.misfit import FAIL_PX, FAIL_SIGMA, compute_misfit, misfit_fields
from dualcam_calib.errors import CalibrationError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.pipeline.checks import _misfit_check
from dualcam_calib.pipeline.metrics import camera_block


def _calibrated(camera: str, sag_mm: tuple[float, float] = (0.0, 0.0), sigma_px: float = 0.01,
                seed: int = 5, lens: CameraModel | None = None) -> IntrinsicsResult:
    """The sample's views of ``camera`` calibrated with the true model on a plane (the
    default options: no board size, so no shape is fitted)."""
    truth, dets = sample_detections(camera, sag_mm, sigma_px, seed, lens)
    return calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=truth.model))


def _thin_prism_narrow() -> CameraModel:
    """The sample's narrow lens with thin-prism terms radtan cannot follow."""
    t = sample_truth()[0]["narrow"]
    d = np.zeros(12)
    d[:5] = t.distortion
    d[8:12] = [2e-3, -1e-3, -1.5e-3, 1e-3]
    return CameraModel("opencv-thinprism", t.width, t.height, t.camera_matrix, d)


def _cells(m) -> tuple[np.ndarray, np.ndarray]:
    """(own, check) significance of every non-empty cell of both fields."""
    own = np.concatenate([m.image.sigma.ravel(), m.board.sigma.ravel()])
    check = np.concatenate([m.image.sigma_check.ravel(), m.board.sigma_check.ravel()])
    ok = np.isfinite(own)
    return own[ok], check[ok]


# ------------------------------------------------------------------ the right model passes
def test_white_noise_and_the_right_model_pass() -> None:
    # 0.3 px noise: a chance cell's mean passes 0.05 px, so the significance decides
    own, check, failed = [], [], []
    for camera in ("narrow", "wide"):
        for seed in (1, 2, 3, 4):
            m = compute_misfit(_calibrated(camera, sigma_px=0.3, seed=seed))
            o, c = _cells(m)
            own.append(o)
            check.append(c)
            if m.status == "fail":
                failed.append((camera, seed, m.note))
            else:
                assert m.diagnosis == "fits" and m.systematic_px == 0.0
            # neither field predicts held-out views: noise is fixed nowhere
            assert abs(m.shares["image"]) < 0.01 and abs(m.shares["board"]) < 0.01, m.shares
    own, check = np.concatenate(own), np.concatenate(check)
    print(own.size, "cells,", (own > 3).mean(), "past 3 own sigma;", failed)
    # measured over 50 draws a camera: 0.07% of image cells and 0.46% of board cells past 3
    # sigma of their own (normal: 0.27%), 0 of 100 checks failed; here narrow seed 2 has a
    # board cell at 4.0 sigma of its own, 3.04 referred to the 35 cells
    assert own.size > 2500 and (own > 3).mean() < 0.005
    assert len(failed) <= 1 and (check > FAIL_SIGMA).sum() <= 1, failed


# ------------------------------------------------------------------ a bent board fitted flat
@pytest.mark.parametrize(("camera", "sag_mm"), [("narrow", (1.5, 0.8)), ("wide", (1.5, 0.8)),
                                                ("narrow", (1.0, -0.6))])
def test_a_bent_board_fitted_flat_fails_as_the_board(camera: str, sag_mm: tuple[float, float]) -> None:
    m = compute_misfit(_calibrated(camera, sag_mm, sigma_px=0.05))
    print(camera, sag_mm, m.note, m.shares, m.systematic_px)
    assert m.status == "fail" and m.diagnosis == "board", m.note
    assert m.worst_sigma > FAIL_SIGMA and m.worst_px > 0.1
    assert "the board is not flat" in m.note
    # the board field predicts held-out views, the image field does not
    assert m.shares["board"] > 0.2 > 0.0 > m.shares["image"]
    # it is a bend: the out-of-plane part carries the pixels where the check fails
    failing = (m.board.sigma_check > FAIL_SIGMA) & (m.board.px > FAIL_PX)
    assert failing.any() and np.all(m.board.px_z[failing] > 0.5 * m.board.px[failing])


# ------------------------------------------------------------------ a lens outside the model
def test_a_lens_outside_the_model_fails_as_the_lens_model() -> None:
    res = _calibrated("narrow", lens=_thin_prism_narrow())  # radtan fitted to a thin prism
    m = compute_misfit(res)
    print(m.note, m.shares, m.systematic_px)
    assert res.camera.model == "opencv-radtan"
    assert m.status == "fail" and m.diagnosis == "lens model", m.note
    assert m.worst_field == "image" and m.worst_sigma > 4 and m.worst_px > 0.06
    assert m.shares["image"] > 0.08 and m.shares["board"] < 0.02


# ------------------------------------------------------------------ a pattern that grows with motion
def _sheared(dets: list[Detection], motion: dict[str, float]) -> list[Detection]:
    """Each view's corners displaced along the rows by a wobble as large as the view's motion
    (0.3 px per px/frame; a rolling shutter on a shaking mount: no pose can take it up)."""
    out = []
    for d in dets:
        shift = motion[d.path.name] * 0.3 * np.sin(2 * np.pi * d.image_points[:, 1] / 540.0)
        out.append(Detection(d.path, d.image_size, d.ids, d.image_points + np.column_stack(
            [shift, 0.5 * shift]), d.object_points, d.sigma_px))
    return out


def test_a_pattern_growing_with_motion_is_named_when_motion_is_known() -> None:
    truth, dets = sample_detections("narrow", (0.0, 0.0), 0.01, 7)
    rng = np.random.default_rng(3)
    motion = {d.path.name: float(v) for d, v in zip(dets, rng.uniform(1.0, 1.5, len(dets)), strict=True)}
    res = calibrate_intrinsics(_sheared(dets, motion), truth.image_size, IntrinsicsOptions(model=truth.model))
    known = compute_misfit(res, motion_px=motion)
    unknown = compute_misfit(res)
    print(known.note, known.motion, unknown.note)
    assert known.status == "fail" and known.diagnosis == "motion", known.note
    assert known.motion[0] > 0.5 and known.motion[1] < 1e-3
    assert unknown.status == "fail" and unknown.diagnosis != "motion" and unknown.motion is None
    # motion that has nothing to do with it names nothing
    shuffled = dict(zip(motion, rng.permutation(list(motion.values())), strict=True))
    assert compute_misfit(res, motion_px=shuffled).diagnosis != "motion"


# ------------------------------------------------------------------ the systematic part
def test_the_systematic_part_is_added_only_when_the_check_fails() -> None:
    good = _calibrated("narrow", sigma_px=0.05)
    bad = _calibrated("narrow", (1.5, 0.8), sigma_px=0.05)
    blocks = {"good": camera_block(good), "bad": camera_block(bad)}
    g, b = blocks["good"], blocks["bad"]
    print({k: v["projection_uncertainty_parts_px"] for k, v in blocks.items()})
    # passing: the headline exactly as before, no systematic part
    assert g["misfit"]["status"] == "pass"
    assert g["projection_uncertainty_rms_px"] == good.headline_uncertainty_px
    assert g["projection_uncertainty_parts_px"] == {
        "statistical": good.headline_uncertainty_px, "systematic": 0.0,
        "total": good.headline_uncertainty_px}
    # failing: the systematic part in quadrature, stated apart
    parts = b["projection_uncertainty_parts_px"]
    assert b["misfit"]["status"] == "fail" and parts["statistical"] == bad.headline_uncertainty_px
    assert parts["systematic"] > 0.05
    assert parts["total"] == pytest.approx(np.hypot(parts["statistical"], parts["systematic"]), rel=1e-12)
    assert b["projection_uncertainty_rms_px"] == parts["total"] > parts["statistical"]
    # the verdict's row: fail with the cause and the systematic part
    check = _misfit_check("narrow", b["misfit"])
    assert check.status == "fail" and check.value == pytest.approx(b["misfit"]["worst_px"])
    assert "not flat" in check.note and "systematic part" in check.note
    assert _misfit_check("narrow", g["misfit"]).status == "pass"


def test_the_fields_are_compact_json_data() -> None:
    m = compute_misfit(_calibrated("wide"))
    data = misfit_fields(m)
    im, bd = data["image"], data["board"]
    assert len(im["y_px"]) == 14 and len(im["x_px"]) == 24  # ~80 px cells on 1920 x 1080
    assert np.array(im["mean_px"], dtype=float).shape == (14, 24, 2)
    assert None in np.array(im["sigma"], dtype=object).ravel()  # empty cells are None, not NaN
    assert np.array(bd["delta_mm"], dtype=float).shape == (5, 7, 3)  # 14 x 10 squares, 2 x 2 cells
    assert sum(bd["corners"][r][c] for r in range(5) for c in range(7)) == sum(
        sum(row) for row in im["corners"])
    assert m.to_dict()["limits"] == {"sigma": FAIL_SIGMA, "px": FAIL_PX}


def test_no_corners_is_refused() -> None:
    res = _calibrated("narrow")
    empty = replace(res, fit=replace(res.fit, inlier=np.zeros_like(res.fit.inlier)))
    with pytest.raises(CalibrationError, match="no corners"):
        compute_misfit(empty)


def test_sample_detections_cut_to_the_image() -> None:
    _, dets = sample_detections("wide", (0.0, 0.0), 0.01, 0)
    pts = np.concatenate([d.image_points for d in dets])
    assert len(dets) >= 30 and pts.min() > -0.1 and pts[:, 0].max() < 1920 and isinstance(dets[0].path, Path)
