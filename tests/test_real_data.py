"""Real calibration data against published reference results (``../shared/data``).

Four data sets, each with its own reference (see each folder's ``SOURCE.md`` and
``REFERENCE_VALUES.md``):

* ``opencv_stereo_left_right``: OpenCV's sample chessboard images, OpenCV's regression values and
  Bouguet's toolbox results (detection + radtan solve);
* ``opencv_fisheye_JY_points``: real fisheye corners with OpenCV's fisheye test values
  (fisheye solve and its standard errors);
* ``zhang1998``: Zhang's own corners and his published calibration (radtan solve);
* ``opencv_charuco_tutorial``: OpenCV's ChArUco tutorial photos (ChArUco detection, partial
  detection under occlusion, radtan solve on 4 views).

The data are read in place, never copied. "Plain" below means a least-squares solve with nothing
rejected or down-weighted (``NO_REJECTION``: no robust loss, no gross-error cut), which is what
every reference did; our default options take the tails with a Huber loss and reject gross
misdetections, so those results are compared separately, with tolerances stated at each check.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dualcam_calib.calib.analysis import observed_pixels, projection_diff, uncertainty_summary
from dualcam_calib.calib.bundle import Observations, bundle_adjust, intrinsic_names, rotation_from_rotvec
from dualcam_calib.calib.covariance import intrinsics_covariance
from dualcam_calib.calib.detect import Detection, detect_images, detect_in_image
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics
from dualcam_calib.calib.lens_fit import fit_model, model_covariance, pnp_poses
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.io.targets import CharucoSpec, ChessboardSpec

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
if not DATA.is_dir():
    pytest.skip(f"real calibration data not found at {DATA}", allow_module_level=True)

#: options under which nothing is rejected or down-weighted: the plain least-squares solve of the
#: references (a Huber threshold and a gross-error cut far beyond any residual)
NO_REJECTION = {"huber_k": 1e6, "gross_sigma": 1e7, "view_rms_factor": 1e6}


def _plain(model: str) -> IntrinsicsOptions:
    return IntrinsicsOptions(model=model, **NO_REJECTION)


def _k_vector(camera: CameraModel) -> np.ndarray:
    return np.array([camera.fx, camera.fy, camera.cx, camera.cy])


def _k_l1(camera: CameraModel, K_ref: np.ndarray) -> float:
    """OpenCV's test metric: L1 norm of the camera-matrix difference."""
    return float(np.abs(np.asarray(camera.camera_matrix) - K_ref).sum())


# =============================================================== opencv_stereo_left_right
STEREO = DATA / "opencv_stereo_left_right"
STEREO_SIZE = (640, 480)
CHESSBOARD_9X6 = ChessboardSpec(10, 7, 0.03)  # 9 x 6 inner corners, 30 mm squares

# reference/REFERENCE_VALUES.md, section 1 (modules/python/test/test_calibration.py)
OPENCV_RMS = 0.196334638034  # test tolerance: abs 0.01
OPENCV_K = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
OPENCV_K_L1_TOL = 10.0
OPENCV_D = np.array([-2.81325576e-01, 2.91130406e-02, 1.21234330e-03, -1.40825372e-04,
                     1.54865844e-01])
# section 2: Bouguet's toolbox, left camera; MATLAB's cc is 1-based, subtract 1
BOUGUET_LEFT = np.array([533.00371, 533.15259591, 341.58612161 - 1, 234.25940057 - 1])


@pytest.fixture(scope="module")
def left_paths() -> list[Path]:
    paths = sorted((STEREO / "images").glob("left*.jpg"))
    assert len(paths) == 13
    return paths


@pytest.fixture(scope="module")
def left_detections(left_paths: list[Path]) -> list[Detection]:
    return detect_images(left_paths, CHESSBOARD_9X6)


@pytest.fixture(scope="module")
def left_reference_corners(left_paths: list[Path]) -> list[np.ndarray]:
    """The corners of OpenCV's own test procedure: findChessboardCorners + cornerSubPix 5x5."""
    out = []
    for p in left_paths:
        grey = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        ok, c = cv2.findChessboardCorners(grey, (9, 6))
        assert ok, p.name
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
        out.append(cv2.cornerSubPix(grey, c, (5, 5), (-1, -1), crit).reshape(-1, 2))
    return out


