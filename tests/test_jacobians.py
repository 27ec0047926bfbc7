"""The bundle adjustment's analytic Jacobians against OpenCV's and against central differences.

``CameraModel.project_with_jacobians`` and the bundle's block Jacobian (intrinsics, then per
view rvec and tvec) must equal what ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``
return for the same model (their Jacobians are analytic too, written apart from ours; the 12-
and 14-coefficient models included, their tilt derivatives too), every model's (also
``fisheye-radtan-thinprism``, which OpenCV lacks) must equal central differences, and the rig
Jacobian (two cameras, the rig transform, one pose per instant) must equal central
differences of the rig residual.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from jacobians import assert_block_jacobian
from test_camera import CAMERAS as OLD_CAMERAS
from test_lens_models import NEW_CAMERAS

from dualcam_calib.calib import block_solver, rig_bundle
from dualcam_calib.calib.bundle import Observations, bundle_adjust, free_intrinsics, project_views
from dualcam_calib.calib.rig_bundle import rig_bundle_adjust
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.poses import rotated_jacobian, rotation_from_rotvec

SEED = 7
CAMERAS = {**OLD_CAMERAS, **NEW_CAMERAS}


def _points(camera: CameraModel, rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """Camera-frame points spread over the whole image (and a little beyond), 1-6 m away."""
    px = rng.uniform([-40, -40], [camera.width + 40, camera.height + 40], (n, 2))
    rays = camera.unproject(px)
    return rays * rng.uniform(1.0, 6.0, (n, 1))


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_projection_jacobians_equal_central_differences(name: str) -> None:
    cam = CAMERAS[name]
    rng = np.random.default_rng(SEED)
    P = _points(cam, rng)
    P[0] = [0.0, 0.0, 2.0]  # on the optical axis, where the fisheye formula has its limit
    pix, J_point, J_intr = cam.project_with_jacobians(P)
    np.testing.assert_allclose(pix, cam.project(P), rtol=0, atol=1e-9)
    num = np.zeros_like(J_point)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        num[:, :, k] = (cam.project(P + e) - cam.project(P - e)) / 2e-6
    scale = np.abs(num).max()
    assert np.abs(num - J_point).max() < 1e-6 * scale
    theta = np.concatenate([[cam.fx, cam.fy, cam.cx, cam.cy], cam.distortion])
    skew = cam.camera_matrix[0, 1]
    for k in range(theta.size):
        h = 1e-5 * max(abs(theta[k]), 1e-2)
        plus, minus = theta.copy(), theta.copy()
        plus[k] += h
        minus[k] -= h
        cams = [CameraModel(cam.model, cam.width, cam.height,
                            [[t[0], skew, t[2]], [0, t[1], t[3]], [0, 0, 1]], t[4:]) for t in (plus, minus)]
        d = (cams[0].project(P) - cams[1].project(P)) / (2 * h)
        col = J_intr[:, :, k]
        assert np.abs(d - col).max() <= 1e-6 * max(np.abs(col).max(), 1.0), (name, k)


def test_projection_jacobian_rows_are_nan_where_a_point_does_not_project() -> None:
    cam = CAMERAS["radtan"]
    pix, J_point, J_intr = cam.project_with_jacobians([[0.1, 0.2, -1.0], [0.1, 0.2, 1.0]])
    assert np.isnan(pix[0]).all() and np.isnan(J_point[0]).all() and np.isnan(J_intr[0]).all()
    assert np.isfinite(pix[1]).all() and np.isfinite(J_point[1]).all() and np.isfinite(J_intr[1]).all()


def test_rotated_jacobian_equals_central_differences() -> None:
    rng = np.random.default_rng(SEED)
    r = rng.normal(size=(40, 3)) * rng.uniform(0.0, 3.0, (40, 1))
    r[0], r[1] = 0.0, 1e-13  # the identity, and just beside it
    u = rng.normal(size=(40, 3))
    R = rotation_from_rotvec(r)
    J = rotated_jacobian(r, R, np.einsum("nij,nj->ni", R, u), np.arange(40))
    num = np.zeros_like(J)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        num[:, :, k] = (np.einsum("nij,nj->ni", rotation_from_rotvec(r + e), u)
                        - np.einsum("nij,nj->ni", rotation_from_rotvec(r - e), u)) / 2e-6
    assert np.abs(num - J).max() < 1e-8


def _board() -> np.ndarray:
    g = np.stack(np.meshgrid(np.arange(9), np.arange(6)), -1).reshape(-1, 2) * 0.06
    return np.concatenate([g - g.mean(0), np.zeros((g.shape[0], 1))], axis=1)


def _views(camera: CameraModel, rng: np.random.Generator, n_views: int = 5
           ) -> tuple[np.ndarray, np.ndarray, Observations]:
    obj = _board()
    rv = rng.normal(size=(n_views, 3)) * 0.4
    tv = np.column_stack([rng.uniform(-0.3, 0.3, (n_views, 2)), rng.uniform(1.0, 2.5, n_views)])
    fake = Observations.from_views([obj] * n_views, [np.zeros((len(obj), 2))] * n_views)
    img = project_views(camera, rv, tv, fake) + rng.normal(0, 0.2, (fake.view.size, 2))
    return rv, tv, Observations.from_views([obj] * n_views, list(img.reshape(n_views, -1, 2)))


@pytest.mark.parametrize("name", ["radtan", "rational", "fisheye", "fisheye-strong125", "thinprism",
                                  "tilted", "tilted-wide"])
def test_bundle_jacobian_equals_opencv(name: str) -> None:
    cam = CAMERAS[name]
    if cam.camera_matrix[0, 1] != 0:
        pytest.skip("the solver holds skew at zero")
    rng = np.random.default_rng(SEED)
    rv, tv, obs = _views(cam, rng)
    res = bundle_adjust(cam, rv, tv, obs, max_nfev=0)  # the Jacobian at the start
    J = res.jac
    for v in range(obs.n_views):
        sel = obs.view == v
        rows = np.repeat(sel, 2)
        X = obs.object_points[sel].reshape(-1, 1, 3)
        if cam.is_fisheye:  # columns f(2), c(2), k(4), rvec(3), tvec(3), alpha
            _, Jcv = cv2.fisheye.projectPoints(X, rv[v], tv[v], cam.camera_matrix, cam.distortion)
            intr, pose = Jcv[:, :8], Jcv[:, 8:14]
        else:  # columns rvec(3), tvec(3), f(2), c(2), distortion
            _, Jcv = cv2.projectPoints(X, rv[v], tv[v], cam.camera_matrix, cam.distortion)
            intr, pose = Jcv[:, 6:6 + 4 + cam.distortion.size], Jcv[:, :6]
        intr = intr[:, free_intrinsics(cam.model)]  # the columns a fit of the model solves
        np.testing.assert_allclose(J.globals_[rows], intr, rtol=1e-6, atol=1e-6 * np.abs(intr).max())
        np.testing.assert_allclose(J.blocks[rows], pose, rtol=1e-6, atol=1e-6 * np.abs(pose).max())


def test_rig_jacobian_equals_central_differences(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(SEED)
    cams = (CAMERAS["radtan"], CAMERAS["fisheye"])
    n_inst = 4
    pr = rng.normal(size=(n_inst, 3)) * 0.3
    pt = np.column_stack([rng.uniform(-0.2, 0.2, (n_inst, 2)), rng.uniform(2.0, 3.0, n_inst)])
    rig_r, rig_t = np.array([0.01, -0.02, 0.005]), np.array([-0.042, 0.001, 0.002])
    obj = _board()
    R = rotation_from_rotvec(pr)
    X = np.einsum("iab,nb->ina", R, obj) + pt[:, None]
    obs = []
    for c, cam in enumerate(cams):
        Xc = X @ rotation_from_rotvec(rig_r)[0].T + rig_t if c == 1 else X
        px = cam.project(Xc.reshape(-1, 3)) + rng.normal(0, 0.2, (n_inst * len(obj), 2))
        obs.append(Observations.from_views([obj] * n_inst, list(px.reshape(n_inst, -1, 2))))
    captured = {}

    def capture(fun, jac, x0, max_iter=100, rtol=1e-12):
        captured.update(fun=fun, jac=jac, x0=x0)
        return original(fun, jac, x0, max_iter=0)

    original = block_solver.levenberg_marquardt
    monkeypatch.setattr(rig_bundle, "levenberg_marquardt", capture)
    sigma = (0.1, np.full(n_inst * len(obj), 0.25))  # a number and one per corner
    rig_bundle_adjust(cams, (obs[0], obs[1]), (np.arange(n_inst), np.arange(n_inst)), pr, pt,
                      rig_r, rig_t, sigma, max_nfev=0)
    assert_block_jacobian(captured["fun"], captured["jac"], captured["x0"])
