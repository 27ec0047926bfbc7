"""Shared fixtures: rendered captures and their calibrations, each made once per test session.

``small_capture`` (seed 21) is the main test capture. ``same_rig_capture`` is another capture of
the same rig (rig seed 21, other poses, textures and noise); ``knocked_capture`` is one more of
that rig with the wide camera turned by 0.3 deg about its vertical axis after calibration.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from dualcam_calib.simulate import SimOptions, write_capture


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered DualCam capture (seed 21): 16 board instants, 1 scene pair, JPEG."""
    out = tmp_path_factory.mktemp("capture") / "small"
    write_capture(out, SimOptions(seed=21, n_boards=16, n_scenes=1, supersample=2))
    return out


@pytest.fixture(scope="session")
def same_rig_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rig of ``small_capture`` captured again: 16 other board instants, another scene."""
    out = tmp_path_factory.mktemp("capture") / "same_rig"
    write_capture(out, SimOptions(seed=22, rig_seed=21, n_boards=16, n_scenes=1, supersample=2))
    return out


@pytest.fixture(scope="session")
def knocked_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rig of ``small_capture`` with its wide camera turned 0.3 deg (yaw): 6 boards, 1 scene."""
    out = tmp_path_factory.mktemp("capture") / "knocked"
    write_capture(out, SimOptions(seed=23, rig_seed=21, n_boards=6, n_scenes=1, supersample=2,
                                  wide_rotation_deg=(0.0, 0.3, 0.0)))
    return out


@dataclasses.dataclass
class Calibrated:
    """A ``calibrate`` run through the CLI: its CWD, CLI result, pipeline result and duration."""

    cwd: Path
    result: Any
    run: Any  # pipeline.RigCalibrationRun
    seconds: float

    @property
    def folder(self) -> Path:
        """The output folder (``outputs/<rig>/latest`` resolved)."""
        return (self.cwd / "outputs" / "dualcam-sim" / "latest").resolve()


def invoke_recorded(module: Any, name: str, args: list[str], cwd: Path | None = None
                    ) -> tuple[Any, list[Any], float]:
    """The CLI with ``module.name`` (a stage function) recorded: (CLI result, its results, s)."""
    from dualcam_calib.cli import app

    results: list[Any] = []
    real = getattr(module, name)

    def recording(*a: Any, **k: Any) -> Any:
        results.append(real(*a, **k))
        return results[-1]

    old = Path.cwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(module, name, recording)
            t0 = time.perf_counter()
            res = CliRunner().invoke(app, args)
            seconds = time.perf_counter() - t0
    finally:
        os.chdir(old)
    return res, results, seconds


def calibrate_via_cli(capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Calibrated:
    """`calibrate CAPTURE --cache TMP` from an empty temporary CWD (default output layout)."""
    from dualcam_calib import pipeline

    cwd = tmp_path_factory.mktemp("calibrate_cwd")
    cache = tmp_path_factory.mktemp("calibrate_cache")
    result, runs, seconds = invoke_recorded(pipeline, "run_calibration",
                                            ["calibrate", str(capture), "--cache", str(cache)], cwd)
    assert result.exit_code == 0, (result.output, result.exception)
    assert len(runs) == 1
    return Calibrated(cwd, result, runs[0], seconds)


@pytest.fixture(scope="session")
def small_calibrated(small_capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Calibrated:
    """``calibrate`` of ``small_capture`` (read-only for tests: copy before changing anything)."""
    return calibrate_via_cli(small_capture, tmp_path_factory)


@pytest.fixture(scope="session")
def same_rig_calibrated(same_rig_capture: Path, tmp_path_factory: pytest.TempPathFactory
                        ) -> Calibrated:
    """``calibrate`` of ``same_rig_capture`` (read-only for tests)."""
    return calibrate_via_cli(same_rig_capture, tmp_path_factory)
