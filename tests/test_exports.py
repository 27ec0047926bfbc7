"""Exports: OpenCV FileStorage, ROS camera_info and Kalibr camchain (fast)."""

from __future__ import annotations

import dataclasses
from functools import cache
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from dualcam_calib.calib.region import region_r0
from dualcam_calib.export.formats import (
    CAMERA_INFO_FILES,
    KALIBR_FILE,
    KALIBR_REFIT_MAX_PX,
    OPENCV_FILE,
    Exports,
    export_files,
)
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.sim.render import make_rig

SEED = 7


@cache
def _calibration(wide_model: str, extrinsics: bool) -> CalibrationFile:
    rig = make_rig(SEED, wide_model=wide_model)
    H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
    region = region_r0(rig.narrow, rig.wide, H, step_px=8.0)
    R = rig.R_wide_from_narrow if extrinsics else None
    t = rig.t_wide_from_narrow_m if extrinsics else None
    return CalibrationFile("test-rig", "2024-05-01T12:00:00Z", "dualcam-calib test", rig.narrow, rig.wide,
                           H, region, 0.37, R, t)


def calibration(wide_model: str = "opencv-fisheye", extrinsics: bool = True, **changes: object
                ) -> CalibrationFile:
    cal = _calibration(wide_model, extrinsics)
    return dataclasses.replace(cal, **changes) if changes else cal


def with_params(cam: CameraModel, K: np.ndarray | None = None, D: np.ndarray | None = None) -> CameraModel:
    return CameraModel(cam.model, cam.width, cam.height,
                       cam.camera_matrix if K is None else K, cam.distortion if D is None else D)


def narrow_without_k3(cal: CalibrationFile, k3: float = 0.0) -> CameraModel:
    D = cal.narrow.distortion.copy()
    D[4] = k3
    return with_params(cal.narrow, D=D)


def assert_matrix(node: cv2.FileNode, expected: np.ndarray, shape: tuple[int, int]) -> None:
    assert node.isMap(), "not an !!opencv-matrix node"
    got = node.mat()
    assert got is not None and got.dtype == np.float64
    assert got.shape == shape
    want = np.asarray(expected, dtype=np.float64).reshape(shape)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
    assert np.array_equal(got, want)  # %.17g: bit for bit in fact


# ------------------------------------------------------------------ OpenCV FileStorage
@pytest.mark.parametrize("wide_model", ["opencv-fisheye", "opencv-rational"])
@pytest.mark.parametrize("extrinsics", [True, False])
def test_opencv_filestorage_round_trip(tmp_path: Path, wide_model: str, extrinsics: bool) -> None:
    cal = calibration(wide_model, extrinsics)
    files, _ = export_files(cal)
    text = files[OPENCV_FILE]
    assert text.startswith("%YAML") and "!!opencv-matrix" in text
    path = tmp_path / OPENCV_FILE
    path.write_text(text, encoding="utf-8")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.isOpened()
        expected_keys = [f"{n}_{k}" for n in ("narrow", "wide") for k in
                         ("model", "image_width", "image_height", "camera_matrix", "distortion")]
        expected_keys += ["H_wide_from_narrow", "R0_polygon_px", "R0_bbox_px", "fusion_zeta"]
        if extrinsics:
            expected_keys += ["R_wide_from_narrow", "t_wide_from_narrow_m"]
        assert list(fs.root().keys()) == expected_keys
        for name, cam in (("narrow", cal.narrow), ("wide", cal.wide)):
            model = fs.getNode(f"{name}_model")
            assert model.isString() and model.string() == cam.model
            for key, value in (("image_width", cam.width), ("image_height", cam.height)):
                node = fs.getNode(f"{name}_{key}")
                assert node.isInt() and int(node.real()) == value
            assert_matrix(fs.getNode(f"{name}_camera_matrix"), cam.camera_matrix, (3, 3))
            n = cam.distortion.shape[0]
            assert_matrix(fs.getNode(f"{name}_distortion"), cam.distortion, (1, n))
        assert_matrix(fs.getNode("H_wide_from_narrow"), cal.H_wide_from_narrow, (3, 3))
        k = cal.region.polygon_px.shape[0]
        assert_matrix(fs.getNode("R0_polygon_px"), cal.region.polygon_px, (k, 2))
        assert_matrix(fs.getNode("R0_bbox_px"), cal.region.bbox_px, (1, 4))
        zeta = fs.getNode("fusion_zeta")
        assert zeta.isReal() and zeta.real() == cal.zeta
        if extrinsics:
            assert_matrix(fs.getNode("R_wide_from_narrow"), cal.R_wide_from_narrow, (3, 3))
            assert_matrix(fs.getNode("t_wide_from_narrow_m"), cal.t_wide_from_narrow_m, (3, 1))
        else:
            assert fs.getNode("R_wide_from_narrow").empty()
            assert fs.getNode("t_wide_from_narrow_m").empty()
    finally:
        fs.release()


