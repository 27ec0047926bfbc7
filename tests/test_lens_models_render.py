"""The renderer draws the lens models outside the families (``simulate --narrow-distortion``,
``--wide-tangential``, ``--wide-thin-prism``) and its ground truth holds them.

The parameters of the rig are drawn as before and only then replaced, so a rig with other lenses
is its in-family twin's (same seed) but for them; the defaults render the images of before
(tests/test_simulate_scene.py).
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from test_simulate import _detect
from typer.testing import CliRunner

from dualcam_calib.cli import app
from dualcam_calib.errors import DualcamError
from dualcam_calib.sim.render import (
    DEFAULT_TARGET,
    SimOptions,
    load_ground_truth,
    make_rig,
    render_capture,
    true_board_points,
    truth_board_sag_mm,
)

SEED = 13
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"capture"})
LENSES = {"narrow_distortion": (-0.12, 0.09, 5e-4, -3e-4, 0.0, 0.0, 0.0, 0.0,
                                4e-3, -2e-3, -3e-3, 1.5e-3, 0.02, -0.015),
          "wide_tangential": (1.5e-4, -1e-4), "wide_thin_prism": (4e-4, -2e-4, 6e-4, 2e-4)}


@pytest.fixture(scope="module")
def capture() -> dict:
    return dict(render_capture(SimOptions(seed=SEED, n_boards=5, n_scenes=0, supersample=1, **LENSES)))


def test_ground_truth_holds_the_true_models(capture: dict) -> None:
    rig, truth = load_ground_truth(capture["ground_truth.yaml"])
    twin = make_rig(SEED)
    assert rig.narrow.model == "opencv-tilted"
    np.testing.assert_array_equal(rig.narrow.distortion, LENSES["narrow_distortion"])
    assert rig.wide.model == "fisheye-radtan-thinprism"
    np.testing.assert_array_equal(rig.wide.distortion[:4], twin.wide.distortion)
    np.testing.assert_array_equal(rig.wide.distortion[4:], [*LENSES["wide_tangential"],
                                                            *LENSES["wide_thin_prism"]])
    np.testing.assert_array_equal(rig.wide.camera_matrix, twin.wide.camera_matrix)
    np.testing.assert_array_equal(rig.R_wide_from_narrow, twin.R_wide_from_narrow)
    assert truth["options"]["narrow_distortion"] == list(LENSES["narrow_distortion"])
    # the narrow focal length keeps the field of view of the drawn lens (the 1.1 deg tilt
    # moves the image edges a little)
    assert rig.narrow.horizontal_fov_deg() == pytest.approx(twin.narrow.horizontal_fov_deg(), abs=0.5)


@pytest.mark.parametrize("camera", ["narrow", "wide"])
def test_detected_corners_follow_the_true_lens(capture: dict, camera: str) -> None:
    """Corners detected in the images sit where the true (new) model projects them, and not
    where the twin's lens would: the images really are drawn through the new model."""
    rig, truth = load_ground_truth(capture["ground_truth.yaml"])
    twin = make_rig(SEED)
    board = true_board_points(DEFAULT_TARGET, truth_board_sag_mm(truth))
    errors, twin_errors = [], []
    for stem, entry in truth["boards"].items():
        corners, ids = _detect(capture[f"boards/{camera}/{stem}.jpg"])
        if ids.size < 6:
            continue
        pose = entry[f"{camera}_from_board"]
        P = board[ids] @ np.array(pose["R"]).T + np.array(pose["t_m"])
        errors.append(np.linalg.norm(corners - rig.camera(camera).project(P), axis=1))
        twin_errors.append(np.linalg.norm(corners - twin.camera(camera).project(P), axis=1))
    err, twin_err = np.concatenate(errors), np.concatenate(twin_errors)
    assert len(errors) >= 3, camera
    assert np.median(err) < 0.1 and np.percentile(err, 99) < 0.6, (camera, np.median(err))
    assert np.median(twin_err) > 3 * np.median(err), (camera, np.median(twin_err))


def test_the_drawn_coefficients_give_the_drawn_rig() -> None:
    """Replacing the narrow lens by its own drawn coefficients changes nothing, bit for bit."""
    rig = make_rig(SEED)
    same = make_rig(SEED, narrow_distortion=tuple(rig.narrow.distortion))
    assert same.narrow == rig.narrow and same.wide == rig.wide
    four = make_rig(SEED, narrow_distortion=tuple(rig.narrow.distortion[:4]))
    assert four.narrow.model == "opencv-radtan" and four.narrow.distortion[4] == 0.0
    rational = make_rig(SEED, narrow_distortion=(*rig.narrow.distortion, 0.1, 0.0, 0.0))
    assert rational.narrow.model == "opencv-rational"
    strong = make_rig(SEED, narrow_distortion=(-0.3, 0.1, 0.0, 0.0, 0.0))  # the focal follows
    assert strong.narrow.fx != rig.narrow.fx
    assert strong.narrow.horizontal_fov_deg() == pytest.approx(rig.narrow.horizontal_fov_deg(), abs=0.05)


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"narrow_distortion": (0.1, 0.2, 0.0)}, "narrow_distortion must be 4, 5, 8, 12 or 14"),
     ({"narrow_distortion": (0.1, float("nan"), 0.0, 0.0, 0.0)}, "narrow_distortion must be"),
     ({"wide_tangential": (1e-4,)}, "wide_tangential must be 2 finite numbers"),
     ({"wide_thin_prism": (0.0, 0.0, 0.0, True)}, "wide_thin_prism must be 4 finite numbers")],
)
def test_bad_lens_options_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(DualcamError, match=message):
        SimOptions(**changes)


def test_lenses_that_cannot_be_drawn_are_refused() -> None:
    with pytest.raises(DualcamError, match="need the opencv-fisheye wide lens"):
        make_rig(SEED, wide_model="opencv-rational", wide_tangential=(1e-4, 0.0))
    with pytest.raises(DualcamError, match="the narrow lens given folds inside the image"):
        make_rig(SEED, narrow_distortion=(-0.9, 0.0, 0.0, 0.0, 0.0))


def test_cli_options(tmp_path) -> None:
    runner = CliRunner()
    out = tmp_path / "cap"
    args = ["simulate", str(out), "--seed", str(SEED), "--n-boards", "0", "--n-scenes", "0",
            "--supersample", "1", "--narrow-distortion=-0.1,0.05,0,0,0,0,0,0,1e-3,0,0,0",
            "--wide-tangential=1e-4,-1e-4", "--wide-thin-prism=0,0,2e-4,0"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    truth = yaml.safe_load((out / "ground_truth.yaml").read_text())
    assert truth["cameras"]["narrow"]["model"] == "opencv-thinprism"
    assert truth["cameras"]["wide"]["model"] == "fisheye-radtan-thinprism"
    assert truth["cameras"]["wide"]["distortion"][4:] == [1e-4, -1e-4, 0.0, 0.0, 2e-4, 0.0]
    bad = runner.invoke(app, ["simulate", str(tmp_path / "x"), "--narrow-distortion", "0.1,a"])
    assert bad.exit_code == 2 and "--narrow-distortion" in bad.output and "0.1,a" in bad.output
    assert not (tmp_path / "x").exists()
