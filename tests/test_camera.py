"""Tests for the lens models (dualcam_calib.geometry.camera) against OpenCV and pycolmap.

Conventions checked here: our pixel origin is the centre of the top-left pixel (OpenCV's),
COLMAP's is its corner, so a COLMAP pixel (and COLMAP's cx, cy) is ours + 0.5.

Numbers measured when this file was written (opencv 5.1.0, pycolmap 4.2.1; camera.py's Newton
solvers stop at a residual of 1e-13 in normalized units / radians):
    * project vs cv2.projectPoints / cv2.fisheye.projectPoints: <= 7e-13 px;
    * project vs pycolmap img_from_cam: <= 9e-13 px;
    * pycolmap cam_from_img vs ours: see PYCOLMAP_UNDISTORT_BOUND_PX;
    * undistort_points vs OpenCV with (COUNT+EPS, 200, 1e-12): <= 2.2e-9 px (fisheye corners);
    * our round trips over the whole image (grid step 4 px, borders and corners): <= 2.2e-10 px;
    * OpenCV's *default* undistortion: see test_opencv_default_undistortion_drift_in_corners.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pycolmap
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dualcam_calib.errors import CameraModelError
from dualcam_calib.geometry.camera import MODEL_N_COEFFS, MODELS, CameraModel

W, H = 1920, 1080
TOL_PX = 1e-6
STRICT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
CORNERS = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])


def make_K(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


CAMERAS: dict[str, CameraModel] = {
    # narrow Brown-Conrady lens, ~49 deg HFOV
    "radtan": CameraModel(
        "opencv-radtan", W, H, make_K(2150.0, 2147.6, 961.3, 538.7),
        [-0.11, 0.09, 4e-4, -2.5e-4, -0.03],
    ),
    # same kind of lens with k3 = 0 (COLMAP's OPENCV model)
    "radtan-k3zero": CameraModel(
        "opencv-radtan", W, H, make_K(2162.4, 2160.9, 958.8, 540.9),
        [-0.07, 0.05, -3e-4, 1.5e-4, 0.0],
    ),
    # a stronger, wider (~80 deg) radtan lens for the OpenCV-default drift test
    "radtan-strong": CameraModel(
        "opencv-radtan", W, H, make_K(1150.0, 1149.2, 957.9, 541.2),
        [-0.28, 0.09, 6e-4, -4e-4, -0.012],
    ),
    # rational model, ~72.6 deg HFOV
    "rational": CameraModel(
        "opencv-rational", W, H, make_K(1400.0, 1398.0, 958.2, 541.6),
        [0.3, -0.1, 5e-4, -3e-4, 0.01, 0.42, -0.05, 0.02],
    ),
    # 125 deg wide fisheye with small Kannala-Brandt terms (corners at ~71 deg)
    "fisheye": CameraModel(
        "opencv-fisheye", W, H, make_K(866.0, 865.2, 961.7, 538.9),
        [0.02, -0.01, 0.003, -0.0005],
    ),
    # 125 deg fisheye with strong terms that stay monotonic up to ~89.7 deg (corners td 1.15 rad,
    # the polynomial peaks at 1.21 rad)
    "fisheye-strong125": CameraModel(
        "opencv-fisheye", W, H, make_K(958.0, 957.4, 960.4, 539.1),
        [-0.05, -0.02, 0.006, -0.002],
    ),
    # the suggested strong lens [-0.08, -0.03, 0.01, -0.004]: its polynomial peaks at
    # theta = 79.2 deg, theta_d = 1.042 rad, so at fx = 880 (125 deg) the corners (1.25 rad) lie
    # beyond the fold (see test_strong_fisheye_folds_at_125_deg). At fx = 1090 (~113 deg HFOV)
    # the corners (1.012 rad, ~75 deg) are just inside the fold: a hard case for undistortion.
    "fisheye-strong": CameraModel(
        "opencv-fisheye", W, H, make_K(1090.0, 1089.3, 959.6, 539.8),
        [-0.08, -0.03, 0.01, -0.004],
    ),
}
MODEL_CAMS = ["radtan", "rational", "fisheye"]  # one per model
ALL_CAMS = list(CAMERAS)


# ---------------------------------------------------------------- independent reference maps
def radial_factor(D: np.ndarray, r2: np.ndarray) -> np.ndarray:
    k1, k2, k3 = D[0], D[1], D[4]
    k4, k5, k6 = (D[5], D[6], D[7]) if len(D) == 8 else (0.0, 0.0, 0.0)
    return (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)


def kb_theta_d(D: np.ndarray, theta: np.ndarray) -> np.ndarray:
    k1, k2, k3, k4 = D
    return theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)


def corner_radius_normalized(cam: CameraModel, pixels: np.ndarray = CORNERS) -> float:
    """Largest distorted normalized radius over ``pixels`` (no skew in these tests)."""
    x = (pixels[:, 0] - cam.cx) / cam.fx
    y = (pixels[:, 1] - cam.cy) / cam.fy
    return float(np.max(np.hypot(x, y)))


def monotonic_over_image(model: str, D: np.ndarray, rd_needed: float, max_theta: float) -> bool:
    """Is the radial map strictly increasing from 0 until it passes ``rd_needed`` (+2%)?

    For the fisheye that must happen before ``max_theta``; for the perspective models ``rd`` is
    sampled on r in [0, 4].
    """
    target = 1.02 * rd_needed
    if model == "opencv-fisheye":
        t = np.linspace(0.0, max_theta, 20001)
        rd = kb_theta_d(D, t)
    else:
        r = np.linspace(0.0, 4.0, 20001)
        rd = r * radial_factor(D, r * r)
    reach = np.nonzero(rd >= target)[0]
    if reach.size == 0:
        return False
    return bool(np.all(np.diff(rd[: reach[0] + 1]) > 0))


def colmap_camera(cam: CameraModel) -> pycolmap.Camera:
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5
    d = [float(v) for v in cam.distortion]
    if cam.model == "opencv-fisheye":
        model, params = "OPENCV_FISHEYE", [fx, fy, cx, cy, *d]
    elif cam.model == "opencv-rational":
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, *d]
    elif d[4] == 0.0:
        model, params = "OPENCV", [fx, fy, cx, cy, *d[:4]]
    else:
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, *d, 0.0, 0.0, 0.0]
    return pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=params)


def opencv_project(cam: CameraModel, pts: np.ndarray) -> np.ndarray:
    rvec = tvec = np.zeros(3)
    K = cam.camera_matrix.copy()
    if cam.is_fisheye:
        alpha = K[0, 1] / K[0, 0]
        K[0, 1] = 0.0
        out, _ = cv2.fisheye.projectPoints(
            pts[:, None, :], rvec, tvec, K, cam.opencv_distortion(), alpha=alpha
        )
    else:
        out, _ = cv2.projectPoints(pts, rvec, tvec, K, cam.opencv_distortion())
    return out[:, 0, :]


def opencv_undistort(cam: CameraModel, px: np.ndarray, criteria=None) -> np.ndarray:
    kw = {} if criteria is None else {"criteria": criteria}
    K, D = cam.camera_matrix, cam.opencv_distortion()
    fn = cv2.fisheye.undistortPoints if cam.is_fisheye else cv2.undistortPoints
    return fn(px[:, None, :].copy(), K, D, P=K, **kw)[:, 0, :]


def random_points_in_fov(cam: CameraModel, n: int, seed: int) -> np.ndarray:
    """``n`` camera-frame points in front of the camera spread over (a bit beyond) the FOV."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 60.0, n)
    if cam.is_fisheye:
        theta = np.arccos(rng.uniform(np.cos(np.radians(75.0)), 1.0, n))
        phi = rng.uniform(-np.pi, np.pi, n)
        theta[:4] = np.radians(75.0)  # include the extreme angle exactly
        rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    else:
        # the undistorted extent of the image border, from OpenCV's strict undistortion
        border = np.concatenate([CORNERS, [[W / 2, -0.5], [W / 2, H - 0.5], [-0.5, H / 2],
                                           [W - 0.5, H / 2]]])
        K, D = cam.camera_matrix, cam.opencv_distortion()
        xy = cv2.undistortPoints(border[:, None, :], K, D, criteria=STRICT)[:, 0, :]
        x = rng.uniform(1.05 * xy[:, 0].min(), 1.05 * xy[:, 0].max(), n)
        y = rng.uniform(1.05 * xy[:, 1].min(), 1.05 * xy[:, 1].max(), n)
        rays = np.stack([x, y, np.ones(n)], 1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True) * depth[:, None]


