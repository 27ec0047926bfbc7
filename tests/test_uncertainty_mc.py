"""The reported projection uncertainty is a 1-sigma: Monte Carlo of the calibrator itself.

A known lens, exact corners plus Gaussian noise (``tests/mc.py``), solved by
``calibrate_intrinsics`` (the weights, the robust loss, the outlier rounds, the model's fit and
the cross-validation ``calibrate`` runs) many times: over the draws the RMS of the measured
projection error (against the true lens, over the image the corners covered, after the
best-fit rotation) divided by the reported one must be within 0.85-1.15. The noise is
homoscedastic or not, and the detector's per-corner sigmas right, 2x too large, or wrong in
pattern (the true scatter flat while the sigmas spread: the weights are wrong, which the
weights' own covariance cannot see: it was 1.25-1.30x too small there before issue 25).
"""

from __future__ import annotations

import numpy as np
import pytest
from mc import (
    CHESSBOARD,
    DEFAULT_TARGET,
    exact_views,
    far_near_poses,
    noisy_detections,
    projection_error,
    rms_ratio,
    sample_poses,
)

from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from dualcam_calib.sim.render import make_rig

SIGMA = 0.02  # px per axis: the corners' noise level of a good real capture, x2
#: name -> (rig options, camera, poses, target, noise, draws, explicit model or None (the true))
CASES = {
    "narrow-radtan-far-flat-2x": ({}, "narrow", "far-near", DEFAULT_TARGET, "flat-2x", 60),
    "wide-fisheye-near-hetero": ({}, "wide", "far-near", DEFAULT_TARGET, "hetero", 50),
    "narrow-radtan-chessboard-hetero-2x": ({}, "narrow", "sample", CHESSBOARD, "hetero-2x", 50),
    "wide-rational-sample-homo": ({"wide_model": "opencv-rational"}, "wide", "sample", DEFAULT_TARGET,
                                  "homo", 50),
    "narrow-thinprism-sample-hetero": (
        {"narrow_distortion": (-0.1, 0.05, 2e-4, -3e-4, 0.0, 0.0, 0.0, 0.0, 4e-3, -2e-3, -3e-3, 1.5e-3)},
        "narrow", "sample", DEFAULT_TARGET, "hetero", 50),
    "wide-decentred-fisheye-near-flat-2x": ({"wide_tangential": (1.5e-4, -1e-4)}, "wide", "far-near",
                                            DEFAULT_TARGET, "flat-2x", 50),
}
#: the bound on the RMS ratio: 0.85-1.15, wider where the evidence about the lens comes from
#: few views (the wide camera of the far-near plan: its 20 far boards are small in its image,
#: about 11 views carry the evidence for 8-14 coefficients), so that the covariance estimated
#: from the views is itself noisy and the RMS of a ratio of two noisy numbers runs above 1
#: (measured: 1.20 and 1.29; the weights' own covariance 1.05 where they are right, 1.55
#: where they are wrong)
BAND = {"wide-fisheye-near-hetero": (0.85, 1.3), "wide-decentred-fisheye-near-flat-2x": (0.85, 1.35)}


def draws(case: str, seed: int = 31) -> tuple[list[float], list[float], str]:
    """(measured, reported, model) over the case's draws."""
    rig_opts, camera, plan, spec, noise, n = CASES[case]
    rig = make_rig(seed, **rig_opts)
    rng = np.random.default_rng(seed)
    poses = (far_near_poses(rig, spec, 20, 16, rng) if plan == "far-near"
             else sample_poses(rig, spec, 40, rng))
    views = exact_views(rig, camera, spec, poses)
    truth = views.camera
    measured, reported = [], []
    for k in range(n):
        dets = noisy_detections(views, noise, SIGMA, np.random.default_rng([seed, k]))
        res = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=truth.model))
        measured.append(projection_error(res, truth))
        reported.append(res.headline_uncertainty_px)
    return measured, reported, truth.model


#: every case is slow (25-90 s each on one core: 50-60 calibrations with their cross-validation),
#: too much for the fast tier's 3 minutes; the fast tier keeps test_intrinsics' Monte Carlo of
#: the weights' covariance (50 refits, 10 s)


def check_case(case: str) -> None:
    """The case's draws: RMS of measured / reported within its band, at most 10% above 2."""
    measured, reported, model = draws(case)
    ratio, above_2 = rms_ratio(measured, reported)
    msg = (f"{case} ({model}): RMS measured / reported {ratio:.3f} over {len(measured)} draws, "
           f"{above_2:.0%} above 2; measured RMS {np.sqrt(np.mean(np.square(measured))):.4f} px, "
           f"reported mean {np.mean(reported):.4f} px")
    print(msg)
    lo, hi = BAND.get(case, (0.85, 1.15))
    assert lo <= ratio <= hi and above_2 <= 0.1, msg


def params(camera: str) -> list:
    """The cases of ``camera`` (the wide ones run from test_uncertainty_mc_wide.py, so that the
    two files share the cores), slow."""
    return [pytest.param(c, marks=pytest.mark.slow) for c in sorted(CASES) if CASES[c][1] == camera]


@pytest.mark.parametrize("case", params("narrow"))
def test_reported_uncertainty_is_a_one_sigma(case: str) -> None:
    check_case(case)
