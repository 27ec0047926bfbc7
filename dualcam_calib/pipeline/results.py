"""The results of the calibration stages (the types :mod:`.calibrate` returns and
:mod:`.metrics` reads)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..calib.depth import HomographyChoice
from ..calib.homography import HomographyResult
from ..calib.intrinsics import IntrinsicsResult
from ..calib.rig import Extrinsics, JointOutcome
from ..geometry.polygon import Region
from ..io.capture import Capture
from ..runtime.calibfile import CalibrationFile


@dataclass(frozen=True, eq=False)
class HomographyStage:
    """Everything the homography stage produced (see :func:`run_homography`)."""

    result: HomographyResult
    region: Region  # R0 of the written homography
    extrinsics: Extrinsics | None
    summary: dict[str, Any]
    choice: HomographyChoice  # the homography calib.yaml carries (the SIFT fit or the best plane)


@dataclass(frozen=True, eq=False)
class RigCalibrationRun:
    """The whole-rig calibration: every stage's result and the calibration file."""

    capture: Capture
    joint: JointOutcome
    homography: HomographyStage
    calibration: CalibrationFile

    @property
    def intrinsics(self) -> dict[str, IntrinsicsResult]:
        """Each camera's final intrinsics (joint when the joint solution was kept)."""
        return {"narrow": self.joint.narrow, "wide": self.joint.wide}
