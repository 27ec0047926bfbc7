"""``H_wide_from_narrow``: robust fit, refinement, uncertainty, plane geometry, stage and CLI.

Synthetic correspondences come from the true geometry (narrow pixel -> ray -> scene plane ->
wide camera), never from a homography, so a test cannot agree with the code by construction.
The rendered tests use the true cameras from the ground truth, so the only error left is the
homography's own. The end-to-end error is the distorted wide pixel that ``map_narrow_to_wide``
gives with the fitted H minus the one it gives with the true H, over a grid of the whole
narrow image.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from dualcam_calib.calib.depth import depth_budget
from dualcam_calib.calib.homography import (
    ESTIMATORS,
    HomographyOptions,
    HomographyResult,
    PairImages,
    check_spread,
    fit_plane_pair,
    fit_rig_homography,
    refine_homography,
    robust_homography,
)
from dualcam_calib.calib.mapping_uncertainty import chain_mapping_uncertainty, mapping_uncertainty
from dualcam_calib.cli import app
from dualcam_calib.errors import EstimationError, InputError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.homography import best_plane_depth, plane_from_homography, plane_homography
from dualcam_calib.io.capture import load_capture
from dualcam_calib.pipeline.calibrate import run_homography
from dualcam_calib.runtime.mapping import map_narrow_to_wide
from dualcam_calib.sim.render import (
    RigTruth,
    SimOptions,
    encode_image,
    load_ground_truth,
    make_rig,
    render_capture,
)

NORMAL = np.array([0.0, 0.0, 1.0])
DEPTH_M = 25.0
runner = CliRunner()
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"facade_capture"})


# ------------------------------------------------------------------ helpers
def _e2e(rig: RigTruth, H: np.ndarray, H_true: np.ndarray, step_px: float = 20.0
         ) -> tuple[float, float]:
    """(RMS, max) px of the end-to-end mapping error over the narrow image."""
    grid = rig.narrow.pixel_grid(step_px, margin_px=0.5)
    d = map_narrow_to_wide(rig.narrow, rig.wide, H, grid) - map_narrow_to_wide(
        rig.narrow, rig.wide, H_true, grid)
    n = np.linalg.norm(d, axis=1)
    assert np.all(np.isfinite(n))
    return float(np.sqrt(np.mean(n**2))), float(n.max())


def _plane_correspondences(rig: RigTruth, rng: np.random.Generator, n: int
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Ideal narrow and wide pixels (n, 2) of points of the plane z = 25 m (narrow frame)."""
    px = np.stack([rng.uniform(0, rig.narrow.width - 1, n), rng.uniform(0, rig.narrow.height - 1, n)], 1)
    rays = rig.narrow.unproject(px)
    X = rays * (DEPTH_M / rays[:, 2:3])
    wide_px = rig.wide.project(X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m)
    return rig.narrow.undistort_points(px), rig.wide.undistort_points(wide_px)


def _truth(capture: Path | dict[str, Any]) -> tuple[RigTruth, dict[str, Any]]:
    """Ground truth of a capture folder or of rendered items (``render_capture`` as a dict)."""
    if isinstance(capture, Path):
        return load_ground_truth(yaml.safe_load((capture / "ground_truth.yaml").read_text()))
    return load_ground_truth(capture["ground_truth.yaml"])


def _rotation_only(rig: RigTruth) -> np.ndarray:
    return plane_homography(rig.narrow, rig.wide, rig.R_wide_from_narrow, rig.t_wide_from_narrow_m,
                            None, np.inf)


