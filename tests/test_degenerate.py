"""Degenerate geometry is refused, not fitted, with a message that says what to capture instead.

Board cases are synthetic detections (the true corners of a ``make_rig`` camera, noise 0.1 px;
the helpers of ``test_intrinsics``): every view head-on, every corner in the central 20% x 20%
of the image. Then one rendered head-on capture and one too small capture through
``intrinsics``, and matches on a line through ``match-plane``. The rules' margins on the good
captures are checked too: they must not be close calls.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_intrinsics import NOISE_SEED, POSE_SEED, RIG, SIGMA, camera_poses, synthesize
from typer.testing import CliRunner

from dualcam_calib.calib.bundle import Observations
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics, check_coverage, check_tilt
from dualcam_calib.cli import app
from dualcam_calib.errors import CalibrationError
from dualcam_calib.sim.render import DEFAULT_TARGET, SimOptions, board_poses, write_capture

MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}
DEFAULTS = IntrinsicsOptions()
runner = CliRunner()
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"head_on_capture"})


def head_on_poses(name: str, n: int, max_tilt_deg: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boards parallel to the image plane of camera ``name``, tilted at most ``max_tilt_deg``."""
    rng = np.random.default_rng(POSE_SEED)
    out = []
    for aim, pose in board_poses(RIG, DEFAULT_TARGET, 4 * n, rng, max_tilt_deg, facing="axis"):
        if aim == name:  # aimed at the other camera, a board is tilted by the rig's rotation
            out.append(RIG.wide_from_narrow(pose) if name == "wide" else pose)
    return out


def _one_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in output, output
    return lines[0]


# ------------------------------------------------------------------ head-on views
@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_head_on_views_are_refused(name: str) -> None:
    truth = RIG.camera(name)
    dets = synthesize(truth, head_on_poses(name, 40, max_tilt_deg=2.0), SIGMA, NOISE_SEED, n_views=15)
    assert len(dets) == 15
    with pytest.raises(CalibrationError, match=r"all \d+ board views are head-on \(largest tilt "
                       r"[0-2]\.\d deg, below 5 deg\).*capture views with the board tilted") as info:
        calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=MODELS[name]))
    assert "\n" not in str(info.value)


def test_head_on_refusal_does_not_depend_on_the_model() -> None:
    truth = RIG.narrow
    dets = synthesize(truth, head_on_poses("narrow", 40, max_tilt_deg=2.0), SIGMA, NOISE_SEED,
                      n_views=15)
    with pytest.raises(CalibrationError, match="head-on"):
        calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model="auto"))


def test_one_tilted_view_among_head_on_ones_is_enough_to_pass_the_rule() -> None:
    truth = RIG.narrow
    poses = head_on_poses("narrow", 40, max_tilt_deg=2.0)
    dets = synthesize(truth, poses, SIGMA, NOISE_SEED, n_views=12)
    dets += synthesize(truth, camera_poses("narrow", 4), SIGMA, NOISE_SEED + 1, n_views=1)
    res = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model="opencv-radtan"))
    assert check_tilt(res.fit, 0.0) >= DEFAULTS.min_tilt_deg


# ------------------------------------------------------------------ corners in the centre only
@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_corners_in_the_image_centre_only_are_refused(name: str) -> None:
    truth = RIG.camera(name)
    W, H = truth.image_size
    centre = (0.4 * W, 0.4 * H, 0.6 * W, 0.6 * H)  # the central 20% of each side: 4% of the area
    dets = synthesize(truth, camera_poses(name, 25), SIGMA, NOISE_SEED, region=centre)
    assert len(dets) >= 10
    with pytest.raises(CalibrationError, match=r"the board corners cover only [0-4]\.\d% of the "
                       r"image \(below 8%\).*near every edge and corner of the image"):
        calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=MODELS[name]))


# ------------------------------------------------------------------ margins of the good captures
def _margins(dets: list, size: tuple[int, int], model: str) -> tuple[float, float]:
    res = calibrate_intrinsics(dets, size, IntrinsicsOptions(model=model))
    obs = Observations.from_views([d.object_points for d in dets if d.found],
                                  [d.image_points for d in dets if d.found])
    return check_coverage(obs, size, 0.0), check_tilt(res.fit, 0.0)


