"""Issue 26's round trip for the new lens models: calib.yaml, the numpy runtime, the exports, diff.

Rigs from the renderer's own ``make_rig`` with a narrow lens of 12 or 14 coefficients and a
decentred wide fisheye: calib.yaml holds them bit for bit; the runtime's exact chain equals an
independent one (OpenCV's undistortPoints for the narrow camera, pycolmap's
RAD_TAN_THIN_PRISM_FISHEYE for the wide one) to 1e-9 px, its lookup tables stay within their
measured bounds; every export a format cannot hold is the refit its warning and its comment
describe, to the stated deviation; diff sees nothing between a file and itself and the refit's
deviation between a file and its exported model.

Measured when written (max over a 20 px grid of the image): the tilted narrow lens written as
rational_polynomial deviates 4.07 px, as Kalibr's radtan 4.08 px; the decentred fisheye
(p1 1.5e-4, p2 -1e-4, prism) as equidistant 1.30 px; with terms 30x smaller every refit stays
below Kalibr's 0.05 px and camchain.yaml is written.
"""

from __future__ import annotations

import dataclasses
import re
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml
from test_intrinsics import N_VIEWS, NOISE_SEED, SIGMA, camera_poses, synthesize
from test_lens_models import colmap_camera
from typer.testing import CliRunner

from dualcam_calib.calib.region import region_r0
from dualcam_calib.cli import app
from dualcam_calib.export.formats import (
    CAMERA_INFO_FILES,
    KALIBR_FILE,
    KALIBR_REFIT_MAX_PX,
    OPENCV_FILE,
    REFIT_STEP_PX,
    export_files,
)
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.pipeline.compare import compare_calibrations
from dualcam_calib.pipeline.validate import validate_boards
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import CalibrationFile, read_calibration
from dualcam_calib.sim.render import make_rig

SEED = 7
TOL_PX = 1e-9
NARROW = tuple(float(v) for v in make_rig(SEED).narrow.distortion)  # the drawn radtan
CASES = {
    # the terms issue 26 renders: every format but calib.opencv.yaml's narrow block refits
    "tilted+decentred": {"narrow_distortion": (*NARROW, 0, 0, 0, 4e-3, -2e-3, -3e-3, 1.5e-3, 0.02, -0.015),
                         "wide_tangential": (1.5e-4, -1e-4), "wide_thin_prism": (4e-4, -2e-4, 6e-4, 2e-4)},
    # slight terms: Kalibr's refits stay within its bound
    "thinprism+slight": {"narrow_distortion": (*NARROW, 0, 0, 0, 5e-5, -2e-5, -4e-5, 1e-5),
                         "wide_tangential": (3e-6, -2e-6)},
}


@cache
def calibration(case: str) -> CalibrationFile:
    rig = make_rig(SEED, **CASES[case])
    H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
    region = region_r0(rig.narrow, rig.wide, H, step_px=8.0)
    return CalibrationFile("lens-rig", "2024-05-01T12:00:00Z", "dualcam-calib test", rig.narrow,
                           rig.wide, H, region, 0.37, rig.R_wide_from_narrow, rig.t_wide_from_narrow_m)


def written(tmp_path: Path, cal: CalibrationFile, name: str = "calib.yaml") -> Path:
    path = tmp_path / name
    path.write_text(cal.dumps(), encoding="utf-8")
    return path


def narrow_grid(cal: CalibrationFile, step_px: float = 40.0) -> np.ndarray:
    return cal.narrow.pixel_grid(step_px, margin_px=0.5)


