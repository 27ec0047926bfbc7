"""The board's shape: solved with the intrinsics (two parabolas, mrcal's), kept only when the
held-out views support it, one shape for both cameras in the joint solve.

Exact corners of a bent board are projected through the sample capture's true cameras and
poses (no rendering), with Gaussian noise: the shape must be found to a fraction of its
1-sigma where it exists, and refused on a flat board (where fitting it would only add noise).
"""

from __future__ import annotations

import numpy as np
import pytest
from jacobians import assert_block_jacobian
from mc import SAMPLE_SPEC, sample_detections, sample_truth

from dualcam_calib.calib import block_solver, bundle, rig_bundle
from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.bundle import Observations, bundle_adjust
from dualcam_calib.calib.detect import Detection
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from dualcam_calib.calib.rig import refine_jointly
from dualcam_calib.calib.rig_bundle import rig_bundle_adjust
from dualcam_calib.errors import CalibrationError, TargetError
from dualcam_calib.geometry.board import sag_basis, sagged_points
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.poses import rotation_from_rotvec
from dualcam_calib.io.targets import target_from_dict, target_to_dict

SPEC = SAMPLE_SPEC
SIGMA = 0.01  # px per axis


def _truth() -> tuple[dict[str, CameraModel], dict]:
    return sample_truth()


def _detections(camera: str, sag_mm: tuple[float, float], seed: int) -> tuple[CameraModel, list[Detection]]:
    """The sample's board poses for ``camera``, the board bent by ``sag_mm``, true corners +
    N(0, SIGMA^2) per axis, cut to the image."""
    return sample_detections(camera, sag_mm, SIGMA, seed)


def _error(result, truth: CameraModel) -> float:
    pix = observed_pixels(truth, result.coverage)
    d, _ = projection_diff(result.camera, truth, pix)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


# ------------------------------------------------------------------ the model and its Jacobians
def test_sag_basis_is_zero_at_the_edges_and_the_sum_at_the_centre() -> None:
    w, h = SPEC.size_m
    pts = np.array([[0, 0], [w, 0], [w, h], [w / 2, h / 2], [w / 2, 0], [2 * w, h / 2]])
    b = sag_basis(pts, SPEC.size_m)
    np.testing.assert_allclose(b, [[0, 0], [0, 0], [0, 0], [1, 1], [1, 0], [0, 1]], atol=1e-12)
    z = sagged_points(np.column_stack([pts, np.zeros(len(pts))]), SPEC.size_m, [1.5e-3, 0.8e-3])[:, 2]
    assert z[3] == pytest.approx(2.3e-3) and z[0] == 0 and z[5] == pytest.approx(0.8e-3)


def _capture(monkeypatch: pytest.MonkeyPatch) -> dict:
    captured = {}
    original = block_solver.levenberg_marquardt

    def capture(fun, jac, x0, max_iter=100, rtol=1e-12):
        captured.update(fun=fun, jac=jac, x0=x0)
        return original(fun, jac, x0, max_iter=0)

    for module in (bundle, rig_bundle):  # the solves call it by the name they import
        monkeypatch.setattr(module, "levenberg_marquardt", capture)
    return captured


def _check_jacobian(captured: dict) -> None:
    assert_block_jacobian(captured["fun"], captured["jac"], captured["x0"])


def _views(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    obj = SPEC.corner_points_m()[::3]
    rv = rng.normal(size=(n, 3)) * 0.3
    tv = np.column_stack([rng.uniform(-0.4, 0.0, (n, 2)), rng.uniform(1.0, 2.0, n)])
    return obj, rv, tv


def test_bundle_jacobian_of_the_sag_equals_central_differences(monkeypatch: pytest.MonkeyPatch) -> None:
    cams, _ = _truth()
    rng = np.random.default_rng(3)
    obj, rv, tv = _views(4, rng)
    bent = sagged_points(obj, SPEC.size_m, [1e-3, -2e-3])
    px = [cams["narrow"].project(bent @ rotation_from_rotvec(r)[0].T + t)
          + rng.normal(0, 0.2, (len(obj), 2)) for r, t in zip(rv, tv, strict=True)]
    obs = Observations.from_views([obj] * 4, px, board_size_m=SPEC.size_m)
    captured = _capture(monkeypatch)
    bundle_adjust(cams["narrow"], rv, tv, obs, max_nfev=0, weights=np.full(obs.view.size, 2.0),
                  sag_m=np.array([0.5e-3, 0.2e-3]), fit_sag=True)
    assert captured["x0"].size == 9 + 2 + 6 * 4
    _check_jacobian(captured)


def test_rig_jacobian_of_the_sag_equals_central_differences(monkeypatch: pytest.MonkeyPatch) -> None:
    cams, _ = _truth()
    rng = np.random.default_rng(4)
    obj, pr, pt = _views(3, rng)
    rig_r, rig_t = np.array([0.01, -0.02, 0.005]), np.array([0.0, -0.042, 0.001])
    obs = []
    for c, cam in enumerate((cams["narrow"], cams["wide"])):
        px = []
        for r, t in zip(pr, pt, strict=True):
            X = sagged_points(obj, SPEC.size_m, [1e-3, 1e-3]) @ rotation_from_rotvec(r)[0].T + t
            if c == 1:
                X = X @ rotation_from_rotvec(rig_r)[0].T + rig_t
            px.append(cam.project(X) + rng.normal(0, 0.2, (len(obj), 2)))
        obs.append(Observations.from_views([obj] * 3, px, board_size_m=SPEC.size_m))
    captured = _capture(monkeypatch)
    sol = rig_bundle_adjust((cams["narrow"], cams["wide"]), (obs[0], obs[1]), (np.arange(3), np.arange(3)),
                            pr, pt, rig_r, rig_t, (0.1, 0.3), max_nfev=0, sag_m=np.array([2e-4, 1e-4]),
                            fit_sag=True)
    assert sol.layout["sag"] == slice(9 + 8 + 6, 9 + 8 + 6 + 2)
    _check_jacobian(captured)


def test_a_shape_needs_the_board_size() -> None:
    cams, _ = _truth()
    obj, rv, tv = _views(2, np.random.default_rng(0))
    obs = Observations.from_views([obj] * 2, [np.zeros((len(obj), 2))] * 2)
    with pytest.raises(CalibrationError, match="size"):
        bundle_adjust(cams["narrow"], rv, tv, obs, fit_sag=True)


# ------------------------------------------------------------------ the stage decides
@pytest.mark.parametrize("camera", ["narrow", "wide"])
def test_a_bent_board_is_found_and_the_projection_is_right(camera: str) -> None:
    truth, dets = _detections(camera, (0.5, 0.25), seed=11)
    flat = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=truth.model))
    bent = calibrate_intrinsics(dets, truth.image_size,
                                IntrinsicsOptions(model=truth.model, board_size_m=SPEC.size_m))
    shape = bent.board_shape
    print(camera, shape.reason, shape.sag_mm, shape.std_mm, _error(flat, truth), _error(bent, truth))
    assert shape.kept and shape.heldout_bent_px < shape.heldout_flat_px
    # the shape within 4 of its own 1-sigma and 2% (the noise is what is left)
    for got, want, std in zip(shape.sag_mm, (0.5, 0.25), shape.std_mm, strict=True):
        assert abs(got - want) < 4 * std + 0.02 * want, (got, want, std)
    # the plane's fit is pixels off; the bent fit is at the noise's level
    assert _error(flat, truth) > 0.5
    assert _error(bent, truth) < 0.05 < _error(flat, truth) / 10
    assert bent.headline_uncertainty_px < 0.05


