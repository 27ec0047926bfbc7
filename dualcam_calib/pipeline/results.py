"""The results of the calibration stages (the types :mod:`.calibrate` returns and
:mod:`.metrics` reads)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..calib.homography import HomographyChoice, HomographyResult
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
    """The whole-rig calibration: every stage's result and the calibration file.

    ``timings``: wall seconds per stage as :func:`.calibrate.run_calibration` measured them
    (``scene_features`` runs beside the intrinsics, so the stages overlap; ``total`` is the
    whole call). Not part of any output file.
    """

    capture: Capture
    joint: JointOutcome
    homography: HomographyStage
    calibration: CalibrationFile
    timings: Mapping[str, float] = field(default_factory=dict)

    @property
    def intrinsics(self) -> dict[str, IntrinsicsResult]:
        """Each camera's final intrinsics (joint when the joint solution was kept)."""
        return {"narrow": self.joint.narrow, "wide": self.joint.wide}