def max_px_err(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    return float(np.max(np.abs(a - b)))


# ------------------------------------------------------------------------ sanity of the lenses
@pytest.mark.parametrize("name", ALL_CAMS)
def test_catalog_lenses_are_monotonic_over_the_image(name: str) -> None:
    cam = CAMERAS[name]
    assert monotonic_over_image(cam.model, cam.distortion, corner_radius_normalized(cam), np.pi / 2)


def test_catalog_fields_of_view() -> None:
    assert CAMERAS["radtan"].horizontal_fov_deg() == pytest.approx(49.0, abs=0.5)
    assert CAMERAS["fisheye"].horizontal_fov_deg() == pytest.approx(125.0, abs=0.5)
    assert CAMERAS["fisheye-strong125"].horizontal_fov_deg() == pytest.approx(125.0, abs=0.5)


def test_strong_fisheye_folds_at_125_deg() -> None:
    """[-0.08, -0.03, 0.01, -0.004] at fx = 880 is not invertible over the whole image."""
    D = np.array([-0.08, -0.03, 0.01, -0.004])
    cam = CameraModel("opencv-fisheye", W, H, make_K(880.0, 880.0, 959.5, 539.5), D)
    assert not monotonic_over_image(cam.model, D, corner_radius_normalized(cam), np.pi / 2)
    t = np.linspace(0, np.pi / 2, 20001)
    assert np.degrees(t[np.argmax(kb_theta_d(D, t))]) == pytest.approx(79.2, abs=0.1)


# ----------------------------------------------------------------- 1. project vs OpenCV
@pytest.mark.parametrize("name", ALL_CAMS)
def test_project_matches_opencv(name: str) -> None:
    cam = CAMERAS[name]
    pts = random_points_in_fov(cam, 2000, seed=11)
    ours = cam.project(pts)
    ref = opencv_project(cam, pts)
    assert max_px_err(ours, ref) <= TOL_PX
    # the sample really spreads over the image (and a bit beyond)
    assert ours[:, 0].min() < 20 and ours[:, 0].max() > W - 20
    assert ours[:, 1].min() < 20 and ours[:, 1].max() > H - 20


def test_project_fisheye_with_skew_matches_opencv() -> None:
    base = CAMERAS["fisheye"]
    cam = CameraModel(base.model, W, H, make_K(866.0, 865.2, 961.7, 538.9, skew=1.3), base.distortion)
    pts = random_points_in_fov(cam, 2000, seed=12)
    assert max_px_err(cam.project(pts), opencv_project(cam, pts)) <= TOL_PX
    g = cam.pixel_grid(16, margin_px=0.5)
    assert max_px_err(cam.distort_points(cam.undistort_points(g)), g) <= TOL_PX
    assert max_px_err(cam.project(cam.unproject(g)), g) <= TOL_PX


# ------------------------------------------------------------------ 2. pycolmap agreement
@pytest.mark.parametrize("name", ALL_CAMS)
def test_project_matches_pycolmap(name: str) -> None:
    cam = CAMERAS[name]
    pts = random_points_in_fov(cam, 2000, seed=21)
    ref = np.asarray(colmap_camera(cam).img_from_cam(pts)) - 0.5
    assert max_px_err(cam.project(pts), ref) <= TOL_PX


# pycolmap's cam_from_img is an iterative solver that stops earlier than ours. Measured with
# pycolmap 4.2.1 over pixel_grid(8, 0.5), as |ours - pycolmap| in normalized units times fx, and
# as the residual |distort(pycolmap's answer) - pixel| in distorted pixels (ours: <= 2e-10 px):
#     radtan 1.5e-8 / 1.4e-8, radtan-k3zero 2.2e-9 / 2.2e-9, radtan-strong 5.4e-8 / 3.5e-8,
#     rational 3.5e-8 / 2.5e-8, fisheye 3.8e-9 / 4.0e-10,
#     fisheye-strong125 1.29e-6 / 4.8e-8, fisheye-strong 6.1e-7 / 6.0e-8.
# In the far corners of the strong fisheyes (75-80 deg off axis) d(normalized)/d(pixel) ~ 20x
# the centre value, which turns pycolmap's 5e-8 px residual into ~1.3e-6 "ideal" px. So there
# the agreement bound is pycolmap's real one (5e-6); our own round trip stays at 1e-6.
PYCOLMAP_UNDISTORT_BOUND_PX = {"fisheye-strong125": 5e-6, "fisheye-strong": 5e-6}


@pytest.mark.parametrize("name", ALL_CAMS)
def test_undistortion_matches_pycolmap(name: str) -> None:
    cam = CAMERAS[name]
    g = cam.pixel_grid(8, margin_px=0.5)
    ref = np.asarray(colmap_camera(cam).cam_from_img(g + 0.5))
    ours = cam.normalized_from_ideal(cam.undistort_points(g))
    bound = PYCOLMAP_UNDISTORT_BOUND_PX.get(name, TOL_PX)
    assert max_px_err(ours, ref) * cam.fx <= bound
    # pycolmap's answer, pushed through the (OpenCV-verified) forward model, lands on the pixel
    assert max_px_err(cam.distort_points(cam.ideal_from_normalized(ref)), g) <= TOL_PX
    assert max_px_err(cam.distort_points(cam.undistort_points(g)), g) <= TOL_PX


# ------------------------------------------------------- 3. undistort vs strict OpenCV
def opencv_redistort(cam: CameraModel, ideal: np.ndarray) -> np.ndarray:
    """OpenCV's own forward model applied to ideal pixels."""
    xy = (ideal - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return opencv_project(cam, pts)


@pytest.mark.parametrize("name", ALL_CAMS)
def test_undistort_matches_strict_opencv(name: str) -> None:
    cam = CAMERAS[name]
    g = cam.pixel_grid(8, margin_px=0.5)
    ref = opencv_undistort(cam, g, STRICT)
    with np.errstate(invalid="ignore"):
        converged = np.all(np.abs(opencv_redistort(cam, ref) - g) <= 1e-7, axis=1)
    # measured: OpenCV converges on every grid point of these lenses
    assert converged.mean() >= 0.99
    assert max_px_err(cam.undistort_points(g)[converged], ref[converged]) <= TOL_PX


# ---------------------------------------------------------------------- 4. round trips
@pytest.mark.parametrize("name", ALL_CAMS)
def test_round_trips_over_whole_image(name: str) -> None:
    cam = CAMERAS[name]
    g = cam.pixel_grid(4, margin_px=0.5)
    assert g.min(axis=0).tolist() == [-0.5, -0.5]
    assert g.max(axis=0).tolist() == [W - 0.5, H - 0.5]
    ideal = cam.undistort_points(g)
    assert max_px_err(cam.distort_points(ideal), g) <= TOL_PX
    assert max_px_err(cam.project(cam.unproject(g)), g) <= TOL_PX
    # and the other way round, from ideal pixels
    assert max_px_err(cam.undistort_points(cam.distort_points(ideal)), ideal) <= TOL_PX
    # ideal pixels are K @ normalized
    xy = cam.normalized_from_ideal(ideal)
    assert max_px_err(cam.ideal_from_normalized(xy), ideal) <= TOL_PX
    rays = cam.unproject(g)
    assert max_px_err(rays[:, :2] / rays[:, 2:], xy) * cam.fx <= TOL_PX


# ------------------------------------------------ 5. OpenCV's default undistortion drifts
def corner_patches(size: int = 96, step: float = 4.0) -> np.ndarray:
    a = np.arange(0.0, size + 1e-9, step)
    out = []
    for x0, sx in ((-0.5, 1), (W - 0.5, -1)):
        for y0, sy in ((-0.5, 1), (H - 0.5, -1)):
            gx, gy = np.meshgrid(x0 + sx * a, y0 + sy * a)
            out.append(np.stack([gx.ravel(), gy.ravel()], 1))
    return np.concatenate(out)


# Max error of OpenCV's default undistortion in the 96 px corner patches, measured against
# strict OpenCV (200 iterations, eps 1e-12) with opencv 5.1.0:
#     radtan 2.3e-6 px, radtan-k3zero 1.3e-7 px  (5 fixed iterations nearly suffice when narrow)
#     radtan-strong 3.14 px                      (k1 = -0.28, ~80 deg HFOV)
#     rational 6.4e-2 px
#     fisheye 0, fisheye-strong125 7e-12, fisheye-strong 1.1e-11 px: cv2.fisheye.undistortPoints
#         uses Newton (10 iterations, eps 1e-8), which converges even next to the fold, so no
#         drift can be shown for the fisheye; the value is only recorded.
# Ours: <= 2.7e-12 px (radtan), 1.6e-10 px (rational), 2.5e-9 px (fisheye corners).
@pytest.mark.parametrize("name", ALL_CAMS)
def test_opencv_default_undistortion_drift_in_corners(
    name: str, record_property: pytest.RecordProperty
) -> None:
    cam = CAMERAS[name]
    g = corner_patches()
    strict = opencv_undistort(cam, g, STRICT)
    default = opencv_undistort(cam, g)
    ours = cam.undistort_points(g)
    ours_err = max_px_err(ours, strict)
    default_err = float(np.max(np.abs(default - strict)))
    residual = max_px_err(cam.distort_points(ours), g)
    record_property("opencv_default_err_px", default_err)
    record_property("ours_err_px", ours_err)
    print(f"{name}: OpenCV default {default_err:.3g} px, ours {ours_err:.3g} px, "
          f"our residual {residual:.3g} px")
    assert ours_err <= TOL_PX
    assert residual <= TOL_PX
    if default_err > 1e-5:
        assert ours_err * 100 <= default_err
    if name in ("rational", "radtan-strong"):
        assert default_err > 1e-3  # the drift this package's Newton solver exists for


# ------------------------------------------------------------- 6. unit rays, beyond 90 deg
@pytest.mark.parametrize("name", ALL_CAMS)
def test_unproject_returns_unit_rays(name: str) -> None:
    cam = CAMERAS[name]
    rays = cam.unproject(cam.pixel_grid(16, margin_px=0.5))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.all(rays[:, 2] > 0)


def test_fisheye_beyond_90_degrees() -> None:
    D = np.array([0.01, -0.002, 0.0, 0.0])
    cam = CameraModel("opencv-fisheye", W, H, make_K(520.0, 520.0, 959.5, 539.5), D)
    rd_corner = corner_radius_normalized(cam)
    assert rd_corner > np.pi / 2  # the corners really are beyond 90 deg
    assert monotonic_over_image(cam.model, D, rd_corner, np.pi)
    undist = cam.undistort_points(CORNERS)
    assert np.all(np.isnan(undist))
    rays = cam.unproject(CORNERS)
    assert np.all(np.isfinite(rays))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.all(rays[:, 2] < 0)
    theta = np.arccos(rays[:, 2])
    np.testing.assert_allclose(kb_theta_d(D, theta), rd_corner, rtol=0, atol=1e-12)
    assert max_px_err(cam.project(rays), CORNERS) <= TOL_PX
    # points within 816 px (90 deg) of the centre are finite in both
    inside = np.array([[959.5, 539.5], [959.5, 0.0], [300.0, 539.5]])
    assert np.all(np.isfinite(cam.undistort_points(inside)))
    assert max_px_err(cam.project(cam.unproject(inside)), inside) <= TOL_PX


def test_perspective_models_give_nan_behind_camera() -> None:
    pts = np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0], [0.1, 0.1, 2.0]])
    for name in ("radtan", "rational"):
        px = CAMERAS[name].project(pts)
        assert np.all(np.isnan(px[:2])) and np.all(np.isfinite(px[2]))
    px = CAMERAS["fisheye"].project(pts)
    assert np.all(np.isfinite(px[[0, 2]])) and np.all(np.isnan(px[1]))


