"""Small file helpers: strict YAML reading and atomic writes.

Outputs are written to a temporary sibling and renamed into place (``os.replace`` is atomic on
POSIX within one filesystem), so an interrupted run never leaves a half-written file behind.
A set of files (:func:`atomic_write_files`) or a whole folder (:func:`atomic_directory`) is
swapped in with SIGINT and SIGTERM held back, so an interruption leaves the old set or the new
one, never a mix.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import secrets
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from .errors import DualcamError, OutputExistsError

_HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def read_text(path: str | Path, error: type[DualcamError] = DualcamError) -> str:
    """A UTF-8 text file; a missing or unreadable file is raised as ``error`` naming ``path``."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error("file not found", path) from None
    except UnicodeDecodeError:
        raise error("cannot read file (UnicodeDecodeError)", path) from None
    except OSError as exc:
        raise error(f"cannot read file ({exc.__class__.__name__}: {exc.strerror})", path) from None


def load_yaml(path: str | Path, error: type[DualcamError] = DualcamError) -> Any:
    """Read a YAML file with ``yaml.safe_load``; any failure is raised as ``error`` naming ``path``."""
    import yaml  # here, not at import: the runtime reads calib.yaml without PyYAML

    text = read_text(path, error)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise error(f"not valid YAML{where}: {problem}", path) from None


def dump_yaml(data: Any) -> str:
    """YAML text for plain Python data (dicts keep their order)."""
    import yaml

    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then deliver them as usual.

    For the few renames that swap outputs in: an exception raised between two of them would
    leave half of a set in place. The Python handlers are swapped for one that only notes the
    signal (a thread signal mask would not do: the kernel hands a process's signal to any
    thread that does not block it, OpenCV's and BLAS's included). Only the main thread can set
    handlers, and only it runs them, so elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}
    for sig in _HELD_SIGNALS:
        handler = signal.getsignal(sig)
        if handler is not None:  # None: set outside Python, and not restorable from here
            previous[sig] = signal.signal(sig, lambda signum, _frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in pending:
            signal.raise_signal(sig)


def atomic_write_files(files: Mapping[str | Path, str | bytes]) -> None:
    """Write several files so that they appear together: all temporaries first, then the renames.

    Text is written as UTF-8. A failure or an interruption before the renames leaves every
    target as it was and no temporary behind.
    """
    staged: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((tmp, path))
            with os.fdopen(fd, "wb") as fh:
                fh.write(data.encode("utf-8") if isinstance(data, str) else data)
                fh.flush()
                os.fsync(fh.fileno())
        with signals_held():
            for tmp, path in staged:
                os.replace(tmp, path)
    except BaseException:
        for tmp, _ in staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def atomic_symlink(path: str | Path, target: str) -> None:
    """Point the symlink ``path`` at ``target`` (created or replaced in one rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with signals_held():
        os.symlink(target, tmp)
        try:
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # a C library without it (glibc < 2.28, musl)
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):  # old kernel, or a filesystem without it
        return False
    raise OSError(err, os.strerror(err), str(b))


def _swap_in(tmp: Path, path: Path) -> None:
    """Move the finished folder ``tmp`` to ``path``, replacing what is there, and clean up."""
    with signals_held():
        if not os.path.lexists(path):
            os.replace(tmp, path)
            return
        if path.is_dir() and _exchange(tmp, path):
            shutil.rmtree(tmp, ignore_errors=True)  # now the old folder
            return
        old = path.with_name(f".{path.name}.old-{secrets.token_hex(4)}")
        os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            os.replace(old, path)
            raise
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink()


@contextlib.contextmanager
def atomic_directory(path: str | Path, force: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it to ``path`` only on success.

    An existing non-empty ``path`` is an error unless ``force``; with ``force`` it is replaced
    only after the new one is complete, in one step where the system can exchange two paths
    atomically (Linux), else by two renames that no SIGINT or SIGTERM can come between. A
    symlink to a folder is followed: the folder it points at is replaced, the link kept.
    """
    path = Path(path)
    if path.is_symlink() and path.is_dir():
        path = path.resolve()
    if path.exists() and not force and (not path.is_dir() or any(path.iterdir())):
        raise OutputExistsError("already exists and is not empty (use --force to replace it)", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        _swap_in(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
