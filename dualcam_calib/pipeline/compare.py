"""Compare two calibration files: did a recalibration change anything that matters?

Three kinds of difference, each measured over a regular pixel grid and set beside what the
files' own uncertainties predict for two independent calibrations of one rig:

* the *mapping*: a narrow pixel mapped with A and with B (distorted narrow -> distorted wide,
  :func:`dualcam_calib.runtime.mapping.map_narrow_to_wide`), the distance between the two wide pixels;
* each *camera's projection*, after the rotation that best explains the change is removed
  (mrcal's projection diff [mrcal docs, "differencing"; ``mrcal-show-projection-diff``], via
  :func:`dualcam_calib.calib.analysis.projection_diff`): a rotation of a camera's frame is not a
  change of its intrinsics, only a relabelling of its axes. The wide camera is also compared
  within R0's bounding box (rotation fitted there), the part of its image that fusion uses;
* the *extrinsics* ``wide_from_narrow``, when both files have them.

For independent errors the expected squared difference is the sum of the two expected squared
errors, so the predicted RMS difference is ``sqrt(u_A^2 + u_B^2)`` with ``u`` a file's RMS
uncertainty; a file without that number gives no prediction (None), never an invented one.
A camera's uncertainty in ``calib.yaml`` is an RMS over the pixels where the board was observed
(rotation fitted there), which the file does not record; the whole-image difference measured
here also covers the unobserved corners, where a lens model extrapolates, so its ratio to the
prediction runs above 1 even for two good calibrations.

Metrics are data (:class:`CalibrationDiff`, :meth:`CalibrationDiff.data`); :func:`..report.diff.diff_figure`
and :func:`..report.diff.render_diff_html` render that plain data (matplotlib imported inside them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..calib.analysis import projection_diff
from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.poses import rotation_angle_deg
from ..io.capture import CAMERAS
from ..runtime.calibfile import CalibrationFile, read_calibration
from ..runtime.mapping import map_narrow_to_wide


# ------------------------------------------------------------------ data
@dataclass(frozen=True, eq=False)
class GridDiff:
    """Difference magnitudes (px) over a regular pixel grid.

    Attributes:
        xs, ys: (nx,), (ny,) grid coordinates (pixel convention of :mod:`dualcam_calib.geometry.camera`).
        magnitude_px: (ny, nx) length of the difference; NaN where a point was excluded.
        excluded: how many grid points were excluded (NaN, or outside the image).
    """

    xs: np.ndarray
    ys: np.ndarray
    magnitude_px: np.ndarray
    excluded: int

    @property
    def valid(self) -> np.ndarray:
        return self.magnitude_px[np.isfinite(self.magnitude_px)]

    @property
    def n_points(self) -> int:
        return int(self.valid.size)

    @property
    def rms_px(self) -> float | None:
        v = self.valid
        return float(np.sqrt(np.mean(v * v))) if v.size else None

    @property
    def p95_px(self) -> float | None:
        v = self.valid
        return float(np.percentile(v, 95)) if v.size else None

    @property
    def max_px(self) -> float | None:
        v = self.valid
        return float(v.max()) if v.size else None

    def stats(self) -> dict[str, Any]:
        return {"rms_px": self.rms_px, "p95_px": self.p95_px, "max_px": self.max_px,
                "n_points": self.n_points, "excluded": int(self.excluded)}

    def data(self) -> dict[str, Any]:
        return {**self.stats(), "xs": _floats(self.xs), "ys": _floats(self.ys),
                "magnitude_px": [_floats(row) for row in self.magnitude_px]}


@dataclass(frozen=True, eq=False)
class Prediction:
    """Measured RMS difference against ``sqrt(u_a^2 + u_b^2)`` from the files' uncertainties."""

    measured_rms_px: float | None
    uncertainty_a_px: float | None
    uncertainty_b_px: float | None

    @property
    def predicted_rms_px(self) -> float | None:
        if self.uncertainty_a_px is None or self.uncertainty_b_px is None:
            return None
        return math.hypot(self.uncertainty_a_px, self.uncertainty_b_px)

    @property
    def ratio(self) -> float | None:
        """measured / predicted (None without a prediction or when the prediction is 0)."""
        p, m = self.predicted_rms_px, self.measured_rms_px
        if p is None or m is None or p <= 0:
            return None
        return m / p

    def data(self) -> dict[str, Any]:
        return {"measured_rms_px": self.measured_rms_px, "predicted_rms_px": self.predicted_rms_px,
                "ratio": self.ratio, "uncertainty_a_px": self.uncertainty_a_px,
                "uncertainty_b_px": self.uncertainty_b_px}


