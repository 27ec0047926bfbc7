"""The detector runtime: load ``calib.yaml``, map narrow boxes into the wide frame, fuse.

Needs only numpy and the standard library (tests/test_layers.py imports it with nothing else
available): the calibration file is read by :func:`.calibfile.read_calibration`'s own parser,
and the geometry lives in :mod:`..geometry.camera`, :mod:`.mapping`, :mod:`..geometry.polygon`
and :mod:`.fusion`. Pixel convention and box layout: see :mod:`..geometry.camera` (``(N, 4)``
float64 ``x0, y0, x1, y1``).

    cal = RigCalibration.load("calib.yaml")             # lookup_table=False: the exact chain
    wide_px = cal.map_points(narrow_px)                 # (N, 2) distorted wide pixels
    boxes_w = cal.map_boxes(narrow_boxes)               # (N, 4), the mapped outline's bbox
    fused = cal.fuse(narrow_boxes, wide_boxes, narrow_scores=..., wide_scores=...)

Depth: a planar homography is exact at one depth only (the file's is the best single one over
its ``depth_range_m``). With the file's extrinsics, ``depth_m`` (a number, or one per box or
point) maps through the exact geometry at that depth, and ``object_height_m`` (a number, one per
box, or a mapping class -> metres with ``classes``) derives each box's depth from its narrow
height (:func:`.mapping.depth_from_height`), clamped to the depth range; a box without a depth
(a class missing from the mapping) maps with the homography:

    boxes_w = cal.map_boxes(narrow_boxes, object_height_m={0: 0.3, 1: 0.9}, classes=cls)
    fused = cal.fuse(narrow_boxes, wide_boxes, narrow_classes=cls, wide_classes=...,
                     object_height_m={0: 0.3})
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ..geometry.boxes import validated_boxes
from ..geometry.camera import as_points
from .calibfile import CalibrationFile, read_calibration
from .fusion import FusionResult, check_box_count, check_classes, fuse
from .mapping import (
    DEFAULT_DEPTH_RANGE_M,
    DepthLUT,
    MappingLUT,
    _depths,
    depth_from_height,
    map_at_depth,
    map_boxes,
    map_boxes_at_depth,
    map_narrow_to_wide,
)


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
             lut_max_error_px: float = 0.0005) -> RigCalibration:
        """Read ``calib.yaml``, ready for the detector.

        By default the mapping runs through a lookup table (:meth:`.MappingLUT.build_within`:
        the coarsest grid whose measured interpolation error is at most ``lut_max_error_px``,
        tens of milliseconds to build; ``lut_step_px`` forces a step); ``lookup_table=False``
        keeps the exact chain, and so does a file whose table would need more than
        :data:`.mapping.MAX_LUT_NODES` nodes to meet the bound (a huge image, a lens folding
        inside it): ``lut`` is None then. A file that cannot be read, or does not follow the
        schema, raises :class:`~..errors.SchemaError` naming the file and the key.
        """
        cal = read_calibration(path)
        lut = None
        if lookup_table and lut_step_px is not None:
            lut = MappingLUT.build(cal.narrow, cal.wide, cal.H_wide_from_narrow, step_px=lut_step_px)
        elif lookup_table:
            lut = MappingLUT.build_within(cal.narrow, cal.wide, cal.H_wide_from_narrow, lut_max_error_px)
            if not lut.max_error_px <= lut_max_error_px:
                lut = None
        return cls(cal, lut)

    @property
    def zeta(self) -> float:
        return self.calibration.zeta

    @property
    def depth_range_m(self) -> tuple[float, float]:
        """The objects' depth range: the file's ``depth_range_m``, else 20-200 m."""
        return self.calibration.depth_range_m or DEFAULT_DEPTH_RANGE_M

    def _extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.calibration
        if c.R_wide_from_narrow is None or c.t_wide_from_narrow_m is None:
            raise InputError("this calibration has no wide_from_narrow extrinsics (no board view "
                             "both cameras saw): mapping at a depth needs them")
        return c.R_wide_from_narrow, c.t_wide_from_narrow_m

    def depth_lut(self) -> DepthLUT | None:
        """The lookup table of the mapping at depth (None on the exact chain), built on first
        use with the step of :attr:`lut` (three tables, tens of milliseconds) and kept."""
        if self.lut is None:
            return None
        got = self.__dict__.get("_depth_lut")
        if got is None:
            c = self.calibration
            R, t = self._extrinsics()
            got = DepthLUT.build(c.narrow, c.wide, R, t, self.depth_range_m, self.lut.step_px)
            object.__setattr__(self, "_depth_lut", got)
        return got

    def box_depths(self, narrow_boxes: ArrayLike, object_height_m: float | ArrayLike | Mapping[Any, float],
                   classes: ArrayLike | None = None) -> NDArray[np.float64]:
        """(N,) depth of each narrow box's object from its size, clamped to :attr:`depth_range_m`.

        ``object_height_m``: metres, a number or one per box, or a mapping class -> metres
        (with ``classes``, one per box); a class the mapping lacks gets NaN (no depth), and so
        does a box within a pixel of the image's top or bottom edge: the frame cuts its
        object, so its height tells nothing of the depth. Raises :class:`~..errors.InputError`
        for boxes that are not (N, 4) finite, heights not positive and finite, or classes
        missing or of the wrong shape.
        """
        b = validated_boxes(narrow_boxes, "boxes", False)[0]
        if isinstance(object_height_m, Mapping):
            if classes is None:
                raise InputError("object_height_m per class needs the boxes' classes")
            cls = np.asarray(classes)
            if cls.shape != (b.shape[0],):
                raise InputError(f"classes must have shape ({b.shape[0]},), one per box, got {cls.shape}")
            check_classes(cls, "classes")
            lookup = {}
            for k, v in object_height_m.items():
                key = _class_key(k)
                if key in lookup:
                    raise InputError(f"object_height_m gives class {key!r} twice")
                lookup[key] = float(_given(v, 1, f"object_height_m[{k!r}]")[0])
            heights = np.array([lookup.get(_class_key(k), np.nan) for k in cls.tolist()], dtype=np.float64)
        else:
            heights = _given(object_height_m, b.shape[0], "object_height_m")
        narrow = self.calibration.narrow
        lut = self.depth_lut() if self.lut is not None else None
        z = depth_from_height(narrow, b, heights, None if lut is None else lut.ideal_narrow)
        z[(b[:, 1] <= 0.5) | (b[:, 3] >= narrow.height - 1.5)] = np.nan  # cut by the frame
        z0, z1 = self.depth_range_m
        return np.where(np.isnan(z), np.nan, np.clip(z, z0, z1))

    def map_points(self, narrow_points: ArrayLike,
                   depth_m: float | ArrayLike | None = None) -> NDArray[np.float64]:
        """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2); ``depth_m`` (a
        number or one per point): the exact geometry at that depth instead of the homography.

        A point with no wide pixel (beyond the fisheye's 90 deg, sent to infinity by H) or a
        non-finite point maps to a row of NaN. Raises :class:`~..errors.InputError` for points
        not of shape (N, 2), a depth not positive and finite, or ``depth_m`` on a file without
        extrinsics.
        """
        c = self.calibration
        if depth_m is not None:
            R, t = self._extrinsics()
            lut = self.depth_lut()
            p = as_points(narrow_points, 2)
            d = _given(depth_m, p.shape[0], "depth_m")
            if lut is None:
                return map_at_depth(c.narrow, c.wide, R, t, p, d)
            x, y = lut._map_xy(p[:, 0], p[:, 1], d)
            return np.stack([x, y], axis=1)
        if self.lut is not None:
            return self.lut.map_points(narrow_points)
        return map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, narrow_points)

    def map_boxes(self, narrow_boxes: ArrayLike, samples_per_edge: int = 8,
                  depth_m: float | ArrayLike | None = None,
                  object_height_m: float | ArrayLike | Mapping[Any, float] | None = None,
                  classes: ArrayLike | None = None) -> NDArray[np.float64]:
        """Narrow boxes (N, 4) -> bounding boxes (N, 4) of their mapped outlines (wide px).

        ``depth_m`` (a number or one per box) or ``object_height_m`` (see :meth:`box_depths`):
        each box maps at its depth; boxes without one, and all boxes without either option,
        map with the file's homography. A box whose outline has no wide pixel (see
        :meth:`map_points`) comes back as a row of NaN. Raises :class:`~..errors.InputError` for
        boxes that are not (N, 4) finite ``x0 <= x1, y0 <= y1``, both options at once, or a
        depth on a file without extrinsics.
        """
        if depth_m is not None and object_height_m is not None:
            raise InputError("give depth_m or object_height_m, not both")
        if depth_m is None and object_height_m is None:
            # the table's own cameras and H (equal to the file's, checked when it was built)
            c = self.calibration if self.lut is None else self.lut
            return map_boxes(c.narrow, c.wide, c.H_wide_from_narrow, narrow_boxes, samples_per_edge,
                             lut=self.lut)
        b = validated_boxes(narrow_boxes, "boxes", False)[0]
        d = (_given(depth_m, b.shape[0], "depth_m") if depth_m is not None
             else self.box_depths(b, object_height_m, classes))
        c = self.calibration
        R, t = self._extrinsics()
        has = ~np.isnan(d)
        if has.all():
            return map_boxes_at_depth(c.narrow, c.wide, R, t, b, d, samples_per_edge, lut=self.depth_lut())
        out = np.empty((b.shape[0], 4))
        out[~has] = self.map_boxes(b[~has], samples_per_edge)
        if has.any():
            out[has] = map_boxes_at_depth(c.narrow, c.wide, R, t, b[has], d[has], samples_per_edge,
                                          lut=self.depth_lut())
        return out

    def fuse(self, narrow_boxes: ArrayLike, wide_boxes: ArrayLike, narrow_scores: ArrayLike | None = None,
             wide_scores: ArrayLike | None = None, narrow_classes: ArrayLike | None = None,
             wide_classes: ArrayLike | None = None, zeta: float | None = None,
             depth_m: float | ArrayLike | None = None,
             object_height_m: float | ArrayLike | Mapping[Any, float] | None = None) -> FusionResult:
        """Map the narrow boxes (at ``depth_m`` or from ``object_height_m``, see
        :meth:`map_boxes`) and fuse them with the wide ones (rule: :func:`.fusion.fuse`).

        A narrow box that maps to NaN is left out and listed in the result's
        ``dropped_unmappable``. Raises :class:`~..errors.InputError` for the errors of
        :meth:`map_boxes`, wide boxes that are not (M, 4) finite, more than
        :data:`.fusion.MAX_BOXES` boxes a camera, scores or classes given for one camera only
        or of the wrong shape, or ``zeta`` outside (0, 1].
        """
        for name, boxes in (("narrow_boxes", narrow_boxes), ("wide_boxes", wide_boxes)):
            with contextlib.suppress(TypeError):  # not a sequence: the box check says so
                check_box_count(len(boxes), name)  # before any work
        mapped = self.map_boxes(narrow_boxes, depth_m=depth_m, object_height_m=object_height_m,
                                classes=narrow_classes)
        return fuse(mapped, wide_boxes, self.calibration.region,
                    self.zeta if zeta is None else zeta, narrow_scores, wide_scores,
                    narrow_classes, wide_classes)


def _given(value: Any, n: int, name: str) -> np.ndarray:
    """A depth or height the caller gave (a number or one per box/point) as (n,): positive and
    finite metres, NaN refused like the CLI's options (a missing depth is a class without a
    height, never a NaN)."""
    d = _depths(value, n, name)
    if np.isnan(d).any():
        i = int(np.argmax(np.isnan(d)))
        raise InputError(f"{name} must be positive and finite (metres), got NaN at [{i}]")
    return d


def _class_key(value: Any) -> Any:
    """Class labels compare as numbers when they are numbers (3, 3.0 and "3" alike)."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        return value
    return int(f) if f.is_integer() else f