@pytest.fixture(scope="module")
def left_default(left_detections: list[Detection]) -> IntrinsicsResult:
    return calibrate_intrinsics(left_detections, STEREO_SIZE, IntrinsicsOptions(model="opencv-radtan"))


@pytest.fixture(scope="module")
def left_plain(left_detections: list[Detection]) -> IntrinsicsResult:
    return calibrate_intrinsics(left_detections, STEREO_SIZE, _plain("opencv-radtan"))


def test_stereo_left_detection_finds_every_board(left_detections, left_reference_corners):
    assert [d.ids.size for d in left_detections] == [54] * 13
    assert all(d.image_size == STEREO_SIZE for d in left_detections)
    # findChessboardCornersSB and the reference's findChessboardCorners + cornerSubPix are two
    # sub-pixel estimators of the same corners (SB starts from the opposite board corner, so match
    # by nearest neighbour); they agree to ~0.2 px on average, ~1.4 px at worst on these
    # 640x480 JPEGs
    for det, ref in zip(left_detections, left_reference_corners, strict=True):
        d = np.linalg.norm(ref[:, None] - det.image_points[None], axis=2)
        assert len(set(d.argmin(axis=1))) == 54  # one-to-one
        assert d.min(axis=1).mean() < 0.35, det.path.name
        assert d.min(axis=1).max() < 2.0, det.path.name


def test_stereo_left_solver_reproduces_opencv_on_reference_corners(left_paths, left_reference_corners):
    """Same corners as OpenCV's test -> our solver must give OpenCV's answer."""
    obj = CHESSBOARD_9X6.corner_points_m()
    dets = [Detection(p, STEREO_SIZE, np.arange(54), c.astype(np.float64), obj)
            for p, c in zip(left_paths, left_reference_corners, strict=True)]
    res = calibrate_intrinsics(dets, STEREO_SIZE, _plain("opencv-radtan"))
    assert res.outlier_share == 0.0
    # 1. OpenCV 5.1 on the very same corners (both minimise the same cost to convergence; we
    #    agree to ~1e-4 px in K and ~1e-7 px in RMS, so 0.01 px / 1e-5 px / 1e-4 leave margin)
    rms_cv, K_cv, D_cv, _, _ = cv2.calibrateCamera(
        [obj.astype(np.float32)] * 13, [c.astype(np.float32) for c in left_reference_corners],
        STEREO_SIZE, None, None)
    np.testing.assert_allclose(res.camera.camera_matrix, K_cv, atol=0.01)
    np.testing.assert_allclose(res.camera.distortion, D_cv.ravel(), atol=1e-4)
    assert res.rms_px == pytest.approx(rms_cv, abs=1e-5)
    # 2. the published regression values, with that test's tolerances (rms abs 0.01, K L1 < 10)
    assert abs(res.rms_px - OPENCV_RMS) < 0.01
    assert _k_l1(res.camera, OPENCV_K) < OPENCV_K_L1_TOL
    # the README's commit asserts L1(D) < 0.001; OpenCV 5.1 itself misses that here (L1 = 0.0057,
    # mostly k3 and k2, which trade against each other), and later versions of the test relaxed it
    # to 0.05; 0.01 is what an exact reproduction of the procedure achieves with margin
    assert float(np.abs(res.camera.distortion - OPENCV_D).sum()) < 0.01


