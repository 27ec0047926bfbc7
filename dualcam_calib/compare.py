"""Compare two calibration files: did a recalibration change anything that matters?

Three kinds of difference, each measured over a regular pixel grid and set beside what the
files' own uncertainties predict for two independent calibrations of one rig:

* the *mapping*: a narrow pixel mapped with A and with B (distorted narrow -> distorted wide,
  :func:`dualcam_calib.mapping.map_narrow_to_wide`), the distance between the two wide pixels;
* each *camera's projection*, after the rotation that best explains the change is removed
  (mrcal's projection diff [mrcal docs, "differencing"; ``mrcal-show-projection-diff``], via
  :func:`dualcam_calib.intrinsics.projection_diff`): a rotation of a camera's frame is not a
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

Metrics are data (:class:`CalibrationDiff`, :meth:`CalibrationDiff.data`); :func:`diff_figure`
and :func:`render_diff_html` render that plain data (matplotlib imported inside them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .calibfile import CalibrationFile, read_calibration
from .camera import CameraModel
from .errors import CalibrationError
from .intrinsics import projection_diff
from .mapping import map_narrow_to_wide

CAMERAS = ("narrow", "wide")


# ------------------------------------------------------------------ data
@dataclass(frozen=True, eq=False)
class GridDiff:
    """Difference magnitudes (px) over a regular pixel grid.

    Attributes:
        xs, ys: (nx,), (ny,) grid coordinates (pixel convention of :mod:`dualcam_calib.camera`).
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


def _rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix: atan2 of sin (from R - R^T) and cos (from the trace),
    accurate at small angles where acos of the trace alone is not."""
    s = 0.5 * math.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2)
    return math.degrees(math.atan2(s, (float(np.trace(R)) - 1) / 2))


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
    :func:`~dualcam_calib.intrinsics.projection_diff` fits, and compared with ``camera``'s own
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
    return mag, _rotation_angle_deg(R)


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
        extrinsics = {"rotation_deg": _rotation_angle_deg(dR),
                      "translation_mm": 1000.0 * float(np.linalg.norm(tb - ta)),
                      "baseline_a_mm": 1000.0 * float(np.linalg.norm(ta)),
                      "baseline_b_mm": 1000.0 * float(np.linalg.norm(tb))}
    else:
        notes.append("extrinsics not compared: wide_from_narrow is missing from "
                     + " and ".join(n for n, c in ((name_a, ca), (name_b, cb))
                                    if c.R_wide_from_narrow is None))
    return CalibrationDiff(name_a, name_b, float(step_px), mapping, mapping_pred, cams, extrinsics,
                           tuple(notes))


# ------------------------------------------------------------------ rendering (plain data in)
def summary_rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per compared quantity of :meth:`CalibrationDiff.data`, for tables.

    Keys: ``quantity``, ``models``, ``rms_px``, ``p95_px``, ``max_px``, ``predicted_rms_px``,
    ``ratio``, ``rotation_deg``, ``n_points``, ``excluded`` (None where it does not apply).
    """
    m = data["mapping"]
    rows = [{"quantity": "mapping", "models": "", **_grid_stats(m["grid"]),
             "predicted_rms_px": m["predicted_rms_px"], "ratio": m["ratio"], "rotation_deg": None}]
    for cam, c in data["cameras"].items():
        models = c["model_a"] if c["model_a"] == c["model_b"] else f"{c['model_a']} / {c['model_b']}"
        rows.append({"quantity": cam, "models": models, **_grid_stats(c["grid"]),
                     "predicted_rms_px": c["predicted_rms_px"], "ratio": c["ratio"],
                     "rotation_deg": c["rotation_deg"]})
        if "region" in c:
            # no prediction: the files' uncertainty is an RMS over the observed image with the
            # rotation fitted there, not over R0 with the rotation fitted to R0
            rows.append({"quantity": f"{cam} in R0 bbox", "models": models,
                         **_grid_stats(c["region"]["grid"]), "predicted_rms_px": None, "ratio": None,
                         "rotation_deg": c["region"]["rotation_deg"]})
    return rows


def _grid_stats(grid: dict[str, Any]) -> dict[str, Any]:
    return {k: grid[k] for k in ("rms_px", "p95_px", "max_px", "n_points", "excluded")}


