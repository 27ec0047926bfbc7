"""End-to-end CLI: version, simulate, inspect, and one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import checkout_env
from typer.testing import CliRunner

from dualcam_calib import __version__
from dualcam_calib.cli import app

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_captures" / "dualcam-sim"
runner = CliRunner()


def test_version_and_help() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"dualcam-calib {__version__}"
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "simulate" in result.output and "inspect" in result.output


def test_python_dash_m_runs_the_same_cli() -> None:
    out = subprocess.run([sys.executable, "-m", "dualcam_calib", "--version"],
                         capture_output=True, text=True, check=True, env=checkout_env())
    assert out.stdout.strip() == f"dualcam-calib {__version__}"


@pytest.mark.slow  # renders and writes a capture
def test_simulate_then_inspect(tmp_path: Path) -> None:
    out = tmp_path / "cap"
    args = ["simulate", str(out), "--seed", "9", "--n-boards", "1", "--n-scenes", "1",
            "--supersample", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["boards", "ground_truth.yaml", "rig.yaml", "scene"]
    assert not list(tmp_path.glob(".cap.*")), "temporary folder left behind"
    result = runner.invoke(app, ["inspect", str(out)])
    assert result.exit_code == 0, result.output
    assert "1920x1080" in result.output and "scene pairs: 1" in result.output

    # an existing capture is not overwritten without --force, and is left untouched
    before = (out / "rig.yaml").read_bytes()
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "already exists" in result.output and str(out) in result.output
    assert (out / "rig.yaml").read_bytes() == before


def test_inspect_bad_capture_is_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "rig.yaml").write_text("name: [unclosed\n")
    result = runner.invoke(app, ["inspect", str(tmp_path)])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "rig.yaml" in lines[0] and "YAML" in lines[0]
    assert "Traceback" not in result.output


def test_sample_capture_is_valid() -> None:
    result = runner.invoke(app, ["inspect", str(SAMPLE)])
    assert result.exit_code == 0, result.output
    assert "dualcam-sim" in result.output and "scene pairs: 3" in result.output
