"""Workshop-proof: what a new user hits first, each through the CLI in a real process.

- the sample capture, with junk frames added (a flat frame, an empty file, a blank scene pair),
  calibrates (the skipped frames listed on the terminal, in the JSON and the report) and then
  validates against itself;
- two runs on one output: one result kept, one refusal, nothing mixed; default folders unique;
- unwritable outputs refused before any work; an unwritable cache is a warning;
- EXIF orientation and 12-bit PNGs decoded as the sensor wrote them;
- outputs get the umask's modes; temporaries of dead runs are removed;
- a calibration whose verdict is FAIL exits 1 (with its files written) and says why.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import SampleRun, run_cli
from PIL import Image

from dualcam_calib.calib.detect import detect_file
from dualcam_calib.io.fileio import lock_new_folder, lock_outputs
from dualcam_calib.io.images import read_grey
from dualcam_calib.io.targets import CharucoSpec
from dualcam_calib.runtime.calibfile import read_calibration

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_captures" / "dualcam-sim"


cli = run_cli


def lines(proc: subprocess.CompletedProcess[str]) -> list[str]:
    return [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]


def test_junk_frames_are_skipped_and_reported(sample_cli: SampleRun) -> None:
    proc = sample_cli.calibrated
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = proc.stdout + proc.stderr
    assert "verdict: PASS" in text
    # the terminal lists every skipped frame with its reason
    assert re.search(r"skipped boards/narrow: \d+ image\(s\): .*9990\.png: blank image", text)
    assert "9991.jpg: unreadable image (empty file)" in text
    assert re.search(r"skipped scene: 1 image\(s\): 9992: blank image \(narrow", text)
    out = sample_cli.folder
    narrow = json.loads((out / "intrinsics_narrow.json").read_text())
    wide = json.loads((out / "intrinsics_wide.json").read_text())
    assert {"name": "9991.jpg", "reason": "unreadable image (empty file)"} in wide["skipped"]
    skipped = {v["name"]: v["reason"] for v in narrow["skipped"]}
    assert skipped["9990.png"].startswith("blank image (no contrast: ")
    # the views on one line (0022: 6 corners, 0036: 7) are skipped by the one view filter
    assert skipped["0022.jpg"].startswith("too few corners (6, need 8)")
    # the console's view count is calib.yaml's
    cal = yaml.safe_load((out / "calib.yaml").read_text())
    for cam in ("narrow", "wide"):
        used = cal["cameras"][cam]["views_used"]
        assert f"{used} of 41 views used" in text, (cam, used)
    homography = json.loads((out / "homography.json").read_text())
    assert [p["name"] for p in homography["skipped_pairs"]] == ["9992"]
    assert "9992" not in homography["matching"]["pairs"]
    page = (out / "report.html").read_text()
    assert "9990.png" in page and "9991.jpg" in page and "skipped: blank image" in page


def test_validate_passes_on_the_capture_it_was_calibrated_on(sample_cli: SampleRun) -> None:
    proc = sample_cli.validated
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    data = json.loads((sample_cli.validation / "validation.json").read_text())
    assert data["verdict"] == "pass"
    for cam in ("narrow", "wide"):
        b = data["boards"][cam]
        assert b["views_unfitted"] == 0 and b["rms_px"] < 0.1, b["rms_px"]
        # the same views calibrate skipped, for the same reasons
        cal = json.loads((sample_cli.folder / f"intrinsics_{cam}.json").read_text())
        assert {v["name"] for v in b["skipped"]} == {v["name"] for v in cal["skipped"]}
    assert data["boards"]["narrow"]["max_px"] < 1.0  # no placeholder residual anywhere


# ------------------------------------------------------------------ one output, two runs
def _wait_for(path: Path, proc: subprocess.Popen[str], seconds: float = 300) -> None:
    end = time.monotonic() + seconds
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < end, f"{path} never appeared"
        time.sleep(0.05)


def test_two_runs_on_one_output_one_refused(small_capture: Path, tmp_path: Path) -> None:
    out = tmp_path / "X"
    args = ["calibrate", str(small_capture), "--out", str(out), "--cache", str(tmp_path / "cache")]
    first = cli(args, tmp_path, wait=False)
    _wait_for(tmp_path / ".X.lock", first)
    second = cli(args, tmp_path)
    err = lines(second)
    assert second.returncode == 2 and len(err) == 1, err
    assert err[0].startswith(f"error: {out}: another dualcam-calib run is writing this output "
                             f"(pid {first.pid})"), err
    _, stderr = first.communicate(timeout=900)
    assert first.returncode == 0, stderr[-2000:]
    # the result is the first run's, whole: its own created_utc in every file that has one
    cal = read_calibration(out / "calib.yaml")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["created_utc"] == cal.created_utc
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    # the modes the umask gives (the temporaries were 0600 / 0700)
    assert (out.stat().st_mode & 0o777, (out / "calib.yaml").stat().st_mode & 0o777) == (0o755, 0o644)


def test_default_output_folders_are_unique(tmp_path: Path) -> None:
    a, locks_a = lock_new_folder(tmp_path / "rig", "20261218T010203Z")
    b, locks_b = lock_new_folder(tmp_path / "rig", "20261218T010203Z")  # same second
    assert (a.name, b.name) == ("20261218T010203Z", "20261218T010203Z-2")
    locks_a.release()
    locks_b.release()
    assert sorted(p.name for p in (tmp_path / "rig").iterdir()) == []  # lock files gone


def test_umask_is_respected(tmp_path: Path) -> None:
    proc = cli(["make-target", str(ROOT / "targets" / "charuco_14x10_50mm.yaml"), "--out",
                str(tmp_path / "sub" / "t.pdf")], tmp_path, umask=0o027)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "sub").stat().st_mode & 0o777 == 0o750
    assert (tmp_path / "sub" / "t.pdf").stat().st_mode & 0o777 == 0o640


def test_temporaries_of_dead_runs_are_removed(tmp_path: Path) -> None:
    stale_dir = tmp_path / ".t.pdf.k3j9x_a1.tmp"  # what a SIGKILL-ed run leaves
    stale_dir.mkdir()
    (stale_dir / "half.bin").write_bytes(b"x" * 100)
    stale_file = tmp_path / ".t.pdf.zz81aq0e.tmp"
    stale_file.write_bytes(b"partial")
    other = tmp_path / ".t.pdf.yaml.abcdefgh.tmp"  # another target's: not ours to remove
    other.write_bytes(b"")
    proc = cli(["make-target", str(ROOT / "targets" / "charuco_14x10_50mm.yaml"), "--out",
                str(tmp_path / "t.pdf")], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not stale_dir.exists() and not stale_file.exists() and other.exists()


def test_a_live_runs_temporaries_are_kept(tmp_path: Path) -> None:
    target = tmp_path / "t.pdf"
    live = tmp_path / ".t.pdf.k3j9x_a1.tmp"
    holder = subprocess.Popen(  # another process holding the output's lock
        [sys.executable, "-c", "import sys, time; from dualcam_calib.io.fileio import lock_outputs;"
         f"locks = lock_outputs([{str(target)!r}]); print('locked', flush=True); time.sleep(60)"],
        env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        live.write_bytes(b"being written")  # by the holder, say
        proc = cli(["make-target", str(ROOT / "targets" / "charuco_14x10_50mm.yaml"), "--out",
                    str(target)], tmp_path)
        assert proc.returncode == 2 and "another dualcam-calib run is writing" in proc.stderr
        assert live.exists() and not target.exists()
    finally:
        holder.kill()
        holder.wait()


_KILLED_RUN = """
import sys, time
from pathlib import Path
from dualcam_calib.io.fileio import atomic_directory, lock_new_folder
folder, locks = lock_new_folder(Path(sys.argv[1]), "20261218T010203Z")
with locks, atomic_directory(folder, locks=locks) as tmp:
    (tmp / "report.html").write_text("half a report" * 1000)
    print("writing", flush=True)
    time.sleep(600)
