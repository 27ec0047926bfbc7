"""Shared fixtures: a small rendered capture, made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from dualcam_calib.simulate import SimOptions, write_capture


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered DualCam capture (seed 21): 16 board instants, 1 scene pair, JPEG."""
    out = tmp_path_factory.mktemp("capture") / "small"
    write_capture(out, SimOptions(seed=21, n_boards=16, n_scenes=1, supersample=2))
    return out