def _grey(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


@pytest.fixture(scope="module")
def synth_rig() -> RigTruth:
    return make_rig(11)


# ------------------------------------------------------------------ 1. synthetic robust fit
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_robust_fit_and_refinement_recover_the_plane_homography(synth_rig: RigTruth, estimator: str
                                                                ) -> None:
    rig = synth_rig
    H_true = rig.plane_homography(NORMAL, DEPTH_M)
    rng = np.random.default_rng(3)
    src0, dst0 = _plane_correspondences(rig, rng, 3000)
    src = src0 + rng.normal(0.0, 0.3, src0.shape)
    dst = dst0 + rng.normal(0.0, 0.3, dst0.shape)
    # 30% gross outliers: half anywhere in the wide image, half near misses 5-50 px away
    out = rng.random(src.shape[0]) < 0.3
    far = out & (rng.random(src.shape[0]) < 0.5)
    near = out & ~far
    dst[far] = np.stack([rng.uniform(0, rig.wide.width, far.sum()),
                         rng.uniform(0, rig.wide.height, far.sum())], 1)
    ang = rng.uniform(0, 2 * np.pi, near.sum())
    dst[near] += np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(5, 50, near.sum())[:, None]

    opt = HomographyOptions(estimator=estimator, threshold_px=1.0)
    H, inl = robust_homography(src, dst, opt, "synthetic")
    ref = refine_homography(H, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
    raw_rms, raw_max = _e2e(rig, H, H_true)
    rms, mx = _e2e(rig, ref.H, H_true)
    grid = rig.narrow.pixel_grid(20.0, margin_px=0.5)
    predicted = float(np.sqrt(np.mean(mapping_uncertainty(rig.narrow, rig.wide, ref, grid) ** 2)))
    recall = (inl & ~out).sum() / (~out).sum()
    print(f"{estimator}: robust H {raw_rms:.4f}/{raw_max:.4f} px, refined {rms:.4f}/{mx:.4f} px "
          f"(RMS/max; predicted RMS {predicted:.4f}), outliers accepted {(inl & out).sum()}, "
          f"inlier recall {recall:.3f}, sigma {ref.sigma_px:.3f} px")
    assert (inl & out).sum() == 0, "an outlier was accepted"
    assert recall > 0.95
    assert rms < 0.05 and mx < 0.1
    assert rms < 3 * predicted, "the error is far above the fit's own uncertainty"
    assert rms <= raw_rms + 1e-3 and mx <= raw_max + 1e-3, "the refinement made H worse"
    # noise of the symmetric transfer residuals: 0.3 px on both sides, scaled by the pixel ratio
    assert 0.3 < ref.sigma_px < 1.0
    assert ref.residuals.shape == (int(inl.sum()), 4) and ref.covariance.shape == (8, 8)


# ------------------------------------------------------------------ 2. uncertainty honesty
def test_mapping_uncertainty_matches_monte_carlo(synth_rig: RigTruth) -> None:
    rig = synth_rig
    H_true = rig.plane_homography(NORMAL, DEPTH_M)
    src0, dst0 = _plane_correspondences(rig, np.random.default_rng(5), 300)
    grid = rig.narrow.pixel_grid(60.0, margin_px=0.5)
    truth = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    rng = np.random.default_rng(6)
    opt = HomographyOptions(threshold_px=1.5, min_inliers=40)
    sq_err, sq_pred = [], []
    for _ in range(20):
        src = src0 + rng.normal(0.0, 0.3, src0.shape)
        dst = dst0 + rng.normal(0.0, 0.3, dst0.shape)
        H, inl = robust_homography(src, dst, opt)
        ref = refine_homography(H, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
        sq_err.append(np.sum((map_narrow_to_wide(rig.narrow, rig.wide, ref.H, grid) - truth) ** 2, 1))
        sq_pred.append(mapping_uncertainty(rig.narrow, rig.wide, ref, grid) ** 2)
    measured = float(np.sqrt(np.mean(sq_err)))
    predicted = float(np.sqrt(np.mean(sq_pred)))
    print(f"mapping error over 20 trials: measured RMS {measured:.4f} px, predicted {predicted:.4f} px "
          f"(ratio {measured / predicted:.2f})")
    assert 1 / 1.5 < measured / predicted < 1.5


# ------------------------------------------------------------------ 3. degenerate input
def test_matches_on_a_line_are_refused() -> None:
    rng = np.random.default_rng(8)
    t = rng.uniform(0, 1900, 300)
    on_line = np.stack([t, 300 + 0.2 * t], 1) + rng.normal(0, 0.3, (300, 2))
    with pytest.raises(EstimationError, match="line"):
        check_spread(on_line, 1920, "scene pairs 0000")
    check_spread(rng.uniform(0, 1000, (300, 2)), 1920, "spread")  # spread points pass

    # the same through fit_plane_pair: texture only in a 22 px strip of a 1200 x 600 image
    strip = (rng.uniform(0, 1, (22, 1000)) * 255).astype(np.uint8)
    strip = cv2.GaussianBlur(strip, (0, 0), 1.5)
    a = np.full((600, 1200), 128, np.uint8)
    a[290:312, 100:1100] = cv2.normalize(strip, None, 0, 255, cv2.NORM_MINMAX)
    b = cv2.warpAffine(a, np.float32([[1, 0, 6], [0, 1, 3]]), (1200, 600), borderValue=128)
    with pytest.raises(EstimationError, match=r"strip_a\.png / strip_b\.png: the matches lie on a line"):
        fit_plane_pair(a, b, what="strip_a.png / strip_b.png")


def test_too_few_matches_name_the_pair(synth_rig: RigTruth) -> None:
    src, dst = _plane_correspondences(synth_rig, np.random.default_rng(9), 12)
    with pytest.raises(EstimationError, match=r"scene pairs 0007: only 12 matches \(need 40\)"):
        robust_homography(src, dst, HomographyOptions(), "scene pairs 0007")
    # texture-less images: no keypoints at all; the error names the pair's stem
    flat = np.full((1080, 1920), 120, np.uint8)
    with pytest.raises(EstimationError, match="scene pairs blank_0003: only 0 matches"):
        fit_rig_homography(synth_rig.narrow, synth_rig.wide, [PairImages("blank_0003", flat, flat)])
    with pytest.raises(EstimationError, match="no scene pairs"):
        fit_rig_homography(synth_rig.narrow, synth_rig.wide, [])


# ------------------------------------------------------------------ 4. plane geometry
def test_plane_geometry(synth_rig: RigTruth) -> None:
    rig = synth_rig
    n, w, R, t = rig.narrow, rig.wide, rig.R_wide_from_narrow, rig.t_wide_from_narrow_m
    H_true = rig.plane_homography(NORMAL, DEPTH_M)
    np.testing.assert_allclose(plane_homography(n, w, R, t, NORMAL, DEPTH_M), H_true, rtol=1e-12,
                               atol=1e-12)
    H_inf = w.camera_matrix @ R @ np.linalg.inv(n.camera_matrix)
    np.testing.assert_allclose(plane_homography(n, w, R, t, None, DEPTH_M), H_inf / H_inf[2, 2], atol=1e-12)
    np.testing.assert_allclose(plane_homography(n, w, R, t, NORMAL, np.inf), H_inf / H_inf[2, 2], atol=1e-12)

    plane = plane_from_homography(H_true, n, w, R, t)
    np.testing.assert_allclose(plane["normal"], NORMAL, atol=1e-9)
    assert plane["distance_m"] == pytest.approx(DEPTH_M, rel=1e-9)
    assert plane["relative_residual"] < 1e-12
    at_inf = plane_from_homography(H_inf, n, w, R, t)
    assert at_inf["normal"] is None or at_inf["distance_m"] > 1e6

    assert best_plane_depth(20, 200) == pytest.approx(400 / 11)  # 36.36 m
    assert best_plane_depth(20, 200) == pytest.approx(36.36, abs=0.005)
    with pytest.raises(InputError, match="depth range"):
        best_plane_depth(200, 20)

    depths = np.array([10.0, 20.0, DEPTH_M, 50.0, 200.0, 1e6])
    budget = depth_budget(n, w, R, t, H_true, DEPTH_M, depths, n.pixel_grid(60.0)).to_dict()
    assert budget["baseline_m"] == pytest.approx(0.042, abs=2e-3)
    assert budget["worst_px"] == max(row["max_px"] for row in budget["rows"])
    for row in budget["rows"]:
        print(f"Z {row['depth_m']:9.1f} m: exact max {row['max_px']:.4f} rms {row['rms_px']:.4f}, "
              f"approx {row['approx_px']:.4f} px")
        if row["depth_m"] == DEPTH_M:
            assert row["max_px"] < 1e-9 and row["approx_px"] == 0.0
        else:
            assert row["max_px"] == pytest.approx(row["approx_px"], rel=0.05)
            assert 0.8 * row["approx_px"] < row["rms_px"] <= row["max_px"]
    # at the image centre, exactly: f_w * b * |1/Z - 1/d|
    centre = np.array([[n.cx, n.cy]])
    ray = n.unproject(centre)
    mapped = map_narrow_to_wide(n, w, H_true, centre)
    b = float(np.linalg.norm(t))
    for Z in (10.0, 20.0, 50.0, 200.0):
        X = ray * (Z / ray[:, 2:3])
        err = float(np.linalg.norm(mapped - w.project(X @ R.T + t)))
        assert err == pytest.approx(w.fx * b * abs(1 / Z - 1 / DEPTH_M), rel=0.03)


# ------------------------------------------------------------------ 5. rendered scene pairs
@pytest.fixture(scope="module")
def facade_capture() -> dict[str, Any]:
    """One scene pair with a window facade, a pole at 8-10 m and a lighting difference (JPEG)."""
    opt = SimOptions(seed=33, n_boards=0, n_scenes=1, supersample=2, scene_facade=True,
                     scene_pole=True, scene_lighting=1.0)
    t0 = time.perf_counter()
    items = dict(render_capture(opt))
    for rel in list(items):
        if rel.startswith("scene/"):
            buf = np.frombuffer(encode_image(rel, items[rel], opt.jpeg_quality), np.uint8)
            items[rel] = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    print(f"facade capture rendered in {time.perf_counter() - t0:.1f} s")
    return items


@pytest.fixture(scope="module")
def small_fits(small_capture: Path) -> dict[str, HomographyResult]:
    rig, _ = _truth(small_capture)
    pair = PairImages("0000", _grey(small_capture / "scene/narrow/0000.jpg"),
                      _grey(small_capture / "scene/wide/0000.jpg"))
    return {"unguided": fit_rig_homography(rig.narrow, rig.wide, [pair]),
            "prior": fit_rig_homography(rig.narrow, rig.wide, [pair], prior_H=_rotation_only(rig))}


@pytest.fixture(scope="module")
def facade_fits(facade_capture: dict[str, Any]) -> dict[str, HomographyResult]:
    rig, _ = _truth(facade_capture)
    pair = PairImages("0000", facade_capture["scene/narrow/0000.jpg"],
                      facade_capture["scene/wide/0000.jpg"])
    return {"unguided": fit_rig_homography(rig.narrow, rig.wide, [pair]),
            "prior": fit_rig_homography(rig.narrow, rig.wide, [pair], prior_H=_rotation_only(rig))}


def test_rendered_plain_scene_end_to_end(small_capture: Path, small_fits: dict) -> None:
    rig, truth = _truth(small_capture)
    H_true = np.array(truth["H_wide_from_narrow"])
    res = small_fits["unguided"]
    rms, mx = _e2e(rig, res.H_wide_from_narrow, H_true)
    stats = res.stats()
    print(f"plain scene: end-to-end {rms:.4f} px RMS, {mx:.4f} px max; {stats['inliers']}/"
          f"{stats['matches']} inliers, inlier RMS {stats['inlier_rms_px']:.3f} px")
    assert rms < 0.03 and mx < 0.1
    assert stats["inliers"] > 1000 and stats["pairs"]["0000"]["inliers"] == stats["inliers"]
    assert res.inlier_rms_px < 1.0
    assert res.narrow_px.shape == res.wide_px.shape == res.transfer_px.shape == (res.inlier.size, 2)


def _on_pole(rig: RigTruth, truth: dict[str, Any], narrow_px: np.ndarray) -> np.ndarray:
    """Narrow pixels whose ray meets the pole (in front of the scene plane) inside its strip."""
    on = np.zeros(narrow_px.shape[0], bool)
    rays = rig.narrow.unproject(narrow_px)
    for obj in truth["scene_objects"]:
        assert obj["type"] == "pole" and obj["frame"] == "narrow" and obj["normal_narrow"] == [0, 0, 1]
        lam = obj["depth_m"] / rays[:, 2]  # ray . n = depth
        X = rays * lam[:, None]
        nearer = obj["depth_m"] < truth["scene_plane"]["distance_m"]
        on |= (nearer & (lam > 0) & (X[:, 0] >= obj["x_range_m"][0]) & (X[:, 0] <= obj["x_range_m"][1])
               & (X[:, 1] >= obj["y_range_m"][0]) & (X[:, 1] <= obj["y_range_m"][1]))
    return on


def test_rendered_facade_pole_lighting_scene(facade_capture: dict, facade_fits: dict) -> None:
    rig, truth = _truth(facade_capture)
    H_true = np.array(truth["H_wide_from_narrow"])
    res = facade_fits["unguided"]
    rms, mx = _e2e(rig, res.H_wide_from_narrow, H_true)
    pole = _on_pole(rig, truth, res.narrow_px)
    stats = res.stats()
    print(f"facade+pole+lighting: end-to-end {rms:.4f} px RMS, {mx:.4f} px max; "
          f"{stats['inliers']}/{stats['matches']} inliers; pole matches {pole.sum()}, "
          f"of them inliers {(pole & res.inlier).sum()}")
    assert rms < 0.04
    assert pole.sum() > 50, "the pole should be matched"
    assert (pole & res.inlier).sum() <= 0.02 * pole.sum()
    # the pole's parallax at 8-10 m against the 25 m plane is well above the threshold
    assert np.median(np.linalg.norm(res.transfer_px[pole], axis=1)) > 1.5


@pytest.mark.slow  # its fixtures, taken by name, render and fit the small capture
@pytest.mark.parametrize("scene", ["plain", "facade"])
def test_prior_guided_fit_agrees_with_unguided(scene: str, request: pytest.FixtureRequest) -> None:
    fits = request.getfixturevalue("small_fits" if scene == "plain" else "facade_fits")
    if scene == "plain":
        rig, truth = _truth(request.getfixturevalue("small_capture"))
    else:
        rig, truth = _truth(request.getfixturevalue("facade_capture"))
    H_true = np.array(truth["H_wide_from_narrow"])
    a, b = fits["unguided"], fits["prior"]
    diff = _e2e(rig, b.H_wide_from_narrow, a.H_wide_from_narrow)
    guided = _e2e(rig, b.H_wide_from_narrow, H_true)
    print(f"{scene}: guided vs unguided {diff[0]:.5f} px RMS, {diff[1]:.5f} px max; inliers "
          f"{b.inlier.sum()} vs {a.inlier.sum()}; guided end-to-end {guided[0]:.4f}/{guided[1]:.4f} px")
    assert diff[0] < 0.005 and diff[1] < 0.02
    assert abs(int(b.inlier.sum()) - int(a.inlier.sum())) <= 0.02 * a.inlier.sum()


# ------------------------------------------------------------------ 6. the stage
def test_run_homography_summary(small_capture: Path) -> None:
    rig, truth = _truth(small_capture)
    stage = run_homography(load_capture(small_capture), rig.narrow, rig.wide, None)
    s = stage.summary
    for key in ("H_wide_from_narrow", "H_wide_from_narrow_sift", "R0", "matching", "mapping_uncertainty",
                "wide_from_narrow", "plane", "depth_budget", "H_wide_from_narrow_best_depth", "written"):
        assert key in s, key
    json.dumps(s, allow_nan=False)  # plain data
    assert set(s["R0"]) >= {"polygon_px", "bbox_px"} and len(s["R0"]["bbox_px"]) == 4
    # the homography written is the stage's choice, and R0 is its region
    assert s["H_wide_from_narrow"] == stage.choice.H_wide_from_narrow.tolist()
    assert s["R0"] == stage.region.to_dict()
    rms, mx = _e2e(rig, np.array(s["H_wide_from_narrow_sift"]), np.array(truth["H_wide_from_narrow"]))
    assert rms < 0.03 and mx < 0.1
    assert s["matching"]["inliers"] > 1000
    assert 0 < s["mapping_uncertainty"]["rms_px"] <= s["mapping_uncertainty"]["max_px"] < 0.1
    assert s["wide_from_narrow"]["baseline_m"] == pytest.approx(np.linalg.norm(rig.t_wide_from_narrow_m),
                                                                abs=1e-3)
    assert s["wide_from_narrow"]["baseline_m"] == pytest.approx(0.042, abs=2e-3)
    assert s["plane"]["distance_m"] == pytest.approx(DEPTH_M, rel=0.05)
    assert s["plane"]["normal"][2] > 0.99
    # the best depth is found over the whole frame: near the harmonic midpoint of 20-200 m
    assert s["written"]["plane_depth_m"] == pytest.approx(400 / 11, rel=0.02)
    b = s["depth_budget"]
    assert b["source"] == s["written"]["source"]
    assert b[b["source"]]["worst_px"] == s["written"]["worst_px_written"]
    assert b["sift"]["worst_px"] == s["written"]["worst_px_sift"]
    assert s["sift_vs_extrinsics_plane"]["max_px"] == s["written"]["rotation_check_px"]
    assert np.array(s["H_wide_from_narrow_best_depth"]).shape == (3, 3)
    print(f"stage: end-to-end {rms:.4f}/{mx:.4f} px, baseline {s['wide_from_narrow']['baseline_m']:.5f} m, "
          f"plane {s['plane']['distance_m']:.2f} m, uncertainty {s['mapping_uncertainty']}")


# ------------------------------------------------------------------ 7. CLI
def _write_cameras(rig: RigTruth, folder: Path) -> tuple[Path, Path]:
    paths = folder / "narrow.yaml", folder / "wide.yaml"
    for p, cam in zip(paths, (rig.narrow, rig.wide), strict=True):
        p.write_text(yaml.safe_dump(cam.to_dict(), sort_keys=False))
    return paths


def test_cli_homography_writes_yaml_and_json(small_capture: Path, tmp_path: Path) -> None:
    rig, truth = _truth(small_capture)
    narrow, wide = _write_cameras(rig, tmp_path)
    out = tmp_path / "H.yaml"
    args = ["homography", str(small_capture), "--narrow", str(narrow), "--wide", str(wide),
            "--out", str(out), "--cache", str(tmp_path / "cache")]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(out.read_text())
    rms, mx = _e2e(rig, np.array(data["H_wide_from_narrow_sift"]), np.array(truth["H_wide_from_narrow"]))
    assert rms < 0.03 and mx < 0.1
    assert data["plane"]["distance_m"] == pytest.approx(DEPTH_M, rel=0.05)
    full = json.loads(out.with_suffix(".json").read_text())
    m = full["matches"]
    assert len(m["narrow_px"]) == len(m["wide_px"]) == len(m["inlier"]) == data["matching"]["matches"]
    assert sum(m["inlier"]) == data["matching"]["inliers"] and set(m["pair"]) == {"0000"}
    assert full["H_wide_from_narrow"] == data["H_wide_from_narrow"]
    assert "wrote" in result.output

    before = out.read_bytes()
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "already exists" in result.output and str(out) in result.output
    assert out.read_bytes() == before


@pytest.mark.parametrize("bad", ["rig_yaml", "bad_model", "wrong_size"])
def test_cli_homography_bad_camera_file_is_one_line(small_capture: Path, tmp_path: Path, bad: str) -> None:
    rig, _ = _truth(small_capture)
    narrow, wide = _write_cameras(rig, tmp_path)
    if bad == "rig_yaml":  # the capture's rig.yaml given by mistake
        wide.write_text((small_capture / "rig.yaml").read_text())
    elif bad == "bad_model":
        wide.write_text(yaml.safe_dump({**rig.wide.to_dict(), "model": "pinhole-ish"}))
    else:
        small = CameraModel(rig.narrow.model, 1280, 720, rig.narrow.camera_matrix, rig.narrow.distortion)
        narrow.write_text(yaml.safe_dump(small.to_dict()))
    result = runner.invoke(app, ["homography", str(small_capture), "--narrow", str(narrow),
                                 "--wide", str(wide), "--out", str(tmp_path / "H.yaml"),
                                 "--cache", str(tmp_path / "cache")])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    if bad == "wrong_size":
        assert "narrow calibration is for (1280, 720)" in lines[0]
    else:
        assert str(wide) in lines[0] and "not a camera block" in lines[0]
    assert not (tmp_path / "H.yaml").exists()


def test_chain_mapping_uncertainty_matches_monte_carlo(synth_rig: RigTruth) -> None:
    """Both cameras' intrinsics errors and the match noise, through the whole mapping.

    Each trial draws intrinsics errors from a covariance, undistorts the (noisy) matches with
    the wrong cameras, fits H to them as the pipeline does and maps the narrow frame with the
    wrong cameras and that H: the error against the true mapping is what the detector sees.
    H absorbs part of an intrinsics error (it is fitted through the same cameras), which the
    prediction must account for (implicit-function response of H), or it over-predicts.
    """
    from dualcam_calib.calib.bundle import camera_from_params, params_from_camera
    rig = synth_rig
    H_true = rig.plane_homography(NORMAL, DEPTH_M)
    grid = rig.narrow.pixel_grid(80.0, margin_px=0.5)
    truth = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    rng = np.random.default_rng(8)
    n = 400
    px = np.stack([rng.uniform(0, rig.narrow.width - 1, n), rng.uniform(0, rig.narrow.height - 1, n)], 1)
    X = rig.narrow.unproject(px) * (DEPTH_M / rig.narrow.unproject(px)[:, 2:3])
    wide_px = rig.wide.project(X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m)
    # a covariance like a weak calibration's: focal and centre errors are what H absorbs best
    # (a change of K is a homography), the distortion's are not
    covs = {}
    for name, cam in (("narrow", rig.narrow), ("wide", rig.wide)):
        theta = params_from_camera(cam)
        sd = 1e-3 * np.abs(theta)
        sd[4:] = 1e-2 * np.abs(theta[4:]) + 1e-3
        corr = np.eye(theta.size)
        corr[0, 4] = corr[4, 0] = corr[1, 4] = corr[4, 1] = 0.6
        covs[name] = corr * np.outer(sd, sd)
    opt = HomographyOptions(threshold_px=1.5, min_inliers=40)
    sq_err, sq_pred, sq_matches = [], [], []
    for _ in range(24):
        cams = {}
        for name, cam in (("narrow", rig.narrow), ("wide", rig.wide)):
            delta = rng.multivariate_normal(np.zeros(covs[name].shape[0]), covs[name])
            cams[name] = camera_from_params(cam.model, cam.image_size, params_from_camera(cam) + delta)
        obs_n = px + rng.normal(0.0, 0.3, px.shape)
        obs_w = wide_px + rng.normal(0.0, 0.3, px.shape)
        src, dst = cams["narrow"].undistort_points(obs_n), cams["wide"].undistort_points(obs_w)
        H, inl = robust_homography(src, dst, opt)
        ref = refine_homography(H, src[inl], dst[inl], loss_scale_px=opt.threshold_px / 2)
        res = HomographyResult(ref.H, obs_n[inl], obs_w[inl], np.zeros(int(inl.sum()), int),
                               np.ones(int(inl.sum()), bool), np.zeros((int(inl.sum()), 2)), ref,
                               ("synthetic",), opt)
        got = map_narrow_to_wide(cams["narrow"], cams["wide"], ref.H, grid)
        sq_err.append(np.sum((got - truth) ** 2, axis=1))
        parts = chain_mapping_uncertainty(cams["narrow"], covs["narrow"], cams["wide"], covs["wide"],
                                          res, grid)
        sq_pred.append(parts["total"] ** 2)
        sq_matches.append(parts["matches"] ** 2)
    measured = float(np.sqrt(np.mean(sq_err)))
    predicted = float(np.sqrt(np.mean(sq_pred)))
    matches_only = float(np.sqrt(np.mean(sq_matches)))
    print(f"chain mapping error over 24 trials: measured RMS {measured:.4f} px, predicted "
          f"{predicted:.4f} px (ratio {measured / predicted:.2f}); matches alone {matches_only:.4f}")
    assert 1 / 1.4 < measured / predicted < 1.4
    # the intrinsics are a real part of it: the match noise alone would under-predict
    assert measured > 1.5 * matches_only
