"""``dualcam-calib calibrate`` end to end on the rendered ``small_capture`` (seed 21).

The whole-rig calibration runs ONCE (module fixture, default output layout under a temporary
CWD); everything else here is a cheap failure case or reuses that run's result.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import Calibrated
from typer.testing import CliRunner

from dualcam_calib import pipeline
from dualcam_calib.calibfile import read_calibration
from dualcam_calib.cli import app
from dualcam_calib.mapping import map_narrow_to_wide
from dualcam_calib.region import polygon_iou, region_r0
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.simulate import load_ground_truth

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


def _stamp_dir(calibrated: Calibrated) -> Path:
    rig_dir = calibrated.cwd / "outputs" / "dualcam-sim"
    stamps = [p for p in rig_dir.iterdir() if p.name != "latest"]
    assert len(stamps) == 1, sorted(p.name for p in rig_dir.iterdir())
    return stamps[0]


def test_default_output_layout(calibrated: Calibrated) -> None:
    assert sorted(p.name for p in calibrated.cwd.iterdir()) == ["outputs"]
    rig_dir = calibrated.cwd / "outputs" / "dualcam-sim"
    assert sorted(p.name for p in rig_dir.iterdir()) == sorted(["latest", _stamp_dir(calibrated).name])
    folder = _stamp_dir(calibrated)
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
    assert cal.dumps() == calibrated.run.calibration.dumps()
    assert f"wrote outputs/dualcam-sim/{folder.name}/calib.yaml" in calibrated.result.output
    print(f"calibrate took {calibrated.seconds:.1f} s")


def test_end_to_end_accuracy(calibrated: Calibrated, truth: tuple[Any, np.ndarray]) -> None:
    rig, H_true = truth
    cal = RigCalibration.load(_stamp_dir(calibrated) / "calib.yaml")
    grid = rig.narrow.pixel_grid(16.0)
    grid = np.concatenate([grid, [[-0.5, -0.5], [1919.5, -0.5], [1919.5, 1079.5], [-0.5, 1079.5]]])
    got = cal.map_points(grid)
    want = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    err = np.hypot(*(got - want).T)
    assert np.all(np.isfinite(err))
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"mapping vs truth over the narrow image: rms {rms:.4f} px, max {err.max():.4f} px")
    assert rms < 0.05

    true_r0 = region_r0(rig.narrow, rig.wide, H_true)
    iou = polygon_iou(cal.calibration.region.polygon_px, true_r0.polygon_px)
    print(f"R0 IoU with the true region: {iou:.5f}")
    assert iou >= 0.995


def _fake_run(calibrated: Calibrated, calls: list[str]):
    """A stand-in for run_calibration returning the module run's result (no second calibration)."""

    def fake(capture: Any, cache_dir: Any, created_utc: str, progress: Any = None, zeta: float = 0.5,
             **_: Any) -> pipeline.RigCalibrationRun:
        calls.append(created_utc)
        run = calibrated.run
        return dataclasses.replace(run, calibration=dataclasses.replace(
            run.calibration, created_utc=created_utc, zeta=zeta))

    return fake


def test_out_dir_is_not_overwritten_without_force(calibrated: Calibrated, small_capture: Path,
                                                  tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    cache = ["--cache", str(tmp_path / "cache")]
    calls: list[str] = []
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pipeline, "run_calibration", _fake_run(calibrated, calls))
    first = runner.invoke(app, ["calibrate", str(small_capture), "--out", str(out), *cache])
    assert first.exit_code == 0, first.output
    names = _outputs(out)
    assert not (tmp_path / "outputs").exists()  # --out: no default tree, no latest link
    before = (out / "calib.yaml").read_bytes()
    assert read_calibration(out / "calib.yaml").zeta == 0.5

    # the second run must refuse BEFORE calibrating: run_calibration is not called at all
    def must_not_run(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("calibrate ran the calibration before refusing the existing output")

    monkeypatch.setattr(pipeline, "run_calibration", must_not_run)
    t0 = time.perf_counter()
    second = runner.invoke(app, ["calibrate", str(small_capture), "--out", str(out), *cache])
    refused_s = time.perf_counter() - t0
    assert second.exit_code == 2, (second.output, second.exception)
    lines = [x for x in second.output.splitlines() if x.strip()]
    assert len(lines) == 1 and "already exists" in lines[0] and str(out / "calib.yaml") in lines[0], lines
    assert (out / "calib.yaml").read_bytes() == before
    assert _outputs(out) == names
    print(f"refused in {refused_s:.2f} s (the calibration took {calibrated.seconds:.1f} s)")

    monkeypatch.setattr(pipeline, "run_calibration", _fake_run(calibrated, calls))
    forced = runner.invoke(app, ["calibrate", str(small_capture), "--out", str(out), "--force",
                                 "--zeta", "0.7", *cache])
    assert forced.exit_code == 0, forced.output
    assert len(calls) == 2
    assert (out / "calib.yaml").read_bytes() != before
    assert read_calibration(out / "calib.yaml").zeta == 0.7
    assert _outputs(out) == names


def test_capture_without_scene_is_one_line_error(small_capture: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    capture = tmp_path / "noscene"
    shutil.copytree(small_capture, capture, ignore=shutil.ignore_patterns("scene"))
    assert not (capture / "scene").exists() and (capture / "boards" / "wide").is_dir()
    monkeypatch.chdir(tmp_path)

    def must_not_run(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("calibration started on a capture without scene pairs")

    monkeypatch.setattr(pipeline, "run_calibration", must_not_run)
    result = runner.invoke(app, ["calibrate", str(capture), "--cache", str(tmp_path / "cache")])
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1, lines
    assert str(capture / "scene") in lines[0] and "Traceback" not in result.output
    assert not (tmp_path / "outputs").exists()