def test_stereo_left_our_detector_against_opencv_reference(left_default, left_plain):
    # K: the reference test's own tolerance (L1 < 10), and per element within 1.5 px ~ 3 sigma
    # of our standard errors (sigma_f ~ 0.45 px, sigma_c ~ 0.5 px): our detector's corners differ
    # from the reference's by ~0.2 px, which moves K by ~1 px (plain) / ~0.2 px (default)
    for res in (left_default, left_plain):
        assert _k_l1(res.camera, OPENCV_K) < OPENCV_K_L1_TOL
        np.testing.assert_allclose(_k_vector(res.camera), OPENCV_K[[0, 1, 0, 1], [0, 1, 2, 2]],
                                   atol=1.5)
    # the views' spread (cluster-robust; 13 views for 9 parameters, shrunk towards the weights'
    # prediction): sigma_c ~0.9 px, sigma_f ~0.5 px - OpenCV's and Bouguet's cx differ by 1.9
    # px (test_stereo_left_against_bouguet), two of these sigmas; the weights alone said 0.5 px
    std = left_default.std()
    assert max(std["fx"], std["fy"]) < 0.6 and max(std["cx"], std["cy"]) < 1.0
    # RMS: it measures the detector's noise, not the solver (which the previous test checks to
    # 1e-5 px). Raw findChessboardCornersSB corners fit these images at ~0.256 px, the reference
    # procedure's (findChessboardCorners + cornerSubPix 5x5) at 0.196 px; the package's symmetry
    # refiner at 0.163 px (measured).
    assert left_plain.outlier_share == 0.0
    assert left_plain.rms_px < OPENCV_RMS - 0.02
    # the detector's per-corner sigmas (~0.024 px) are what the pixels support; the residual is
    # ~5x larger (lens-model misfit, board flatness, JPEG): the noise scale takes it up, so the
    # covariance is scaled to the residual, not to the detector's optimism
    assert 2.0 < left_default.fit.scale < 10.0
    # the default solve down-weights the tails and rejects only gross misdetections: none here
    assert 0.0 <= left_default.outlier_share < 0.01
    assert abs(left_default.rms_px - left_plain.rms_px) < 0.005
    assert left_default.fit.view_used.all()


def test_stereo_left_cross_validation_agrees_with_the_covariance(left_default):
    # mrcal's check for real data: two disjoint halves of the 13 views calibrated apart. Their
    # difference over what the halves' covariances predict for it checks the covariance; the
    # full solution's propagated uncertainty scaled by that ratio is what the data show, and the
    # propagated one must be within 2x of it (measured: halves differ by 0.196 px RMS where
    # 0.211 px is predicted, ratio 0.93 pooled over 4 splits; propagated 0.114 px,
    # cross-validated 0.106 px)
    cv = left_default.cross_validation
    assert cv is not None and sorted(cv.views) == [6, 7]
    prop = left_default.uncertainty.rms_px
    assert 0.5 < prop / cv.uncertainty_rms_px < 2.0
    assert left_default.headline_uncertainty_px == max(prop, cv.uncertainty_rms_px)


def test_stereo_left_against_bouguet(left_default, left_plain):
    # Bouguet: 14 views (view 10 is absent here), k3 fixed at 0, his own corner extractor. OpenCV's
    # regression K and Bouguet's differ by 1.9 px in cx and 0.2 px in f, i.e. the two reference
    # implementations disagree by ~4 of our sigmas (sigma_c ~ 0.5 px, sigma_f ~ 0.45 px). Tolerance:
    # that disagreement plus ~1 sigma on c (2.5 px) and ~3 sigma on f (1.6 px, 0.3%).
    for res in (left_default, left_plain):
        d = _k_vector(res.camera) - BOUGUET_LEFT
        assert np.all(np.abs(d[:2]) < 1.6), d
        assert np.all(np.abs(d[2:]) < 2.5), d


def test_stereo_left_auto_model(left_detections):
    res = calibrate_intrinsics(left_detections, STEREO_SIZE, IntrinsicsOptions(model="auto"))
    chosen = res.model_selection[res.camera.model]
    held = chosen.heldout_rms_px
    assert held is not None and np.isfinite(held)
    # held-out error is not below the training error, and stays at the detector's noise level
    assert chosen.train_rms_px <= held < 0.5
    assert res.camera.model in ("opencv-radtan", "opencv-rational", "opencv-fisheye")


# =============================================================== opencv_fisheye_JY_points
FISHEYE = DATA / "opencv_fisheye_JY_points"
FISHEYE_SIZE = (1280, 800)
# REFERENCE_VALUES.md (modules/calib3d/test/test_fisheye.cpp)
GOLD_K = np.array([[558.4780870585967, 0, 620.4585053962692],
                   [0, 560.5067667343917, 381.9394122875291], [0, 0, 1]])
