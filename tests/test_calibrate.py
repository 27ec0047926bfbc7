"""``dualcam-calib calibrate`` end to end.

The default output layout is checked on the CLI's own run of the sample capture
(``conftest.sample_cli``); accuracy on the rendered ``small_capture`` (seed 21), calibrated once
by the pipeline functions the CLI calls (``small_calibrated``); the rest are cheap failure cases.
No pipeline function is replaced: a refusal is shown to come before the work by the cache folder
it never creates.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import Calibrated, SampleRun
from typer.testing import CliRunner

from dualcam_calib.calib.region import region_r0
from dualcam_calib.cli import app
from dualcam_calib.geometry.polygon import polygon_iou
from dualcam_calib.pipeline.calibrate import write_run
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import read_calibration
from dualcam_calib.runtime.mapping import map_narrow_to_wide
from dualcam_calib.sim.render import load_ground_truth

FILES = ["calib.yaml", "homography.json", "intrinsics_narrow.json", "intrinsics_wide.json"]


def _outputs(folder: Path) -> list[str]:
    """The files of an output folder: the four of the contract (exports may sit beside them)."""
    names = sorted(p.name for p in folder.iterdir())
    assert set(FILES) <= set(names), names
    assert not [n for n in names if n.startswith(".") or n.endswith(".tmp")], names  # no leftovers
    return names

runner = CliRunner()


@pytest.fixture(scope="module")
def calibrated(small_calibrated: Calibrated) -> Calibrated:
    return small_calibrated


@pytest.fixture(scope="module")
def truth(small_capture: Path) -> tuple[Any, np.ndarray]:
    rig, data = load_ground_truth(yaml.safe_load((small_capture / "ground_truth.yaml").read_text()))
    return rig, np.array(data["H_wide_from_narrow"], dtype=np.float64)


def _stamp_dir(cwd: Path) -> Path:
    rig_dir = cwd / "outputs" / "dualcam-sim"
    stamps = [p for p in rig_dir.iterdir() if p.name != "latest"]
    assert len(stamps) == 1, sorted(p.name for p in rig_dir.iterdir())
    return stamps[0]


def test_default_output_layout(sample_cli: SampleRun) -> None:
    cwd = sample_cli.cwd
    assert sample_cli.calibrated.returncode == 0, sample_cli.calibrated.stderr[-2000:]
    assert sorted(p.name for p in cwd.iterdir()) == ["outputs"]
    rig_dir = cwd / "outputs" / "dualcam-sim"
    folder = _stamp_dir(cwd)
    assert sorted(p.name for p in rig_dir.iterdir()) == sorted(["latest", folder.name])
    stamp = dt.datetime.strptime(folder.name, "%Y%m%dT%H%M%SZ")  # UTC stamp, e.g. 20240501T120000Z
    _outputs(folder)
    latest = rig_dir / "latest"
    assert latest.is_symlink()
    assert os.readlink(latest) == folder.name  # relative: the outputs tree can be moved
    assert latest.resolve() == folder.resolve()
    for name in FILES[1:]:
        assert isinstance(json.loads((folder / name).read_text()), dict)

    cal = read_calibration(latest / "calib.yaml")
    assert cal.rig == "dualcam-sim" and cal.zeta == 0.5
    created = dt.datetime.fromisoformat(cal.created_utc)
    assert created.utcoffset() == dt.timedelta(0)
    assert created.replace(tzinfo=None) == stamp
    assert cal.dumps() == (folder / "calib.yaml").read_text(encoding="utf-8")
    assert f"wrote outputs/dualcam-sim/{folder.name}/calib.yaml" in sample_cli.calibrated.stdout


def test_pipeline_writes_what_calibrate_writes(calibrated: Calibrated) -> None:
    folder = _stamp_dir(calibrated.cwd)
    assert calibrated.folder == folder.resolve()
    _outputs(folder)
    assert (folder / "calib.yaml").read_text(encoding="utf-8") == calibrated.written.calibration.dumps()
    # the run's calibration with the verdict of its checks (issue 27: validate reads it)
    q = calibrated.written.calibration.quality
    assert q == {**calibrated.run.calibration.quality, "verdict": calibrated.written.verdict,
                 "failed_checks": [c["name"] for c in calibrated.written.metrics["checks"]
                                   if c["status"] == "fail"]}
    print(f"calibration took {calibrated.seconds:.1f} s")


def test_end_to_end_accuracy(calibrated: Calibrated, truth: tuple[Any, np.ndarray]) -> None:
    rig, H_scene = truth
    cal = RigCalibration.load(calibrated.folder / "calib.yaml")
    grid = rig.narrow.pixel_grid(16.0)
    grid = np.concatenate([grid, [[-0.5, -0.5], [1919.5, -0.5], [1919.5, 1079.5], [-0.5, 1079.5]]])
    # calib.yaml carries the plane at the best depth: against the true rig's homography of that plane
    q = cal.calibration.quality
    assert q["homography_source"] == "plane_at_best_depth"
    H_true = rig.plane_homography(np.array([0.0, 0.0, 1.0]), q["homography_plane_depth_m"])
    got = cal.map_points(grid)
    want = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    err = np.hypot(*(got - want).T)
    assert np.all(np.isfinite(err))
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"mapping vs truth over the narrow image: rms {rms:.4f} px, max {err.max():.4f} px")
    assert rms < 0.05
    # and the SIFT homography of the scene pairs against the true homography of the scene plane
    sift = calibrated.run.homography.result.H_wide_from_narrow
    err = np.hypot(*(map_narrow_to_wide(rig.narrow, rig.wide, sift, grid)
                     - map_narrow_to_wide(rig.narrow, rig.wide, H_scene, grid)).T)
    print(f"SIFT homography vs the scene plane's: rms {np.sqrt(np.mean(err**2)):.4f} px")
    assert np.sqrt(np.mean(err**2)) < 0.05

    true_r0 = region_r0(rig.narrow, rig.wide, H_true)
    iou = polygon_iou(cal.calibration.region.polygon_px, true_r0.polygon_px)
    print(f"R0 IoU with the true region: {iou:.5f}")
    assert iou >= 0.995


def test_out_dir_is_not_overwritten_without_force(calibrated: Calibrated, small_capture: Path,
                                                  tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    cache = tmp_path / "cache"
    monkeypatch.chdir(tmp_path)
    first = write_run(calibrated.run, out)  # what the first calibrate wrote
    names = _outputs(out)
    before = (out / "calib.yaml").read_bytes()
    assert first.folder == out and read_calibration(out / "calib.yaml").zeta == 0.5

    # the second run refuses BEFORE calibrating: it never even opens the detection cache
    second = runner.invoke(app, ["calibrate", str(small_capture), "--out", str(out), "--cache", str(cache)])
    assert second.exit_code == 2, (second.output, second.exception)
    lines = [x for x in second.output.splitlines() if x.strip()]
    assert len(lines) == 1 and "already exists" in lines[0] and str(out / "calib.yaml") in lines[0], lines
    assert (out / "calib.yaml").read_bytes() == before
    assert _outputs(out) == names
    assert not cache.exists() and not (tmp_path / "outputs").exists()

    # --force replaces the folder as a whole, with the new run's files
    again = dataclasses.replace(calibrated.run, calibration=dataclasses.replace(
        calibrated.run.calibration, zeta=0.7))
    write_run(again, out)
    assert (out / "calib.yaml").read_bytes() != before
    assert read_calibration(out / "calib.yaml").zeta == 0.7
    assert _outputs(out) == names


def test_a_capture_of_boards_only_calibrates_through_the_extrinsics(
        calibrated: Calibrated, small_capture: Path, truth: tuple[Any, np.ndarray], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without scene/ the homography is the plane at the best depth from the extrinsics (as it is
    with the scene pairs here): the verdict warns that SIFT had nothing to cross-check, and the
    mapping is as good as the one calibrated with scene pairs, against the rendered truth."""
    capture = tmp_path / "boards_only"
    shutil.copytree(small_capture, capture, ignore=shutil.ignore_patterns("scene"))
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["calibrate", str(capture), "--cache", str(tmp_path / "cache")])
    assert result.exit_code == 0, (result.output, result.exception)
    assert "verdict: WARN" in result.output and "no scene pairs (boards only)" in result.output
    folder = _stamp_dir(tmp_path)
    metrics = json.loads((folder / "metrics.json").read_text())
    checks = {c["name"]: c for c in metrics["checks"]}
    assert checks["homography: scene pairs"]["status"] == "warn"
    assert "nothing checks their rotation" in checks["homography: scene pairs"]["note"]
    assert "SIFT H vs extrinsics-plane H (max)" not in checks
    assert metrics["homography"]["matching"] is None and metrics["homography"]["matches"] is None
    assert b"Boards only" in (folder / "report.html").read_bytes()
    rig, _ = truth
    errors = {}
    for name, path in (("scene pairs", calibrated.folder / "calib.yaml"),
                       ("boards only", folder / "calib.yaml")):
        cal = RigCalibration.load(path)
        q = cal.calibration.quality
        assert q["homography_source"] == "plane_at_best_depth", (name, q)
        H_true = rig.plane_homography(np.array([0.0, 0.0, 1.0]), q["homography_plane_depth_m"])
        grid = rig.narrow.pixel_grid(16.0)
        err = np.hypot(*(cal.map_points(grid) - map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)).T)
        errors[name] = float(np.sqrt(np.mean(err**2)))
    print("mapping error against the truth at the written plane's depth (RMS px):", errors)
    assert "homography_inliers" not in RigCalibration.load(folder / "calib.yaml").calibration.quality
    assert abs(errors["boards only"] - errors["scene pairs"]) <= 0.1 * errors["scene pairs"], errors


def test_a_capture_without_scene_or_shared_boards_is_one_line_error(small_capture: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    capture = tmp_path / "noscene"
    shutil.copytree(small_capture, capture, ignore=shutil.ignore_patterns("scene"))
    for p in (capture / "boards" / "wide").iterdir():  # no stem in both cameras
        p.rename(p.with_name("w" + p.name))
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["calibrate", str(capture), "--cache", str(tmp_path / "cache")])
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1, lines
    assert str(capture / "scene") in lines[0] and "Traceback" not in result.output
    assert "no board view both cameras saw" in lines[0]
    assert not (tmp_path / "outputs").exists()
    assert not (tmp_path / "cache").exists()  # refused before the work
