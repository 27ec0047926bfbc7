"""Depth-aware mapping: the homography written for a depth range, and mapping at a depth.

Truth from geometry, from two sources: rigs of the project's renderer (``make_rig``, and the
``small_calibrated`` capture), and a small capture of the independent renderer in
``shared/tools/rigsim`` (rendered and calibrated here; skipped where it is not present), whose
true wide pixels come from OpenCV's own projection of the 3-D points. Camera math at a depth is
cross-checked against ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from conftest import Calibrated, calibrate_capture

from dualcam_calib.calib.depth import (
    best_depth_homography,
    choose_homography,
    depth_samples,
    frame_grid,
    worst_error_over_depths,
)
from dualcam_calib.calib.region import region_r0
from dualcam_calib.errors import InputError, SchemaError
from dualcam_calib.geometry.boxes import box_outline
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import CalibrationFile, read_calibration
from dualcam_calib.runtime.mapping import map_at_depth, map_boxes
from dualcam_calib.sim.render import RigTruth, load_ground_truth, make_rig

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "tests" / "corpus"
RIGSIM = ROOT.parent / "shared" / "tools" / "rigsim"
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"rigsim_calibrated"})
RANGE = (20.0, 200.0)


# ------------------------------------------------------------------ truth in OpenCV's terms
def _opencv_project(cam: CameraModel, X: np.ndarray) -> np.ndarray:
    """Distorted pixels of camera-frame points by OpenCV's own projection."""
    zero = np.zeros(3)
    if cam.is_fisheye:
        out, _ = cv2.fisheye.projectPoints(X[:, None, :], zero, zero, cam.camera_matrix,
                                           cam.opencv_distortion())
    else:
        out, _ = cv2.projectPoints(X, zero, zero, cam.camera_matrix, cam.opencv_distortion())
    return out.reshape(-1, 2)


def _opencv_rays(cam: CameraModel, px: np.ndarray) -> np.ndarray:
    """Rays (N, 3) with z = 1 of distorted pixels, by OpenCV's undistortion."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    if cam.is_fisheye:
        n = cv2.fisheye.undistortPoints(px[:, None, :], cam.camera_matrix, cam.opencv_distortion(),
                                        criteria=crit)
    else:
        n = cv2.undistortPoints(px[:, None, :], cam.camera_matrix, cam.opencv_distortion(), criteria=crit)
    n = n.reshape(-1, 2)
    return np.concatenate([n, np.ones((n.shape[0], 1))], axis=1)


@dataclasses.dataclass(frozen=True)
class Truth:
    narrow: CameraModel
    wide: CameraModel
    R: np.ndarray
    t: np.ndarray

    def wide_px(self, narrow_px: np.ndarray, depth_m: Any) -> np.ndarray:
        """The true wide pixels of the points at depth ``depth_m`` on the narrow pixels' rays."""
        X = _opencv_rays(self.narrow, narrow_px) * np.broadcast_to(depth_m, narrow_px.shape[:1])[:, None]
        return _opencv_project(self.wide, X @ self.R.T + self.t)


def _truth(rig: RigTruth) -> Truth:
    return Truth(rig.narrow, rig.wide, rig.R_wide_from_narrow, rig.t_wide_from_narrow_m)


def _worst(truth: Truth, H: np.ndarray, grid: np.ndarray, depths: np.ndarray) -> float:
    return float(worst_error_over_depths(truth.narrow, truth.wide, H, truth.R, truth.t, depths, grid).max())


def _file_of(truth: Truth, H: np.ndarray) -> CalibrationFile:
    region = region_r0(truth.narrow, truth.wide, H)
    return CalibrationFile("truth", "2026-01-01T00:00:00+00:00", "test", truth.narrow, truth.wide, H, region,
                           0.5, truth.R, truth.t, depth_range_m=RANGE)


# ------------------------------------------------------------------ the camera math at a depth
@pytest.mark.parametrize("seed", [0, 21])
def test_map_at_depth_is_opencvs_projection_of_the_3d_point(seed: int) -> None:
    truth = _truth(make_rig(seed))
    px = frame_grid(truth.narrow, 60.0)
    for z in (20.0, 36.4, 200.0, 5000.0):
        ours = map_at_depth(truth.narrow, truth.wide, truth.R, truth.t, px, z)
        err = np.hypot(*(ours - truth.wide_px(px, z)).T)
        assert err.max() < 1e-6, (z, err.max())
    # one depth per point, and NaN for a point without one
    z = np.linspace(20.0, 200.0, px.shape[0])
    z[3] = np.nan
    ours = map_at_depth(truth.narrow, truth.wide, truth.R, truth.t, px, z)
    assert np.isnan(ours[3]).all()
    ok = np.arange(px.shape[0]) != 3
    assert np.hypot(*(ours[ok] - truth.wide_px(px, z)[ok]).T).max() < 1e-6
    with pytest.raises(InputError, match="depth_m must be positive"):
        map_at_depth(truth.narrow, truth.wide, truth.R, truth.t, px, -3.0)