GOLD_D = np.array([-0.00146136, -0.00329847, 0.00605742, -0.00374201])
GOLD_RMS = 0.263782587133546
# EstimateUncertainties: errors = 3 * sigma * sqrt(diag((J^T J)^-1)), i.e. THREE standard errors,
# with sigma = residual std * sqrt(2N / (2N - n_params)), the same dof correction as our sigma_px
GOLD_3SIGMA = {"fx": 1.34250246865020720, "fy": 1.36037536429654530,
               "cx": 0.92070526160049848, "cy": 0.84383585812851514,
               "k1": 0.0053379581373996041, "k2": 0.017389792901700545,
               "k3": 0.022036256089491224, "k4": 0.0094714594258908952}
GOLD_ERR_STD = (0.187475975266883, 0.185678953263995)  # per-axis residual std (ddof 1)


@pytest.fixture(scope="module")
def fisheye_detections() -> list[Detection]:
    with np.load(FISHEYE / "left_points.npz") as z:
        image_points, object_points = z["image_points"], z["object_points"]
    assert image_points.shape == (34, 48, 2) and object_points.shape == (48, 3)
    return [Detection(Path(f"view_{i:02d}"), FISHEYE_SIZE, np.arange(48), image_points[i],
                      object_points) for i in range(34)]


@pytest.fixture(scope="module")
def fisheye_plain_fit(fisheye_detections):
    obs = Observations.from_views([d.object_points for d in fisheye_detections],
                                  [d.image_points for d in fisheye_detections],
                                  [d.ids for d in fisheye_detections])
    return fit_model("opencv-fisheye", obs, FISHEYE_SIZE, _plain("opencv-fisheye"))