"""


def test_a_later_run_removes_what_a_killed_run_left_in_the_rigs_folder(tmp_path: Path) -> None:
    # issue 27: the SIGKILL-ed run's .<stamp>.*.tmp/ and .lock stayed after four later runs
    import signal

    rig_dir = tmp_path / "outputs" / "junk-rig"
    dead = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(rig_dir)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert dead.stdout.readline().strip() == "writing"
    dead.send_signal(signal.SIGKILL)
    dead.wait()
    assert len([p for p in rig_dir.iterdir() if p.name.startswith(".")]) == 2  # .tmp/ and .lock
    cap = tmp_path / "cap"  # a capture calibrate refuses at once, after taking its output lock
    for cam in ("narrow", "wide"):
        (cap / "boards" / cam).mkdir(parents=True)
        for k in range(3):
            cv2.imwrite(str(cap / "boards" / cam / f"{k}.png"), np.full((48, 64), 40 * k, np.uint8))
        (cap / "scene" / cam).mkdir(parents=True)
        cv2.imwrite(str(cap / "scene" / cam / "s.png"), np.full((48, 64), 90, np.uint8))
    (cap / "rig.yaml").write_text(yaml.safe_dump({"name": "junk-rig", "target": {
        "type": "charuco", "squares_x": 5, "squares_y": 4, "square_size_m": 0.04,
        "marker_size_m": 0.03, "dictionary": "DICT_4X4_50"}}))
    proc = cli(["calibrate", str(cap), "--cache", str(tmp_path / "cache")], tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert list(rig_dir.iterdir()) == [], list(rig_dir.iterdir())


# ------------------------------------------------------------------ unwritable places
@contextlib.contextmanager
def unwritable(folder: Path) -> Iterator[None]:
    """``folder`` made unwritable for this user: immutable for root (chattr +i; root ignores
    modes), mode 0555 otherwise."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:
        if shutil.which("chattr") is None or subprocess.run(
                ["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
            pytest.skip("root without chattr +i: no way to make a folder unwritable")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)


def test_unwritable_output_is_refused_before_work(small_capture: Path, tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    with unwritable(ro):
        for out in (ro / "run1", ro):
            proc = cli(["calibrate", str(small_capture), "--out", str(out), "--cache",
                        str(tmp_path / "cache")], tmp_path)
            err = lines(proc)
            assert proc.returncode == 2 and len(err) == 1 and "Traceback" not in proc.stderr, err
            assert err[0] == f"error: {ro}: folder is not writable (permission denied)", err
            assert not (tmp_path / "cache").exists()  # refused before the detection started
        assert list(ro.iterdir()) == []


def test_unwritable_cache_is_a_warning_and_one_camera_needs_only_its_folder(
        small_capture: Path, tmp_path: Path) -> None:
    cap = tmp_path / "cap"
    shutil.copytree(small_capture, cap)
    for p in (cap / "boards" / "wide").iterdir():  # the wide camera's boards are not here yet
        p.unlink()
    cache = tmp_path / "cache"
    with unwritable(cache):
        proc = cli(["intrinsics", str(cap), "--camera", "narrow", "--no-joint", "--model",
                    "opencv-radtan", "--out", str(tmp_path / "narrow.yaml"), "--cache", str(cache)],
                   tmp_path)
        assert list(cache.iterdir()) == []
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"warning: {cache}: cache not writable" in proc.stderr
    assert yaml.safe_load((tmp_path / "narrow.yaml").read_text())["rms_px"] < 0.2


# ------------------------------------------------------------------ how images are decoded
def _board_image() -> np.ndarray:
    spec = CharucoSpec(8, 6, 0.04, 0.03, "DICT_4X4_50")
    board = spec.board().generateImage((640, 480), marginSize=40)
    return cv2.GaussianBlur(board, (0, 0), 0.8)


def test_exif_orientation_is_ignored(tmp_path: Path) -> None:
    img = _board_image()
    plain, rotated = tmp_path / "plain.jpg", tmp_path / "tagged.jpg"
    Image.fromarray(img).save(plain, quality=95)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display": a phone held upright
    Image.fromarray(img).save(rotated, quality=95, exif=exif)
    # what OpenCV's default decode does with the tag: the transposed image
    assert cv2.imread(str(rotated), cv2.IMREAD_GRAYSCALE).shape == img.shape[::-1]
    assert read_grey(rotated).shape == img.shape == read_grey(plain).shape
    assert np.array_equal(read_grey(rotated), read_grey(plain))
    spec = CharucoSpec(8, 6, 0.04, 0.03, "DICT_4X4_50")
    a, _ = detect_file(plain, spec, None)
    b, _ = detect_file(rotated, spec, None)
    assert a.ids.size == 35 and np.array_equal(a.ids, b.ids)
    assert np.abs(a.image_points - b.image_points).max() < 1e-9


def test_twelve_bit_png_is_scaled_by_its_depth(tmp_path: Path) -> None:
    img = _board_image()
    path = tmp_path / "12bit.png"
    assert cv2.imwrite(str(path), (img.astype(np.uint16) << 4) | 0xF)  # values up to 4095
    grey = read_grey(path)
    assert grey.dtype == np.uint8 and np.array_equal(grey, img)
    assert (cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).max()) <= 16  # the 8-bit decode: black
    det, _ = detect_file(path, CharucoSpec(8, 6, 0.04, 0.03, "DICT_4X4_50"), None)
    assert det.ids.size == 35


# ------------------------------------------------------------------ a FAIL verdict
def test_fail_verdict_exits_1_with_files_written(small_capture: Path, tmp_path: Path) -> None:
    # the target spec in millimetres, given as metres: every distance 1000x, baseline 42 m
    cap = tmp_path / "cap"
    shutil.copytree(small_capture, cap)
    rig = yaml.safe_load((cap / "rig.yaml").read_text())
    rig["target"] = {**rig["target"], "square_size_m": 50.0, "marker_size_m": 37.0}
    (cap / "rig.yaml").write_text(yaml.safe_dump(rig))
    proc = cli(["calibrate", str(cap), "--out", str(tmp_path / "out"), "--cache",
                str(tmp_path / "cache")], tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "verdict: FAIL" in proc.stdout and "the verdict is FAIL" in proc.stdout
    assert re.search(r"FAIL extrinsics: baseline: 4\d{4}\.\d+ mm \(2-2000 mm\) implausible", proc.stderr)
    assert re.search(r"FAIL target: board size: 700\.0 m \(0\.02-5 m\) implausible", proc.stderr)
    cal = read_calibration(tmp_path / "out" / "calib.yaml")
    assert cal.narrow.fx > 0  # written, loadable, and saying it failed
    assert cal.quality["verdict"] == "fail"
    assert {"target: board size", "extrinsics: baseline"} <= set(cal.quality["failed_checks"])

    # validate refuses it, before any work, with the reason (issue 27: it passed, exit 0)
    args = ["validate", str(tmp_path / "out" / "calib.yaml"), str(small_capture), "--cache",
            str(tmp_path / "cache")]
    refused = cli([*args, "--out", str(tmp_path / "v1")], tmp_path)
    err = lines(refused)
    assert refused.returncode == 1 and len(err) == 1 and not (tmp_path / "v1").exists(), err
    assert err[0].startswith(f"error: {tmp_path / 'out' / 'calib.yaml'}: the calibration's own "
                             "verdict is FAIL (its quality.verdict: ") and "--allow-failed" in err[0]
    assert "extrinsics: baseline" in err[0]
    # insisted on: it fails on its own numbers, the written homography and the baseline
    proc = cli([*args, "--out", str(tmp_path / "v2"), "--allow-failed"], tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-2000:]
    data = json.loads((tmp_path / "v2" / "validation.json").read_text())
    checks = {c["name"]: c for c in data["checks"]}
    assert data["verdict"] == "fail"
    print({k: (checks[k]["value"], checks[k]["status"]) for k in (
        "the file's homography at these scenes", "the file's baseline", "scene transfer RMS (pooled)")})
    written = checks["the file's homography at these scenes"]
    assert written["status"] == "fail" and written["value"] > 100  # ~600 px off
    # the parallax the file plans (500 px at a 42 m baseline) excuses at most 3 px of it
    assert written["threshold"] == "<= 1 px + 3.00 px planned parallax"
    baseline = checks["the file's baseline"]
    assert baseline["status"] == "fail" and baseline["value"] > 10_000  # mm: 42 m
    assert checks["the calibration's own verdict"]["value"] == "FAIL"
    assert "verdict: FAIL" in proc.stdout


# ------------------------------------------------------------------ small ones (API)
def test_map_points_empty_and_non_finite() -> None:
    import warnings

    from test_calibfile import _calibration

    from dualcam_calib.runtime import RigCalibration

    rig = RigCalibration(_calibration())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning may leak
        for empty in (np.zeros((0,)), np.zeros((0, 2)), []):
            assert rig.map_points(empty).shape == (0, 2)
        out = rig.map_points([[960.0, 540.0], [np.nan, 3.0], [np.inf, 3.0], [3.0, -np.inf]])
        assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1:]))
        assert rig.map_boxes(np.zeros((0, 4))).shape == (0, 4)