def test_depth_table_within_its_bound_and_exact_outside_the_range(tmp_path: Path) -> None:
    truth = _truth(make_rig(3))
    H = best_depth_homography(truth.narrow, truth.wide, truth.R, truth.t, RANGE, frame_grid(truth.narrow))[1]
    path = tmp_path / "calib.yaml"
    path.write_text(_file_of(truth, H).dumps())
    cal, exact = RigCalibration.load(path), RigCalibration.load(path, lookup_table=False)
    rng = np.random.default_rng(5)
    px = rng.uniform([-0.5, -0.5], [1919.5, 1079.5], (20000, 2))
    z = 1.0 / rng.uniform(1 / 200.0, 1 / 20.0, px.shape[0])
    lut = cal.depth_lut()
    assert 0 < lut.max_error_px < 0.01
    err = np.hypot(*(cal.map_points(px, depth_m=z) - exact.map_points(px, depth_m=z)).T)
    assert err.max() <= lut.max_error_px, (err.max(), lut.max_error_px)
    far = np.full(px.shape[0], 900.0)  # beyond the range: the exact chain
    np.testing.assert_array_equal(cal.map_points(px, depth_m=far), exact.map_points(px, depth_m=far))
    # boxes through the tables in one pass give the per-point interpolation's numbers
    boxes = np.concatenate([px[:300], px[:300] + rng.uniform(2, 60, (300, 2))], axis=1)
    boxes[:, 2:] = np.minimum(boxes[:, 2:], [1919.5, 1079.5])
    zb = z[:300]
    from dualcam_calib.geometry.boxes import bbox_of_outlines, outline_xy

    xs, ys = outline_xy(boxes, 8)
    x, y = lut._map_xy(xs.ravel(), ys.ravel(), np.repeat(zb, 32))
    np.testing.assert_allclose(lut._map_boxes(boxes, 8, zb), bbox_of_outlines(x, y, 300), rtol=0, atol=1e-9)
    # the narrow undistortion on the grid, for depths from heights: 0.01 px on a 3 px box is a
    # 0.3% depth error, 1e-5 px of mapping at 20 m
    err = np.hypot(*(lut.ideal_narrow(px) - truth.narrow.undistort_points(px)).T)
    assert err.max() < 0.01, err.max()


