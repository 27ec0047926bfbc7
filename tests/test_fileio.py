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
