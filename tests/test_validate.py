"""``dualcam-calib validate``: the calibration of ``small_capture`` applied to held-out captures.

``same_rig_capture`` is the same rig again (it must pass); ``knocked_capture`` is that rig with the
wide camera turned 0.3 deg about its vertical axis after calibration (it must fail, by the
transfer error that turn predicts, while the board checks pass: the lenses did not change).
Each capture is validated ONCE through the CLI (module fixtures; the knocked one with --force
over an earlier result); the rest reuses those runs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import images_in_browser
from conftest import Calibrated
from typer.testing import CliRunner

from dualcam_calib.calib.detect import Detection
from dualcam_calib.calib.heldout import validate_boards
from dualcam_calib.calib.rig import fit_view_fixed
from dualcam_calib.cli import app
from dualcam_calib.errors import CalibrationError
from dualcam_calib.io.capture import load_capture
from dualcam_calib.pipeline import validate as validate_mod
from dualcam_calib.pipeline.calibrate import detect_boards
from dualcam_calib.runtime.calibfile import read_calibration

runner = CliRunner()
KNOCK_DEG = 0.3  # conftest.knocked_capture: wide_rotation_deg=(0, 0.3, 0)


@dataclasses.dataclass
class Run:
    """One ``validate`` through the CLI: its output folder, CLI result, JSON data, duration."""

    out: Path
    cli: Any
    data: dict[str, Any]
    seconds: float


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("validate_cache")


@pytest.fixture(scope="module")
def calib(small_calibrated: Calibrated) -> Path:
    return small_calibrated.folder / "calib.yaml"


@pytest.fixture(scope="module")
def same_rig(calib: Path, same_rig_capture: Path, cache: Path,
             tmp_path_factory: pytest.TempPathFactory) -> Run:
    """Through the CLI, default output layout: from an empty CWD, outputs/<rig>/validate-<stamp>/."""
    cwd = tmp_path_factory.mktemp("validate_cwd")
    old = Path.cwd()
    os.chdir(cwd)
    try:
        t0 = time.perf_counter()
        res = runner.invoke(app, ["validate", str(calib), str(same_rig_capture), "--cache", str(cache)])
        seconds = time.perf_counter() - t0
    finally:
        os.chdir(old)
    assert res.exit_code == 0, (res.output, res.exception)
    folders = list((cwd / "outputs" / "dualcam-sim").iterdir())
    assert len(folders) == 1
    out = folders[0]
    data = json.loads((out / "validation.json").read_text())
    return Run(out, res, data, seconds)


@pytest.fixture(scope="module")
def knocked(calib: Path, knocked_capture: Path, cache: Path,
            tmp_path_factory: pytest.TempPathFactory) -> Run:
    """Through the CLI with --force over an earlier (here: empty) validation.json."""
    out = tmp_path_factory.mktemp("validate_knocked") / "v"
    out.mkdir()
    (out / "validation.json").write_text("{}")
    t0 = time.perf_counter()
    res = runner.invoke(app, ["validate", str(calib), str(knocked_capture), "--out", str(out),
                              "--force", "--cache", str(cache)])
    seconds = time.perf_counter() - t0
    assert res.exit_code == 1, (res.output, res.exception)
    data = json.loads((out / "validation.json").read_text())
    return Run(out, res, data, seconds)


def _checks(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {c["name"]: c for c in data["checks"]}


def _error_line(res: Any) -> str:
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1, res.output
    assert "Traceback" not in res.output
    return lines[0]


# ------------------------------------------------------------------ the two acceptance cases
def test_same_rig_passes(same_rig: Run, same_rig_capture: Path) -> None:
    out, d = same_rig.out, same_rig.data
    assert re.fullmatch(r"validate-\d{8}T\d{6}Z", out.name), out.name
    assert sorted(p.name for p in out.iterdir()) == ["validation.html", "validation.json"]
    assert d["passed"] is True and d["verdict"] == "pass"
    assert "PASS" in same_rig.cli.output
    checks = _checks(d)
    for cam in ("narrow", "wide"):
        b = d["boards"][cam]
        print(f"{cam}: {b['views']} views, {b['corners']} corners, rms {b['rms_px']:.4f} px, "
              f"max {b['max_px']:.4f} px (calibration {b['calibration_rms_px']:.4f} px)")
        assert checks[f"{cam} board RMS (intrinsics fixed)"]["status"] == "pass"
        # every view where the target was found is reported (16 boards rendered)
        assert b["views"] + len(b["undetected"]) == 16 and b["views"] >= 14
        assert b["views_unfitted"] == 0 and len(b["per_view"]) == b["views"]
        assert b["rms_px"] < 0.3 and b["max_px"] < 2.0
        assert all(v["rms_px"] < 0.5 for v in b["per_view"])
    pooled = d["scene"]["pooled"]
    print("same rig transfer:", {k: pooled[k] for k in ("matches", "inliers", "rms_px", "median_px",
                                                        "p95_px", "max_px", "mean_px",
                                                        "own_fit_rms_px", "mapping_error_px")})
    assert checks["scene transfer RMS (pooled)"]["status"] == "pass"
    assert pooled["inliers"] >= 200 and pooled["matches"] >= pooled["inliers"]
    assert pooled["rms_px"] < 0.35  # well below the 1 px threshold
    assert pooled["mean_norm_px"] < 0.1  # no systematic shift
    # the transfer error is mostly match noise: what the mapping adds is smaller than the noise
    assert pooled["mapping_error_px"] < pooled["own_fit_rms_px"]
    m = d["scene"]["matches"]
    assert len(m["transfer_px"]) == len(m["narrow_px"]) == len(m["pair"]) == pooled["inliers"]
    ext = d["extrinsics"]
    print("same rig extrinsics:", ext)
    assert ext["rotation_deg"] < 0.05 and ext["translation_diff_mm"] < 2.0
    print(f"validate (same rig) took {same_rig.seconds:.1f} s")


def test_knocked_fails_by_the_predicted_shift(knocked: Run, calib: Path) -> None:
    d = knocked.data
    assert d["passed"] is False and d["verdict"] == "fail"
    assert "FAIL" in knocked.cli.output
    checks = _checks(d)
    # the lenses did not change: the board views still fit the intrinsics
    for cam in ("narrow", "wide"):
        b = d["boards"][cam]
        print(f"knocked {cam}: {b['views']} views, rms {b['rms_px']:.4f} px")
        assert checks[f"{cam} board RMS (intrinsics fixed)"]["status"] == "pass"
        assert b["rms_px"] < 0.3
    scene = checks["scene transfer RMS (pooled)"]
    assert scene["status"] == "fail" and scene["value"] > 1.0
    assert f"{scene['value']:.4g} px" in knocked.cli.output  # the transfer error is shown

    # Turning the wide camera by a yaw of d moves the image of every ray by about f_wide * d
    # pixels along x (exactly so on the centre row of an equidistant fisheye, which the narrow
    # view's +-24 deg lies within); the mapping still points at the old place, so the
    # transfer (mapped minus matched) is -f_wide * d in x on average.
    f_wide = read_calibration(calib).wide.fx
    predicted = f_wide * math.radians(KNOCK_DEG)
    pooled = d["scene"]["pooled"]
    mx, my = pooled["mean_px"]
    print(f"knocked: predicted shift {predicted:.3f} px (f_wide {f_wide:.1f} px x {KNOCK_DEG} deg), "
          f"measured mean ({mx:+.3f}, {my:+.3f}) px, rms {pooled['rms_px']:.3f} px, "
          f"noise {pooled['own_fit_rms_px']:.3f} px, mapping error {pooled['mapping_error_px']:.3f} px")
    # off the centre row the shift is smaller by cos(elevation): 3 % at the narrow view's top
    # and bottom edges (+-13.5 deg), under 1 % on average
    assert -mx == pytest.approx(predicted, rel=0.05)
    assert abs(my) < 0.1 * predicted
    assert pooled["rms_px"] == pytest.approx(math.hypot(mx, my), rel=0.1)  # a shift, not noise
    assert pooled["own_fit_rms_px"] < 0.35  # the matches themselves are as good as ever
    assert pooled["mapping_error_px"] > 0.9 * predicted
    assert "mean transfer vector" in checks and checks["mean transfer vector"]["status"] == "info"


def test_knocked_extrinsics_diagnostic(knocked: Run) -> None:
    ext = knocked.data["extrinsics"]
    print("knocked extrinsics:", ext)
    assert ext["shared_instants"] >= 3
    assert ext["rotation_deg"] == pytest.approx(KNOCK_DEG, abs=0.05)
    wx, wy, wz = ext["rotation_vector_deg"]  # the turn itself, in the wide frame: about +y
    assert wy == pytest.approx(KNOCK_DEG, abs=0.05) and abs(wx) < 0.05 and abs(wz) < 0.05
    # the camera turned about its own centre: t turns with it by 0.3 deg of 42 mm (0.2 mm)
    assert ext["translation_diff_mm"] < 2.0
    checks = _checks(knocked.data)
    assert checks["extrinsics rotation vs calibration"]["status"] == "info"
    assert checks["extrinsics translation vs calibration"]["status"] == "info"


def test_pages_load_in_browser(same_rig: Run, knocked: Run) -> None:
    for run in (same_rig, knocked):
        page = run.out / "validation.html"
        text = page.read_text()
        assert "(a 1 px error is drawn" in text  # the quiver's scale is stated
        probe = images_in_browser(page)
        images = probe["images"]
        alts = [im["alt"] for im in images]
        assert any(a.startswith("transfer vectors") for a in alts), alts
        assert "transfer error histogram" in alts
        assert "narrow per-view board RMS" in alts and "wide per-view board RMS" in alts
        bad = [im for im in images if not (im["complete"] and im["width"] > 0 and im["height"] > 0)]
        assert not bad, bad
        assert run.data["verdict"].upper() in probe["title"]


def test_page_without_the_narrow_image(knocked: Run) -> None:
    # the transfer plot falls back to a blank frame when the capture has moved away
    data = json.loads(json.dumps(knocked.data))
    for p in data["scene"]["pairs"]:
        p["narrow_image"] = str(knocked.out / "moved.jpg")
    page = validate_mod.render_validation_html(data)
    assert page.count("<img ") == 4 and "Verdict: <b>FAIL</b>" in page


# ------------------------------------------------------------------ a bad view is the finding
def test_bad_view_is_reported_not_dropped(same_rig: Run, same_rig_capture: Path, calib: Path,
                                          cache: Path) -> None:
    cal = read_calibration(calib)
    dets = detect_boards(load_capture(same_rig_capture), "narrow", cache)  # cached by the run
    found = [k for k, d in enumerate(dets) if d.found]
    k = found[len(found) // 2]
    rng = np.random.default_rng(7)
    bad = dataclasses.replace(dets[k], image_points=dets[k].image_points
                              + rng.normal(0.0, 3.0, dets[k].image_points.shape))
    board = validate_boards("narrow", cal.narrow, [*dets[:k], bad, *dets[k + 1:]])
    names = [v.name for v in board.views]
    assert dets[k].path.name in names and len(names) == len(found)
    worst = max(board.views, key=lambda v: v.rms_px)
    assert worst.name == dets[k].path.name and worst.rms_px > 2.5
    assert board.rms_px > same_rig.data["boards"]["narrow"]["rms_px"] * 2
    assert board.rms_px > 1.0  # it decides the verdict: one bad view fails the camera


def test_fit_view_fixed_refuses_an_empty_view(calib: Path) -> None:
    cal = read_calibration(calib)
    empty = Detection(Path("boards/narrow/b99.png"), cal.narrow.image_size, np.zeros(0, np.int64),
                      np.zeros((0, 2)), np.zeros((0, 3)))
    with pytest.raises(CalibrationError, match=r"b99\.png: target not found"):
        fit_view_fixed(cal.narrow, empty)


# ------------------------------------------------------------------ errors and outputs
@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_bad_max_error_px(value: str, calib: Path, same_rig_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "v"
    res = runner.invoke(app, ["validate", str(calib), str(same_rig_capture), "--out", str(out),
                              f"--max-error-px={value}"])
    assert res.exit_code == 2
    line = _error_line(res)
    assert "--max-error-px" in line and "positive finite" in line
    assert not out.exists()


def test_missing_calib_file(same_rig_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "v"
    missing = tmp_path / "nowhere" / "calib.yaml"
    res = runner.invoke(app, ["validate", str(missing), str(same_rig_capture), "--out", str(out)])
    assert res.exit_code == 2
    line = _error_line(res)
    assert str(missing) in line and "not found" in line
    assert not out.exists()


def test_capture_without_boards_or_scene(calib: Path, same_rig_capture: Path, tmp_path: Path) -> None:
    cap = tmp_path / "empty_capture"
    cap.mkdir()
    shutil.copy(same_rig_capture / "rig.yaml", cap / "rig.yaml")
    out = tmp_path / "v"
    res = runner.invoke(app, ["validate", str(calib), str(cap), "--out", str(out)])
    assert res.exit_code == 2
    line = _error_line(res)
    assert str(cap) in line and "no board images" in line and "no scene pairs" in line
    assert not out.exists()


def test_existing_output_refused_without_force(same_rig: Run, calib: Path, same_rig_capture: Path,
                                               tmp_path: Path) -> None:
    before = (same_rig.out / "validation.json").read_bytes()
    res = runner.invoke(app, ["validate", str(calib), str(same_rig_capture), "--out",
                              str(same_rig.out)])
    assert res.exit_code == 2
    line = _error_line(res)
    assert "already exists" in line and "validation.json" in line
    assert (same_rig.out / "validation.json").read_bytes() == before

    # --force: see the knocked fixture, which replaces an earlier validation.json