# ------------------------------------------------------------------ traffic lights
def _lights(truth: Truth, depth_m: float, height_m: float, n: int, seed: int
            ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` upright lights (``height_m`` tall, 0.4 as wide, facing the narrow camera) at one
    depth anywhere in the narrow view: their narrow boxes (bbox of the projected outline) and
    the true wide boxes of those boxes (bbox of the true wide pixels of each narrow box's
    outline, 32 points, at the lights' depth): what a mapping of the narrow box should give."""
    rng = np.random.default_rng(seed)
    c = rng.uniform([60.0, 60.0], [1860.0, 1020.0], (n, 2))
    centre = _opencv_rays(truth.narrow, c) * depth_m
    u = np.linspace(-0.5, 0.5, 17)[:-1]
    ox = np.concatenate([u, np.full(16, 0.5), -u, np.full(16, -0.5)]) * 0.4 * height_m
    oy = np.concatenate([np.full(16, -0.5), u, np.full(16, 0.5), -u]) * height_m
    X = centre[:, None, :] + np.stack([ox, oy, np.zeros(64)], axis=1)[None]
    p = _opencv_project(truth.narrow, X.reshape(-1, 3)).reshape(n, 64, 2)
    nb = np.concatenate([p.min(axis=1), p.max(axis=1)], axis=1)
    outline = box_outline(nb, 8).reshape(-1, 2)
    w = truth.wide_px(outline, depth_m).reshape(n, 32, 2)
    return nb, np.concatenate([w.min(axis=1), w.max(axis=1)], axis=1)


@pytest.mark.parametrize("seed", [0, 21])
def test_size_prior_maps_traffic_lights_at_every_depth(seed: int, tmp_path: Path) -> None:
    truth = _truth(make_rig(seed))
    grid = frame_grid(truth.narrow, 40.0)
    d, H_best = best_depth_homography(truth.narrow, truth.wide, truth.R, truth.t, RANGE, grid)
    worst_best = _worst(truth, H_best, grid, depth_samples(RANGE, also=[d]))
    path = tmp_path / "calib.yaml"
    path.write_text(_file_of(truth, H_best).dumps())
    cal = RigCalibration.load(path)
    worst = {"exact": 0.0, "+20%": 0.0, "-20%": 0.0}
    for k, z in enumerate(depth_samples(RANGE, 10)):
        nb, wb = _lights(truth, z, 1.0, 40, seed * 100 + k)
        for name, h in (("exact", 1.0), ("+20%", 1.2), ("-20%", 0.8)):
            got = cal.map_boxes(nb, object_height_m=h)
            worst[name] = max(worst[name], float(np.abs(got - wb).max()))
    print(f"rig {seed}: best single H (plane {d:.1f} m) worst {worst_best:.3f} px; size prior worst "
          + ", ".join(f"{k} {v:.3f} px" for k, v in worst.items()))
    assert worst["exact"] <= 0.1
    assert max(worst["+20%"], worst["-20%"]) <= 0.5 * worst_best


def test_depths_from_heights_per_class(tmp_path: Path) -> None:
    truth = _truth(make_rig(0))
    H = best_depth_homography(truth.narrow, truth.wide, truth.R, truth.t, RANGE, frame_grid(truth.narrow))[1]
    path = tmp_path / "calib.yaml"
    path.write_text(_file_of(truth, H).dumps())
    cal = RigCalibration.load(path)
    nb1, wb1 = _lights(truth, 30.0, 1.0, 5, 1)
    nb2, _ = _lights(truth, 120.0, 0.3, 5, 2)
    boxes, classes = np.concatenate([nb1, nb2]), np.array([2] * 5 + [7] * 5)
    z = cal.box_depths(boxes, {2: 1.0, "7": 0.3}, classes)
    np.testing.assert_allclose(z, [30.0] * 5 + [120.0] * 5, rtol=0.02)
    # a class without a height maps with the file's homography
    got = cal.map_boxes(boxes, object_height_m={2: 1.0}, classes=classes)
    np.testing.assert_array_equal(got[5:], cal.map_boxes(nb2))
    assert np.abs(got[:5] - wb1).max() < 0.1
    # clamped to the range; no depth for a box the frame cuts at the top or bottom
    assert cal.box_depths(nb2, 30.0).min() == 200.0
    cut = np.array([[500.0, -0.5, 520.0, 40.0], [500.0, 1000.0, 520.0, 1079.5], [-0.5, 300.0, 20.0, 350.0]])
    assert np.isnan(cal.box_depths(cut, 1.0)[:2]).all() and np.isfinite(cal.box_depths(cut, 1.0)[2])
    with pytest.raises(InputError, match="needs the boxes' classes"):
        cal.map_boxes(boxes, object_height_m={2: 1.0})
    with pytest.raises(InputError, match="not both"):
        cal.map_boxes(boxes, depth_m=30.0, object_height_m=1.0)
    fused = cal.fuse(boxes, wb1, narrow_classes=classes, wide_classes=np.full(5, 2), object_height_m={2: 1.0})
    assert fused.boxes.shape[1] == 4


def test_mapping_at_a_depth_needs_extrinsics(tmp_path: Path) -> None:
    truth = _truth(make_rig(0))
    cal_file = dataclasses.replace(_file_of(truth, np.eye(3) + 0.0), R_wide_from_narrow=None,
                                   t_wide_from_narrow_m=None)
    path = tmp_path / "calib.yaml"
    path.write_text(cal_file.dumps())
    cal = RigCalibration.load(path)
    with pytest.raises(InputError, match="no wide_from_narrow extrinsics"):
        cal.map_boxes(np.array([[10.0, 10.0, 20.0, 40.0]]), object_height_m=1.0)


# ------------------------------------------------------------------ the homography written
def test_choice_without_extrinsics_and_with_a_wrong_rotation() -> None:
    truth = _truth(make_rig(21))
    H_scene = make_rig(21).plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
    ch = choose_homography(truth.narrow, truth.wide, H_scene, None, None, RANGE)
    assert ch.source == "sift" and ch.H_wide_from_narrow is H_scene and ch.worst_px_plane is None
    ok = choose_homography(truth.narrow, truth.wide, H_scene, truth.R, truth.t, RANGE)
    assert ok.source == "plane_at_best_depth" and ok.rotation_check_px < 1e-6
    # extrinsics knocked by 0.1 deg about the baseline (which no plane absorbs): the SIFT
    # homography disagrees by about f_wide * 0.1 deg, and the plane is not written
    axis = truth.t / np.linalg.norm(truth.t)
    knocked = cv2.Rodrigues(axis * np.radians(0.1))[0] @ truth.R
    bad = choose_homography(truth.narrow, truth.wide, H_scene, knocked, truth.t, RANGE)
    assert bad.source == "sift" and bad.rotation_check_px > 0.5 * truth.wide.fx * np.radians(0.1), bad.reason


def _check_written(cal_path: Path, truth: Truth, label: str) -> None:
    cal = read_calibration(cal_path)
    grid = frame_grid(truth.narrow, 20.0)
    depths = depth_samples(RANGE, 40)
    d, H_best = best_depth_homography(truth.narrow, truth.wide, truth.R, truth.t, RANGE, grid)
    best = _worst(truth, H_best, grid, depths)
    written = _worst(truth, cal.H_wide_from_narrow, grid, depths)
    q = cal.quality
    print(f"{label}: written ({q['homography_source']}, plane {q.get('homography_plane_depth_m')}) worst "
          f"{written:.4f} px against the best single homography's {best:.4f} px (plane {d:.1f} m)")
    assert q["homography_source"] == "plane_at_best_depth"
    assert cal.depth_range_m == RANGE
    assert written <= 1.05 * best
    # the file's own account of it is close to the truth's
    assert abs(q["worst_mapping_px_over_depth_range"]["written"] - written) < 0.05 * written
    # with the exact size prior, lights map within 0.1 px at every depth (calibration error included)
    rc = RigCalibration.load(cal_path)
    for k, z in enumerate((20.0, 36.0, 80.0, 200.0)):
        nb, wb = _lights(truth, z, 0.3, 30, 50 + k)
        assert np.abs(rc.map_boxes(nb, object_height_m=0.3) - wb).max() <= 0.1, z


def test_written_homography_on_the_projects_renderer(small_calibrated: Calibrated,
                                                     small_capture: Path) -> None:
    rig, _ = load_ground_truth(yaml.safe_load((small_capture / "ground_truth.yaml").read_text()))
    _check_written(small_calibrated.folder / "calib.yaml", _truth(rig), "simulate seed 21")


@pytest.fixture(scope="module")
def rigsim_calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Calibrated, Truth]:
    if not (RIGSIM / "render.py").exists():
        pytest.skip("shared/tools/rigsim not present")
    cap = tmp_path_factory.mktemp("rigsim") / "cap"
    subprocess.run([sys.executable, str(RIGSIM / "render.py"), str(cap), "--seed", "31", "--far", "10",
                    "--near", "6", "--scenes", "1", "--supersample", "1"], check=True, capture_output=True,
                   timeout=900)
    gt = json.loads((cap / "ground_truth.json").read_text())

    def cam(block: dict[str, Any]) -> CameraModel:
        return CameraModel.from_dict({"model": block["model"], "image_size": {"width": gt["image_size"][0],
                                      "height": gt["image_size"][1]}, "camera_matrix": block["K"],
                                      "distortion": block["D"]})

    truth = Truth(cam(gt["narrow"]), cam(gt["wide"]), np.array(gt["wide_R_narrow"], float),
                  np.array(gt["wide_t_narrow_m"], float))
    return calibrate_capture(cap, tmp_path_factory.mktemp("calibrate")), truth


def test_written_homography_on_rigsim(rigsim_calibrated: tuple[Calibrated, Truth]) -> None:
    calibrated, truth = rigsim_calibrated
    _check_written(calibrated.folder / "calib.yaml", truth, "rigsim seed 31")


# ------------------------------------------------------------------ old files
def test_files_before_depth_ranges_load_and_map_identically() -> None:
    """A calib.yaml written before depth_range_m existed, and the numbers that version mapped
    (its lookup table, bilinear within 0.005 px, has since become a bicubic one within 0.0005 px:
    the table now maps within its own bound of that version's exact numbers)."""
    path = CORPUS / "calib_before_depth.yaml"
    want = json.loads((CORPUS / "calib_before_depth.expected.json").read_text())
    assert "depth_range_m" not in path.read_text()
    pts, boxes, wide = (np.array(want[k]) for k in ("points", "boxes", "wide_boxes"))
    for lut in (False, True):
        cal = RigCalibration.load(path, lookup_table=lut)
        assert cal.calibration.depth_range_m is None and cal.depth_range_m == RANGE
        w = want["lut" if lut else "exact"]
        if lut:
            bound = cal.lut.max_error_px
            assert 0 < bound <= 0.0005
            assert np.hypot(*(cal.map_points(pts) - want["exact"]["map_points"]).T).max() <= bound
            assert np.abs(cal.map_boxes(boxes) - want["exact"]["map_boxes"]).max() <= bound
        else:
            np.testing.assert_array_equal(cal.map_points(pts), w["map_points"])
            np.testing.assert_array_equal(cal.map_boxes(boxes), w["map_boxes"])
        res = cal.fuse(boxes, wide)
        assert res.index.tolist() == w["fuse_index"] and res.source.tolist() == w["fuse_source"]
    c = read_calibration(path)
    np.testing.assert_array_equal(map_boxes(c.narrow, c.wide, c.H_wide_from_narrow, boxes),
                                  want["exact"]["map_boxes"])


def test_depth_range_key_round_trips_and_is_checked(tmp_path: Path) -> None:
    truth = _truth(make_rig(0))
    f = _file_of(truth, np.eye(3))
    path = tmp_path / "calib.yaml"
    path.write_text(f.dumps())
    assert read_calibration(path).depth_range_m == RANGE
    for bad in ("[200.0, 20.0]", "[0.0, 10.0]", "[20.0]", '"far"'):
        path.write_text(f.dumps().replace("depth_range_m: [20.0, 200.0]", f"depth_range_m: {bad}"))
        with pytest.raises(SchemaError, match="depth_range_m must be"):
            read_calibration(path)


# ------------------------------------------------------------------ the CLI
def test_cli_size_priors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dualcam_calib.cli import app

    truth = _truth(make_rig(0))
    H = best_depth_homography(truth.narrow, truth.wide, truth.R, truth.t, RANGE, frame_grid(truth.narrow))[1]
    calib = tmp_path / "calib.yaml"
    calib.write_text(_file_of(truth, H).dumps())
    nb, wb = _lights(truth, 150.0, 0.3, 3, 9)
    labels = tmp_path / "labels"
    labels.mkdir()
    W, Hh = 1920.0, 1080.0  # YOLO's normalised coordinates: the left image edge is x = -0.5
    lines = [f"4 {((b[0] + b[2]) / 2 + 0.5) / W:.9f} {((b[1] + b[3]) / 2 + 0.5) / Hh:.9f} "
             f"{(b[2] - b[0]) / W:.9f} {(b[3] - b[1]) / Hh:.9f}" for b in nb]
    (labels / "f.txt").write_text("\n".join(lines) + "\n")
    heights = tmp_path / "heights.yaml"
    heights.write_text("4: 0.3\n")
    runner = CliRunner()
    outs = {}
    for name, extra in (("plain", []), ("size", ["--object-height-m", "0.3"]),
                        ("class", ["--class-heights", str(heights)])):
        out = tmp_path / name
        res = runner.invoke(app, ["map-labels", str(calib), "--labels", str(labels), "--out", str(out),
                                  *extra])
        assert res.exit_code == 0, res.output
        text = (out / "f.txt").read_text().splitlines()
        rows = np.array([[float(v) for v in line.split()[1:]] for line in text])
        c, s = rows[:, :2] * [1920, 1080] - 0.5, rows[:, 2:] * [1920, 1080]
        outs[name] = np.concatenate([c - s / 2, c + s / 2], axis=1)
    assert np.abs(outs["size"] - wb).max() < 2e-3  # the label text's 9 decimals
    np.testing.assert_array_equal(outs["size"], outs["class"])
    assert np.abs(outs["plain"] - wb).max() > 0.2  # the homography's parallax at 150 m
    # refusals: both options; a bad heights file; no extrinsics
    res = runner.invoke(app, ["map-labels", str(calib), "--labels", str(labels), "--out", str(tmp_path / "x"),
                              "--object-height-m", "0.3", "--class-heights", str(heights)])
    assert res.exit_code == 2 and "not both" in res.output
    heights.write_text("red: 0.3\n")
    res = runner.invoke(app, ["map-labels", str(calib), "--labels", str(labels), "--out", str(tmp_path / "x"),
                              "--class-heights", str(heights)])
    assert res.exit_code == 2 and "heights.yaml" in res.output and "not a non-negative integer" in res.output
    flat = dataclasses.replace(_file_of(truth, H), R_wide_from_narrow=None, t_wide_from_narrow_m=None)
    calib.write_text(flat.dumps())
    res = runner.invoke(app, ["fuse", str(calib), "--narrow", str(labels), "--wide", str(labels),
                              "--out", str(tmp_path / "y"), "--object-height-m", "0.3"])
    assert res.exit_code == 2 and "calib.yaml" in res.output and "extrinsics" in res.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