def test_fisheye_solution_matches_opencv(fisheye_plain_fit):
    fit = fisheye_plain_fit
    assert fit.inlier.all() and fit.view_used.all()  # nothing rejected: OpenCV's cost exactly
    cam = fit.camera
    # Same cost, both solvers converged: we land 3e-9 (relative) from goldK and 4e-8 from goldD.
    # The reference's own digits bound how tight this can be: goldD is printed to 1e-8, and the
    # test's fixture constants for the same solution differ from goldD by up to 1.8e-7. So 1e-7
    # relative on K and 1e-6 absolute on D (~ 30x our observed deviation).
    np.testing.assert_allclose(cam.camera_matrix, GOLD_K, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(cam.distortion, GOLD_D, rtol=0, atol=1e-6)
    r = fit.residuals
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    assert rms == pytest.approx(GOLD_RMS, abs=1e-6)
    np.testing.assert_allclose(r.std(axis=0, ddof=1), GOLD_ERR_STD, rtol=1e-5)


def test_fisheye_standard_errors_match_opencv(fisheye_plain_fit):
    fit = fisheye_plain_fit
    cov = intrinsics_covariance(fit.bundle, fit.sigma_px)
    std = dict(zip(intrinsic_names("opencv-fisheye"), np.sqrt(np.diag(cov)), strict=True))
    # OpenCV reports 3 sigma; with the same Jacobian (ours by central differences) and the same
    # sigma, 3 * ours matches to ~1e-7 relative; 1e-4 allows for finite-difference error
    for name, ref in GOLD_3SIGMA.items():
        assert 3 * std[name] == pytest.approx(ref, rel=1e-4), name


def test_fisheye_default_options(fisheye_detections):
    """The default path (Huber loss, gross-error cut) on real fisheye data."""
    res = calibrate_intrinsics(fisheye_detections, FISHEYE_SIZE,
                               IntrinsicsOptions(model="opencv-fisheye"))
    # no corner is a gross misdetection; the Huber loss down-weights the tails (~4% of the
    # corners, measured) instead of dropping them, which moves f by ~0.06% and c by < 0.1 px
    assert res.outlier_share == 0.0 and res.fit.view_used.all()
    assert 0.01 < float(np.mean(res.fit.weights < 0.999 * res.fit.weights.max())) < 0.10
    assert res.rms_px == pytest.approx(GOLD_RMS, abs=2e-3)
    np.testing.assert_allclose(_k_vector(res.camera), GOLD_K[[0, 1, 0, 1], [0, 1, 2, 2]],
                               rtol=1.5e-3)


def test_fisheye_views_covariance_agrees_with_cross_validation(fisheye_detections):
    # OpenCV's real fisheye corners, 34 views: the weights' covariance (one noise level, the
    # residual's) is 2.6x too small - two halves of 17 views differ by 1.28 px RMS where it
    # predicts 0.49 px (measured before issue 25). The views' own spread (cluster-robust,
    # tests/mc.py checks it is a 1-sigma) predicts the halves' difference: ratio 0.86
    res = calibrate_intrinsics(fisheye_detections, FISHEYE_SIZE,
                               IntrinsicsOptions(model="opencv-fisheye"))
    cv = res.cross_validation
    assert cv is not None and cv.views == (17, 17)
    assert 0.6 < cv.ratio < 1.4
    weights_only = uncertainty_summary(res.camera, model_covariance(res.fit), res.coverage).rms_px
    prop = res.uncertainty.rms_px
    assert 0.1 < weights_only < prop / 2 < 1.0
    assert res.headline_uncertainty_px == max(prop, cv.uncertainty_rms_px)


# =============================================================== zhang1998
ZHANG = DATA / "zhang1998"
ZHANG_SIZE = (640, 480)
INCH = 0.0254
# REFERENCE_VALUES.md: completecalibration.txt (a, c, b, u0, v0, k1, k2)
ZHANG_K = np.array([[832.5, 0.204494, 303.959], [0, 832.53, 206.585], [0, 0, 1]])
ZHANG_D = np.array([-0.228601, 0.190353, 0.0, 0.0, 0.0])  # radial only
ZHANG_T_INCH = np.array([[-3.84019, 3.65164, 12.791], [-3.71693, 3.76928, 13.1974],
                         [-2.94409, 3.77653, 14.2456], [-3.40697, 3.6362, 12.4551],
                         [-4.07238, 3.21033, 14.3441]])
ZHANG_R = np.array([
    [[0.992759, -0.026319, 0.117201], [0.0139247, 0.994339, 0.105341], [-0.11931, -0.102947, 0.987505]],
    [[0.997397, -0.00482564, 0.0719419], [0.0175608, 0.983971, -0.17746],
     [-0.0699324, 0.178262, 0.981495]],
    [[0.915213, -0.0356648, 0.401389], [-0.00807547, 0.994252, 0.106756],
     [-0.402889, -0.100946, 0.909665]],
    [[0.986617, -0.0175461, -0.16211], [0.0337573, 0.994634, 0.0977953],
     [0.159524, -0.101959, 0.981915]],
    [[0.967585, -0.196899, -0.158144], [0.191542, 0.980281, -0.0485827],
     [0.164592, 0.0167167, 0.98622]],
])
# README check: mean / max error of Zhang's own parameters per image, px
ZHANG_SELF_ERR = [(0.325, 0.775), (0.196, 0.722), (0.515, 1.096), (0.218, 0.490), (0.192, 0.533)]


@pytest.fixture(scope="module")
def zhang_detections() -> list[Detection]:
    # 64 lines x (4 corners x (X, Y)): 256 points, line i of dataN.txt <-> line i of Model.txt
    model = np.loadtxt(ZHANG / "Model.txt").reshape(-1, 2) * INCH
    obj = np.concatenate([model, np.zeros((model.shape[0], 1))], axis=1)
    assert obj.shape == (256, 3)
    return [Detection(Path(f"data{i}.txt"), ZHANG_SIZE, np.arange(256),
                      np.loadtxt(ZHANG / f"data{i}.txt").reshape(-1, 2), obj) for i in range(1, 6)]


@pytest.fixture(scope="module")
def zhang_plain(zhang_detections) -> IntrinsicsResult:
    return calibrate_intrinsics(zhang_detections, ZHANG_SIZE, _plain("opencv-radtan"))


def test_zhang_reference_reprojects_through_our_camera_model(zhang_detections):
    """Zhang's parameters (with skew) in our CameraModel reproduce his data as the README says."""
    zc = CameraModel("opencv-radtan", 640, 480, ZHANG_K, ZHANG_D)
    obs = Observations.from_views([d.object_points for d in zhang_detections],
                                  [d.image_points for d in zhang_detections])
    rv, tv = pnp_poses(zc, obs)
    res = bundle_adjust(zc, rv, tv, obs, fix_intrinsics=True)
    err = np.linalg.norm(res.residuals, axis=1)
    for v, (mean, worst) in enumerate(ZHANG_SELF_ERR):
        sel = obs.view == v
        assert err[sel].mean() == pytest.approx(mean, abs=2e-3)
        assert err[sel].max() == pytest.approx(worst, abs=2e-3)
    # and the poses fitted with his intrinsics are his poses (t to 1e-3 inch)
    np.testing.assert_allclose(res.tvecs / INCH, ZHANG_T_INCH, atol=1e-3)


def test_zhang_intrinsics(zhang_plain):
    res = zhang_plain
    cam, std = res.camera, res.std()
    assert res.outlier_share == 0.0
    assert res.rms_px < 0.4  # Zhang's own parameters give mean errors of 0.19..0.52 px
    # f: 0.5% (4.2 px) ~ 3 of our sigmas (sigma_f ~ 1.47 px); we are within 0.4 px. Zhang's skew of
    # 0.2 px (we fix 0) is too small to move f.
    assert cam.fx == pytest.approx(ZHANG_K[0, 0], rel=5e-3)
    assert cam.fy == pytest.approx(ZHANG_K[1, 1], rel=5e-3)
    assert 1.0 < std["fx"] < 2.0 and 1.0 < std["fy"] < 2.0
    # c: 3 px. Our sigma_c ~ 0.75 px, but our radtan also frees p1, p2 (Zhang: none), and p1 ~ 1e-3
    # trades with v0: we get v0 = 208.6, 2 px from 206.585 (OpenCV with ZERO_TANGENT_DIST | FIX_K3
    # gives 206.4). The pixel-origin convention of the data (0- or 1-based) is not stated either.
    assert abs(cam.cx - ZHANG_K[0, 2]) < 3.0
    assert abs(cam.cy - ZHANG_K[1, 2]) < 3.0
    # k1, k2: within 3 of our sigmas (we also fit k3, which trades with k2: sigma_k2 ~ 0.14)
    assert abs(cam.distortion[0] - ZHANG_D[0]) < 3 * std["k1"]
    assert abs(cam.distortion[1] - ZHANG_D[1]) < 3 * std["k2"]
    assert abs(cam.distortion[0] - ZHANG_D[0]) < 0.01
    # the whole lens, compared where it was observed: after the best-fit rotation the two cameras
    # place the observed pixels 0.11 px rms / 0.28 px max apart (the coefficients trade against
    # each other, the lens they describe does not); 0.25 / 0.6 px, about twice that
    zc = CameraModel("opencv-radtan", 640, 480, ZHANG_K, ZHANG_D)
    diff, _ = projection_diff(cam, zc, res.observations.image_points)
    assert float(np.sqrt(np.mean(np.sum(diff**2, axis=1)))) < 0.25
    assert float(np.linalg.norm(diff, axis=1).max()) < 0.6


def test_zhang_poses(zhang_plain):
    fit = zhang_plain.fit
    R = rotation_from_rotvec(fit.rvecs)
    for v in range(5):
        dR = R[v] @ ZHANG_R[v].T
        angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert angle < 0.5, v
    # our 2 px shift of v0 moves the board by ~2 / 832 * 13 in ~ 0.03 in; 0.1 in (0.7% of the
    # distance) covers it and the 0.1% difference in f
    np.testing.assert_allclose(fit.tvecs / INCH, ZHANG_T_INCH, atol=0.1)


# =============================================================== opencv_charuco_tutorial
CHARUCO = DATA / "opencv_charuco_tutorial"
CHARUCO_SIZE = (640, 480)
CHARUCO_SPEC = CharucoSpec(5, 7, 0.04, 0.02, "DICT_6X6_250")
# reference/tutorial_camera_charuco.yml
TUTORIAL_K = np.array([[452.51072219637672, 0, 317.70297317353277],
                       [0, 456.76707935146891, 277.75155919135995], [0, 0, 1]])
TUTORIAL_D = np.array([1.2136925618707872e-01, -1.0854664722560681e+00, 1.1786843796668460e-04,
                       -4.6240686046485508e-04, 2.9542589406810080e+00])
TUTORIAL_RMS = 0.18234905535936044
# SOURCE.md: OpenCV 5.1 CharucoDetector + plain calibrateCamera on the same 4 photos
OPENCV51_RMS, OPENCV51_FX, OPENCV51_FY = 0.188, 457.3, 461.3


@pytest.fixture(scope="module")
def charuco_paths() -> list[Path]:
    return [CHARUCO / "images" / f"img_{i:02d}.jpg" for i in range(4)]


@pytest.fixture(scope="module")
def charuco_detections(charuco_paths) -> list[Detection]:
    return detect_images(charuco_paths, CHARUCO_SPEC)


def _grey(name: str) -> np.ndarray:
    img = cv2.imread(str(CHARUCO / "images" / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None, name
    return img


def _homography_residual(ids: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    board = CHARUCO_SPEC.corner_points_m()[ids][:, :2]
    H, _ = cv2.findHomography(board, pixels)
    pred = cv2.perspectiveTransform(board.reshape(-1, 1, 2), H).reshape(-1, 2)
    return np.linalg.norm(pred - pixels, axis=1)


def test_charuco_all_boards_found(charuco_detections):
    assert [d.ids.size for d in charuco_detections] == [24] * 4  # 4 x 6 inner corners each
    for d in charuco_detections:
        np.testing.assert_array_equal(d.ids, np.arange(24))
        # a 0.04 m board seen from ~0.3 m with mild distortion: a homography fits within 1 px
        assert _homography_residual(d.ids, d.image_points).max() < 1.0


def test_charuco_markers_match_opencv_gold():
    gold = np.loadtxt(CHARUCO / "reference" / "choriginal_marker_corners.txt")
    gold_ids, gold_px = gold[:, 0].astype(int), gold[:, 1:].reshape(-1, 4, 2)
    grey = _grey("choriginal.jpg")
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(grey)
    found = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    assert sorted(found) == sorted(gold_ids.tolist()) == list(range(17))
    for i, px in zip(gold_ids, gold_px, strict=True):
        assert np.abs(found[i] - px).max() <= 1.0, i  # the gold file's tolerance
    # our ChArUco corners against the gold marker corners: a homography from the 68 gold marker
    # corners (board coordinates from the board itself) predicts every chessboard corner to 1 px
    board = CHARUCO_SPEC.board()
    marker_obj = {int(i): np.asarray(o, np.float64)[:, :2]
                  for i, o in zip(board.getIds().ravel(), board.getObjPoints(), strict=True)}
    H, _ = cv2.findHomography(np.concatenate([marker_obj[i] for i in gold_ids]),
                              gold_px.reshape(-1, 2))
    ids, pixels, _ = detect_in_image(grey, CHARUCO_SPEC)
    assert ids.size == 24
    pred = cv2.perspectiveTransform(
        CHARUCO_SPEC.corner_points_m()[ids][:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
    assert np.linalg.norm(pred - pixels, axis=1).max() < 1.0


def test_charuco_occluded_board_gives_partial_detection():
    ids, pixels, _ = detect_in_image(_grey("chocclusion_original.jpg"), CHARUCO_SPEC)
    # 16 of the 24 corners are found with OpenCV 5.1 (the hand hides the rest); a partial view must
    # neither vanish nor invent corners
    assert 12 <= ids.size < 24
    assert len(np.unique(ids)) == ids.size and ids.min() >= 0 and ids.max() < 24
    assert _homography_residual(ids, pixels).max() < 1.0


def _tutorial_diff_px(res) -> float:
    """RMS projection difference (px) of ``res.camera`` to the tutorial's camera, rotation fitted."""
    ref = CameraModel("opencv-radtan", *CHARUCO_SIZE, TUTORIAL_K, TUTORIAL_D)
    diff, _ = projection_diff(res.camera, ref, observed_pixels(res.camera, res.coverage))
    return float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))


def test_charuco_calibration_against_tutorial(charuco_detections):
    # 4 views only: our standard errors are sigma_f ~ 20 px (4.4%), sigma_cx ~ 1.5 px,
    # sigma_cy ~ 15 px, so f within 3% is already ~0.7 sigma, and k2, k3 are not comparable
    # (the README says so).
    plain = calibrate_intrinsics(charuco_detections, CHARUCO_SIZE, _plain("opencv-radtan"))
    assert plain.outlier_share == 0.0
    std = plain.std()
    assert 5 < std["fx"] < 30  # weakly constrained, as expected
    # 4 views: f and c trade against the free k3 and the tangential terms, so the single
    # parameters of two estimates from different corners differ by up to a few sigma (measured
    # with the symmetry refiner's corners: f +11.8 / +4.7 px (1.2 / 0.5 sigma), cx +1.1 px
    # (1.3 sigma), cy -20.9 px (3.4 sigma)); the whole camera is compared by its projection
    # difference to the tutorial's (after the best-fit rotation): two independent 4-view
    # estimates differ by ~sqrt(2) x our predicted uncertainty (measured 1.98 px, predicted 2.40)
    assert abs(plain.camera.fx - TUTORIAL_K[0, 0]) < 3 * std["fx"]
    assert abs(plain.camera.fy - TUTORIAL_K[1, 1]) < 3 * std["fy"]
    assert abs(plain.camera.cx - TUTORIAL_K[0, 2]) < 3 * std["cx"]
    assert abs(plain.camera.cy - TUTORIAL_K[1, 2]) < 4 * std["cy"]
    assert _tutorial_diff_px(plain) < 2 * np.sqrt(2) * plain.uncertainty.rms_px
    # our detector refines OpenCV's ChArUco corners by their point symmetry: the views fit at
    # ~0.177 px, against 0.188 px with OpenCV's own corners (SOURCE.md's OpenCV 5.1 run)
    assert plain.rms_px < OPENCV51_RMS - 0.005
    assert abs(plain.rms_px - TUTORIAL_RMS) < 0.02
    # too few views to split into two calibratable halves: the cross-validation says so
    assert "too few" in plain.cross_validation.skipped
    # the default options (Huber loss, gross-error cut) reject none of the corners here
    default = calibrate_intrinsics(charuco_detections, CHARUCO_SIZE,
                                   IntrinsicsOptions(model="opencv-radtan"))
    dstd = default.std()
    assert default.outlier_share < 0.05
    assert abs(default.camera.fx - TUTORIAL_K[0, 0]) < 3 * dstd["fx"]
    assert abs(default.camera.fy - TUTORIAL_K[1, 1]) < 3 * dstd["fy"]
    assert _tutorial_diff_px(default) < 2 * np.sqrt(2) * default.uncertainty.rms_px
    assert abs(default.rms_px - TUTORIAL_RMS) < 0.05


def test_charuco_unrefined_corners_reproduce_opencv(charuco_paths):
    """OpenCV's own ChArUco corners (refine=False) through our solver: SOURCE.md's OpenCV 5.1 run."""
    dets = detect_images(charuco_paths, CHARUCO_SPEC, refine=False)
    res = calibrate_intrinsics(dets, CHARUCO_SIZE, _plain("opencv-radtan"))
    # SOURCE.md gives 3-4 digits: rms 0.188, fx 457.3, fy 461.3
    assert res.rms_px == pytest.approx(OPENCV51_RMS, abs=1e-3)
    assert res.camera.fx == pytest.approx(OPENCV51_FX, abs=0.1)
    assert res.camera.fy == pytest.approx(OPENCV51_FY, abs=0.1)
    # and the tutorial's (older OpenCV, other detector parameters): f within 1.5%, rms 0.01 px
    assert res.camera.fx == pytest.approx(TUTORIAL_K[0, 0], rel=0.015)
    assert res.camera.fy == pytest.approx(TUTORIAL_K[1, 1], rel=0.015)
    assert abs(res.rms_px - TUTORIAL_RMS) < 0.01
