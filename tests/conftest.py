"""Shared fixtures: rendered captures and their calibrations, each made once per test session.

``small_capture`` (seed 21) is the main test capture. ``same_rig_capture`` is another capture of
the same rig (rig seed 21, other poses, textures and noise); ``knocked_capture`` is one more of
that rig with the wide camera turned by 0.3 deg about its vertical axis after calibration.

The fast tier: every test that renders or calibrates a whole capture is marked ``slow``
(``python -m pytest -m "not slow"`` leaves them out). A test is marked when it uses, directly or
through other fixtures, one of :data:`SLOW_FIXTURES` or of its module's own ``SLOW_FIXTURES``
(:func:`pytest_collection_modifyitems`); a test that renders or calibrates inline carries
``@pytest.mark.slow`` itself.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dualcam_calib.sim.render import SimOptions, write_capture

#: the session fixtures here that render or calibrate a whole capture (a minute or more each)
SLOW_FIXTURES = frozenset({"small_capture", "same_rig_capture", "knocked_capture", "small_calibrated",
                           "same_rig_calibrated", "sample_cli"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test whose fixture closure holds a fixture that renders or calibrates:
    one of :data:`SLOW_FIXTURES`, or one its module names in its own ``SLOW_FIXTURES``."""
    for item in items:
        slow = SLOW_FIXTURES | getattr(getattr(item, "module", None), "SLOW_FIXTURES", frozenset())
        if slow.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def made_once(tmp_path_factory: pytest.TempPathFactory, name: str, make: Callable[[Path], Any]) -> Any:
    """``make(folder)``'s result, made once per test run even with the tests spread over xdist
    workers (read-only for tests).

    Each worker holds its own session fixtures, and a render or a calibration takes a minute
    here: the first worker to need one makes it under a file lock, in a folder all workers of
    the run share (pytest's base temp's parent), and leaves the result pickled beside it; the
    others wait for the lock and read it.
    """
    import fcntl
    import pickle
    import shutil

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    shared = root / "made_once"
    shared.mkdir(exist_ok=True)
    done = shared / f"{name}.pickle"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if done.is_file():
            return pickle.loads(done.read_bytes())
        folder = shared / name
        shutil.rmtree(folder, ignore_errors=True)  # what a failed attempt left
        folder.mkdir()
        value = make(folder)
        part = shared / f"{name}.part"
        part.write_bytes(pickle.dumps(value))
        part.rename(done)
        return value


def rendered_once(tmp_path_factory: pytest.TempPathFactory, name: str, opt: SimOptions) -> Path:
    """A capture rendered once per test run (:func:`made_once`)."""
    def render(folder: Path) -> Path:
        write_capture(folder / "capture", opt)
        return folder / "capture"

    return made_once(tmp_path_factory, name, render)


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered DualCam capture (seed 21): 16 board instants, 1 scene pair, JPEG."""
    return rendered_once(tmp_path_factory, "small", SimOptions(seed=21, n_boards=16, n_scenes=1,
                                                                supersample=2))


@pytest.fixture(scope="session")
def same_rig_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rig of ``small_capture`` captured again: 16 other board instants, another scene."""
    return rendered_once(tmp_path_factory, "same_rig", SimOptions(seed=22, rig_seed=21, n_boards=16,
                                                                   n_scenes=1, supersample=2))


