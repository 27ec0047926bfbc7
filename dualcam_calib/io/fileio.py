"""Small file helpers: strict YAML reading and atomic writes.

Outputs are written to a temporary sibling and renamed into place (``os.replace`` is atomic on
POSIX within one filesystem), so an interrupted run never leaves a half-written file behind.
A set of files (:func:`atomic_write_files`) or a whole folder (:func:`atomic_directory`) is
swapped in with SIGINT and SIGTERM held back, so an interruption leaves the old set or the new
one, never a mix. Files get the mode the umask gives (0644 / 0755 by default), not the 0600 /
0700 of the temporaries.

A command locks its outputs before it starts (:func:`lock_outputs`: ``flock`` on
``.<name>.lock`` beside each target, released by the kernel when the process dies, even by
SIGKILL) and checks the lock again right before the swap. A second run on the same target is
refused; temporaries beside a target whose lock is free belong to a dead run and are removed.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime as dt
import errno
import fcntl
import functools
import os
import re
import secrets
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml

from ..errors import DualcamError, OutputBusyError, OutputError, OutputExistsError
from ..runtime.calibfile import DuplicateKeyError, read_text, unique_key_loader

_HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@functools.cache
def _umask() -> int:
    """The process umask, read without changing it where Linux allows (``/proc``)."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)  # elsewhere: set and restore (once, cached)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new output file: 0666 minus the umask (0644 by default)."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """Mode of a new output folder: 0777 minus the umask (0755 by default)."""
    return 0o777 & ~_umask()


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


def path_component_problem(name: str) -> str:
    """Why ``name`` cannot be one folder name in an output path, or "" when it can.

    A rig name becomes ``outputs/<name>/``: it must never climb out (``..``), nest (``/``) or
    hide (leading dot). Letters, digits, ``.``, ``_`` and ``-``, at most 100, first a letter or
    digit.
    """
    if not isinstance(name, str) or not _SAFE_NAME.match(name) or name in (".", ".."):
        return (f"must be one folder name (letters, digits, '.', '_', '-'; at most 100, starting "
                f"with a letter or digit), got {name!r}")
    return ""


