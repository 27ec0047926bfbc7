"""The same capture gives the same calib.yaml as a reference commit: refactoring changes no result.

``REFERENCE`` is the last commit whose outputs this code must reproduce byte for byte (apart from
``created_utc``). A change that alters results on purpose (a better solver, say) moves it to
itself, and says so in its commit; every other change must leave the bytes alone. Both sides run
here, on this machine, on the same rendered capture: float rounding differs between CPUs, so a
stored file could not be compared across machines. The reference's package is taken from git
(``git archive``); without the repository's history the test is skipped.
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
#: the commit before the package restructure (issue 14), which changed no result
REFERENCE = "6c61d37a"


def _reference_tree(dest: Path) -> Path | None:
    """The reference commit's ``dualcam_calib`` package unpacked under ``dest``, or None."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", REFERENCE, "dualcam_calib"],
                             capture_output=True, timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    with tarfile.open(fileobj=io.BytesIO(out.stdout)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def _without_created(text: str) -> str:
    return re.sub(r"(?m)^created_utc: .*$", "created_utc: <>", text)


def test_calib_yaml_is_the_reference_commits(small_calibrated: Calibrated, small_capture: Path,
                                             tmp_path: Path) -> None:
    tree = _reference_tree(tmp_path / "reference")
    if tree is None:
        pytest.skip(f"commit {REFERENCE} is not in this clone's history")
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
