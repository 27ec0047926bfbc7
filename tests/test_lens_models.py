"""The lens models outside the radtan / rational / Kannala-Brandt families (issue 26).

``opencv-thinprism`` (12 coefficients) and ``opencv-tilted`` (14) against OpenCV's own
``projectPoints`` / ``undistortPoints``; ``fisheye-radtan-thinprism`` against pycolmap's
``RAD_TAN_THIN_PRISM_FISHEYE`` (with its radial k4 = k5 = 0; COLMAP's pixel origin is ours + 0.5)
and against the decentred fisheye of ``shared/tools/rigsim``. pycolmap has no tilted-sensor
model, and no model of its own holds OpenCV's thin prism (FULL_OPENCV stops at k6): it checks
the 12/14-coefficient code paths where they reduce to FULL_OPENCV.

Measured when this file was written (opencv 5.1.0, pycolmap 4.2.1), max over the image grids:
    * project vs cv2.projectPoints (12, 14 coefficients): <= 9.1e-13 px;
    * project vs pycolmap img_from_cam (fisheye-radtan-thinprism): <= 9.1e-13 px;
    * our round trips (undistort/distort, unproject/project): <= 2.2e-10 px;
    * cv2.undistortPoints (200 iterations, eps 1e-15) vs ours: <= 2.3e-10 px;
    * pycolmap cam_from_img vs ours: see PYCOLMAP_UNDISTORT_BOUND_PX.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from test_camera import CORNERS, H, W, make_K

from dualcam_calib.calib.bundle import intrinsic_names
from dualcam_calib.errors import CameraModelError
from dualcam_calib.geometry.camera import DISTORTION_NAMES, MODEL_N_COEFFS, CameraModel
from dualcam_calib.geometry.distortion_terms import tilt_matrices
from dualcam_calib.geometry.monotonic import check_monotonic

TOL_PX = 1e-9
PRISM = [3e-3, -1.5e-3, -2e-3, 1e-3]
RATIONAL_WIDE = [0.3, -0.1, 5e-4, -3e-4, 0.01, 0.42, -0.05, 0.02]  # test_camera's "rational"
NARROW = [-0.11, 0.09, 4e-4, -2.5e-4, -0.03, 0.02, -0.01, 0.005]

NEW_CAMERAS: dict[str, CameraModel] = {
    # a ~49 deg lens behind a windshield: thin prism
    "thinprism": CameraModel("opencv-thinprism", W, H, make_K(2150.0, 2147.6, 961.3, 538.7),
                             [*NARROW, *PRISM]),
    # ~73 deg, strong rational radial and thin prism
    "thinprism-wide": CameraModel("opencv-thinprism", W, H, make_K(1400.0, 1398.0, 958.2, 541.6),
                                  [*RATIONAL_WIDE, 2e-3, -5e-4, -1.5e-3, 4e-4]),
    # the sensor tilted by ~1 deg against the lens
    "tilted": CameraModel("opencv-tilted", W, H, make_K(2150.0, 2147.6, 961.3, 538.7),
                          [*NARROW, *PRISM, 0.02, -0.015]),
    "tilted-wide": CameraModel("opencv-tilted", W, H, make_K(1400.0, 1398.0, 958.2, 541.6),
                               [*RATIONAL_WIDE, 2e-3, -5e-4, -1.5e-3, 4e-4, 0.01, 0.03]),
    # a decentred 125 deg fisheye (test_camera's "fisheye" + tangential and prism terms)
    "fisheye-rtp": CameraModel("fisheye-radtan-thinprism", W, H, make_K(866.0, 865.2, 961.7, 538.9),
                               [0.02, -0.01, 0.003, -0.0005, 1.5e-4, -1e-4, 4e-4, -2e-4, 6e-4, 2e-4]),
    # strong Kannala-Brandt terms (test_camera's "fisheye-strong125"), stronger decentring
    "fisheye-rtp-strong": CameraModel(
        "fisheye-radtan-thinprism", W, H, make_K(958.0, 957.4, 960.4, 539.1),
        [-0.05, -0.02, 0.006, -0.002, 6e-4, -4e-4, 1e-3, -3e-4, -8e-4, 2e-4]),
}
PERSPECTIVE = [n for n, c in NEW_CAMERAS.items() if not c.is_fisheye]
FISHEYE = [n for n, c in NEW_CAMERAS.items() if c.is_fisheye]


def max_px_err(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    return float(np.max(np.abs(a - b)))


def colmap_camera(cam: CameraModel) -> pycolmap.Camera:
    """pycolmap's camera for ``cam``: RAD_TAN_THIN_PRISM_FISHEYE (``k0..k3, k4 = k5 = 0, p0 =
    our p2, p1 = our p1, s0..s3``) or, for a perspective camera without prism and tilt terms,
    FULL_OPENCV; COLMAP's principal point is ours + 0.5."""
    K, d = cam.camera_matrix, [float(v) for v in cam.distortion]
    head = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    if cam.model == "fisheye-radtan-thinprism":
        k1, k2, k3, k4, p1, p2, s1, s2, s3, s4 = d
        return pycolmap.Camera(model="RAD_TAN_THIN_PRISM_FISHEYE", width=cam.width,
                               height=cam.height,
                               params=[*head, k1, k2, k3, k4, 0.0, 0.0, p2, p1, s1, s2, s3, s4])
    assert not any(d[8:]), "FULL_OPENCV has no prism or tilt terms"
    return pycolmap.Camera(model="FULL_OPENCV", width=cam.width, height=cam.height,
                           params=[*head, *d[:8]])


