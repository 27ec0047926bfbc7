"""Atomic outputs: a folder swapped in whole, a set of files renamed together, signals held."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from dualcam_calib.errors import OutputExistsError
from dualcam_calib.io import fileio


def _tree(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def _old_result(root: Path) -> Path:
    out = root / "out"
    out.mkdir()
    (out / "a.txt").write_text("old a")
    (out / "b.txt").write_text("old b")
    return out


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_atomic_directory_replaces_the_folder_whole(tmp_path: Path, exchange: bool,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    if not exchange:
        monkeypatch.setattr(fileio, "_exchange", lambda a, b: False)
    out = _old_result(tmp_path)
    with pytest.raises(OutputExistsError, match="already exists and is not empty"), \
            fileio.atomic_directory(out):
        pass
    with fileio.atomic_directory(out, force=True) as tmp:
        (tmp / "a.txt").write_text("new a")
    assert _tree(out) == {"a.txt": "new a"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failure_inside_leaves_the_old_folder(tmp_path: Path) -> None:
    out = _old_result(tmp_path)
    with pytest.raises(KeyboardInterrupt), fileio.atomic_directory(out, force=True) as tmp:
        (tmp / "a.txt").write_text("new a")
        raise KeyboardInterrupt
    assert _tree(out) == {"a.txt": "old a", "b.txt": "old b"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_failed_second_rename_puts_the_old_folder_back(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fileio, "_exchange", lambda a, b: False)
    out = _old_result(tmp_path)
    real = os.replace
    calls = []

    def failing(src: object, dst: object) -> None:
        calls.append(dst)
        if len(calls) == 2:  # the new folder into place
            raise OSError(28, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(fileio.os, "replace", failing)
    with pytest.raises(OSError, match="No space"), fileio.atomic_directory(out, force=True) as tmp:
        (tmp / "a.txt").write_text("new a")
    assert _tree(out) == {"a.txt": "old a", "b.txt": "old b"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_symlinked_folder_is_replaced_behind_its_link(tmp_path: Path) -> None:
    out = _old_result(tmp_path)
    (tmp_path / "latest").symlink_to("out")
    with fileio.atomic_directory(tmp_path / "latest", force=True) as tmp:
        (tmp / "c.txt").write_text("new c")
    assert (tmp_path / "latest").is_symlink() and _tree(out) == {"c.txt": "new c"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "out"]


@pytest.fixture
def python_sigint() -> Iterator[None]:
    """Python's own SIGINT handler for the test, the inherited one back after it: a shell
    without job control starts background jobs with SIGINT ignored, and an ignored signal
    stays ignored once :func:`fileio.signals_held` hands it back."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        # None: a handler set outside Python, which Python cannot reinstate; the default then
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)


def test_signals_are_held_until_the_block_ends(tmp_path: Path, python_sigint: None) -> None:
    done = []
    with pytest.raises(KeyboardInterrupt), fileio.signals_held():
        os.kill(os.getpid(), signal.SIGINT)
        done.append("renamed")  # still runs: the signal waits for the block to end
    assert done == ["renamed"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handed back


def test_atomic_write_files_writes_all_or_nothing(tmp_path: Path) -> None:
    (tmp_path / "a.txt").write_text("old a")
    (tmp_path / "blocker").write_text("a file where a folder should be")
    with pytest.raises(OSError):
        fileio.atomic_write_files({tmp_path / "a.txt": "new a", tmp_path / "blocker" / "b.txt": b"b"})
    assert _tree(tmp_path) == {"a.txt": "old a", "blocker": "a file where a folder should be"}
    fileio.atomic_write_files({tmp_path / "a.txt": "new a", tmp_path / "sub" / "b.bin": b"\x00b"})
    assert (tmp_path / "a.txt").read_text() == "new a"
    assert (tmp_path / "sub" / "b.bin").read_bytes() == b"\x00b"
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_atomic_symlink_replaces_in_one_step(tmp_path: Path) -> None:
    fileio.atomic_symlink(tmp_path / "latest", "a")
    fileio.atomic_symlink(tmp_path / "latest", "b")
    assert os.readlink(tmp_path / "latest") == "b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest"]


def test_atomic_symlink_never_replaces_what_it_did_not_write(tmp_path: Path) -> None:
    from dualcam_calib.errors import OutputExistsError

    (tmp_path / "latest").write_text("someone's notes\n")
    with pytest.raises(OutputExistsError, match=r"latest: is a file, not the link this tool writes"):
        fileio.atomic_symlink(tmp_path / "latest", "run1")
    assert (tmp_path / "latest").read_text() == "someone's notes\n"
    (tmp_path / "latest").unlink()
    (tmp_path / "latest").mkdir()
    with pytest.raises(OutputExistsError, match=r"is a folder"):
        fileio.atomic_symlink(tmp_path / "latest", "run1")
    (tmp_path / "latest").rmdir()
    (tmp_path / "latest").symlink_to("/etc")
    with pytest.raises(OutputExistsError, match=r"is a link to /etc, outside its folder"):
        fileio.atomic_symlink(tmp_path / "latest", "run1")
    # a link into its own folder is ours, even when what it pointed at is gone
    (tmp_path / "latest").unlink()
    (tmp_path / "latest").symlink_to(tmp_path / "deleted-run")
    fileio.atomic_symlink(tmp_path / "latest", "run1")
    assert os.readlink(tmp_path / "latest") == "run1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest"]  # no lock or temporary left


_DEAD_RUN = """
import os, sys, time
from pathlib import Path
from dualcam_calib.io.fileio import atomic_directory, lock_new_folder
folder, locks = lock_new_folder(Path(sys.argv[1]), sys.argv[2])
with locks, atomic_directory(folder, locks=locks) as tmp:
    (tmp / "report.html").write_text("half a report")
    print("writing", flush=True)
    time.sleep(600)
"""


def test_a_run_taking_a_rigs_lock_removes_what_killed_runs_left(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    rig = tmp_path / "outputs" / "rig"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    runs = [subprocess.Popen([sys.executable, "-c", _DEAD_RUN, str(rig), stamp], env=env,
                             stdout=subprocess.PIPE, text=True)
            for stamp in ("20261218T010203Z", "20261218T010204Z", "20261218T010205Z")]
    try:
        for run in runs:
            assert run.stdout.readline().strip() == "writing"
        for run in runs[:2]:  # two die by SIGKILL; the third is alive, writing
            run.send_signal(signal.SIGKILL)
            run.wait()
        left = sorted(p.name for p in rig.iterdir())
        assert len([n for n in left if n.endswith(".tmp")]) == 3 and len(
            [n for n in left if n.endswith(".lock")]) == 3, left
        _, locks = fileio.lock_new_folder(rig, "20261218T020000Z")  # a later run
        with locks:
            now = sorted(p.name for p in rig.iterdir())
        # the dead runs' half-written folders and lock files are gone, the live run's stay
        live = [n for n in now if "010205Z" in n]
        assert len(live) == 2 and not any("010203Z" in n or "010204Z" in n for n in now), now
        assert set(now) - set(live) == {".20261218T020000Z.lock"}, now
    finally:
        for run in runs:
            run.kill()
            run.wait()
