"""``dualcam-calib diff``: two calibrations compared, against what their uncertainty predicts.

Uses the session calibrations ``small_calibrated`` and ``same_rig_calibrated`` (one rig, two
captures with other poses, textures and noise) and rigs perturbed from the first by a known
amount, whose effect is computed independently with OpenCV.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from browser import images_in_browser
from conftest import Calibrated
from typer.testing import CliRunner

from dualcam_calib.calib.analysis import convert_model, projection_diff
from dualcam_calib.calib.bundle import rotation_from_rotvec
from dualcam_calib.cli import app
from dualcam_calib.errors import CalibrationError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.pipeline.compare import CalibrationDiff, camera_diff, compare_calibrations
from dualcam_calib.report.diff import diff_figure, render_diff_html
from dualcam_calib.runtime.calibfile import CalibrationFile, read_calibration

runner = CliRunner()
STEP_PX = 40.0
OUTPUTS = ("diff.json", "diff.png", "diff.html")


@pytest.fixture(scope="module")
def calib_a(small_calibrated: Calibrated) -> Path:
    return small_calibrated.folder / "calib.yaml"


@pytest.fixture(scope="module")
def calib_b(same_rig_calibrated: Calibrated) -> Path:
    return same_rig_calibrated.folder / "calib.yaml"


@pytest.fixture(scope="module")
def same_rig(calib_a: Path, calib_b: Path) -> CalibrationDiff:
    return compare_calibrations(calib_a, calib_b, step_px=STEP_PX)


def _write(cal: CalibrationFile, path: Path) -> Path:
    path.write_text(cal.dumps(), encoding="utf-8")
    return path


def _observed_px(calib: Path, cam: str) -> np.ndarray:
    """The pixels the file's projection uncertainty was computed over (observed coverage cells)."""
    report = json.loads((calib.parent / f"intrinsics_{cam}.json").read_text())
    return np.array(report["uncertainty"]["pixels"], dtype=np.float64)


# ------------------------------------------------------------------ an independent mapping
def _opencv_rays(cal: CalibrationFile, narrow_px: np.ndarray) -> np.ndarray:
    """Narrow pixels -> normalized wide rays (x, y, 1) through H, with OpenCV's undistortion."""
    n = cal.narrow
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ideal = cv2.undistortPoints(narrow_px[:, None, :], n.camera_matrix, n.opencv_distortion(),
                                P=n.camera_matrix, criteria=criteria)
    wide_ideal = cv2.perspectiveTransform(ideal, cal.H_wide_from_narrow)[:, 0, :]
    xy = cal.wide.normalized_from_ideal(wide_ideal)
    return np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)


def _opencv_fisheye(camera: CameraModel, rays: np.ndarray, rvec: np.ndarray | None = None
                    ) -> np.ndarray:
    """cv2.fisheye.projectPoints of camera-frame rays, optionally rotated by ``rvec``."""
    K = camera.camera_matrix
    out, _ = cv2.fisheye.projectPoints(rays[:, None, :], np.zeros(3) if rvec is None else rvec,
                                       np.zeros(3), K, camera.distortion, alpha=K[0, 1] / K[0, 0])
    return out[:, 0, :]