def test_opencv_doubles_awkward_values_round_trip(tmp_path: Path) -> None:
    cal = calibration()
    H = np.array([[1 / 3, 2e-300, -0.1], [np.pi, 1e20, 5e-324], [-1e-17, 7.0 / 9.0, 1.0]])
    files, _ = export_files(dataclasses.replace(cal, H_wide_from_narrow=H, zeta=0.1 + 0.2))
    path = tmp_path / OPENCV_FILE
    path.write_text(files[OPENCV_FILE], encoding="utf-8")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert np.array_equal(fs.getNode("H_wide_from_narrow").mat(), H)
        assert fs.getNode("fusion_zeta").real() == 0.1 + 0.2
    finally:
        fs.release()


# ------------------------------------------------------------------ ROS camera_info
def _random_points(rng: np.random.Generator, n: int, max_theta_deg: float) -> np.ndarray:
    theta = np.radians(rng.uniform(0.0, max_theta_deg, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
    return rays * rng.uniform(0.5, 50.0, (n, 1))


@pytest.mark.parametrize("wide_model", ["opencv-fisheye", "opencv-rational"])
def test_camera_info_values_and_projection(wide_model: str) -> None:
    cal = calibration(wide_model)
    files, warnings = export_files(cal)
    assert not any("camera_info" in w for w in warnings)
    expected_model = {"opencv-radtan": "plumb_bob", "opencv-rational": "rational_polynomial",
                      "opencv-fisheye": "equidistant"}
    rng = np.random.default_rng(3)
    for name, cam in (("narrow", cal.narrow), ("wide", cal.wide)):
        info = yaml.safe_load(files[CAMERA_INFO_FILES[name]])
        assert list(info) == ["image_width", "image_height", "camera_name", "camera_matrix",
                              "distortion_model", "distortion_coefficients", "rectification_matrix",
                              "projection_matrix"]
        assert info["image_width"] == cam.width and info["image_height"] == cam.height
        assert info["camera_name"] == name
        assert info["distortion_model"] == expected_model[cam.model]
        assert {k: info["camera_matrix"][k] for k in ("rows", "cols")} == {"rows": 3, "cols": 3}
        K = np.array(info["camera_matrix"]["data"]).reshape(3, 3)
        assert np.array_equal(K, cam.camera_matrix)
        dc = info["distortion_coefficients"]
        n = cam.distortion.shape[0]
        assert (dc["rows"], dc["cols"], len(dc["data"])) == (1, n, n)
        D = np.array(dc["data"])
        assert np.array_equal(D, cam.distortion)
        rect = info["rectification_matrix"]
        assert (rect["rows"], rect["cols"]) == (3, 3)
        assert np.array_equal(np.array(rect["data"]).reshape(3, 3), np.eye(3))
        proj = info["projection_matrix"]
        assert (proj["rows"], proj["cols"]) == (3, 4)
        P = np.array(proj["data"]).reshape(3, 4)
        assert np.array_equal(P[:, :3], cam.camera_matrix) and np.array_equal(P[:, 3], np.zeros(3))

        # the file's model projects as our camera model does
        if info["distortion_model"] == "equidistant":
            X = _random_points(rng, 500, 85.0)
            alpha = K[0, 1] / K[0, 0]  # cv2.fisheye takes skew as alpha, not from K
            px, _ = cv2.fisheye.projectPoints(X[:, None, :], np.zeros(3), np.zeros(3), K, D, alpha=alpha)
        else:
            X = _random_points(rng, 500, 40.0 if name == "narrow" else 70.0)
            px, _ = cv2.projectPoints(X[:, None, :], np.zeros(3), np.zeros(3), K, D[None, :])
        ours = cam.project(X)
        assert np.all(np.isfinite(ours))
        np.testing.assert_allclose(px.reshape(-1, 2), ours, rtol=0, atol=1e-9)


def test_camera_info_skewed_fisheye_warns() -> None:
    cal = calibration()
    K = cal.wide.camera_matrix.copy()
    K[0, 1] = 0.8
    files, warnings = export_files(dataclasses.replace(cal, wide=with_params(cal.wide, K=K)))
    info = yaml.safe_load(files[CAMERA_INFO_FILES["wide"]])
    assert info["camera_matrix"]["data"][1] == 0.8  # written anyway
    assert any(w.startswith(CAMERA_INFO_FILES["wide"]) and "skew" in w for w in warnings)
    assert KALIBR_FILE not in files  # Kalibr's pinhole has no skew either


# ------------------------------------------------------------------ Kalibr camchain
def test_camchain_extrinsics_and_intrinsics() -> None:
    base = calibration()
    cal = dataclasses.replace(base, narrow=narrow_without_k3(base))
    files, warnings = export_files(cal)
    assert warnings == []
    chain = yaml.safe_load(files[KALIBR_FILE])
    assert list(chain) == ["cam0", "cam1"]
    for key, cam, model, overlaps in (("cam0", cal.narrow, "radtan", [1]),
                                      ("cam1", cal.wide, "equidistant", [0])):
        block = chain[key]
        K = cam.camera_matrix
        assert block["camera_model"] == "pinhole"
        assert block["intrinsics"] == [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        assert block["distortion_model"] == model
        assert block["distortion_coeffs"] == list(cam.distortion[:4])
        assert block["resolution"] == [cam.width, cam.height]
        assert block["cam_overlaps"] == overlaps
        assert block["rostopic"].startswith("/")
    assert "T_cn_cnm1" not in chain["cam0"]
    T = np.array(chain["cam1"]["T_cn_cnm1"])
    assert T.shape == (4, 4) and np.array_equal(T[3], [0, 0, 0, 1])
    X = np.random.default_rng(5).uniform(-5, 5, (50, 3)) + np.array([0.0, 0.0, 10.0])
    Xh = np.concatenate([X, np.ones((50, 1))], axis=1)
    expected = X @ cal.R_wide_from_narrow.T + cal.t_wide_from_narrow_m
    np.testing.assert_allclose((Xh @ T.T)[:, :3], expected, rtol=0, atol=1e-12)


def test_camchain_tiny_k3_is_dropped() -> None:
    base = calibration()
    cal = dataclasses.replace(base, narrow=narrow_without_k3(base, 1e-13))
    files, warnings = export_files(cal)
    assert warnings == []
    chain = yaml.safe_load(files[KALIBR_FILE])
    assert chain["cam0"]["distortion_coeffs"] == list(cal.narrow.distortion[:4])


def test_camchain_radtan_k3_is_refitted_without_it() -> None:
    cal = calibration()  # make_rig draws a non-zero k3
    assert abs(cal.narrow.distortion[4]) > 1e-6
    files, warnings = export_files(cal)
    assert KALIBR_FILE in files
    assert len(warnings) == 1 and "refitted without k3" in warnings[0]
    chain = yaml.safe_load(files[KALIBR_FILE])
    fu, fv, pu, pv = chain["cam0"]["intrinsics"]
    k1, k2, p1, p2 = chain["cam0"]["distortion_coeffs"]
    refit = CameraModel("opencv-radtan", cal.narrow.width, cal.narrow.height,
                        [[fu, 0, pu], [0, fv, pv], [0, 0, 1]], [k1, k2, p1, p2, 0.0])
    # the written model projects like the calibrated one to within the stated bound
    grid = cal.narrow.pixel_grid(7.0, margin_px=0.5)
    dev = np.linalg.norm(refit.project(cal.narrow.unproject(grid)) - grid, axis=1)
    assert dev.max() <= KALIBR_REFIT_MAX_PX
    stated = float(warnings[0].split("within ")[1].split(" px")[0])
    assert dev.max() == pytest.approx(stated, abs=0.005)


def test_camchain_radtan_k3_that_cannot_be_refitted_is_skipped() -> None:
    base = calibration()
    D = base.narrow.distortion.copy()
    D[4] = 2.0  # a k3 no 4-coefficient model can imitate over the image
    strong = CameraModel("opencv-radtan", base.narrow.width, base.narrow.height,
                         base.narrow.camera_matrix, D)
    cal = dataclasses.replace(base, narrow=strong)
    files, warnings = export_files(cal)
    assert KALIBR_FILE not in files
    assert len(warnings) == 1 and KALIBR_FILE in warnings[0] and "k3" in warnings[0]


def test_camchain_rational_warns_and_skips() -> None:
    base = calibration("opencv-rational")
    cal = dataclasses.replace(base, narrow=narrow_without_k3(base))
    files, warnings = export_files(cal)
    assert KALIBR_FILE not in files
    assert len(warnings) == 1 and "rational" in warnings[0] and "wide" in warnings[0]


def test_camchain_needs_extrinsics() -> None:
    base = calibration(extrinsics=False)
    cal = dataclasses.replace(base, narrow=narrow_without_k3(base))
    result = export_files(cal)
    assert isinstance(result, Exports)
    assert KALIBR_FILE not in result.files
    assert len(result.warnings) == 1 and "extrinsics" in result.warnings[0]
