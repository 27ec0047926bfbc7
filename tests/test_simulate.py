"""The renderer is right: rendered images agree with the geometry they were rendered from."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from dualcam_calib.errors import DualcamError
from dualcam_calib.io.capture import load_capture
from dualcam_calib.sim.render import (
    DEFAULT_TARGET,
    SimOptions,
    board_poses,
    load_ground_truth,
    make_rig,
    render_capture,
    true_board_points,
    truth_board_sag_mm,
    write_capture,
)

# seeds used by tests; the sample capture and acceptance runs use others
SEED = 11
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"rendered"})


@pytest.fixture(scope="module")
def rendered() -> dict:
    """A small capture with the default sensor effects on, held in memory."""
    opt = SimOptions(seed=SEED, n_boards=8, n_scenes=1, supersample=2)
    return dict(render_capture(opt))


def _detect(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    detector = cv2.aruco.CharucoDetector(DEFAULT_TARGET.board())
    corners, ids, _, _ = detector.detectBoard(image)
    if ids is None:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    return corners.reshape(-1, 2).astype(np.float64), ids.ravel()


@pytest.mark.parametrize("camera", ["narrow", "wide"])
def test_detected_corners_match_true_projections(rendered: dict, camera: str) -> None:
    rig, truth = load_ground_truth(rendered["ground_truth.yaml"])
    cam = rig.camera(camera)
    board_pts = true_board_points(DEFAULT_TARGET, truth_board_sag_mm(truth))
    errors, views = [], 0
    for stem, entry in truth["boards"].items():
        corners, ids = _detect(rendered[f"boards/{camera}/{stem}.jpg"])
        if ids.size < 6:
            continue
        views += 1
        pose = entry[f"{camera}_from_board"]
        P = board_pts[ids] @ np.array(pose["R"]).T + np.array(pose["t_m"])
        errors.append(np.linalg.norm(corners - cam.project(P), axis=1))
    err = np.concatenate(errors)
    assert views >= 4, f"only {views} views of the board detected in {camera}"
    # a wrong half-pixel convention or texture origin would give >= 0.5 px
    assert err.mean() < 0.15, f"{camera}: mean corner error {err.mean():.3f} px"
    assert np.median(err) < 0.1
    assert np.percentile(err, 99) < 0.6


def test_scene_pair_follows_the_true_homography(rendered: dict) -> None:
    rig, truth = load_ground_truth(rendered["ground_truth.yaml"])
    H = np.array(truth["H_wide_from_narrow"])
    # the stored H is the plane-induced homography for the stored plane
    plane = truth["scene_plane"]
    pts_n = rig.narrow.pixel_grid(97.0)
    rays = rig.narrow.unproject(pts_n)
    X = rays * (plane["distance_m"] / rays[:, 2:3])
    wide_px = rig.wide.project(X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m)
    ideal_n = rig.narrow.undistort_points(pts_n)
    mapped = cv2.perspectiveTransform(ideal_n[:, None, :], H).reshape(-1, 2)
    np.testing.assert_allclose(rig.wide.distort_points(mapped), wide_px, atol=1e-6)

    # and the two rendered images agree with it: SIFT matches transfer within a fraction of a px
    a, b = rendered["scene/narrow/0000.jpg"], rendered["scene/wide/0000.jpg"]
    sift = cv2.SIFT_create(nfeatures=4000)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in matches if m.distance < 0.75 * n.distance]
    pa = np.array([ka[m.queryIdx].pt for m in good], dtype=np.float64)
    pb = np.array([kb[m.trainIdx].pt for m in good], dtype=np.float64)
    pred = rig.wide.distort_points(
        cv2.perspectiveTransform(rig.narrow.undistort_points(pa)[:, None, :], H).reshape(-1, 2))
    err = np.linalg.norm(pred - pb, axis=1)
    inliers = err < 3.0
    assert inliers.sum() >= 100, f"only {inliers.sum()} consistent matches"
    assert np.median(err[inliers]) < 0.5


def test_board_poses_cover_the_image_corners() -> None:
    rig = make_rig(SEED)
    rng = np.random.default_rng(SEED)
    poses = board_poses(rig, DEFAULT_TARGET, 30, rng)
    board_pts = DEFAULT_TARGET.corner_points_m()
    for camera in ("narrow", "wide"):
        cam = rig.camera(camera)
        seen = np.zeros((3, 3), dtype=bool)
        tilts = []
        for _aim, pose_n in poses:
            R, t = pose_n if camera == "narrow" else rig.wide_from_narrow(pose_n)
            px = cam.project(board_pts @ R.T + t)
            ok = np.all(np.isfinite(px), axis=1)
            ok &= (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
            if ok.sum() < 20:
                continue
            cell = np.floor(px[ok] / [cam.width / 3, cam.height / 3]).astype(int)
            seen[cell[:, 1], cell[:, 0]] = True
            tilts.append(np.degrees(np.arccos(abs(R[2, 2]))))
        assert seen.all(), f"{camera}: image cells without corners:\n{seen}"
        assert max(tilts) > 30 and min(tilts) < 30, f"{camera}: tilts {min(tilts):.0f}..{max(tilts):.0f}"


@pytest.mark.slow  # the fast tier's budget: seconds of CPU each
def test_render_is_deterministic_for_a_seed() -> None:
    opt = SimOptions(seed=3, n_boards=1, n_scenes=0, supersample=1)
    a = dict(render_capture(opt))
    b = dict(render_capture(opt))
    c = dict(render_capture(SimOptions(seed=4, n_boards=1, n_scenes=0, supersample=1)))
    assert np.array_equal(a["boards/wide/0000.jpg"], b["boards/wide/0000.jpg"])
    assert a["ground_truth.yaml"] == b["ground_truth.yaml"]
    assert not np.array_equal(a["boards/wide/0000.jpg"], c["boards/wide/0000.jpg"])


@pytest.mark.slow  # renders and writes a capture
def test_written_capture_loads_and_ground_truth_parses(tmp_path) -> None:
    out = tmp_path / "cap"
    opt = SimOptions(seed=5, n_boards=2, n_scenes=1, supersample=1, jpeg_quality=0)
    write_capture(out, opt)
    cap = load_capture(out, require_scene=True)
    assert cap.image_size("narrow") == (1920, 1080) == cap.image_size("wide")
    assert len(cap.board_pairs()) == 2 and len(cap.scene) == 1
    assert cap.boards["wide"][0].suffix == ".png"
    truth = yaml.safe_load((out / "ground_truth.yaml").read_text())
    rig, _ = load_ground_truth(truth)
    assert rig.narrow.model == "opencv-radtan" and rig.wide.model == "opencv-fisheye"
    # the DualCam rig: 42 mm baseline, narrow ~48 deg, wide ~125 deg
    centre_wide = -rig.R_wide_from_narrow.T @ rig.t_wide_from_narrow_m
    assert abs(np.linalg.norm(centre_wide) - 0.042) < 0.003
    assert abs(rig.narrow.horizontal_fov_deg() - 48) < 1.0
    assert abs(rig.wide.horizontal_fov_deg() - 125) < 1.5


def test_rational_wide_rig_is_monotonic_and_wide() -> None:
    rig = make_rig(SEED, wide_model="opencv-rational")
    cam = rig.wide
    assert abs(cam.horizontal_fov_deg() - 125) < 1.5
    r = np.linspace(0, np.tan(np.radians(75)), 2000)
    px = cam.project(np.stack([r, np.zeros_like(r), np.ones_like(r)], 1))[:, 0]
    assert np.all(np.diff(px) > 0)


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"supersample": 0}, "supersample"), ({"vignetting": 1.5}, "vignetting"),
     ({"jpeg_quality": 101}, "jpeg_quality"), ({"scene_depth_m": -1.0}, "scene_depth_m")],
)
def test_bad_options_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(DualcamError, match=message):
        SimOptions(**changes)