@dataclass(frozen=True, eq=False)
class CameraDiff:
    """One camera's projection difference after the best-fit rotation.

    ``region`` is the wide camera's difference within R0's bounding box (of A) with the rotation
    fitted there alone; None for the narrow camera.
    """

    camera: str
    model_a: str
    model_b: str
    grid: GridDiff
    rotation_deg: float
    prediction: Prediction
    region: GridDiff | None = None
    region_rotation_deg: float | None = None
    region_bbox_px: tuple[float, float, float, float] | None = None

    def data(self) -> dict[str, Any]:
        out: dict[str, Any] = {"camera": self.camera, "model_a": self.model_a,
                               "model_b": self.model_b, "rotation_deg": self.rotation_deg,
                               **self.prediction.data(), "grid": self.grid.data()}
        if self.region is not None:
            out["region"] = {"bbox_px": list(self.region_bbox_px or ()),
                             "rotation_deg": self.region_rotation_deg, "grid": self.region.data()}
        return out


@dataclass(frozen=True, eq=False)
class CalibrationDiff:
    """Everything :func:`compare_calibrations` measured; :meth:`data` is its plain form."""

    name_a: str
    name_b: str
    step_px: float
    mapping: GridDiff
    mapping_prediction: Prediction
    cameras: dict[str, CameraDiff]
    extrinsics: dict[str, float] | None
    notes: tuple[str, ...] = ()

    def data(self) -> dict[str, Any]:
        """JSON-ready plain data (floats, ints, strings, None, lists, dicts), grids included."""
        return {
            "a": self.name_a, "b": self.name_b, "step_px": float(self.step_px),
            "mapping": {**self.mapping_prediction.data(), "grid": self.mapping.data()},
            "cameras": {cam: d.data() for cam, d in self.cameras.items()},
            "extrinsics": self.extrinsics,
            "notes": list(self.notes),
        }


def _floats(values: Any) -> list[float | None]:
    """Plain floats, NaN as None (JSON has no NaN)."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, dtype=np.float64)]


# ------------------------------------------------------------------ measuring
def _grid(camera: CameraModel, step_px: float, margin_px: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``camera.pixel_grid`` (N, 2), rows then columns, and its axes xs (nx,), ys (ny,)."""
    grid = camera.pixel_grid(step_px, margin_px)
    return grid, np.unique(grid[:, 0]), np.unique(grid[:, 1])


def _inside(camera: CameraModel, px: np.ndarray) -> np.ndarray:
    """Finite and within the image (pixel edges -0.5 .. size - 0.5)."""
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(px), axis=1) & (px[:, 0] >= -0.5) & (px[:, 1] >= -0.5)
                & (px[:, 0] <= camera.width - 0.5) & (px[:, 1] <= camera.height - 0.5))


def mapping_diff(a: CalibrationFile, b: CalibrationFile, step_px: float = 40.0,
                 margin_px: float = 0.5) -> GridDiff:
    """|map_B(p) - map_A(p)| in distorted wide pixels over a grid of the narrow image.

    A grid point that either calibration maps to NaN or outside the wide image is excluded.
    """
    grid, xs, ys = _grid(a.narrow, step_px, margin_px)
    wa = map_narrow_to_wide(a.narrow, a.wide, a.H_wide_from_narrow, grid)
    wb = map_narrow_to_wide(b.narrow, b.wide, b.H_wide_from_narrow, grid)
    ok = _inside(a.wide, wa) & _inside(b.wide, wb)
    mag = np.full(grid.shape[0], np.nan)
    mag[ok] = np.linalg.norm(wb[ok] - wa[ok], axis=1)
    return GridDiff(xs, ys, mag.reshape(ys.size, xs.size), int((~ok).sum()))


def camera_diff(camera: CameraModel, reference: CameraModel, pixels: np.ndarray
                ) -> tuple[np.ndarray, float]:
    """Projection difference magnitudes (N,) after the best-fit rotation, and its angle (deg).

    The ray ``camera`` sees at each pixel is projected with ``reference`` after the rotation
    :func:`~dualcam_calib.calib.analysis.projection_diff` fits, and compared with ``camera``'s own
    projection of it. Pixels whose ray either model cannot handle are NaN and stay out of the fit.
    """
    mag = np.full(pixels.shape[0], np.nan)
    rays = camera.unproject(pixels)
    own = camera.project(rays)
    ok = (np.all(np.isfinite(rays), axis=1) & np.all(np.isfinite(own), axis=1)
          & np.all(np.isfinite(reference.project(rays)), axis=1))
    if not ok.any():
        return mag, float("nan")
    if reference == camera:
        R = np.eye(3)  # identical models: the best rotation is the identity, exactly
    else:
        _, R = projection_diff(camera, reference, pixels[ok])
    # recomputed rather than taken from projection_diff (which stands 1e3 in for NaN), and
    # against the camera's own reprojection, so the unprojection's round trip (~1e-12 px)
    # cancels and identical models differ by exactly zero
    d = reference.project(rays[ok] @ R.T) - own[ok]
    mag[ok] = np.linalg.norm(d, axis=1)
    return mag, rotation_angle_deg(R)