def opencv_normalized(cam: CameraModel, px: np.ndarray) -> np.ndarray:
    """cv2.undistortPoints to convergence: normalized (x, y) of distorted pixels (N, 2)."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    return cv2.undistortPoints(px[:, None, :], cam.camera_matrix, cam.opencv_distortion(),
                               criteria=crit)[:, 0, :]


def colmap_project(cam: CameraModel, points: np.ndarray) -> np.ndarray:
    return np.asarray(colmap_camera(cam).img_from_cam(points)) - 0.5


def max_dev(a: np.ndarray, b: np.ndarray) -> float:
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    return float(np.max(np.linalg.norm(a - b, axis=1)))


def stated_px(warnings: list[str], prefix: str, name: str) -> float:
    """The deviation a refit warning states for the ``name`` camera of the file ``prefix``."""
    hits = [w for w in warnings if w.startswith(prefix) and f"the {name} camera" in w]
    assert len(hits) == 1, (prefix, name, warnings)
    return float(re.search(r"(?:within|deviates) ([0-9.]+) px", hits[0]).group(1))


# ------------------------------------------------------------------ calib.yaml
@pytest.mark.parametrize("case", CASES)
def test_calib_yaml_holds_the_models_bit_for_bit(tmp_path: Path, case: str) -> None:
    cal = calibration(case)
    assert cal.narrow.model in ("opencv-thinprism", "opencv-tilted")
    assert cal.wide.model == "fisheye-radtan-thinprism"
    path = written(tmp_path, cal)
    back = read_calibration(path)
    assert back.narrow == cal.narrow and back.wide == cal.wide  # array_equal: every bit
    assert back.dumps() == cal.dumps()
    data = yaml.safe_load(path.read_text())  # any YAML parser reads the same blocks
    for name in ("narrow", "wide"):
        assert CameraModel.from_dict(data["cameras"][name]) == getattr(cal, name)


# ------------------------------------------------------------------ the numpy runtime
@pytest.mark.parametrize("case", CASES)
def test_runtime_equals_opencv_and_pycolmap(tmp_path: Path, case: str) -> None:
    cal = calibration(case)
    path = written(tmp_path, cal)
    exact = RigCalibration.load(path, lookup_table=False)
    px = narrow_grid(cal)
    xy = opencv_normalized(cal.narrow, px)
    # through H (ideal px), then the wide lens by pycolmap
    ideal_n = cal.narrow.ideal_from_normalized(xy)
    ideal_w = cv2.perspectiveTransform(ideal_n[:, None, :], cal.H_wide_from_narrow)[:, 0, :]
    rays_w = np.column_stack([cal.wide.normalized_from_ideal(ideal_w), np.ones(len(px))])
    assert max_dev(exact.map_points(px), colmap_project(cal.wide, rays_w)) <= TOL_PX
    # at a depth: the point Z (x, y, 1) through the extrinsics
    for z in (20.0, 64.0, 200.0):
        X = np.column_stack([xy, np.ones(len(px))]) * z
        ref = colmap_project(cal.wide, X @ cal.R_wide_from_narrow.T + cal.t_wide_from_narrow_m)
        assert max_dev(exact.map_points(px, depth_m=z), ref) <= TOL_PX
    # the lookup tables stay within the errors they measured
    fast = RigCalibration.load(path)
    pts = np.random.default_rng(3).uniform([-0.5, -0.5], [1919.5, 1079.5], (20000, 2))
    assert 0 < fast.lut.max_error_px <= 0.005
    assert max_dev(fast.map_points(pts), exact.map_points(pts)) <= fast.lut.max_error_px
    z = 1.0 / np.random.default_rng(4).uniform(1 / 200.0, 1 / 20.0, len(pts))
    lut = fast.depth_lut()
    assert 0 < lut.max_error_px < 0.01
    assert max_dev(fast.map_points(pts, depth_m=z), exact.map_points(pts, depth_m=z)) <= lut.max_error_px


# ------------------------------------------------------------------ exports
def _opencv_node(text: str, tmp_path: Path, key: str) -> cv2.FileNode:
    path = tmp_path / OPENCV_FILE
    path.write_text(text, encoding="utf-8")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    node = fs.getNode(key)
    return node.string() if node.isString() else node.mat()


def _grid_rays(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    g = cam.pixel_grid(REFIT_STEP_PX, margin_px=0.5)
    return g, cam.unproject(g)


def _opencv_pixels(K: np.ndarray, D: np.ndarray, rays: np.ndarray, fisheye: bool) -> np.ndarray:
    """The written model's projection by OpenCV itself (cv::fisheye or cv::projectPoints)."""
    z = np.zeros(3)
    if fisheye:
        out, _ = cv2.fisheye.projectPoints(rays[:, None, :], z, z, K, D.ravel())
    else:
        out, _ = cv2.projectPoints(rays, z, z, K, D.reshape(1, -1))
    return out[:, 0, :]