@pytest.mark.parametrize("name", ["narrow", "wide"])
def test_rendered_style_captures_pass_with_margin(name: str) -> None:
    truth = RIG.camera(name)
    dets = synthesize(truth, camera_poses(name, 25), SIGMA, NOISE_SEED)
    share, tilt = _margins(dets, truth.image_size, MODELS[name])
    print(f"{name}: coverage {share:.1%}, largest tilt {tilt:.1f} deg")
    assert share >= 5 * DEFAULTS.min_coverage and tilt >= 5 * DEFAULTS.min_tilt_deg


def test_the_closest_real_capture_passes_with_margin() -> None:
    """OpenCV's ChArUco tutorial (4 nearly parallel views, a quarter of the image) is the closest
    of the real sets (tests/test_real_data.py) to both rules; it must still pass clearly."""
    from test_real_data import CHARUCO, CHARUCO_SIZE, CHARUCO_SPEC

    from dualcam_calib.calib.detect import detect_images

    dets = detect_images([CHARUCO / "images" / f"img_{i:02d}.jpg" for i in range(4)], CHARUCO_SPEC)
    share, tilt = _margins(dets, CHARUCO_SIZE, "opencv-radtan")
    print(f"charuco tutorial: coverage {share:.1%}, largest tilt {tilt:.1f} deg")
    assert share >= 2.5 * DEFAULTS.min_coverage and tilt >= 4 * DEFAULTS.min_tilt_deg


# ------------------------------------------------------------------ through the CLI
@pytest.fixture(scope="module")
def head_on_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered capture whose boards are all parallel to the image plane (6 instants)."""
    out = tmp_path_factory.mktemp("degenerate") / "head_on"
    write_capture(out, SimOptions(seed=31, n_boards=6, n_scenes=0, supersample=1, max_tilt_deg=0,
                                  board_facing="axis"))
    return out


def _intrinsics(capture: Path, out: Path, cache: Path) -> str:
    result = runner.invoke(app, ["intrinsics", str(capture), "--camera", "narrow", "--no-joint",
                                 "--model", "opencv-radtan", "--out", str(out), "--cache", str(cache)])
    assert result.exit_code == 2, (result.output, result.exception)
    assert not out.exists() and not out.with_suffix(".json").exists()
    return _one_line(result.output)


def test_cli_refuses_a_head_on_capture(head_on_capture: Path, tmp_path: Path) -> None:
    line = _intrinsics(head_on_capture, tmp_path / "narrow.yaml", tmp_path / "cache")
    assert line.startswith(f"error: {head_on_capture / 'boards' / 'narrow'}: all "), line
    assert "head-on" in line and "tilted 20-45 deg" in line


def test_cli_refuses_too_few_views(head_on_capture: Path, tmp_path: Path) -> None:
    small = tmp_path / "small"
    shutil.copytree(head_on_capture, small, ignore=shutil.ignore_patterns("000[3-9].*"))
    assert len(list((small / "boards" / "narrow").iterdir())) == 3
    line = _intrinsics(small, tmp_path / "narrow.yaml", tmp_path / "cache")
    assert f"{small / 'boards' / 'narrow'}: only 2 of 3 images usable (need 4)" in line
    assert "capture more views covering the whole image, tilted" in line


def test_cli_match_plane_refuses_matches_on_a_line(tmp_path: Path) -> None:
    # texture only in a 22 px strip: every match lies on one line, H is not determined
    rng = np.random.default_rng(8)
    strip = cv2.GaussianBlur((rng.uniform(0, 1, (22, 1000)) * 255).astype(np.uint8), (0, 0), 1.5)
    a = np.full((600, 1200), 128, np.uint8)
    a[290:312, 100:1100] = cv2.normalize(strip, None, 0, 255, cv2.NORM_MINMAX)
    b = cv2.warpAffine(a, np.float32([[1, 0, 6], [0, 1, 3]]), (1200, 600), borderValue=128)
    pa, pb, out = tmp_path / "strip_a.png", tmp_path / "strip_b.png", tmp_path / "H_ab.yaml"
    assert cv2.imwrite(str(pa), a) and cv2.imwrite(str(pb), b)
    result = runner.invoke(app, ["match-plane", str(pa), str(pb), "--out", str(out)])
    assert result.exit_code == 2, result.output
    line = _one_line(result.output)
    assert "strip_a.png / strip_b.png: the matches lie on a line" in line
    assert "capture a scene with texture over the whole image" in line
    assert not out.exists()
