"""The on-disk cache of detections (and other per-image results), keyed by content.

A cache is a convenience: a folder that cannot be created or written is a warning, and the run
goes on without it (:func:`open_cache`); a write that fails later is skipped silently, since
the result is in memory anyway and the next run recomputes it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from .fileio import atomic_write_bytes


def default_cache_dir() -> Path:
    """``$DUALCAM_CACHE`` or ``~/.cache/dualcam-calib``."""
    env = os.environ.get("DUALCAM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "dualcam-calib"


def open_cache(path: Path | None) -> tuple[Path | None, str]:
    """``(path, "")`` when the cache folder can be written, else ``(None, warning)``.

    Checked by creating the folder and a temporary file in it, before any work, so that an
    unwritable cache (read-only home, a full disk) costs one warning line and nothing else.
    """
    if path is None:
        return None, ""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or exc.__class__.__name__
        return None, f"{path}: cache not writable ({reason}); running without it"
    return path, ""


def write_cache(path: Path, data: bytes) -> bool:
    """Store one cache entry atomically; False (and nothing left behind) when it fails."""
    with contextlib.suppress(OSError):
        atomic_write_bytes(path, data)
        return True
    return False
