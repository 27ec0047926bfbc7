"""Small file helpers: strict YAML reading and atomic writes.

Outputs are written to a temporary sibling and renamed into place (``os.replace`` is atomic on
POSIX within one filesystem), so an interrupted run never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import DualcamError, OutputExistsError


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
def atomic_directory(path: str | Path, force: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it to ``path`` only on success.

    An existing non-empty ``path`` is an error unless ``force``; with ``force`` it is replaced
    only after the new one is complete.
    """
    path = Path(path)
    if path.exists() and not force and (not path.is_dir() or any(path.iterdir())):
        raise OutputExistsError("already exists and is not empty (use --force to replace it)", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
