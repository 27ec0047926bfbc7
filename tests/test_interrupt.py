"""An interrupted ``calibrate --force`` leaves the previous result exactly as it was.

``python -m dualcam_calib calibrate CAPTURE --out DIR --force`` runs as a subprocess over a DIR
holding a previous result (a copy of the session's ``small_calibrated`` folder). The run is
caught in the solve: the narrow camera is detected and solved before the wide one is looked at,
so once the narrow images' cache entries are all written the process is in the narrow solve.
Then SIGTERM (or SIGINT) is sent. The run must exit non-zero, DIR must be byte-identical, and no
temporary file or folder may be left anywhere in the test's folder (DIR, beside it, the cache).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import Calibrated

ROOT = Path(__file__).resolve().parents[1]


def _default_signals() -> None:
    # a shell without job control starts background jobs with SIGINT ignored, and Python keeps
    # an ignored SIGINT ignored: the child would never see the Ctrl-C this test sends
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def snapshot(root: Path) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel + ("/" if p.is_dir() else "")] = b"" if p.is_dir() else p.read_bytes()
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_interrupted_run_leaves_the_previous_result(sig: signal.Signals, small_calibrated: Calibrated,
                                                    small_capture: Path, tmp_path: Path) -> None:
    out, cache = tmp_path / "run", tmp_path / "cache"
    shutil.copytree(small_calibrated.folder, out)
    before = snapshot(out)
    assert "calib.yaml" in before and "report.html" in before
    n_narrow = len(list((small_capture / "boards" / "narrow").iterdir()))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "dualcam_calib", "calibrate", str(small_capture),
                             "--out", str(out), "--force", "--cache", str(cache)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_default_signals)
    try:
        deadline = time.monotonic() + 240
        while len(list(cache.glob("detections/*/*.npz"))) < n_narrow:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "narrow detection did not finish"
            time.sleep(0.05)
        time.sleep(1.0)  # into the solves (a few seconds), long before the report
        assert proc.poll() is None, "the run ended before it could be interrupted"
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    print(f"{sig.name}: exit {proc.returncode} after {took:.2f} s; stderr tail {stderr[-200:]!r}")
    assert proc.returncode != 0
    assert proc.returncode == 128 + sig, stderr  # the shell's convention for a signal
    assert "Traceback" not in stderr, stderr
    # the previous result, byte for byte; nothing beside it but the cache; no temporaries
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "run"]
    leftovers = [p for p in tmp_path.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert not leftovers, leftovers
    assert not list(cache.glob("figures/*/*.png"))  # it was stopped before the report


def test_interruption_while_writing_the_set_leaves_the_previous_result(
        small_calibrated: Calibrated, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C between two of the files: the files are built in a sibling folder, so DIR keeps
    the previous set whole (before, an interruption here left new files beside old ones)."""
    import dataclasses

    from dualcam_calib.io import fileio
    from dualcam_calib.pipeline import calibrate as pipeline

    out = tmp_path / "run"
    shutil.copytree(small_calibrated.folder, out)
    before = snapshot(out)
    real = fileio.atomic_write_text
    written: list[Path] = []

    def interrupted(path: str | Path, text: str) -> None:
        if len(written) == 4:
            raise KeyboardInterrupt
        real(path, text)
        written.append(Path(path))

    monkeypatch.setattr(pipeline, "atomic_write_text", interrupted)  # the file system, not a stage
    run = dataclasses.replace(small_calibrated.run, calibration=dataclasses.replace(
        small_calibrated.run.calibration, zeta=0.6))
    with pytest.raises(KeyboardInterrupt):
        pipeline.write_run(run, out)
    assert len(written) == 4
    assert all(p.parent != out for p in written)  # built beside DIR, not in it
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