def load_yaml(path: str | Path, error: type[DualcamError] = DualcamError) -> Any:
    """Read a YAML file as ``yaml.safe_load`` does, but a key that appears twice in a mapping
    is refused (PyYAML keeps the last one silently); any failure is raised as ``error``
    naming ``path``."""
    text = read_text(path, error)
    try:
        return yaml.load(text, Loader=unique_key_loader(yaml))
    except DuplicateKeyError as exc:
        raise error(f"not valid YAML at line {exc.line}: key {exc.key!r} appears twice", path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or exc.__class__.__name__
        raise error(f"not valid YAML{where}: {problem}", path) from None


def dump_yaml(data: Any) -> str:
    """YAML text for plain Python data (dicts keep their order)."""
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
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


def atomic_write_files(files: Mapping[str | Path, str | bytes], locks: OutputLocks | None = None
                       ) -> None:
    """Write several files so that they appear together: all temporaries first, then the renames.

    Text is written as UTF-8. A failure or an interruption before the renames leaves every
    target as it was and no temporary behind. With ``locks`` (taken by :func:`lock_outputs`
    before the work), the locks are checked again right before the renames.
    """
    staged: list[tuple[str, Path]] = []
    try:
        for path, data in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            staged.append((tmp, path))
            os.fchmod(fd, file_mode())
            with os.fdopen(fd, "wb") as fh:
                fh.write(data.encode("utf-8") if isinstance(data, str) else data)
                fh.flush()
                os.fsync(fh.fileno())
        with signals_held():
            if locks is not None:
                locks.check()
            for tmp, path in staged:
                os.replace(tmp, path)
    except BaseException:
        for tmp, _ in staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def link_problem(path: str | Path) -> str:
    """Why the symlink ``path`` (a rig folder's ``latest``) is not ours to replace, or "".

    Ours is a symlink to something in its own folder (what :func:`atomic_symlink` writes); a
    folder, a file, or a link elsewhere was put there by someone else and is never replaced.
    """
    path = Path(path)
    if not os.path.lexists(path):
        return ""
    if not path.is_symlink():
        kind = "a folder" if path.is_dir() else "a file"
        return (f"is {kind}, not the link this tool writes there; nothing was replaced: move it "
                "away or give --out")
    folder = os.path.normpath(os.path.abspath(path.parent))
    if os.path.dirname(os.path.normpath(os.path.join(folder, os.readlink(path)))) != folder:
        return (f"is a link to {os.readlink(path)}, outside its folder: not the link this tool "
                "writes there; nothing was replaced: move it away or give --out")
    return ""


def check_link(path: str | Path) -> None:
    """:func:`link_problem` as an :class:`~..errors.OutputExistsError` naming ``path``."""
    if problem := link_problem(path):
        raise OutputExistsError(problem, path)


def atomic_symlink(path: str | Path, target: str) -> None:
    """Point the symlink ``path`` at ``target`` in its own folder (created or replaced in one
    rename), under ``path``'s output lock; what is there must be ours (:func:`check_link`)."""
    path = Path(path)
    for attempt in range(100):  # another run pointing the link elsewhere holds it a moment
        try:
            locks = lock_outputs([path])
            break
        except OutputBusyError:
            if attempt == 99:
                raise
            time.sleep(0.05)
    with locks:
        check_link(path)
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
def atomic_directory(path: str | Path, force: bool = False, locks: OutputLocks | None = None
                     ) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it to ``path`` only on success.

    An existing non-empty ``path`` is an error unless ``force``; with ``force`` it is replaced
    only after the new one is complete, in one step where the system can exchange two paths
    atomically (Linux), else by two renames that no SIGINT or SIGTERM can come between. A
    symlink to a folder is followed: the folder it points at is replaced, the link kept.
    ``locks`` are checked again right before the swap.
    """
    path = Path(path)
    if path.is_symlink() and path.is_dir():
        path = path.resolve()
    if path.exists() and not force and (not path.is_dir() or any(path.iterdir())):
        raise OutputExistsError("already exists and is not empty (use --force to replace it)", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, dir_mode())
        yield tmp
        if locks is not None:
            locks.check()
        _swap_in(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ------------------------------------------------------------------ output locks
def lock_path(path: Path) -> Path:
    """The lock file of an output: ``.<name>.lock`` beside it."""
    return path.parent / f".{path.name}.lock"


def _stale_pattern(name: str) -> re.Pattern[str]:
    # the temporaries this module makes for ``name``: mkstemp / mkdtemp's 8 random characters
    # (never a dot, so ``calib`` does not match ``calib.yaml``'s), and _swap_in's old-<hex>
    return re.compile(rf"^\.{re.escape(name)}\.(?:[A-Za-z0-9_]{{8}}\.tmp|old-[0-9a-f]{{8}})$")


#: a run's lock file beside its output: ``.<name>.lock``
_LOCK_FILE = re.compile(r"^\.(?P<name>.+)\.lock$")


def remove_dead_runs(folder: Path) -> list[Path]:
    """Delete what killed runs left in ``folder`` (a rig's output folder): for every output
    whose lock file is there but free, its temporaries and the lock file itself.

    A run holds its output's lock while it has temporaries there (a lock file without a
    holder is a run that died, by SIGKILL or a power cut); an output whose lock is held
    belongs to a live run and is left alone.
    """
    removed: list[Path] = []
    with contextlib.suppress(OSError):
        names = sorted(m["name"] for e in os.listdir(folder) if (m := _LOCK_FILE.match(e)))
        for name in names:
            try:
                locks = lock_outputs([Path(folder) / name])
            except OutputError:
                continue  # a live run's (or not ours to touch)
            with locks:
                removed += locks.removed
            removed.append(lock_path(Path(folder) / name))
    return removed


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Delete what dead runs left beside ``path``; the caller holds ``path``'s lock.

    Every run writing ``path`` holds its lock, so while we hold it no live process owns a
    temporary of ``path``: whatever is there was left by a run that was killed (SIGKILL, power).
    """
    pattern = _stale_pattern(path.name)
    removed = []
    with contextlib.suppress(OSError):
        for entry in path.parent.iterdir():
            if not pattern.match(entry.name):
                continue
            with contextlib.suppress(OSError):
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
                removed.append(entry)
    return removed


def remove_stale_temporaries_in(folder: Path) -> list[Path]:
    """:func:`remove_stale_temporaries` for every file of ``folder`` (whose writer's lock the
    caller holds): the temporaries of any name this module made there."""
    pattern = re.compile(r"^\..+\.(?:[A-Za-z0-9_]{8}\.tmp|old-[0-9a-f]{8})$")
    removed = []
    with contextlib.suppress(OSError):
        for entry in folder.iterdir():
            if pattern.match(entry.name) and entry.is_file() and not entry.is_symlink():
                with contextlib.suppress(OSError):
                    entry.unlink()
                    removed.append(entry)
    return removed


def _holder(lock: Path) -> str:
    with contextlib.suppress(OSError, ValueError):
        pid = int(lock.read_text().split()[0])
        return f" (pid {pid})"
    return ""


def _try_lock(path: Path) -> int | None:
    """An ``flock``-ed descriptor of ``path``'s lock file, or None while another process holds it."""
    lp = lock_path(path)
    for _ in range(8):
        fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        # a finishing run unlinks its lock file while holding it: the file we locked must
        # still be the one at the path, else we locked a file nobody else will ever see
        try:
            same = os.stat(lp).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)
    raise OutputBusyError("could not take the output lock (it keeps changing)", path)


