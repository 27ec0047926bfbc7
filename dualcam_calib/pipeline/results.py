"""The results of the calibration stages (the types :mod:`.calibrate` returns and
:mod:`.metrics` reads)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..calib.depth import HomographyChoice
from ..calib.homography import HomographyResult
from ..calib.intrinsics import IntrinsicsResult
from ..calib.rig import Extrinsics, JointOutcome
from ..calib.rig_mapping import RigMapping
from ..geometry.polygon import Region
from ..io.capture import Capture
from ..runtime.calibfile import CalibrationFile


@dataclass(frozen=True, eq=False)
class HomographyStage:
    """The homography stage (:func:`.calibrate.run_homography`): the rig mapping, computed once
    (:class:`~dualcam_calib.calib.rig_mapping.RigMapping`), and its plain data
    (:func:`.metrics.homography_summary`)."""

    mapping: RigMapping
    summary: dict[str, Any]

    @property
    def result(self) -> HomographyResult | None:
        """The SIFT homography of the scene pairs and its matches (None: boards only)."""
        return self.mapping.fit

    @property
    def region(self) -> Region:
        """R0 of the written homography."""
        return self.mapping.region

    @property
    def extrinsics(self) -> Extrinsics | None:
        return self.mapping.extrinsics

    @property
    def choice(self) -> HomographyChoice:
        """The homography calib.yaml carries (the SIFT fit or the best plane), and why."""
        return self.mapping.choice


@dataclass(frozen=True, eq=False)
class RigCalibrationRun:
    """The whole-rig calibration: every stage's result and the calibration file.

    ``timings``: wall seconds per stage as :func:`.calibrate.run_calibration` measured them
    (``scene_features``, absent for a capture of boards only, runs beside the intrinsics, so
    the stages overlap; ``total`` is the whole call). Not part of any output file.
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