def opencv_project(cam: CameraModel, pts: np.ndarray) -> np.ndarray:
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.camera_matrix, cam.opencv_distortion())
    return out[:, 0, :]


def rays_over_image(cam: CameraModel, step_px: float = 8.0, margin_px: float = 0.5
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A pixel grid over the image (border included) and its rays, at depths of 0.5-50 m."""
    g = cam.pixel_grid(step_px, margin_px=margin_px)
    depth = np.random.default_rng(3).uniform(0.5, 50.0, (g.shape[0], 1))
    return g, cam.unproject(g) * depth


# ------------------------------------------------------------------ the lenses themselves
@pytest.mark.parametrize("name", NEW_CAMERAS)
def test_catalog_lenses_are_monotonic_and_plain_data(name: str) -> None:
    cam = NEW_CAMERAS[name]
    assert check_monotonic(cam).ok
    data = cam.to_dict()
    assert len(data["distortion"]) == MODEL_N_COEFFS[cam.model] == len(DISTORTION_NAMES[cam.model])
    back = CameraModel.from_dict(data)
    assert back == cam and hash(back) == hash(cam)
    assert intrinsic_names(cam.model) == ("fx", "fy", "cx", "cy", *DISTORTION_NAMES[cam.model])


def test_fields_of_view_and_families() -> None:
    assert NEW_CAMERAS["fisheye-rtp"].horizontal_fov_deg() == pytest.approx(125.0, abs=0.5)
    assert NEW_CAMERAS["thinprism"].horizontal_fov_deg() == pytest.approx(49.0, abs=0.5)
    assert NEW_CAMERAS["fisheye-rtp"].is_fisheye and not NEW_CAMERAS["tilted"].is_fisheye
    assert DISTORTION_NAMES["opencv-tilted"][-2:] == ("tauX", "tauY")
    assert DISTORTION_NAMES["fisheye-radtan-thinprism"] == (
        "k1", "k2", "k3", "k4", "p1", "p2", "s1", "s2", "s3", "s4")


@pytest.mark.parametrize(("model", "n"), [("opencv-thinprism", 12), ("opencv-tilted", 14),
                                          ("fisheye-radtan-thinprism", 10)])
def test_wrong_coefficient_counts_are_refused(model: str, n: int) -> None:
    with pytest.raises(CameraModelError, match=f"{model} needs {n} distortion coefficients, got 8"):
        CameraModel(model, W, H, make_K(1000.0, 1000.0, 959.5, 539.5), [0.0] * 8)


def test_opencv_distortion_shapes() -> None:
    assert NEW_CAMERAS["thinprism"].opencv_distortion().shape == (1, 12)
    assert NEW_CAMERAS["tilted"].opencv_distortion().shape == (1, 14)
    with pytest.raises(CameraModelError, match="no OpenCV equivalent"):
        NEW_CAMERAS["fisheye-rtp"].opencv_distortion()


def test_tilt_matrix_is_opencvs() -> None:
    """T from tilt_matrices maps like OpenCV: a pure tilt (all other coefficients 0) projects
    (x, y, 1) to T (x, y, 1) dehomogenised; dT/dtau by central differences."""
    tx, ty = 0.03, -0.02
    T, dx, dy = tilt_matrices(tx, ty)
    pts = np.array([[0.1, -0.2, 1.0], [0.3, 0.25, 1.0], [-0.4, 0.05, 1.0]])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.eye(3), np.r_[np.zeros(12), tx, ty])
    v = pts @ T.T
    np.testing.assert_allclose(v[:, :2] / v[:, 2:], ref[:, 0], rtol=0, atol=1e-15)
    for d, (ex, ey) in ((dx, (1e-6, 0)), (dy, (0, 1e-6))):
        num = (tilt_matrices(tx + ex, ty + ey)[0] - tilt_matrices(tx - ex, ty - ey)[0]) / 2e-6
        np.testing.assert_allclose(d, num, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ against OpenCV
@pytest.mark.parametrize("name", PERSPECTIVE)
def test_project_matches_opencv_over_the_image(name: str) -> None:
    cam = NEW_CAMERAS[name]
    g, pts = rays_over_image(cam)
    ref = opencv_project(cam, pts)
    assert max_px_err(cam.project(pts), ref) <= TOL_PX
    # OpenCV's projection of our rays lands on the pixels they came from
    assert max_px_err(ref, g) <= TOL_PX
    # and beyond the image: points up to 20% outside its undistorted extent
    rng = np.random.default_rng(5)
    ext = np.abs(pts[:, :2] / pts[:, 2:]).max(axis=0) * 1.2
    far = np.column_stack([rng.uniform(-ext, ext, (2000, 2)), np.ones(2000)]) * rng.uniform(1, 9, (2000, 1))
    assert max_px_err(cam.project(far), opencv_project(cam, far)) <= TOL_PX


@pytest.mark.parametrize("name", PERSPECTIVE)
def test_undistort_matches_strict_opencv(name: str) -> None:
    cam = NEW_CAMERAS[name]
    g = cam.pixel_grid(8, margin_px=0.5)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ref = cv2.undistortPoints(g[:, None, :], cam.camera_matrix, cam.opencv_distortion(),
                              P=cam.camera_matrix, criteria=crit)[:, 0, :]
    xy = cam.normalized_from_ideal(ref)
    converged = np.all(np.abs(opencv_project(cam, np.column_stack([xy, np.ones(len(xy))])) - g)
                       <= 1e-9, axis=1)
    assert converged.mean() >= 0.99  # measured: OpenCV converges on every grid point
    assert max_px_err(cam.undistort_points(g)[converged], ref[converged]) <= TOL_PX


@pytest.mark.parametrize("name", ["thinprism-wide", "tilted-wide"])
def test_long_vectors_reduce_to_full_opencv(name: str) -> None:
    """With the prism and tilt terms zero, the 12/14-coefficient paths are pycolmap's FULL_OPENCV."""
    base = NEW_CAMERAS[name]
    D = base.distortion.copy()
    D[8:] = 0.0
    cam = CameraModel(base.model, W, H, base.camera_matrix, D)
    g, pts = rays_over_image(cam)
    col = colmap_camera(cam)
    assert max_px_err(np.asarray(col.img_from_cam(pts)) - 0.5, g) <= TOL_PX
    assert max_px_err(cam.project(pts), np.asarray(col.img_from_cam(pts)) - 0.5) <= TOL_PX


# ------------------------------------------------------------------ against pycolmap
# pycolmap's cam_from_img iterates to a tolerance of its own, coarser than ours: measured over
# pixel_grid(8, 0.5) as |ours - pycolmap| in normalized units times fx, 4.3e-9 (fisheye-rtp) and
# 1.3e-6 (fisheye-rtp-strong, 75-80 deg off axis in the corners, where d(normalized)/d(pixel) is
# ~20x its centre value); pushed through our forward model its answer lands within 4.8e-8 px
# of the pixel (ours: 2.2e-10 px).
PYCOLMAP_UNDISTORT_BOUND_PX = {"fisheye-rtp": 1e-8, "fisheye-rtp-strong": 5e-6}


@pytest.mark.parametrize("name", FISHEYE)
def test_pycolmap_both_ways_over_the_image(name: str) -> None:
    cam, col = NEW_CAMERAS[name], colmap_camera(NEW_CAMERAS[name])
    g, pts = rays_over_image(cam)
    ref = np.asarray(col.img_from_cam(pts)) - 0.5
    assert max_px_err(cam.project(pts), ref) <= TOL_PX
    assert max_px_err(ref, g) <= TOL_PX
    # rays out to 89 deg from the axis, beyond the image's corners (COLMAP's fisheyes take the
    # angle as atan(r / z), so z must stay positive)
    rng = np.random.default_rng(6)
    th, ph = np.radians(rng.uniform(0, 89.0, 3000)), rng.uniform(-np.pi, np.pi, 3000)
    rays = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1) * 3.0
    assert max_px_err(cam.project(rays), np.asarray(col.img_from_cam(rays)) - 0.5) <= TOL_PX
    # and back: pycolmap's undistortion against ours
    back = np.asarray(col.cam_from_img(g + 0.5))
    assert max_px_err(cam.normalized_from_ideal(cam.undistort_points(g)), back) * cam.fx <= (
        PYCOLMAP_UNDISTORT_BOUND_PX[name])
    assert max_px_err(cam.distort_points(cam.ideal_from_normalized(back)), g) <= 1e-7