class OutputLocks:
    """Exclusive locks on a command's outputs, held for its whole run.

    Use as a context manager (``with lock_outputs([...]) as locks:``); :meth:`check` before a
    swap. Folders created to hold the lock files are removed again (when still empty) if the
    block fails.
    """

    def __init__(self) -> None:
        self._held: dict[Path, int] = {}
        self._created: list[Path] = []
        self.removed: list[Path] = []  # temporaries of dead runs removed when the locks were taken

    @property
    def paths(self) -> tuple[Path, ...]:
        return tuple(self._held)

    def acquire(self, path: Path) -> None:
        """Lock ``path`` (see :func:`lock_outputs` for the refusals)."""
        path = Path(path).absolute()
        if path.is_dir() and not path.is_symlink() and not os.access(path, os.W_OK | os.X_OK):
            raise OutputError("folder is not writable (permission denied)", path)
        self._created += _make_parents(path)
        try:
            fd = _try_lock(path)
        except PermissionError:
            raise OutputError("folder is not writable (permission denied)", path.parent) from None
        if fd is None:
            raise OutputBusyError("another dualcam-calib run is writing this output"
                                  f"{_holder(lock_path(path))}; wait for it or choose another "
                                  "output", path)
        self._held[path] = fd
        self.removed += remove_stale_temporaries(path)

    def check(self) -> None:
        """Refuse to swap outputs in when a lock is no longer ours (its file was replaced)."""
        for path, fd in self._held.items():
            try:
                ours = os.stat(lock_path(path)).st_ino == os.fstat(fd).st_ino
            except OSError:
                ours = False
            if not ours:
                raise OutputBusyError("the output lock was taken away during the run (another "
                                      "process removed .lock); nothing written", path)

    def release(self, failed: bool = False) -> None:
        """Give every lock up (unlinking its file while it is still held, see _try_lock)."""
        for path, fd in self._held.items():
            with contextlib.suppress(OSError):
                if os.stat(lock_path(path)).st_ino == os.fstat(fd).st_ino:
                    os.unlink(lock_path(path))
            os.close(fd)
        self._held.clear()
        if failed:
            for folder in reversed(self._created):
                with contextlib.suppress(OSError):
                    folder.rmdir()
        self._created.clear()

    def __enter__(self) -> OutputLocks:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.release(failed=exc_type is not None)


def _make_parents(path: Path) -> list[Path]:
    """Create ``path``'s missing parent folders (returned, outermost first); a one-line error
    when the nearest existing ancestor is not a writable folder."""
    created: list[Path] = []
    missing = []
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"is not a folder, so it cannot hold {path}", parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError("folder is not writable (permission denied)", parent)
    for folder in reversed(missing):
        try:
            folder.mkdir(mode=dir_mode())
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputError(f"cannot create folder ({exc.strerror})", folder) from None
        created.append(folder)
    return created


def lock_outputs(paths: Iterable[str | Path]) -> OutputLocks:
    """The exclusive locks of every output path, taken now, before the work.

    Refused with a one-line :class:`~..errors.OutputError` when a path cannot be written (its
    parent is a file, or not writable) and :class:`~..errors.OutputBusyError` when another
    process holds a lock; nothing stays locked or created then. Temporaries of dead runs beside
    each path are removed.
    """
    locks = OutputLocks()
    try:
        for path in sorted({Path(p).absolute() for p in paths}):
            locks.acquire(path)
    except BaseException:
        locks.release(failed=True)
        raise
    return locks


def lock_new_folder(parent: Path, name: str) -> tuple[Path, OutputLocks]:
    """A folder ``parent/name`` (or ``name-2``, ``name-3``, ...) that no run uses, locked.

    Two runs started in the same second with the same default output get different folders.
    What killed runs left in ``parent`` (their temporaries and lock files) is removed
    (:func:`remove_dead_runs`).
    """
    for k in range(1, 1000):
        candidate = Path(parent) / (name if k == 1 else f"{name}-{k}")
        if os.path.lexists(candidate):
            continue
        try:
            locks = lock_outputs([candidate])
        except OutputBusyError:
            continue
        if os.path.lexists(candidate):  # made between the check and the lock
            locks.release(failed=True)
            continue
        remove_dead_runs(Path(parent))  # what killed runs left beside it, their locks free
        return candidate, locks
    raise OutputError(f"no free output folder name like {name}", parent)


def utc_stamp() -> tuple[str, str]:
    """(ISO time, folder stamp) of now, UTC, to the second."""
    now = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    return now.isoformat(), now.strftime("%Y%m%dT%H%M%SZ")
