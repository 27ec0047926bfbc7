"""Calibrating the lens models outside the families, on synthetic corners (projected, not rendered).

The corners of test_intrinsics' capture plan are projected with a true lens of each new model,
given Gaussian noise of sigma 0.1 px and calibrated with that model named explicitly
(``IntrinsicsOptions(model=...)``; ``auto`` does not consider them yet). The in-family model
fitted to the same corners shows what the extra terms are worth.

Measured when written (errors: RMS projection difference to the truth over the observed image,
after the best-fit rotation; predicted: the calibration's own projection uncertainty):
    * decentred 125 deg fisheye (p1 = 1.5e-4, p2 = -1e-4 as in issue 26, a thin prism):
      fisheye-radtan-thinprism 0.054 px (predicted 0.054), opencv-fisheye 0.26 px;
    * the 48 deg narrow lens behind a windshield: a thin prism, opencv-thinprism against radtan;
    * the same + a 1.4 deg sensor tilt, opencv-tilted against radtan.
The thin-prism and tilted models are fitted with OpenCV's rational terms k4..k6 held at zero
(CALIB_THIN_PRISM_MODEL without CALIB_RATIONAL_MODEL): free, they are nearly degenerate with
k1..k3 on a lens of moderate field (condition number of the normalised intrinsic Jacobian
~1e10 with them, ~100 without) and the fit wandered along them, folding an image corner.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_intrinsics import N_VIEWS, NOISE_SEED, RIG, SIGMA, camera_poses, synthesize, truth_error

from dualcam_calib.calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.pipeline.metrics import _camera_metrics, camera_block
from dualcam_calib.report.calibration_plots import plot_distortion, plot_uncertainty
from dualcam_calib.runtime.calibfile import plain_data

N, WIDE = RIG.narrow, RIG.wide
#: this module's fixtures too slow for the fast tier (marked slow by conftest.py): six solves
SLOW_FIXTURES = frozenset({"fits"})

# (true camera, poses of which camera of the rig, the in-family model to compare with)
CASES: dict[str, tuple[CameraModel, str, str]] = {
    "decentred-fisheye": (
        CameraModel("fisheye-radtan-thinprism", WIDE.width, WIDE.height, WIDE.camera_matrix,
                    [*WIDE.distortion, 1.5e-4, -1e-4, 4e-4, -2e-4, 6e-4, 2e-4]),
        "wide", "opencv-fisheye"),
    "thinprism-narrow": (
        CameraModel("opencv-thinprism", N.width, N.height, N.camera_matrix,
                    [*N.distortion, 0.0, 0.0, 0.0, 4e-3, -2e-3, -3e-3, 1.5e-3]),
        "narrow", "opencv-radtan"),
    "tilted-narrow": (
        CameraModel("opencv-tilted", N.width, N.height, N.camera_matrix,
                    [*N.distortion, 0.0, 0.0, 0.0, 4e-3, -2e-3, -3e-3, 1.5e-3, 0.02, -0.015]),
        "narrow", "opencv-radtan"),
}


@pytest.fixture(scope="module")
def fits() -> dict[str, tuple[CameraModel, IntrinsicsResult, IntrinsicsResult]]:
    """Per case: the truth, its own model's calibration and the in-family one."""
    out = {}
    for name, (truth, poses, family) in CASES.items():
        det = synthesize(truth, camera_poses(poses, N_VIEWS), SIGMA, NOISE_SEED)
        assert len(det) == N_VIEWS
        own, fam = (calibrate_intrinsics(det, truth.image_size, IntrinsicsOptions(model=m))
                    for m in (truth.model, family))
        out[name] = truth, own, fam
    return out


@pytest.mark.parametrize("name", CASES)
def test_the_true_lens_is_recovered(fits: dict, name: str) -> None:
    truth, own, fam = fits[name]
    assert own.camera.model == truth.model  # the explicit model is obeyed
    assert own.rms_px == pytest.approx(SIGMA * np.sqrt(2), rel=0.1)  # the residual is the noise
    # no warning (at most one view set aside: its planar pose flips, as with any model)
    assert own.outlier_share < 0.03 and own.fit.view_used.sum() >= N_VIEWS - 1
    assert own.monotonic.ok and own.warnings == ()
    err, pred, fam_err = truth_error(own, truth), own.uncertainty.rms_px, truth_error(fam, truth)
    msg = f"{name}: error {err:.4f} px (predicted {pred:.4f}), {fam.camera.model} {fam_err:.4f} px"
    print(msg)
    assert err < 3 * pred, msg
    assert err < SIGMA, msg
    if CASES[name][1] == "wide":  # on a narrow lens radtan's decentring absorbs much of a prism
        assert fam_err > 3 * err, msg
    else:
        assert fam_err > err, msg


def test_camera_block_and_report_figures(fits: dict) -> None:
    _, res, _ = fits["decentred-fisheye"]
    block = camera_block(res)
    assert block["model"] == "fisheye-radtan-thinprism" and len(block["distortion"]) == 10
    assert CameraModel.from_dict(block) == res.camera
    data = json.loads(json.dumps(plain_data(_camera_metrics(res, 80.0)), allow_nan=False))
    assert set(res.std()) == {"fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4", "p1", "p2",
                              "s1", "s2", "s3", "s4"}
    disp = np.array(data["maps"]["distortion_px"], dtype=np.float64)
    assert np.all(np.isfinite(disp)) and disp.max() > 100  # a fisheye moves its corners far
    assert "fisheye-radtan-thinprism" in plot_distortion("wide", data).axes[0].get_title()
    assert plot_uncertainty("wide", data).axes