# ------------------------------------------------------------------ round trips
@pytest.mark.parametrize("name", NEW_CAMERAS)
def test_round_trips_over_whole_image(name: str) -> None:
    cam = NEW_CAMERAS[name]
    g = cam.pixel_grid(4, margin_px=0.5)
    ideal = cam.undistort_points(g)
    assert max_px_err(cam.distort_points(ideal), g) <= TOL_PX
    rays = cam.unproject(g)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-14)
    assert max_px_err(cam.project(rays), g) <= TOL_PX
    # ideal pixels of the strong fisheye's corners lie ~3500 px off the centre, where one
    # distorted pixel is ~10 ideal ones: there the same precision reads 1e-8 ideal px
    assert max_px_err(cam.undistort_points(cam.distort_points(ideal)), ideal) <= 10 * TOL_PX
    assert max_px_err(rays[:, :2] / rays[:, 2:], cam.normalized_from_ideal(ideal)) * cam.fx <= 10 * TOL_PX


def test_decentred_fisheye_beyond_90_degrees() -> None:
    """The fisheye paths: rays beyond 90 deg project and unproject, undistortion is NaN there."""
    D = [0.01, -0.002, 0.0, 0.0, 2e-4, -1e-4, 3e-4, 0.0, -2e-4, 0.0]
    cam = CameraModel("fisheye-radtan-thinprism", W, H, make_K(520.0, 520.0, 959.5, 539.5), D)
    assert check_monotonic(cam).ok
    rays = cam.unproject(CORNERS)
    assert np.all(rays[:, 2] < 0)  # the corners are beyond 90 deg
    assert max_px_err(cam.project(rays), CORNERS) <= TOL_PX
    assert np.all(np.isnan(cam.undistort_points(CORNERS)))
    assert np.all(np.isfinite(cam.project([[0.3, 0.2, -1.0]])))
    assert np.all(np.isnan(cam.project([[0.0, 0.0, -1.0]])))
    centre = np.array([[959.5, 539.5], [300.0, 539.5]])
    assert max_px_err(cam.distort_points(cam.undistort_points(centre)), centre) <= TOL_PX