@pytest.mark.parametrize("case", CASES)
def test_exports_hold_the_closest_model_with_its_deviation(tmp_path: Path, case: str) -> None:
    cal = calibration(case)
    files, warnings = export_files(cal)
    narrow, wide = cal.narrow, cal.wide
    g_n, rays_n = _grid_rays(narrow)
    g_w, rays_w = _grid_rays(wide)

    # calib.opencv.yaml: the 12/14 coefficients as they are (and the flags in a comment), the
    # decentred fisheye as its closest cv::fisheye
    text = files[OPENCV_FILE]
    assert _opencv_node(text, tmp_path, "narrow_model") == narrow.model
    D = _opencv_node(text, tmp_path, "narrow_distortion")
    assert D.shape == (1, narrow.distortion.size) and np.array_equal(D[0], narrow.distortion)
    assert max_dev(_opencv_pixels(narrow.camera_matrix, D, rays_n, False), g_n) <= TOL_PX
    assert "CALIB_THIN_PRISM_MODEL" in text
    assert _opencv_node(text, tmp_path, "wide_model") == "opencv-fisheye"
    K, D = _opencv_node(text, tmp_path, "wide_camera_matrix"), _opencv_node(text, tmp_path, "wide_distortion")
    dev = max_dev(_opencv_pixels(K, D, rays_w, True), g_w)
    assert dev == pytest.approx(stated_px(warnings, OPENCV_FILE, "wide"), abs=1e-4)
    assert f"{stated_px(warnings, OPENCV_FILE, 'wide'):.4f} px" in text  # the file's comment

    # ROS camera_info: rational_polynomial for the narrow lens, equidistant for the wide one
    for name, cam, ros, g, rays in (("narrow", narrow, "rational_polynomial", g_n, rays_n),
                                    ("wide", wide, "equidistant", g_w, rays_w)):
        text = files[CAMERA_INFO_FILES[name]]
        info = yaml.safe_load(text)
        assert info["distortion_model"] == ros
        K = np.array(info["camera_matrix"]["data"]).reshape(3, 3)
        D = np.array(info["distortion_coefficients"]["data"])
        assert D.size == (8 if name == "narrow" else 4)
        dev = max_dev(_opencv_pixels(K, D, rays, ros == "equidistant"), g)
        stated = stated_px(warnings, CAMERA_INFO_FILES[name], name)
        assert dev == pytest.approx(stated, abs=1e-4)
        assert text.startswith("# ") and f"{stated:.4f} px" in text.splitlines()[0]
        assert cam.model in text.splitlines()[0]

    # Kalibr: refitted to its radtan / equidistant, written only within KALIBR_REFIT_MAX_PX
    devs = [stated_px(warnings, KALIBR_FILE, n) for n in ("narrow", "wide")]
    if max(devs) > KALIBR_REFIT_MAX_PX:
        assert case == "tilted+decentred" and KALIBR_FILE not in files
        assert all("not written" in w for w in warnings if w.startswith(KALIBR_FILE))
        return
    assert case == "thinprism+slight"
    chain = yaml.safe_load(files[KALIBR_FILE])
    for key, cam, g, rays, stated in (("cam0", narrow, g_n, rays_n, devs[0]),
                                      ("cam1", wide, g_w, rays_w, devs[1])):
        block = chain[key]
        fu, fv, pu, pv = block["intrinsics"]
        K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1.0]])
        fisheye = block["distortion_model"] == "equidistant"
        assert fisheye == cam.is_fisheye
        D = np.array(block["distortion_coeffs"] if fisheye else [*block["distortion_coeffs"], 0.0])
        assert max_dev(_opencv_pixels(K, D, rays, fisheye), g) == pytest.approx(stated, abs=1e-4)
    assert files[KALIBR_FILE].startswith("# the narrow camera (opencv-thinprism)")


