"""The package's error types.

Every failure a user can cause (bad files, bad layout, degenerate data) is raised as a subclass
of :class:`DualcamError` with a one-line message that names the file and the problem; the CLI
prints that line and exits non-zero. Anything else escaping is a bug.
"""

from __future__ import annotations

from pathlib import Path


class DualcamError(Exception):
    """Base class: a problem the user can fix, described in one line."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.detail = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class OptionError(DualcamError):
    """A command-line option with a value the command cannot use (named as the "path")."""


class CameraModelError(DualcamError):
    """Invalid lens-model name, parameters or point arrays."""


class CaptureError(DualcamError):
    """A capture folder that does not follow the layout, or an unreadable image in it."""


class TargetError(DualcamError):
    """An invalid calibration-target specification."""


class CalibrationError(DualcamError):
    """A calibration that cannot be solved, or input too degenerate to solve it."""


class EstimationError(DualcamError):
    """A robust estimate (homography, pose) that failed or is degenerate."""


class SchemaError(DualcamError):
    """A calibration or ground-truth file that does not follow its schema."""


class OutputError(DualcamError):
    """An output location that cannot be written: not a folder, not writable, or in use."""


class OutputExistsError(OutputError):
    """An output that already exists and would be overwritten without --force."""


class OutputBusyError(OutputError):
    """An output another running dualcam-calib process is writing (it holds the lock)."""
