"""The package's error types: one class per kind of failure.

Every failure a user can cause is raised as a subclass of :class:`DualcamError` with a one-line
message that names the file (or the argument) and the problem; the CLI prints that line and
exits 2. Anything else escaping is a bug. The kinds:

* :class:`InputError` - input data that cannot be used: arrays of points or boxes, lens-model
  parameters (:class:`CameraModelError`), a capture folder (:class:`CaptureError`), a target
  spec (:class:`TargetError`), label files (:class:`LabelError`), an option
  (:class:`OptionError`);
* :class:`EstimationError` - an estimate that failed or is degenerate: a homography, a pose, a
  calibration (:class:`CalibrationError`), one whose own verdict was FAIL
  (:class:`FailedCalibrationError`);
* :class:`SchemaError` - a file (calib.yaml, metrics.json, a camera block) that does not follow
  its schema;
* :class:`OutputError` - an output that cannot be written: not a folder, not writable, already
  there (:class:`OutputExistsError`), or being written by another run (:class:`OutputBusyError`).
"""

from __future__ import annotations

from pathlib import Path


class DualcamError(Exception):
    """Base class: a problem the user can fix, described in one line."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.detail = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class InputError(DualcamError):
    """Input data that cannot be used (malformed arrays, boxes, polygons, values)."""


class CameraModelError(InputError):
    """Invalid lens-model name, parameters or point arrays."""


class CaptureError(InputError):
    """A capture folder that does not follow the layout, or an unreadable image in it."""


class TargetError(InputError):
    """An invalid calibration-target specification."""


class LabelError(InputError):
    """A label or detection file that is not valid YOLO format."""


class OptionError(InputError):
    """A command-line option with a value the command cannot use (named as the "path")."""


class EstimationError(DualcamError):
    """A robust estimate (homography, pose) that failed or is degenerate."""


class CalibrationError(EstimationError):
    """A calibration that cannot be solved, or input too degenerate to solve it."""


class FailedCalibrationError(CalibrationError):
    """A calibration whose own verdict was FAIL, given where a usable one is needed (validate
    refuses it; the CLI exits 1, as for any failed verdict)."""


class SchemaError(DualcamError):
    """A calibration or ground-truth file that does not follow its schema."""


class OutputError(DualcamError):
    """An output location that cannot be written: not a folder, not writable, or in use."""


class OutputExistsError(OutputError):
    """An output that already exists and would be overwritten without --force."""


class OutputBusyError(OutputError):
    """An output another running dualcam-calib process is writing (it holds the lock)."""
