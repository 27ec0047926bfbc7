"""The same capture gives the same calib.yaml as a reference commit: refactoring changes no result.

The reference is the newest commit that changed results on purpose (a better solver, say): its
message has a line ``Results-change: <why>``. Every other change must reproduce its outputs byte
for byte (apart from ``created_utc``); a change that alters them on purpose says so with that
line, and becomes the reference of the commits after it. Both sides run here, on this machine,
on the same rendered capture: float rounding differs between CPUs, so a stored file could not be
compared across machines. The reference's package is taken from git (``git archive``); without
the repository's history the test is skipped.
"""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
from conftest import Calibrated

ROOT = Path(__file__).resolve().parents[1]
#: the marker of a commit that changes results on purpose
TRAILER = "^Results-change: "


def _git(*args: str) -> subprocess.CompletedProcess[bytes] | None:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, timeout=120,
                              check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None


def reference_commit() -> str | None:
    """The newest commit (HEAD or before) whose message marks a change of results, or None."""
    out = _git("log", "-1", "--format=%H", f"--grep={TRAILER}", "HEAD")
    if out is None or out.returncode != 0:
        return None
    sha = out.stdout.decode().strip()
    return sha or None


def _reference_tree(commit: str, dest: Path) -> Path | None:
    """The commit's ``dualcam_calib`` package unpacked under ``dest``, or None."""
    out = _git("archive", "--format=tar", commit, "dualcam_calib")
    if out is None or out.returncode != 0:
        return None
    with tarfile.open(fileobj=io.BytesIO(out.stdout)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def _without_created(text: str) -> str:
    return re.sub(r"(?m)^created_utc: .*$", "created_utc: <>", text)


def test_calib_yaml_is_the_reference_commits(small_calibrated: Calibrated, small_capture: Path,
                                             tmp_path: Path) -> None:
    commit = reference_commit()
    tree = _reference_tree(commit, tmp_path / "reference") if commit else None
    if tree is None:
        pytest.skip("no commit marked 'Results-change:' in this clone's history")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "dualcam_calib", "calibrate", str(small_capture), "--out",
                           str(out), "--cache", str(tmp_path / "cache")], cwd=tmp_path, capture_output=True,
                          text=True, timeout=900, env={**os.environ, "PYTHONPATH": str(tree)})
    assert proc.returncode in (0, 1), proc.stderr[-2000:]
    ours = (small_calibrated.folder / "calib.yaml").read_text(encoding="utf-8")
    theirs = (out / "calib.yaml").read_text(encoding="utf-8")
    assert _without_created(ours) == _without_created(theirs)
    for name in ("homography.json", "camchain.yaml"):
        assert (small_calibrated.folder / name).read_bytes() == (out / name).read_bytes(), name