def _in_image(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    return ((px[:, 0] >= -0.5) & (px[:, 1] >= -0.5) & (px[:, 0] <= camera.width - 0.5)
            & (px[:, 1] <= camera.height - 0.5))


# ------------------------------------------------------------------ (a) same rig
def test_same_rig_difference_is_the_size_the_uncertainty_predicts(
        same_rig: CalibrationDiff, calib_a: Path, calib_b: Path) -> None:
    d = same_rig
    a, b = read_calibration(calib_a), read_calibration(calib_b)
    m = d.mapping_prediction
    print(f"\nmapping: measured {m.measured_rms_px:.4f} px, predicted {m.predicted_rms_px:.4f} px "
          f"(uA {m.uncertainty_a_px:.4f}, uB {m.uncertainty_b_px:.4f}), ratio {m.ratio:.2f}; "
          f"p95 {d.mapping.p95_px:.4f}, max {d.mapping.max_px:.4f} px")
    assert d.mapping.excluded == 0 and d.mapping.n_points == 49 * 28
    # small in absolute terms: far below the 1 px a fusion rule would notice
    assert d.mapping.rms_px < 0.06 and d.mapping.max_px < 0.3
    # The ratio of ONE sample of an RMS difference scatters widely: the mapping error is a
    # smooth field driven by a few parameters, so the squared RMS is a weighted sum of
    # chi-square(1) terms with a small effective number; for the 8 parameters of a SIFT
    # homography its two-sided 99 % interval was [0.41, 1.66]. The file's homography is now the
    # plane the joint solve's extrinsics induce (issue 17), and its uncertainty comes from the
    # joint covariance of both cameras and the rig (cross terms included: a camera error the
    # rig's rotation absorbs cancels); measured 0.0014 px against 0.0018 predicted here.
    assert 0.4 <= m.ratio <= 1.7

    for cam, dof_band in (("narrow", (0.19, 2.63)), ("wide", (0.20, 2.30))):
        c = d.cameras[cam]
        # The file's uncertainty is an RMS over the pixels where the board was observed, with the
        # rotation fitted over them; measured over those same pixels (from intrinsics_<cam>.json
        # beside calib.yaml) the two compare like with like.
        pix = _observed_px(calib_a, cam)
        mag, _ = camera_diff(getattr(a, cam), getattr(b, cam), pix)
        observed = float(np.sqrt(np.mean(mag**2)))
        ratio = observed / c.prediction.predicted_rms_px
        print(f"{cam}: whole image measured {c.grid.rms_px:.4f} px (max {c.grid.max_px:.4f}), "
              f"predicted {c.prediction.predicted_rms_px:.4f} px, ratio {c.prediction.ratio:.2f}; "
              f"over the {pix.shape[0]} observed pixels {observed:.4f} px, ratio {ratio:.2f}, "
              f"rotation {c.rotation_deg:.4f} deg")
        # effective chi-square dof of the rotation-free intrinsics error over the observed
        # pixels: 1.4 (narrow), 2.1 (wide); the bands are their 99 % intervals
        assert dof_band[0] <= ratio <= dof_band[1]
        assert c.rotation_deg < 0.05 and c.grid.excluded == 0
        assert c.model_a == c.model_b
    w = d.cameras["wide"]
    assert w.region is not None and w.region.n_points > 100
    print(f"wide within R0 bbox: {w.region.rms_px:.4f} px (max {w.region.max_px:.4f})")
    assert w.region.max_px < 0.1
    e = d.extrinsics
    assert e is not None
    print(f"extrinsics: {e['rotation_deg']:.4f} deg, {e['translation_mm']:.4f} mm")
    assert e["rotation_deg"] < 0.05 and e["translation_mm"] < 0.2


# ------------------------------------------------------------------ (b) perturbed rigs
def test_turned_wide_camera_is_many_times_the_noise(calib_a: Path, tmp_path: Path) -> None:
    a = read_calibration(calib_a)
    rvec = np.radians([0.0, 0.3, 0.0])  # yaw, wide frame
    R = rotation_from_rotvec(rvec)[0]
    K = a.wide.camera_matrix
    # the wide camera turned about its centre: ideal wide pixels move by K R K^-1
    b = dataclasses.replace(a, H_wide_from_narrow=K @ R @ np.linalg.inv(K) @ a.H_wide_from_narrow,
                            R_wide_from_narrow=R @ a.R_wide_from_narrow,
                            t_wide_from_narrow_m=R @ a.t_wide_from_narrow_m)
    path_b = _write(b, tmp_path / "turned.yaml")
    d = compare_calibrations(calib_a, path_b, step_px=STEP_PX)

    # independently: OpenCV undistorts, maps and projects the same rays with and without the turn
    grid = a.narrow.pixel_grid(STEP_PX, 0.5)
    rays = _opencv_rays(a, grid)
    wa, wb = _opencv_fisheye(a.wide, rays), _opencv_fisheye(a.wide, rays, rvec)
    ok = _in_image(a.wide, wa) & _in_image(a.wide, wb)
    expected = np.linalg.norm(wb - wa, axis=1)
    measured = d.mapping.magnitude_px.ravel()
    assert d.mapping.excluded == int((~ok).sum())
    assert np.max(np.abs(measured[ok] - expected[ok])) < 1e-4
    rms_expected = float(np.sqrt(np.mean(expected[ok] ** 2)))
    m = d.mapping_prediction
    print(f"\nturned 0.3 deg: mapping measured {m.measured_rms_px:.4f} px, OpenCV "
          f"{rms_expected:.4f} px, fx * angle = {a.wide.fx * rvec[1]:.4f} px, noise "
          f"{m.predicted_rms_px:.4f} px -> ratio {m.ratio:.0f}")
    assert m.measured_rms_px == pytest.approx(rms_expected, rel=1e-6)
    assert m.ratio > 50
    # near the image centre a turn moves a pixel by about fx * angle
    assert 0.9 * a.wide.fx * rvec[1] < d.mapping.max_px < 1.1 * a.wide.fx * rvec[1]
    # the intrinsics did not change: no projection difference at all, and the extrinsics say why
    for cam in ("narrow", "wide"):
        assert d.cameras[cam].grid.max_px == 0.0
    assert d.extrinsics is not None
    assert d.extrinsics["rotation_deg"] == pytest.approx(0.3, abs=1e-9)


def test_wide_focal_change_is_many_times_the_noise(calib_a: Path, tmp_path: Path) -> None:
    a = read_calibration(calib_a)
    K = a.wide.camera_matrix
    S = np.diag([1.005, 1.005, 1.0])
    K2 = K.copy()
    K2[:2, :2] = S[:2, :2] @ K[:2, :2]  # fx, fy and skew 0.5 % larger, principal point kept
    wide2 = CameraModel(a.wide.model, a.wide.width, a.wide.height, K2, a.wide.distortion)
    # the same wide rays (H keeps them: normalized = K2^-1 H2 p = K^-1 H p), imaged 0.5 % larger
    b = dataclasses.replace(a, wide=wide2, H_wide_from_narrow=K2 @ np.linalg.inv(K) @ a.H_wide_from_narrow)
    d = compare_calibrations(a, _write(b, tmp_path / "focal.yaml"), step_px=STEP_PX)

    # independently: every distorted wide pixel moves 0.5 % away from the principal point,
    # since K2 [d; 1] - c = 1.005 (K [d; 1] - c) for the distorted normalized point d
    grid = a.narrow.pixel_grid(STEP_PX, 0.5)
    wa = _opencv_fisheye(a.wide, _opencv_rays(a, grid))
    c = np.array([a.wide.cx, a.wide.cy])
    wb = c + 1.005 * (wa - c)
    ok = _in_image(a.wide, wa) & _in_image(a.wide, wb)
    expected = np.linalg.norm(wb - wa, axis=1)
    measured = d.mapping.magnitude_px.ravel()
    assert np.max(np.abs(measured[ok] - expected[ok])) < 1e-4
    rms_expected = float(np.sqrt(np.mean(expected[ok] ** 2)))
    m = d.mapping_prediction
    print(f"\nwide focal +0.5 %: mapping measured {m.measured_rms_px:.4f} px, expected "
          f"{rms_expected:.4f} px, noise {m.predicted_rms_px:.4f} px -> ratio {m.ratio:.0f}")
    assert m.measured_rms_px == pytest.approx(rms_expected, rel=1e-6)
    assert m.ratio > 20

    # a zoom is not a rotation: the wide projection difference stays, ~0.5 % of the radius
    w = d.cameras["wide"]
    pix = a.wide.pixel_grid(STEP_PX, 0.5)
    radial = 0.005 * np.linalg.norm(pix - c, axis=1)
    rms_radial = float(np.sqrt(np.mean(radial**2)))
    print(f"wide projection: measured {w.grid.rms_px:.4f} px, 0.5 % of the radius {rms_radial:.4f} "
          f"px, noise {w.prediction.predicted_rms_px:.4f} px, rotation {w.rotation_deg:.5f} deg")
    assert w.grid.rms_px == pytest.approx(rms_radial, rel=0.03)
    assert w.prediction.ratio > 50 and w.rotation_deg < 0.01
    assert d.cameras["narrow"].grid.max_px == 0.0
    assert d.extrinsics is not None and d.extrinsics["rotation_deg"] == 0.0


# ------------------------------------------------------------------ (c) identical
def test_a_against_itself_is_exactly_zero(calib_a: Path) -> None:
    d = compare_calibrations(calib_a, calib_a, step_px=STEP_PX)
    assert d.mapping.n_points == 49 * 28 and d.mapping.excluded == 0
    assert np.all(d.mapping.magnitude_px == 0.0)
    assert d.mapping_prediction.ratio == 0.0
    for cam in ("narrow", "wide"):
        c = d.cameras[cam]
        assert np.all(c.grid.magnitude_px == 0.0) and c.rotation_deg == 0.0 and c.prediction.ratio == 0.0
    region = d.cameras["wide"].region
    assert region is not None and np.all(region.magnitude_px == 0.0)
    e = d.extrinsics
    assert e is not None and e["rotation_deg"] == 0.0 and e["translation_mm"] == 0.0
    assert e["baseline_a_mm"] == e["baseline_b_mm"]
    assert d.name_a == d.name_b == str(calib_a) and d.notes == ()


# ------------------------------------------------------------------ (d) projection_diff
@dataclasses.dataclass(frozen=True)
class _Rotated:
    """A camera whose frame is turned by R: what no intrinsics can express."""

    camera: CameraModel
    R: np.ndarray

    def project(self, points: np.ndarray) -> np.ndarray:
        return self.camera.project(points @ self.R.T)

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        return self.camera.unproject(pixels) @ self.R


@pytest.mark.parametrize("cam", ["narrow", "wide"])
def test_projection_diff_removes_rotation_not_focal_change(calib_a: Path, cam: str) -> None:
    camera: CameraModel = getattr(read_calibration(calib_a), cam)
    pix = camera.pixel_grid(STEP_PX, 0.5)
    R = rotation_from_rotvec(np.radians([0.1, 0.3, -0.2]))[0]
    turned = _Rotated(camera, R)
    raw, _ = projection_diff(camera, turned, pix, fit_rotation=False)
    fitted, R_fit = projection_diff(camera, turned, pix)
    assert np.sqrt(np.mean(np.sum(raw**2, 1))) > 1.0  # px: the turn itself is large
    assert np.abs(fitted).max() < 1e-6
    assert np.abs(R_fit @ R - np.eye(3)).max() < 1e-9  # the fit found the turn, undone

    K2 = camera.camera_matrix.copy()
    K2[0, 0] *= 1.005
    K2[1, 1] *= 1.005
    zoomed = CameraModel(camera.model, camera.width, camera.height, K2, camera.distortion)
    d, _ = projection_diff(camera, zoomed, pix)
    c = np.array([camera.cx, camera.cy])
    rms_radial = float(np.sqrt(np.mean(np.sum((0.005 * (pix - c)) ** 2, 1))))
    assert np.sqrt(np.mean(np.sum(d**2, 1))) == pytest.approx(rms_radial, rel=0.05)


def test_models_may_differ(calib_a: Path) -> None:
    a = read_calibration(calib_a)
    rational = convert_model(a.wide, "opencv-rational")  # the closest rational to the fisheye
    b = dataclasses.replace(a, wide=rational)
    d = compare_calibrations(a, b, step_px=STEP_PX, names=("fisheye", "rational"))
    w = d.cameras["wide"]
    assert (w.model_a, w.model_b) == ("opencv-fisheye", "opencv-rational")
    assert w.grid.excluded == 0 and w.grid.rms_px < 0.01  # the conversion's own fit error
    assert d.data()["cameras"]["wide"]["model_b"] == "opencv-rational"


def test_missing_uncertainty_gives_no_prediction(calib_a: Path) -> None:
    a = read_calibration(calib_a)
    extra = {cam: {k: v for k, v in block.items() if k != "projection_uncertainty_rms_px"}
             for cam, block in a.camera_extra.items()}
    b = dataclasses.replace(a, camera_extra=extra, quality={}, R_wide_from_narrow=None,
                            t_wide_from_narrow_m=None)
    d = compare_calibrations(a, b, names=("A.yaml", "B.yaml"))
    assert d.mapping_prediction.predicted_rms_px is None and d.mapping_prediction.ratio is None
    assert d.mapping_prediction.uncertainty_a_px == a.quality["mapping_uncertainty_rms_px"]
    for cam in ("narrow", "wide"):
        assert d.cameras[cam].prediction.predicted_rms_px is None
    assert d.extrinsics is None
    assert any("B.yaml" in n and "mapping_uncertainty_rms_px" in n for n in d.notes)
    data = d.data()
    json.dumps(data, allow_nan=False)
    assert "<img" in render_diff_html(data)


def test_image_size_mismatch_names_both_files(calib_a: Path, tmp_path: Path) -> None:
    a = read_calibration(calib_a)
    n = a.narrow
    K = n.camera_matrix.copy()
    K[:2] *= 2 / 3
    b = dataclasses.replace(a, narrow=CameraModel(n.model, 1280, 720, K, n.distortion))
    path_b = _write(b, tmp_path / "small_narrow.yaml")
    with pytest.raises(CalibrationError) as info:
        compare_calibrations(calib_a, path_b)
    msg = str(info.value)
    assert "\n" not in msg and str(calib_a) in msg and str(path_b) in msg
    assert "1920x1080" in msg and "1280x720" in msg


def test_data_is_plain_json_and_the_figure_renders(same_rig: CalibrationDiff) -> None:
    data = same_rig.data()
    back = json.loads(json.dumps(data, allow_nan=False))
    assert back == data
    grid = back["mapping"]["grid"]
    assert len(grid["magnitude_px"]) == len(grid["ys"]) == 28 and len(grid["xs"]) == 49
    assert back["cameras"]["wide"]["region"]["grid"]["rms_px"] == same_rig.cameras["wide"].region.rms_px
    fig = diff_figure(back)
    assert len([ax for ax in fig.axes if ax.images]) == 4  # mapping, narrow, wide, wide in R0
    assert all(f"RMS {g['rms_px']:.4g} px" in "".join(ax.get_title() for ax in fig.axes)
               for g in (back["mapping"]["grid"], back["cameras"]["narrow"]["grid"]))


# ------------------------------------------------------------------ (e, f) the CLI
def test_cli_writes_the_table_and_files_and_refuses_to_overwrite(
        calib_a: Path, calib_b: Path, tmp_path: Path) -> None:
    out = tmp_path / "diff"
    r = runner.invoke(app, ["diff", str(calib_a), str(calib_b), "--out", str(out)])
    assert r.exit_code == 0, r.output
    for word in ("mapping", "narrow", "wide", "predicted", "ratio", "extrinsics"):
        assert word in r.stdout
    data = json.loads((out / "diff.json").read_text())
    assert f"{data['mapping']['measured_rms_px']:.4f}" in r.stdout
    assert f"{data['mapping']['ratio']:.2f}" in r.stdout
    assert (out / "diff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)  # no temporary leftovers
    before = {n: (out / n).read_bytes() for n in OUTPUTS}

    again = runner.invoke(app, ["diff", str(calib_a), str(calib_b), "--out", str(out)])
    assert again.exit_code == 2
    lines = [ln for ln in again.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "already exists" in lines[0] and "--force" in lines[0]
    assert {n: (out / n).read_bytes() for n in OUTPUTS} == before

    forced = runner.invoke(app, ["diff", str(calib_a), str(calib_b), "--out", str(out), "--force"])
    assert forced.exit_code == 0, forced.output

    # the browser test: every image of the page decodes
    seen = images_in_browser(out / "diff.html")
    assert seen["title"] == "Calibration difference"
    assert seen["images"] and all(im["complete"] and im["width"] > 0 for im in seen["images"])


def test_cli_max_diff_px_sets_the_exit_code(calib_a: Path, calib_b: Path, tmp_path: Path) -> None:
    worst = compare_calibrations(calib_a, calib_b, step_px=STEP_PX).mapping.max_px
    above = runner.invoke(app, ["diff", str(calib_a), str(calib_b), "--out", str(tmp_path / "a"),
                                "--max-diff-px", f"{worst / 2}"])
    assert above.exit_code == 1, above.output
    assert "exceeds --max-diff-px" in above.stderr
    assert all((tmp_path / "a" / n).exists() for n in OUTPUTS)  # written all the same
    below = runner.invoke(app, ["diff", str(calib_a), str(calib_b), "--out", str(tmp_path / "b"),
                                "--max-diff-px", f"{worst * 2}"])
    assert below.exit_code == 0, below.output


def test_cli_default_output_folder(calib_a: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["diff", str(calib_a), str(calib_a)])
    assert r.exit_code == 0, r.output
    (stamp,) = (tmp_path / "outputs" / "diff").iterdir()
    when = dt.datetime.strptime(stamp.name, "%Y%m%dT%H%M%SZ").replace(tzinfo=dt.timezone.utc)
    assert abs((dt.datetime.now(dt.timezone.utc) - when).total_seconds()) < 600
    assert sorted(p.name for p in stamp.iterdir()) == sorted(OUTPUTS)


def test_cli_image_size_mismatch_is_one_line_and_writes_nothing(calib_a: Path, tmp_path: Path) -> None:
    a = read_calibration(calib_a)
    w = a.wide
    K = w.camera_matrix.copy()
    K[:2] *= 0.5
    path_b = _write(dataclasses.replace(a, wide=CameraModel(w.model, 960, 540, K, w.distortion)),
                    tmp_path / "half_wide.yaml")
    out = tmp_path / "out"
    r = runner.invoke(app, ["diff", str(calib_a), str(path_b), "--out", str(out)])
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert str(calib_a) in lines[0] and str(path_b) in lines[0] and "960x540" in lines[0]
    assert "Traceback" not in r.output
    assert not out.exists()


def test_rotation_angle_is_exact_at_small_angles() -> None:
    from dualcam_calib.geometry.poses import rotation_angle_deg as _rotation_angle_deg

    for deg in (1e-7, 0.3, 90.0, 179.0):
        R = rotation_from_rotvec(np.radians([0.0, 0.0, deg]))[0]
        assert _rotation_angle_deg(R) == pytest.approx(deg, rel=1e-9)
    assert math.isclose(_rotation_angle_deg(np.eye(3)), 0.0, abs_tol=0.0)