# ------------------------------------------------------------------ diff
@pytest.mark.parametrize("case", CASES)
def test_diff_of_a_file_with_itself_and_with_its_export(tmp_path: Path, case: str) -> None:
    cal = calibration(case)
    same = compare_calibrations(cal, cal, step_px=80.0)
    assert same.mapping.max_px == 0.0
    assert all(c.grid.max_px == 0.0 for c in same.cameras.values())
    # B: the wide camera as calib.opencv.yaml holds it (the cv::fisheye refit)
    files, warnings = export_files(cal)
    fs_path = tmp_path / OPENCV_FILE
    fs_path.write_text(files[OPENCV_FILE], encoding="utf-8")
    fs = cv2.FileStorage(str(fs_path), cv2.FILE_STORAGE_READ)
    refit = CameraModel("opencv-fisheye", cal.wide.width, cal.wide.height,
                        fs.getNode("wide_camera_matrix").mat(), fs.getNode("wide_distortion").mat())
    b = dataclasses.replace(cal, wide=refit)
    a_path, b_path = written(tmp_path, cal, "a.yaml"), written(tmp_path, b, "b.yaml")
    result = runner.invoke(app, ["diff", str(a_path), str(b_path), "--out", str(tmp_path / "diff")])
    assert result.exit_code == 0, result.output
    d = compare_calibrations(a_path, b_path, step_px=REFIT_STEP_PX)  # the refit's own grid
    w = d.cameras["wide"]
    assert (w.model_a, w.model_b) == ("fisheye-radtan-thinprism", "opencv-fisheye")
    # the refit's own deviation over the image; diff's, after its best rotation, can only be
    # smaller in RMS (no rotation is one of the rotations it tries), here by 1-2%
    g, rays = _grid_rays(cal.wide)
    dev = np.linalg.norm(refit.project(rays) - g, axis=1)
    rms = float(np.sqrt(np.mean(dev**2)))
    print(f"{case}: diff rms {w.grid.rms_px:.4f} max {w.grid.max_px:.4f} px; refit rms "
          f"{rms:.4f} max {dev.max():.4f} px")
    assert 0.9 * rms < w.grid.rms_px <= rms + 1e-9
    assert w.grid.max_px <= 1.1 * stated_px(warnings, OPENCV_FILE, "wide")
    assert d.cameras["narrow"].grid.max_px == 0.0
    assert (tmp_path / "diff" / "diff.json").exists()


runner = CliRunner()


# ------------------------------------------------------------------ validate
def test_validate_boards_with_the_new_models() -> None:
    """Held-out boards solved with a new model fixed reproject to the corner noise."""
    cal = calibration("tilted+decentred")
    for name, cam in (("narrow", cal.narrow), ("wide", cal.wide)):
        det = synthesize(cam, camera_poses(name, N_VIEWS), SIGMA, NOISE_SEED + 1, n_views=8)
        res = validate_boards(name, cam, det)
        assert len(res.views) == 8 and not res.skipped
        assert res.rms_px == pytest.approx(SIGMA * np.sqrt(2), rel=0.15), (name, res.rms_px)


def test_pycolmap_reference_is_the_wide_lens() -> None:
    """The reference chain's wide model is pycolmap's own, not ours: a sanity check of the
    parameter mapping (COLMAP's p0 is our p2) on one point off the axes."""
    wide = calibration("tilted+decentred").wide
    cam = colmap_camera(wide)
    assert cam.model == pycolmap.CameraModelId.RAD_TAN_THIN_PRISM_FISHEYE
    swapped = CameraModel(wide.model, wide.width, wide.height, wide.camera_matrix,
                          wide.distortion[[0, 1, 2, 3, 5, 4, 6, 7, 8, 9]])
    pt = np.array([[0.6, -0.4, 1.0]])
    assert max_dev(wide.project(pt), colmap_project(wide, pt)) <= TOL_PX
    assert max_dev(swapped.project(pt), colmap_project(wide, pt)) > 1e-3