def _heat_map(fig: Any, ax: Any, grid: dict[str, Any], title: str, xlabel: str,
              bbox: list[float] | None = None) -> None:
    from .plotting import heat_map, nan_array

    heat_map(fig, ax, grid["xs"], grid["ys"], nan_array(grid["magnitude_px"]), "difference (px)",
             contours=False, vmin=0.0)
    ax.set_aspect("equal")
    if bbox is not None:
        x0, y0, x1, y1 = bbox
        ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="white", lw=1.2, ls="--")
    rms = grid["rms_px"]
    ax.set_title(f"{title}\nRMS {rms:.4g} px" if rms is not None else f"{title}\nno valid points",
                 fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("y (px)")


def diff_figure(data: dict[str, Any]) -> Any:
    """Heat maps of :meth:`CalibrationDiff.data`: the mapping over the narrow image, each
    camera's projection difference, and the wide one within R0's bounding box.

    A ``matplotlib.figure.Figure`` (no pyplot, so no global backend state).
    """
    from matplotlib.figure import Figure

    cams = data["cameras"]
    panels: list[tuple[dict[str, Any], str, str, list[float] | None]] = [
        (data["mapping"]["grid"], "mapping A vs B, over the narrow image", "narrow x (px)", None)]
    for cam, c in cams.items():
        bbox = c["region"]["bbox_px"] if "region" in c else None
        panels.append((c["grid"], f"{cam} projection, rotation {c['rotation_deg']:.4f} deg removed",
                       f"{cam} x (px)", bbox))
        if "region" in c:
            r = c["region"]
            angle = r["rotation_deg"]
            what = f"rotation {angle:.4f} deg removed" if angle is not None else "no rotation"
            panels.append((r["grid"], f"{cam} projection within R0 bbox, {what}", f"{cam} x (px)",
                           None))
    ncols = 2
    nrows = (len(panels) + ncols - 1) // ncols
    fig = Figure(figsize=(6.4 * ncols, 4.2 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (grid, title, xlabel, bbox) in zip(axes, panels, strict=False):
        _heat_map(fig, ax, grid, title, xlabel, bbox)
    for ax in axes[len(panels):]:
        ax.set_axis_off()
    fig.suptitle(f"A: {data['a']}\nB: {data['b']}", fontsize=9)
    return fig


def render_diff_html(data: dict[str, Any], png: bytes | None = None,
                     max_diff_px: float | None = None) -> str:
    """``diff.html``: the numbers, what the uncertainties predict, and the heat maps.

    ``png`` is the figure already rendered (default: :func:`diff_figure` rendered here);
    ``max_diff_px``, when given, adds the check of the mapping difference's maximum.
    """
    from .htmlpage import Check, figure_png, grade, image, page, paragraph, section, table, verdict_table

    if png is None:
        png = figure_png(diff_figure(data))
    m = data["mapping"]
    checks = []
    ratio = m["ratio"]
    # One RMS sample of the mapping difference has ~8 effective chi-square degrees of freedom
    # (the 8 of H): its ratio to the prediction stays below ~1.7 in 99.5 % of same-rig pairs,
    # and 2 leaves room for a covariance that is somewhat optimistic (correlated match errors).
    status = grade(ratio, 2.0, 3.0) if ratio is not None else "info"
    note = ("no prediction: a file lacks mapping_uncertainty_rms_px" if ratio is None else
            "within the two calibrations' noise" if status == "pass" else
            "more than the two calibrations' noise explains: the rig or the calibration changed")
    checks.append(Check("mapping difference / predicted", None if ratio is None else round(ratio, 3),
                        "", "<= 2 (warn <= 3)", status, note))
    if max_diff_px is not None:
        checks.append(Check("mapping difference max", m["grid"]["max_px"], "px",
                            f"<= {max_diff_px:g} px", grade(m["grid"]["max_px"], max_diff_px)))
    for cam, c in data["cameras"].items():
        checks.append(Check(f"{cam} projection difference / predicted",
                            None if c["ratio"] is None else round(c["ratio"], 3), "", "reported",
                            "info", "whole image; the files' uncertainty covers the observed part"))
    header = ["difference", "models", "RMS px", "p95 px", "max px", "predicted RMS px",
              "measured / predicted", "rotation deg", "points", "excluded"]
    keys = ("quantity", "models", "rms_px", "p95_px", "max_px", "predicted_rms_px", "ratio",
            "rotation_deg", "n_points", "excluded")
    rows = [[r[k] for k in keys] for r in summary_rows(data)]
    unc_rows = [["mapping (quality.mapping_uncertainty_rms_px)", m["uncertainty_a_px"],
                 m["uncertainty_b_px"], m["predicted_rms_px"]]]
    for cam, c in data["cameras"].items():
        unc_rows.append([f"{cam} (projection_uncertainty_rms_px)", c["uncertainty_a_px"],
                         c["uncertainty_b_px"], c["predicted_rms_px"]])
    parts = [
        section("Verdict", verdict_table(checks)),
        section("Measured against predicted",
                table(header, rows),
                paragraph("Predicted: sqrt(uA^2 + uB^2), the RMS difference expected between two "
                          "independent calibrations of one rig, from each file's own uncertainty u. "
                          "A ratio well above 1 means the rig or the calibration changed by more "
                          "than noise. The cameras' uncertainties cover the pixels where the board "
                          "was observed; the whole-image difference also includes the extrapolated "
                          "image corners, so its ratio runs higher."),
                table(["uncertainty", "A px", "B px", "predicted px"], unc_rows)),
    ]
    e = data["extrinsics"]
    if e is not None:
        parts.append(section("Extrinsics wide_from_narrow", table(
            ["rotation difference deg", "translation difference mm", "baseline A mm", "baseline B mm"],
            [[e["rotation_deg"], e["translation_mm"], e["baseline_a_mm"], e["baseline_b_mm"]]])))
    parts.append(section("Heat maps", image(
        png, "difference heat maps",
        "Mapping difference over the narrow image; each camera's projection difference after the "
        "best-fit rotation; the wide camera within R0's bounding box (dashed), rotation fitted there.")))
    if data["notes"]:
        parts.append(section("Notes", "".join(paragraph(n) for n in data["notes"])))
    return page("Calibration difference", "".join(parts),
                subtitle=f"A: {data['a']}  B: {data['b']}  (grid step {data['step_px']:g} px)")