def test_a_flat_board_stays_a_plane_and_flat_true_forces_one() -> None:
    truth, dets = _detections("narrow", (0.0, 0.0), seed=12)
    plane = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=truth.model))
    free = calibrate_intrinsics(dets, truth.image_size,
                                IntrinsicsOptions(model=truth.model, board_size_m=SPEC.size_m))
    assert not free.board_shape.kept and "does not predict held-out views better" in free.board_shape.reason
    assert free.camera == plane.camera  # a flat board costs nothing
    truth, dets = _detections("narrow", (1.5, 0.8), seed=13)
    forced = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(
        model=truth.model, board_size_m=SPEC.size_m, flat_board=True))
    assert not forced.board_shape.kept and "flat" in forced.board_shape.reason


def test_the_joint_solve_finds_one_shape_for_both_cameras() -> None:
    res = {}
    truths = {}
    for camera in ("narrow", "wide"):
        truths[camera], dets = _detections(camera, (1.5, -0.8), seed=14)
        res[camera] = calibrate_intrinsics(dets, truths[camera].image_size, IntrinsicsOptions(
            model=truths[camera].model, board_size_m=SPEC.size_m))
    out = refine_jointly(res["narrow"], res["wide"])
    assert out.joint, out.reason
    assert out.narrow.board_shape == out.wide.board_shape
    shape = out.narrow.board_shape
    assert shape.kept and "both cameras" in shape.reason
    for got, want, std in zip(shape.sag_mm, (1.5, -0.8), shape.std_mm, strict=True):
        assert abs(got - want) < 4 * std + 0.01, (got, want, std)
    for camera in ("narrow", "wide"):
        assert _error(getattr(out, camera), truths[camera]) < 0.03


def test_target_flat_is_read_and_written_only_when_true() -> None:
    spec = target_from_dict({**target_to_dict(SPEC), "flat": True})
    assert spec.flat and target_to_dict(spec)["flat"] is True
    assert "flat" not in target_to_dict(SPEC)
    with pytest.raises(TargetError, match="flat must be true or false"):
        target_from_dict({**target_to_dict(SPEC), "flat": "yes"})


@pytest.mark.slow
def test_a_lens_outside_the_families_is_chosen_on_the_bent_board() -> None:
    """A decentred fisheye seen on a board bent by 2.3 mm: compared on a flat board every
    model keeps the bend's misfit and KB4 wins (0.75 px off on a rigsim capture); chosen again
    on the board as found, the decentred model wins and both the lens and the bend are right."""
    cams, _ = sample_truth()
    w = cams["wide"]
    lens = CameraModel("fisheye-radtan-thinprism", w.width, w.height, w.camera_matrix,
                       np.concatenate([w.distortion, [6e-4, -4e-4, 0.0, 0.0, 0.0, 0.0]]))
    _, dets = sample_detections("wide", (1.5, 0.8), SIGMA, 5, lens=lens)
    dets = dets[::2][:12]  # few views, as a real wide camera's near boards
    res = calibrate_intrinsics(dets, (1920, 1080), IntrinsicsOptions(board_size_m=SPEC.size_m))
    assert res.board_shape.kept and res.camera.model == "fisheye-radtan-thinprism", res.board_shape.reason
    assert np.allclose(res.board_shape.sag_mm, (1.5, 0.8), atol=0.05)
    assert _error(res, lens) < 0.01
