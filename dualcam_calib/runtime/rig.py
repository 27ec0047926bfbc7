"""The detector runtime: load ``calib.yaml``, map narrow boxes into the wide frame, fuse.

Needs only numpy and OpenCV (and the standard library): the calibration file is read by
:func:`.calibfile.read_calibration`'s own parser, and the geometry lives in
:mod:`.camera`, :mod:`.mapping`, :mod:`.region` and :mod:`.fusion`. Pixel convention and box
layout: see :mod:`.camera` (``(N, 4)`` float64 ``x0, y0, x1, y1``).

    cal = RigCalibration.load("calib.yaml")             # lookup_table=False: the exact chain
    wide_px = cal.map_points(narrow_px)                 # (N, 2) distorted wide pixels
    boxes_w = cal.map_boxes(narrow_boxes)               # (N, 4), the mapped outline's bbox
    fused = cal.fuse(narrow_boxes, wide_boxes, narrow_scores=..., wide_scores=...)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .calibfile import CalibrationFile, read_calibration
from .fusion import FusionResult, fuse
from .mapping import MappingLUT, map_boxes, map_narrow_to_wide


@dataclass(frozen=True, eq=False)
class RigCalibration:
    """A loaded calibration, ready to map and fuse.

    ``lut`` is the lookup table the mapping uses (None: the exact chain of
    :func:`.mapping.map_narrow_to_wide`, for every point).
    """

    calibration: CalibrationFile
    lut: MappingLUT | None = None

    @classmethod
    def load(cls, path: str | Path, lookup_table: bool = True, lut_step_px: float | None = None,
             lut_max_error_px: float = 0.005) -> RigCalibration:
        """Read ``calib.yaml``, ready for the detector.

        By default the mapping runs through a lookup table (:meth:`.MappingLUT.build_within`:
        the coarsest grid whose measured interpolation error is at most ``lut_max_error_px``,
        tens of milliseconds to build; ``lut_step_px`` forces a step); ``lookup_table=False``
        keeps the exact chain.
        """
        cal = read_calibration(path)
        lut = None
        if lookup_table:
            lut = (MappingLUT.build(cal.narrow, cal.wide, cal.H_wide_from_narrow, step_px=lut_step_px)
                   if lut_step_px is not None else
                   MappingLUT.build_within(cal.narrow, cal.wide, cal.H_wide_from_narrow,
                                           lut_max_error_px))
        return cls(cal, lut)

    @property
    def zeta(self) -> float:
        return self.calibration.zeta

    def map_points(self, points_narrow: Any) -> np.ndarray:
        """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2)."""
        if self.lut is not None:
            return self.lut.map_points(points_narrow)
        c = self.calibration
        return map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, points_narrow)

    def map_boxes(self, boxes_narrow: Any, samples_per_edge: int = 8) -> np.ndarray:
        """Narrow boxes (N, 4) -> bounding boxes (N, 4) of their mapped outlines (wide px)."""
        # the table's own cameras and H (equal to the file's, checked when it was built)
        c = self.calibration if self.lut is None else self.lut
        return map_boxes(c.narrow, c.wide, c.H_wide_from_narrow, boxes_narrow, samples_per_edge,
                         lut=self.lut)

    def fuse(self, narrow_boxes: Any, wide_boxes: Any, narrow_scores: Any = None,
             wide_scores: Any = None, narrow_classes: Any = None, wide_classes: Any = None,
             zeta: float | None = None) -> FusionResult:
        """Map the narrow boxes and fuse them with the wide ones (rule: :func:`.fusion.fuse`)."""
        mapped = self.map_boxes(narrow_boxes)
        return fuse(mapped, wide_boxes, self.calibration.region,
                    self.zeta if zeta is None else zeta, narrow_scores, wide_scores,
                    narrow_classes, wide_classes)
