"""``diff.html`` and ``diff.png``: two calibrations compared, from the plain data of
:meth:`dualcam_calib.pipeline.compare.CalibrationDiff.data` alone."""

from __future__ import annotations

from typing import Any

from ..verdict import Check, grade
from .html import figure_png, image, page, paragraph, section, table, verdict_table
from .plotting import heat_map, nan_array


def summary_rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per compared quantity of :meth:`..pipeline.compare.CalibrationDiff.data`, for tables.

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
    """Heat maps of :meth:`..pipeline.compare.CalibrationDiff.data`: the mapping over the narrow image, each
    camera's projection difference, and the wide one within R0's bounding box.

    A ``matplotlib.figure.Figure`` (no pyplot, so no global backend state).
    """
    from matplotlib.figure import Figure  # here: slow to import, needed only to draw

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