# ------------------------------------------------------------------------ 7. validation
GOOD_K = make_K(1000.0, 1000.0, 959.5, 539.5)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("pinhole", W, H, GOOD_K, [0.0] * 5), "unknown lens model 'pinhole'"),
        (("opencv-radtan", W, H, GOOD_K, [0.0] * 4), "opencv-radtan needs 5 distortion coefficients, got 4"),
        (("opencv-rational", W, H, GOOD_K, [0.0] * 5),
         "opencv-rational needs 8 distortion coefficients, got 5"),
        (("opencv-fisheye", W, H, GOOD_K, [0.0] * 5),
         "opencv-fisheye needs 4 distortion coefficients, got 5"),
        (("opencv-radtan", W, H, make_K(np.nan, 1000.0, 959.5, 539.5), [0.0] * 5),
         "camera_matrix must be a finite 3x3 matrix"),
        (("opencv-radtan", W, H, GOOD_K, [0.0, np.nan, 0.0, 0.0, 0.0]),
         "distortion coefficients must be finite"),
        (("opencv-fisheye", W, H, GOOD_K, [0.0, 0.0, np.inf, 0.0]),
         "distortion coefficients must be finite"),
        (("opencv-radtan", W, H, make_K(0.0, 1000.0, 959.5, 539.5), [0.0] * 5),
         "focal lengths must be positive"),
        (("opencv-radtan", W, H, make_K(1000.0, -1000.0, 959.5, 539.5), [0.0] * 5),
         "focal lengths must be positive"),
        (("opencv-radtan", W, H, np.eye(2), [0.0] * 5), "camera_matrix must be a finite 3x3 matrix"),
        (("opencv-radtan", W, H, GOOD_K[:2], [0.0] * 5), "camera_matrix must be a finite 3x3 matrix"),
        (("opencv-radtan", W, H, GOOD_K + np.diag([0, 0, 1.0]), [0.0] * 5),
         r"camera_matrix must be \[\[fx, s, cx\]"),
        (("opencv-radtan", 0, H, GOOD_K, [0.0] * 5), "width must be a positive integer"),
        (("opencv-radtan", W, 1080.0, GOOD_K, [0.0] * 5), "height must be a positive integer"),
        (("opencv-radtan", True, H, GOOD_K, [0.0] * 5), "width must be a positive integer"),
    ],
)
def test_invalid_camera_raises(args: tuple, match: str) -> None:
    with pytest.raises(CameraModelError, match=match):
        CameraModel(*args)