@pytest.fixture(scope="session")
def knocked_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The rig of ``small_capture`` with its wide camera turned 0.3 deg (yaw): 6 boards, 1 scene."""
    return rendered_once(tmp_path_factory, "knocked", SimOptions(
        seed=23, rig_seed=21, n_boards=6, n_scenes=1, supersample=2, wide_rotation_deg=(0.0, 0.3, 0.0)))


@dataclasses.dataclass
class Calibrated:
    """A calibration made with the pipeline's own functions (``run_calibration``, then
    ``write_run`` into the default layout under ``cwd``): the run, its folder, its duration."""

    cwd: Path
    run: Any  # pipeline.calibrate.RigCalibrationRun
    written: Any  # pipeline.calibrate.WrittenRun
    seconds: float

    @property
    def folder(self) -> Path:
        """The output folder (``outputs/<rig>/latest`` resolved)."""
        return (self.cwd / "outputs" / self.run.calibration.rig / "latest").resolve()


def calibrate_capture(capture: Path, work: Path) -> Calibrated:
    """What ``calibrate CAPTURE`` does, through the pipeline functions it calls (in ``work``)."""
    import datetime as dt

    from dualcam_calib.io.capture import load_capture
    from dualcam_calib.pipeline.calibrate import run_calibration, write_run

    cwd, cache = work / "cwd", work / "cache"
    cwd.mkdir()
    cache.mkdir()
    now = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    t0 = time.perf_counter()
    run = run_calibration(load_capture(capture, require_scene=True), cache, now.isoformat())
    folder = cwd / "outputs" / run.calibration.rig / now.strftime("%Y%m%dT%H%M%SZ")
    written = write_run(run, folder, latest=True)
    return Calibrated(cwd, run, written, time.perf_counter() - t0)


@pytest.fixture(scope="session")
def small_calibrated(small_capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Calibrated:
    """The calibration of ``small_capture`` (read-only for tests: copy before changing anything)."""
    return made_once(tmp_path_factory, "small_calibrated", lambda w: calibrate_capture(small_capture, w))


@pytest.fixture(scope="session")
def same_rig_calibrated(same_rig_capture: Path, tmp_path_factory: pytest.TempPathFactory
                        ) -> Calibrated:
    """The calibration of ``same_rig_capture`` (read-only for tests)."""
    return made_once(tmp_path_factory, "same_rig_calibrated",
                     lambda w: calibrate_capture(same_rig_capture, w))


# ------------------------------------------------------------------ the CLI on the sample
ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_captures" / "dualcam-sim"


def checkout_env(**extra: str) -> dict[str, str]:
    """The environment for a child Python that must import this checkout's package, whatever its
    working folder and whichever package is installed: PYTHONPATH is the repository root."""
    return {**os.environ, "PYTHONPATH": str(ROOT), **extra}


def run_cli(args: list[str], cwd: Path, umask: int | None = None, wait: bool = True,
            **env: str) -> Any:
    """``python -m dualcam_calib ARGS`` in a real process (the user's path); a CompletedProcess,
    or with ``wait=False`` the running Popen."""
    import subprocess
    import sys

    full = checkout_env(**env)
    pre = (lambda: os.umask(umask)) if umask is not None else None
    cmd = [sys.executable, "-m", "dualcam_calib", *args]
    if not wait:
        return subprocess.Popen(cmd, cwd=cwd, env=full, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, preexec_fn=pre)
    return subprocess.run(cmd, cwd=cwd, env=full, capture_output=True, text=True, timeout=900,
                          preexec_fn=pre)


def _flat(path: Path, size: tuple[int, int], level: int, seed: int) -> None:
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    img = np.clip(level + rng.normal(0, 2.0, (size[1], size[0])), 0, 255).astype(np.uint8)
    assert cv2.imwrite(str(path), img)


@dataclasses.dataclass
class SampleRun:
    """``calibrate`` and then ``validate`` of the sample capture through the CLI (real processes),
    with junk frames added: a flat frame (the board out of the narrow view, a plain wall), a
    zero-byte wide frame and a blank scene pair."""

    capture: Path
    cwd: Path
    cache: Path
    calibrated: Any  # subprocess.CompletedProcess
    validated: Any
    validation: Path

    @property
    def folder(self) -> Path:
        return (self.cwd / "outputs" / "dualcam-sim" / "latest").resolve()


@pytest.fixture(scope="session")
def sample_cli(tmp_path_factory: pytest.TempPathFactory) -> SampleRun:
    return made_once(tmp_path_factory, "sample_cli", _sample_cli)


def _sample_cli(base: Path) -> SampleRun:
    import shutil

    cap, cwd, cache = base / "capture", base / "cwd", base / "cache"
    shutil.copytree(SAMPLE, cap)
    cwd.mkdir()
    _flat(cap / "boards" / "narrow" / "9990.png", (1920, 1080), 150, 1)
    (cap / "boards" / "wide" / "9991.jpg").write_bytes(b"")
    for cam, level in (("narrow", 90), ("wide", 100)):
        _flat(cap / "scene" / cam / "9992.png", (1920, 1080), level, 2)
    calibrated = run_cli(["calibrate", str(cap), "--cache", str(cache)], cwd, COLUMNS="250")
    out = (cwd / "outputs" / "dualcam-sim" / "latest").resolve()
    validated = run_cli(["validate", str(out / "calib.yaml"), str(cap), "--out", str(base / "val"),
                         "--cache", str(cache)], base)
    return SampleRun(cap, cwd, cache, calibrated, validated, base / "val")