def _uncertainty(data: dict[str, Any], key: str) -> float | None:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        return None
    return float(v)


def _load(c: CalibrationFile | str | Path, default: str) -> tuple[CalibrationFile, str]:
    if isinstance(c, CalibrationFile):
        return c, default
    return read_calibration(c), str(c)


def compare_calibrations(a: CalibrationFile | str | Path, b: CalibrationFile | str | Path,
                         step_px: float = 40.0, names: tuple[str, str] | None = None
                         ) -> CalibrationDiff:
    """Measure how B differs from A (see the module docstring).

    ``a``/``b`` are calibration files or their paths; ``names`` label them in messages and
    the output (default: the paths, or ``"A"``/``"B"``). ``step_px`` is the grid spacing.
    Cameras of different image sizes are a :class:`CalibrationError` naming both files.
    """
    ca, name_a = _load(a, "A")
    cb, name_b = _load(b, "B")
    if names is not None:
        name_a, name_b = names
    if not (isinstance(step_px, (int, float)) and math.isfinite(step_px) and step_px > 0):
        raise CalibrationError(f"step_px must be a positive number, got {step_px!r}")
    for cam in CAMERAS:
        sa, sb = getattr(ca, cam).image_size, getattr(cb, cam).image_size
        if sa != sb:
            raise CalibrationError(f"cannot compare {name_a} with {name_b}: the {cam} camera is "
                                   f"{sa[0]}x{sa[1]} in one and {sb[0]}x{sb[1]} in the other")
    notes: list[str] = []

    mapping = mapping_diff(ca, cb, step_px)
    mapping_pred = Prediction(mapping.rms_px, _uncertainty(ca.quality, "mapping_uncertainty_rms_px"),
                              _uncertainty(cb.quality, "mapping_uncertainty_rms_px"))
    cams: dict[str, CameraDiff] = {}
    for cam in CAMERAS:
        ma, mb = getattr(ca, cam), getattr(cb, cam)
        pix, xs, ys = _grid(ma, step_px, 0.5)
        mag, angle = camera_diff(ma, mb, pix)
        grid = GridDiff(xs, ys, mag.reshape(ys.size, xs.size), int((~np.isfinite(mag)).sum()))
        key = "projection_uncertainty_rms_px"
        pred = Prediction(grid.rms_px, _uncertainty(ca.camera_extra.get(cam, {}), key),
                          _uncertainty(cb.camera_extra.get(cam, {}), key))
        region = region_angle = bbox = None
        if cam == "wide":
            x0, y0, x1, y1 = (float(v) for v in ca.region.bbox_px)
            bbox = (x0, y0, x1, y1)
            # the grid's own points inside the box: the heat map lines up with the full one
            inx, iny = (xs >= x0) & (xs <= x1), (ys >= y0) & (ys <= y1)
            if inx.any() and iny.any():
                gx, gy = np.meshgrid(xs[inx], ys[iny])
                rpix = np.stack([gx.ravel(), gy.ravel()], axis=1)
                rmag, region_angle = camera_diff(ma, mb, rpix)
                region = GridDiff(xs[inx], ys[iny], rmag.reshape(gy.shape),
                                  int((~np.isfinite(rmag)).sum()))
            else:
                notes.append("R0's bounding box holds no grid point: use a smaller step")
        cams[cam] = CameraDiff(cam, ma.model, mb.model, grid, angle, pred, region, region_angle, bbox)
        for who, name, c in (("A", name_a, ca), ("B", name_b, cb)):
            if _uncertainty(c.camera_extra.get(cam, {}), key) is None:
                notes.append(f"{name} ({who}) has no {cam} {key}: no prediction")
    for who, name, c in (("A", name_a, ca), ("B", name_b, cb)):
        if _uncertainty(c.quality, "mapping_uncertainty_rms_px") is None:
            notes.append(f"{name} ({who}) has no quality.mapping_uncertainty_rms_px: no prediction")

    extrinsics = None
    if all(c.R_wide_from_narrow is not None and c.t_wide_from_narrow_m is not None for c in (ca, cb)):
        dR = cb.R_wide_from_narrow @ ca.R_wide_from_narrow.T
        ta, tb = ca.t_wide_from_narrow_m, cb.t_wide_from_narrow_m
        extrinsics = {"rotation_deg": rotation_angle_deg(dR),
                      "translation_mm": 1000.0 * float(np.linalg.norm(tb - ta)),
                      "baseline_a_mm": 1000.0 * float(np.linalg.norm(ta)),
                      "baseline_b_mm": 1000.0 * float(np.linalg.norm(tb))}
    else:
        notes.append("extrinsics not compared: wide_from_narrow is missing from "
                     + " and ".join(n for n, c in ((name_a, ca), (name_b, cb))
                                    if c.R_wide_from_narrow is None))
    return CalibrationDiff(name_a, name_b, float(step_px), mapping, mapping_pred, cams, extrinsics,
                           tuple(notes))