@pytest.mark.parametrize("name", MODEL_CAMS)
def test_bad_point_shapes_raise(name: str) -> None:
    cam = CAMERAS[name]
    pts3 = np.ones((5, 3))
    with pytest.raises(CameraModelError, match=r"pixels must have shape \(N, 2\), got \(5, 3\)"):
        cam.undistort_points(pts3)
    with pytest.raises(CameraModelError, match=r"pixels must have shape \(N, 2\)"):
        cam.unproject(pts3)
    with pytest.raises(CameraModelError, match=r"ideal_px must have shape \(N, 2\)"):
        cam.distort_points(pts3)
    with pytest.raises(CameraModelError, match=r"points_cam must have shape \(N, 3\), got \(4, 2\)"):
        cam.project(np.ones((4, 2)))
    with pytest.raises(CameraModelError, match=r"points_cam must have shape \(N, 3\)"):
        cam.project(np.ones((2, 3, 1)))
    # a single point is accepted
    assert cam.undistort_points([960.0, 540.0]).shape == (1, 2)
    assert cam.project([0.0, 0.0, 1.0]).shape == (1, 2)


def test_from_dict_rejects_bad_blocks() -> None:
    good = CAMERAS["radtan"].to_dict()
    with pytest.raises(CameraModelError, match="must be a mapping"):
        CameraModel.from_dict([good])
    with pytest.raises(CameraModelError, match=r"missing \['distortion'\]"):
        CameraModel.from_dict({k: v for k, v in good.items() if k != "distortion"})
    with pytest.raises(CameraModelError, match="image_size must be"):
        CameraModel.from_dict({**good, "image_size": [W, H]})
    with pytest.raises(CameraModelError, match="not numeric"):
        CameraModel.from_dict({**good, "distortion": ["a", 0, 0, 0, 0]})
    with pytest.raises(CameraModelError, match="needs 5 distortion coefficients"):
        CameraModel.from_dict({**good, "distortion": [0.0] * 8})