def test_map_labels_keeps_a_confidence_column_and_reads_a_bom(tmp_path: Path) -> None:
    from test_calibfile import _calibration

    calib = tmp_path / "calib.yaml"
    calib.write_text(_calibration().dumps())
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "a.txt").write_bytes("\ufeff0 0.5 0.5 0.1 0.1 0.75\n".encode())
    (labels / "b.txt").write_text("1 0.4 0.5 0.1 0.1\n")
    proc = cli(["map-labels", str(calib), "--labels", str(labels), "--out", str(tmp_path / "m")],
               tmp_path)
    assert proc.returncode == 0, proc.stderr
    a = (tmp_path / "m" / "a.txt").read_text().split()
    assert len(a) == 6 and a[0] == "0" and a[5] == "0.750000"
    assert len((tmp_path / "m" / "b.txt").read_text().split()) == 5


def test_calibrate_without_capture_outside_the_repo_says_so(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from rich.console import Console

    from dualcam_calib.cli import common as cli_mod

    buf = io.StringIO()
    monkeypatch.setattr(cli_mod, "_err", Console(file=buf, width=400))
    monkeypatch.chdir(tmp_path)
    path = cli_mod._default_capture()
    assert path == SAMPLE
    assert f"no CAPTURE given and no sample_captures/dualcam-sim here: calibrating the bundled " \
           f"sample capture {SAMPLE}" in buf.getvalue()


def test_output_lock_refuses_a_second_holder(tmp_path: Path) -> None:
    from dualcam_calib.errors import OutputBusyError

    with lock_outputs([tmp_path / "out"]), pytest.raises(OutputBusyError, match=f"pid {os.getpid()}"):
        lock_outputs([tmp_path / "out"])
    with lock_outputs([tmp_path / "out"]):  # released: free again
        pass
