"""report.html and metrics.json of ``calibrate``, ``dualcam-calib report``, the verdict table.

The calibration is the shared ``small_calibrated`` run (tests/conftest.py); the HTML is opened
in headless Chromium (tests/browser.py), which must load every embedded image.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from browser import images_in_browser
from typer.testing import CliRunner

from dualcam_calib.cli import app
from dualcam_calib.pipeline.checks import ReportThresholds, evaluate
from dualcam_calib.pipeline.metrics import METRICS_SCHEMA, distortion_displacement
from dualcam_calib.report.calibration import render_report
from dualcam_calib.runtime.calibfile import read_calibration
from dualcam_calib.verdict import Check, grade, worst

runner = CliRunner()

# every plot the report must hold (the list), by its alt text
PLOTS = [f"{cam} {what}" for cam in ("narrow", "wide") for what in (
    "per-view RMS", "residual vectors", "residual against radius", "coverage",
    "projection uncertainty", "distortion", "residuals binned over the image",
    "residuals on the board")] + ["the board's fitted shape",
    "SIFT inliers on a scene pair", "transfer residuals", "mapping uncertainty over the narrow frame",
    "SIFT vs extrinsics-plane homography",
    "R0 on the wide image", "depth budget"]


@pytest.fixture(scope="module")
def folder(small_calibrated: Any) -> Path:
    return small_calibrated.folder


@pytest.fixture(scope="module")
def metrics(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "metrics.json").read_text())


def test_calibrate_writes_report_and_metrics(folder: Path, metrics: dict[str, Any],
                                             small_calibrated: Any, small_capture: Path) -> None:
    assert (folder / "report.html").is_file()
    assert metrics["schema"] == METRICS_SCHEMA
    # metrics.json holds the calibration exactly as calib.yaml has it
    cal = read_calibration(folder / "calib.yaml")
    assert metrics["calibration"] == json.loads(json.dumps(cal.to_data()))
    assert metrics["capture"] == str(small_capture.resolve())
    # every per-corner residual of the solve is there, and the numbers are the solve's
    run = small_calibrated.run
    for cam in ("narrow", "wide"):
        res = run.intrinsics[cam]
        c = metrics["cameras"][cam]
        assert len(c["corners"]["residual_px"]) == res.observations.image_points.shape[0]
        assert c["camera"]["rms_px"] == pytest.approx(res.rms_px, rel=1e-12)
        sigma = np.array(c["maps"]["projection_uncertainty_px"], dtype=float)
        assert sigma.shape == (len(c["maps"]["y_px"]), len(c["maps"]["x_px"]))
        assert np.all(sigma > 0)
    assert set(metrics["files"]) >= {"calib.yaml", "metrics.json", "report.html", "homography.json"}
    assert small_calibrated.written.verdict == worst(c["status"] for c in metrics["checks"])


def test_calibrate_prints_the_verdict_of_its_metrics(sample_cli: Any) -> None:
    metrics = json.loads((sample_cli.folder / "metrics.json").read_text())
    verdict = worst(c["status"] for c in metrics["checks"]).upper()
    assert f"verdict: {verdict} (report: " in sample_cli.calibrated.stdout
    # and why the joint refinement was (or was not) kept, in the summary and the metrics
    assert f"joint refinement: {metrics['joint_reason']}" in sample_cli.calibrated.stdout


def test_verdict_reflects_the_thresholds(metrics: dict[str, Any]) -> None:
    th = ReportThresholds(**{k: tuple(v) if isinstance(v, list) else v
                             for k, v in metrics["thresholds"].items()})
    assert th == ReportThresholds()  # calibrate uses the documented defaults
    checks = [Check.from_dict(c) for c in metrics["checks"]]
    by_name = {c.name: c for c in checks}
    # the status of every numeric check follows from its value and its limits
    limits = {"reprojection RMS": th.reprojection_rms_px,
              "projection uncertainty RMS": th.projection_uncertainty_rms_px,
              "outlier corners": th.outlier_share}
    for cam in ("narrow", "wide"):
        for what, lim in limits.items():
            c = by_name[f"{cam}: {what}"]
            assert c.status == grade(c.value, *lim), c
        # held-out / training: the better of the ratio's grade and that of the excess in px
        c = by_name[f"{cam}: held-out / training RMS"]
        cam_block = metrics["cameras"][cam]
        train = cam_block["model_selection"][cam_block["camera"]["model"]]["train_rms_px"]
        excess = c.value * train - train
        assert c.status == min(grade(c.value, *th.heldout_over_train),
                               grade(excess, *th.heldout_excess_px),
                               key=("pass", "warn", "fail").index), c
    # a large ratio of tiny errors is no overfitting: 0.006 px training, 0.018 px held-out
    tiny = copy.deepcopy(metrics)
    for cam in ("narrow", "wide"):
        block = tiny["cameras"][cam]
        block["model_selection"][block["camera"]["model"]]["train_rms_px"] = 0.006
        block["camera"]["heldout_rms_px"] = 0.018
    assert {c.name: c for c in evaluate(tiny, th)}["narrow: held-out / training RMS"].status == "pass"
    big = copy.deepcopy(tiny)
    big["cameras"]["narrow"]["camera"]["heldout_rms_px"] = 0.2  # 0.19 px beyond training
    assert {c.name: c for c in evaluate(big, th)}["narrow: held-out / training RMS"].status == "fail"
    c = by_name["homography: inlier transfer RMS"]
    assert c.status == grade(c.value, *th.homography_inlier_rms_px)
    # 16 board views render this rig well: every judged check passes but the wide camera's
    # corner coverage (those views miss a corner cell of the 125 deg image: a true warning)
    for c in checks:
        if c.status not in ("pass", "info"):
            assert c.name == "wide: image corners covered" and c.status == "warn", c
    for cam in ("narrow", "wide"):
        # rendered corners fit their model: the misfit check passes, nothing is added
        fits = by_name[f"{cam}: model fits the data"]
        block = metrics["cameras"][cam]["camera"]
        assert fits.status == "pass" and fits.value < 0.05, fits
        parts = block["projection_uncertainty_parts_px"]
        assert parts["systematic"] == 0.0 and block["projection_uncertainty_rms_px"] == parts["statistical"]
        covered = metrics["cameras"][cam]["camera"]["corners_covered"]
        assert by_name[f"{cam}: image corners covered"].status == ("pass" if covered else "warn")
    assert 0 < by_name["narrow: reprojection RMS"].value < 0.2
    assert 0 < by_name["wide: projection uncertainty RMS"].value < 0.1
    assert 40 < by_name["extrinsics: baseline"].value < 44
    # tighter limits turn the same numbers into warnings and failures
    strict = ReportThresholds(reprojection_rms_px=(1e-4, 1e9), parallax_worst_px=(1e-4, 2e-4))
    redone = {c.name: c for c in evaluate(metrics, strict)}
    assert redone["narrow: reprojection RMS"].status == "warn"
    assert redone["parallax 20-200 m with the written homography"].status == "fail"
    assert worst(c.status for c in redone.values()) == "fail"


def test_verdict_fails_on_a_fold_and_missing_corners(metrics: dict[str, Any]) -> None:
    bad = copy.deepcopy(metrics)
    bad["cameras"]["wide"]["monotonic"] = {"ok": False, "min_step_px": -0.2, "fold_at_px": [5.0, 6.0]}
    bad["cameras"]["narrow"]["camera"]["corners_covered"] = False
    checks = {c.name: c for c in evaluate(bad, ReportThresholds())}
    assert checks["wide: distortion monotonic"].status == "fail"
    assert checks["narrow: image corners covered"].status == "warn"
    assert "corners" in checks["narrow: image corners covered"].note


def test_report_opens_in_chromium_with_every_plot(folder: Path) -> None:
    seen = images_in_browser(folder / "report.html")
    assert seen["title"].startswith("dualcam-calib report")
    alts = [im["alt"] for im in seen["images"]]
    assert alts == PLOTS
    broken = [im for im in seen["images"] if not (im["complete"] and im["width"] > 50
                                                  and im["height"] > 50)]
    assert not broken, broken


def test_report_numbers_are_the_calibration_numbers(folder: Path, metrics: dict[str, Any]) -> None:
    page = (folder / "report.html").read_text()
    verdict = worst(c["status"] for c in metrics["checks"]).upper()
    assert f"Verdict: <b>{verdict}</b>" in page
    for c in metrics["checks"]:
        assert f"<td>{c['name']}</td>" in page.replace("&#x27;", "'")
    bbox = metrics["calibration"]["R0"]["bbox_px"]
    assert ", ".join(f"{v:.1f}" for v in bbox) in page
    assert "http://" not in page and "https://" not in page  # self-contained


def test_distortion_map_is_what_undistortion_moves() -> None:
    from dualcam_calib.geometry.camera import CameraModel

    cam = CameraModel("opencv-radtan", 640, 480, np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]),
                      np.array([-0.2, 0.05, 0, 0, 0]))
    px = np.array([[320.0, 240.0], [600.0, 400.0]])
    d = distortion_displacement(cam, px)
    assert d[0] == pytest.approx(0.0, abs=1e-9)
    # barrel distortion pulls the corner in: the ideal pixel lies further out
    ideal = cam.undistort_points(px[1:])
    assert d[1] == pytest.approx(np.linalg.norm(ideal[0] - px[1]))
    assert np.linalg.norm(ideal[0] - [320, 240]) > np.linalg.norm(px[1] - [320, 240])


def test_report_command_rerenders_from_metrics(folder: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    shutil.copytree(folder, out)
    before = (out / "report.html").read_bytes()
    r = runner.invoke(app, ["report", str(out)])
    assert r.exit_code == 2 and "already exists (use --force" in r.output
    assert (out / "report.html").read_bytes() == before
    r = runner.invoke(app, ["report", str(out), "--force"])
    assert r.exit_code == 0, r.output
    assert "verdict: " in r.output
    # the same plots from the data alone (byte equality is not promised: PNG metadata)
    assert (out / "report.html").read_text().count("<img ") == len(PLOTS)
    r = runner.invoke(app, ["report", str(out), "--html", str(tmp_path / "other.html")])
    assert r.exit_code == 0 and (tmp_path / "other.html").is_file()


def test_report_without_the_capture_still_renders(metrics: dict[str, Any], tmp_path: Path) -> None:
    moved = copy.deepcopy(metrics)
    moved["capture"] = str(tmp_path / "gone")
    for p in moved["homography"]["scene_pairs"]:
        p["narrow"], p["wide"] = str(tmp_path / "gone/n.jpg"), str(tmp_path / "gone/w.jpg")
    page = tmp_path / "report.html"
    page.write_text(render_report(moved))
    assert "were not found" in page.read_text()
    seen = images_in_browser(page)
    assert [im["alt"] for im in seen["images"]] == PLOTS
    assert all(im["width"] > 50 for im in seen["images"])


@pytest.mark.parametrize("content, message", [
    ("{not json", "not JSON"),
    (json.dumps({"schema": "other/1"}), "not a dualcam-calib-metrics/1 file"),
    (json.dumps({"schema": METRICS_SCHEMA, "rig": "x"}), "missing keys"),
])
def test_report_command_bad_metrics(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "metrics.json").write_text(content)
    r = runner.invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 2
    line = r.output.strip()
    assert "\n" not in line and message in line and "metrics.json" in line, line
    assert not (tmp_path / "report.html").exists()


def test_report_command_missing_folder(tmp_path: Path) -> None:
    r = runner.invoke(app, ["report", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "metrics.json" in r.output
    assert not (tmp_path / "nope").exists()


def test_metrics_json_is_strict_json(folder: Path) -> None:
    text = (folder / "metrics.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    # and YAML-free: the report never needs PyYAML
    assert yaml.safe_load(text)["schema"] == METRICS_SCHEMA