# --------------------------------------------------------------------- 8. plain data, FOV
@pytest.mark.parametrize("name", ALL_CAMS)
def test_dict_round_trip(name: str) -> None:
    cam = CAMERAS[name]
    data = cam.to_dict()
    assert data["model"] == cam.model
    assert data["image_size"] == {"width": W, "height": H}
    assert type(data["image_size"]["width"]) is int
    assert all(type(v) is float for row in data["camera_matrix"] for v in row)
    assert all(type(v) is float for v in data["distortion"])
    assert len(data["distortion"]) == MODEL_N_COEFFS[cam.model]
    back = CameraModel.from_dict(data)
    assert back == cam
    assert hash(back) == hash(cam)
    assert back != CameraModel.from_dict({**data, "distortion": [0.0] * len(data["distortion"])})


def test_model_is_immutable() -> None:
    cam = CAMERAS["radtan"]
    with pytest.raises(ValueError, match="read-only"):
        cam.camera_matrix[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        cam.distortion[0] = 1.0
    assert set(MODELS) == {"opencv-radtan", "opencv-rational", "opencv-fisheye", "opencv-thinprism",
                           "opencv-tilted", "fisheye-radtan-thinprism"}  # tests/test_lens_models.py


@pytest.mark.parametrize("fx", [800.0, 2150.0, 5000.0])
def test_horizontal_fov_of_pinhole(fx: float) -> None:
    cam = CameraModel("opencv-radtan", W, H, make_K(fx, fx * 1.001, 959.5, 539.5), [0.0] * 5)
    assert abs(cam.horizontal_fov_deg() - math.degrees(2 * math.atan(960.0 / fx))) <= 1e-9


def test_pixel_grid_layout() -> None:
    cam = CAMERAS["radtan"]
    g = cam.pixel_grid(8, margin_px=0.5)
    assert g.shape == (241 * 136, 2)
    np.testing.assert_array_equal(g[0], [-0.5, -0.5])
    np.testing.assert_array_equal(g[1], [7.5, -0.5])  # rows then columns
    np.testing.assert_array_equal(g[-1], [W - 0.5, H - 0.5])


# ------------------------------------------------------------- 9. property: round trips
def property_grid() -> np.ndarray:
    return CameraModel("opencv-radtan", W, H, GOOD_K, [0.0] * 5).pixel_grid(40, margin_px=0.5)


PROPERTY_GRID = property_grid()


@settings(max_examples=50, deadline=None)
@given(
    fx=st.floats(1000.0, 2500.0),
    aspect=st.floats(0.995, 1.005),
    dc=st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0)),
    k1=st.floats(-0.2, 0.2),
    k2=st.floats(-0.1, 0.1),
    p1=st.floats(-1e-3, 1e-3),
    p2=st.floats(-1e-3, 1e-3),
    k3=st.floats(-0.05, 0.05),
)
def test_property_radtan_round_trip(fx, aspect, dc, k1, k2, p1, p2, k3) -> None:
    K = make_K(fx, fx * aspect, 959.5 + dc[0], 539.5 + dc[1])
    cam = CameraModel("opencv-radtan", W, H, K, [k1, k2, p1, p2, k3])
    assume(monotonic_over_image(cam.model, cam.distortion, corner_radius_normalized(cam), np.pi / 2))
    g = PROPERTY_GRID
    assert max_px_err(cam.distort_points(cam.undistort_points(g)), g) <= TOL_PX
    assert max_px_err(cam.project(cam.unproject(g)), g) <= TOL_PX


@settings(max_examples=50, deadline=None)
@given(
    fx=st.floats(800.0, 1200.0),
    aspect=st.floats(0.995, 1.005),
    dc=st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0)),
    k1=st.floats(-0.1, 0.1),
    k2=st.floats(-0.05, 0.05),
    k3=st.floats(-0.01, 0.01),
    k4=st.floats(-0.005, 0.005),
)
def test_property_fisheye_round_trip(fx, aspect, dc, k1, k2, k3, k4) -> None:
    K = make_K(fx, fx * aspect, 959.5 + dc[0], 539.5 + dc[1])
    cam = CameraModel("opencv-fisheye", W, H, K, [k1, k2, k3, k4])
    # corners must stay below 90 deg for undistort_points to be defined (else it is NaN)
    assume(monotonic_over_image(cam.model, cam.distortion, corner_radius_normalized(cam), np.pi / 2))
    g = PROPERTY_GRID
    assert max_px_err(cam.distort_points(cam.undistort_points(g)), g) <= TOL_PX
    assert max_px_err(cam.project(cam.unproject(g)), g) <= TOL_PX