def test_perspective_new_models_give_nan_behind_the_camera() -> None:
    for name in PERSPECTIVE:
        px = NEW_CAMERAS[name].project([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0], [0.1, 0.1, 2.0]])
        assert np.all(np.isnan(px[:2])) and np.all(np.isfinite(px[2]))


def test_a_folding_prism_is_found() -> None:
    """A thin-prism term large enough to fold the image is caught by check_monotonic."""
    cam = NEW_CAMERAS["thinprism-wide"]
    D = cam.distortion.copy()
    D[8] = -0.6
    mono = check_monotonic(CameraModel(cam.model, W, H, cam.camera_matrix, D))
    assert not mono.ok and mono.fold_at_px is not None


# ------------------------------------------------------------------ rigsim's decentred fisheye
RIGSIM = Path(__file__).resolve().parents[2] / "shared" / "tools" / "rigsim"


@pytest.mark.skipif(not (RIGSIM / "rigsim.py").exists(), reason="shared/tools/rigsim not present")
def test_rigsim_fisheye_t_is_this_model_and_not_colmaps_thin_prism_fisheye() -> None:
    """rigsim's ``fisheye_t`` (cv2.fisheye.projectPoints, then Brown's p1 p2 on the KB point)
    is fisheye-radtan-thinprism with s = 0, to rounding. COLMAP's THIN_PRISM_FISHEYE with the
    same k, p1, p2 is not: it applies p1, p2 to the equidistant point before the radial
    polynomial, which moves the image by up to 0.011 px with this mild lens (measured; it grows
    with the radial terms), far above rounding: why the model is COLMAP's
    RAD_TAN_THIN_PRISM_FISHEYE instead."""
    sys.path.insert(0, str(RIGSIM))
    try:
        import rigsim
    finally:
        sys.path.remove(str(RIGSIM))
    k, p = [0.02, -0.013, 0.004, -0.0011], [1.5e-4, -1e-4]  # rigsim's default KB4, issue 26's p
    K = make_K(880.0, 879.6, 958.2, 541.3)
    truth = rigsim.Cam("fisheye_t", K, np.array([*k, *p]))
    cam = CameraModel("fisheye-radtan-thinprism", W, H, K, [*k, *p, 0.0, 0.0, 0.0, 0.0])
    g, pts = rays_over_image(cam)
    assert max_px_err(truth.project(pts), g) <= TOL_PX
    assert max_px_err(cam.project(pts), truth.project(pts)) <= TOL_PX
    # rigsim's own inverse (fixed-point iteration, then cv2.fisheye.undistortPoints) agrees
    xy = truth.undistort(g)
    assert max_px_err(xy, pts[:, :2] / pts[:, 2:]) * cam.fx <= 1e-6
    tpf = pycolmap.Camera(model="THIN_PRISM_FISHEYE", width=W, height=H,
                          params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5,
                                  k[0], k[1], p[0], p[1], k[2], k[3], 0.0, 0.0])
    other = np.asarray(tpf.img_from_cam(pts)) - 0.5
    gap = float(np.max(np.linalg.norm(other - g, axis=1)))
    assert 5e-3 < gap < 0.05, gap
