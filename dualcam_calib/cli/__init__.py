"""The ``dualcam-calib`` command line: each command parses, makes one pipeline call, prints.

The commands live in the modules of this package by topic; importing them registers them with
:data:`app`. Each command imports the pipeline, calib, report, export and sim modules it calls
inside its function, for start-up time: they load scipy and matplotlib, ~1.7 s on top of the
CLI's own ~0.45 s, and ``--help`` or one command needs none of the others' (measured
2026-12, 2 shared cores).
"""

from __future__ import annotations

import signal
import sys
from typing import Any

import cv2

from . import calibrate, captures, checks, datasets, stages  # noqa: F401  (registers the commands)
from .common import _state, app, print_error

__all__ = ["app", "main"]


def _terminated(signum: int, _frame: Any) -> None:
    # SIGTERM's default ends the process on the spot; as an exception it unwinds like Ctrl-C,
    # so temporary files and folders are removed and the previous outputs stay as they were
    raise SystemExit(128 + signum)


def main() -> None:
    """Console-script entry point."""
    # a bad image is reported once, by us, as one line naming the file; OpenCV's own decoder
    # warnings would add lines of their own
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:  # an ignored SIGTERM stays ignored
        signal.signal(signal.SIGTERM, _terminated)
    try:
        app(prog_name="dualcam-calib")
    except OSError as exc:
        # a file system failure no check could foresee (a disk filling up mid-run): one line
        # naming the path, like every other error; the atomic writers left nothing behind
        if _state["debug"]:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print_error(f"{where}{exc.strerror or exc}")
        sys.exit(2)


if __name__ == "__main__":
    main()
    sys.exit(0)
