"""Does a lens model fold inside the image? (:func:`check_monotonic`: a fitted distortion that
is not monotonic along rays from the principal point extrapolates as no lens does.)"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .camera import CameraModel


@dataclass(frozen=True)
class Monotonicity:
    """What :func:`check_monotonic` found: ``ok`` (no fold), the smallest outward step between
    samples, px, and on a fold the pixel ``(x, y)`` where it happens."""

    ok: bool
    min_step_px: float
    fold_at_px: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """``{"ok", "min_step_px", "fold_at_px"}``, the form of the report files."""
        fold = None if self.fold_at_px is None else list(self.fold_at_px)
        return {"ok": self.ok, "min_step_px": self.min_step_px, "fold_at_px": fold}


def check_monotonic(camera: CameraModel, n_dirs: int = 180, n_samples: int = 4000,
                    margin_px: float = 0.0) -> Monotonicity:
    """Is the distortion monotonic along every ray from the principal point to the image edge?

    Along each of ``n_dirs`` directions the undistorted radius (or, for the fisheye, the angle
    from the axis) is swept outwards; the distorted pixel must move outwards until it leaves
    the image grown by ``margin_px``. A fold inside the image means two scene directions land
    on one pixel, which no lens does and which breaks undistortion.

    Returns whether it is, the smallest outward step between samples and, on a fold, the pixel
    where it happens.
    """
    phis = np.linspace(0, 2 * np.pi, n_dirs, endpoint=False)
    if camera.is_fisheye:
        s = np.linspace(0.0, np.radians(179.0), n_samples)
    else:
        s = np.tan(np.linspace(0.0, np.radians(88.0), n_samples))
    worst = np.inf
    fold_at_px: tuple[float, float] | None = None
    lo, hi_x, hi_y = -0.5 - margin_px, camera.width - 0.5 + margin_px, camera.height - 0.5 + margin_px
    for phi in phis:
        d = np.array([np.cos(phi), np.sin(phi)])
        if camera.is_fisheye:
            pts = np.stack([np.sin(s) * d[0], np.sin(s) * d[1], np.cos(s)], axis=1)
        else:
            pts = np.stack([s * d[0], s * d[1], np.ones_like(s)], axis=1)
        px = camera.project(pts)
        radial = (px - [camera.cx, camera.cy]) @ d
        with np.errstate(invalid="ignore"):
            inside = (px[:, 0] >= lo) & (px[:, 0] <= hi_x) & (px[:, 1] >= lo) & (px[:, 1] <= hi_y)
        outside = np.nonzero(~inside)[0]
        end = outside[0] + 1 if outside.size else s.size  # up to the first sample outside
        steps = np.diff(radial[:end])
        if steps.size and steps.min() < worst:
            worst = float(steps.min())
            if worst <= 0:
                x, y = px[int(np.argmin(steps))]
                fold_at_px = (float(x), float(y))
    return Monotonicity(bool(worst > 0), float(worst), fold_at_px)
