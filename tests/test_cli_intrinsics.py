"""CLI: intrinsics on a rendered capture, the detection cache, make-target."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from typer.testing import CliRunner

from dualcam_calib.calib.analysis import projection_diff
from dualcam_calib.cli import app
from dualcam_calib.sim.render import load_ground_truth

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def test_intrinsics_cli_writes_camera_block_and_report(small_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "wide.yaml"
    cache = tmp_path / "cache"
    args = ["intrinsics", str(small_capture), "--camera", "wide", "--out", str(out),
            "--cache", str(cache), "--model", "opencv-fisheye"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    block = yaml.safe_load(out.read_text())
    for key in ("model", "image_size", "camera_matrix", "distortion", "rms_px"):
        assert key in block
    assert block["model"] == "opencv-fisheye"
    assert block["image_size"] == {"width": 1920, "height": 1080}
    assert block["rms_px"] < 0.2
    report = json.loads(out.with_suffix(".json").read_text())
    assert len(report["views"]) + len(report["undetected"]) == 16
    assert report["camera"]["joint_refinement"]["with"] == "narrow"
    assert len(report["corners"]["id"]) == len(report["corners"]["residual_px"])

    # accuracy against the truth the capture was rendered from
    from dualcam_calib.geometry.camera import CameraModel

    rig, _ = load_ground_truth(yaml.safe_load((small_capture / "ground_truth.yaml").read_text()))
    cam = CameraModel.from_dict(block)
    pix = np.array(report["uncertainty"]["pixels"])
    diff, _ = projection_diff(cam, rig.wide, pix)
    assert np.sqrt(np.mean(np.sum(diff**2, axis=1))) < 0.08

    # the rerun reads every detection from the cache and refuses to overwrite without --force
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "already exists" in result.output
    result = runner.invoke(app, [*args, "--force"])
    assert result.exit_code == 0, result.output
    assert "(cached)" in result.output
    assert len(list(cache.rglob("*.npz"))) == 32  # both cameras: the solve is joint


def test_intrinsics_cli_bad_camera_and_missing_capture(tmp_path: Path) -> None:
    result = runner.invoke(app, ["intrinsics", str(tmp_path / "nope"), "--camera", "narrow",
                                 "--out", str(tmp_path / "n.yaml")])
    assert result.exit_code == 2 and "capture folder not found" in result.output
    result = runner.invoke(app, ["intrinsics", str(tmp_path), "--camera", "middle",
                                 "--out", str(tmp_path / "n.yaml")])
    assert result.exit_code == 2 and "narrow or wide" in result.output
    assert not (tmp_path / "n.yaml").exists()


def test_make_target_cli(tmp_path: Path) -> None:
    out = tmp_path / "t.pdf"
    spec = ROOT / "targets" / "charuco_14x10_50mm.yaml"
    result = runner.invoke(app, ["make-target", str(spec), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes().startswith(b"%PDF") and "700 x 500 mm" in result.output
    result = runner.invoke(app, ["make-target", str(spec), "--out", str(out), "--page", "A4"])
    assert result.exit_code == 2 and "does not fit" in result.output
