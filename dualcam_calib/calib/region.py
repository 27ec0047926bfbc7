"""Region R0: where the narrow camera's frame lies in the distorted wide image.

The narrow image's outer edge (``-0.5 .. size - 0.5``, see :mod:`dualcam_calib.geometry.camera`)
is sampled densely, every sample is mapped with
:func:`~dualcam_calib.runtime.mapping.map_narrow_to_wide`, the closed outline is simplified
(:func:`~dualcam_calib.geometry.polygon.simplify_closed`) and clipped to the wide image rectangle
``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` (:func:`~dualcam_calib.geometry.polygon.clip_to_rect`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import EstimationError
from ..geometry.camera import CameraModel
from ..geometry.homography import check_homography
from ..geometry.polygon import Region, clip_to_rect, is_simple, oriented, signed_area, simplify_closed
from ..runtime.mapping import image_border, map_narrow_to_wide


def region_r0(narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any, step_px: float = 1.0,
              tolerance_px: float = 0.1) -> Region:
    """Region R0: the narrow frame's outline in the distorted wide image, clipped to it.

    ``step_px`` is the spacing of the samples along the narrow border; every sample is within
    ``tolerance_px`` of the returned polygon (before clipping; clipping only removes the parts
    outside the wide image). The bbox is that of the clipped polygon.

    Raises EstimationError when H is not a finite invertible 3x3 matrix, when the narrow frame
    does not map into the wide image (a sample maps to NaN, or the outline crosses the wide
    camera's line at infinity: the homogeneous scale of ``H @ ideal_narrow`` changes sign, which
    puts part of the frame behind the wide camera; H is defined up to scale, so one common
    sign is accepted), when the mapped outline self-intersects, or when it lies outside the
    wide image.
    """
    if not (np.isfinite(step_px) and step_px > 0):
        raise EstimationError(f"step_px must be positive, got {step_px}")
    if not (np.isfinite(tolerance_px) and tolerance_px >= 0):
        raise EstimationError(f"tolerance_px must be >= 0, got {tolerance_px}")
    H = check_homography(H_wide_from_narrow, error=EstimationError)
    border = image_border(narrow, step_px)
    ideal = narrow.undistort_points(border)
    scale_w = ideal @ H[2, :2] + H[2, 2]
    behind = not (np.all(scale_w > 1e-12) or np.all(scale_w < -1e-12))
    mapped = map_narrow_to_wide(narrow, wide, H, border)
    if behind or not np.all(np.isfinite(mapped)):
        raise EstimationError(
            "the narrow frame does not map into the wide image: part of its outline maps to no "
            "wide pixel (behind the wide camera or at infinity under H_wide_from_narrow)"
        )
    rect = (-0.5, -0.5, wide.width - 0.5, wide.height - 0.5)
    outside = EstimationError(
        f"the narrow frame does not map into the wide image: its outline lies entirely "
        f"outside the {wide.width}x{wide.height} wide image"
    )
    if clip_to_rect(mapped, *rect).shape[0] < 3:
        raise outside
    poly = oriented(simplify_closed(mapped, tolerance_px))
    if poly.shape[0] < 3 or signed_area(poly) == 0.0:
        raise EstimationError("the narrow frame maps to a degenerate (zero-area) outline in the wide image")
    if not is_simple(poly):
        raise EstimationError(
            "the narrow frame's outline self-intersects in the wide image (H or a lens model folds)"
        )
    clipped = clip_to_rect(poly, *rect)
    if clipped.shape[0] < 3 or not abs(signed_area(clipped)) > 1e-9:
        raise outside
    return Region.from_polygon(clipped)
