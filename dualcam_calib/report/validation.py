"""``validation.html``: the figures and tables of a validation, from its ``validation.json``
data alone (:meth:`dualcam_calib.pipeline.validate.ValidationResult.data`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CaptureError
from ..io.images import read_grey
from ..verdict import Check
from . import html as hp

#: at most this many arrows in a transfer plot (every k-th match beyond it)
_MAX_ARROWS = 1200


def _norms(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(v, dtype=np.float64).reshape(-1, 2), axis=1)


def _read(path: str) -> np.ndarray | None:
    """The capture's image for a figure, or None when it is gone or unreadable."""
    if not path or not Path(path).is_file():
        return None
    try:
        return read_grey(path)
    except CaptureError:
        return None


def _nice(x: float, nearest: bool = False) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (or the nearest one on a log scale)."""
    e = 10.0 ** math.floor(math.log10(x))
    steps = [m * e for m in (1.0, 2.0, 5.0, 10.0)]
    if nearest:
        return min(steps, key=lambda v: abs(math.log(v / x)))
    return max(v for v in steps if v <= x * (1 + 1e-12))


def _quiver_figure(pair: dict[str, Any], narrow_px: np.ndarray, transfer: np.ndarray,
                   size: tuple[int, int], max_error_px: float) -> tuple[Any, float]:
    from matplotlib.figure import Figure  # here: slow to import, needed only to draw

    w, h = size
    fig = Figure(figsize=(9.6, 9.6 * h / w + 0.6))
    ax = fig.add_subplot()
    path = pair.get("narrow_image") or ""
    img = _read(path)
    shown = img is not None and (img.shape[1], img.shape[0]) == (w, h)
    if shown:
        # every other pixel is plenty under arrows, and keeps the page small
        ax.imshow(img[::2, ::2], cmap="gray", extent=(-0.5, w - 0.5, h - 0.5, -0.5), alpha=0.45)
    n = _norms(transfer)
    # one scale for a whole report: the larger of the threshold and the p95 error is drawn at
    # 4% of the image width, rounded to 1-2-5 so that the caption states a plain number
    ref = max(max_error_px, float(np.percentile(n, 95)) if n.size else 0.0)
    scale = _nice(0.04 * w / ref)
    step = max(1, math.ceil(n.size / _MAX_ARROWS))
    sel = slice(None, None, step)
    q = ax.quiver(narrow_px[sel, 0], narrow_px[sel, 1], transfer[sel, 0] * scale,
                  transfer[sel, 1] * scale, n[sel], angles="xy", scale_units="xy", scale=1.0,
                  cmap="plasma", width=0.0022)
    key = _nice(ref, nearest=True)
    ax.quiverkey(q, 0.78, 1.03, key * scale, f"{key:g} px error (drawn x{scale:g})",
                 labelpos="E", coordinates="axes")
    fig.colorbar(q, ax=ax, fraction=0.03, label="|transfer| px")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(f"pair {pair['stem']}: transfer error at each narrow keypoint"
                 + ("" if shown else " (narrow image not found)"), loc="left")
    return fig, scale


def _histogram_figure(transfer: np.ndarray, own: np.ndarray, max_error_px: float) -> Any:
    from matplotlib.figure import Figure  # here: slow to import, needed only to draw

    fig = Figure(figsize=(7.0, 3.6))
    ax = fig.add_subplot()
    n, o = _norms(transfer), _norms(own)
    top = max(max_error_px * 1.3, float(np.percentile(n, 99.5)) * 1.1 if n.size else 1.0)
    bins = np.linspace(0.0, top, 60)
    ax.hist(np.clip(n, 0, top), bins=bins, alpha=0.75, label="|transfer| (calibration's mapping)")
    ax.hist(np.clip(o, 0, top), bins=bins, histtype="step", color="k", lw=1.2,
            label="|residual| of the independent fit (match noise)")
    ax.axvline(max_error_px, color="r", ls="--", lw=1.2, label=f"max error {max_error_px:g} px")
    ax.set_xlabel("px (distorted wide image)")
    ax.set_ylabel("inlier matches")
    ax.legend(fontsize=8)
    return fig


def _board_figure(board: dict[str, Any], max_error_px: float) -> Any:
    from matplotlib.figure import Figure  # here: slow to import, needed only to draw

    views = board["per_view"]
    fig = Figure(figsize=(max(5.0, 0.32 * len(views) + 2.0), 3.4))
    ax = fig.add_subplot()
    x = np.arange(len(views))
    rms = np.array([v["rms_px"] if v["rms_px"] is not None else np.nan for v in views], float)
    colours = ["tab:red" if not (r <= max_error_px) else "tab:blue" for r in rms]
    ax.bar(x, np.nan_to_num(rms, nan=0.0), color=colours)
    unfit = np.isnan(rms)
    if unfit.any():
        ax.plot(x[unfit], np.full(unfit.sum(), max_error_px), "rx", ms=9, label="no pose fits")
        ax.legend(fontsize=8)
    ax.axhline(max_error_px, color="r", ls="--", lw=1)
    ax.set_xticks(x, [v["name"] for v in views], rotation=70, fontsize=7)
    ax.set_ylabel("RMS px")
    ax.set_title(f"{board['camera']}: per-view RMS, intrinsics fixed")
    return fig


def _fmt_vec(v: Any) -> str:
    return "-" if v is None else "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def render_validation_html(data: dict[str, Any]) -> str:
    """``validation.html`` from :meth:`..pipeline.validate.ValidationResult.data`
    (self-contained, figures inline)."""
    checks = [Check.from_dict(c) for c in data["checks"]]
    max_px = float(data["max_error_px"])
    cal = data["calibration"]
    parts = [hp.section("Verdict", hp.verdict_table(checks), hp.paragraph(
        f"Pass iff every camera's board RMS (each view fitted with the calibration's intrinsics "
        f"fixed) and the pooled scene transfer RMS are at most {max_px:g} px."))]

    board_parts = []
    for cam, b in data["boards"].items():
        rows = [[v["name"], v["corners"], v["rms_px"], v["max_px"], v["error"]] for v in b["per_view"]]
        rows += [[v["name"], 0, None, None, f"skipped: {v['reason']}"] for v in b["skipped"]]
        board_parts.append(hp.paragraph(
            f"{cam}: {b['views']} views, {b['corners']} corners, RMS "
            f"{'-' if b['rms_px'] is None else format(b['rms_px'], '.4f')} px, max "
            f"{'-' if b['max_px'] is None else format(b['max_px'], '.4f')} px"
            + (f" (calibration: {b['calibration_rms_px']:.4f} px)"
               if b["calibration_rms_px"] is not None else "")))
        if b["per_view"]:
            board_parts.append(hp.image(hp.figure_png(_board_figure(b, max_px)),
                                        f"{cam} per-view board RMS",
                                        f"{cam}: RMS reprojection error of each view; dashed: "
                                        f"{max_px:g} px"))
        board_parts.append(hp.table(["view", "corners", "RMS px", "max px", "note"], rows))
    if board_parts:
        parts.append(hp.section("Board views, intrinsics fixed", *board_parts))

    scene = data["scene"]
    if scene["pairs"]:
        cols = ["pair", "matches", "inliers", "RMS px", "median px", "p95 px", "max px",
                "mean vector px", "match noise px", "mapping error px", "note"]

        def row(name: str, s: dict[str, Any]) -> list[Any]:
            return [name, s["matches"], s["inliers"], s["rms_px"], s["median_px"], s["p95_px"],
                    s["max_px"], _fmt_vec(s["mean_px"]), s["own_fit_rms_px"], s["mapping_error_px"],
                    s.get("error", "")]

        rows = [row(p["stem"], p) for p in scene["pairs"]] + [row("pooled", scene["pooled"])]
        m = scene["matches"]
        narrow_px = np.array(m["narrow_px"], float).reshape(-1, 2)
        transfer = np.array(m["transfer_px"], float).reshape(-1, 2)
        own = np.array(m["own_fit_px"], float).reshape(-1, 2)
        stems = np.array(m["pair"], dtype=object)
        figs = []
        size = tuple(data["image_size"]["narrow"])
        for p in scene["pairs"]:
            sel = stems == p["stem"]
            if not sel.any():
                continue
            fig, scale = _quiver_figure(p, narrow_px[sel], transfer[sel], size, max_px)
            figs.append(hp.image(hp.figure_png(fig), f"transfer vectors {p['stem']}",
                                 f"Pair {p['stem']}: calibration's mapped wide pixel minus the "
                                 f"matched one, drawn at each narrow keypoint and scaled x{scale:g} "
                                 f"(a 1 px error is drawn {scale:g} px long in image pixels)."))
        if transfer.size:
            figs.append(hp.image(hp.figure_png(_histogram_figure(transfer, own, max_px)),
                                 "transfer error histogram",
                                 "|transfer| over all inliers, against the independent fit's own "
                                 "residual: a gap between the two is mapping error, not match noise."))
        parts.append(hp.section(
            "Scene pairs, narrow-to-wide transfer",
            hp.paragraph("Matches computed afresh (SIFT, unguided); inliers chosen by a homography "
                         "fitted to each pair's matches alone; transfer = calibration's mapping "
                         "of the narrow keypoint minus the matched wide keypoint, in distorted "
                         "wide pixels. The pair's own fit leaves the match noise; a mean transfer "
                         "vector well above it is a systematic shift, which is what a turned "
                         "(knocked) camera produces."),
            hp.table(cols, rows), *figs))

    ext = data["extrinsics"]
    if ext is not None:
        rows = [["shared board instants", ext["shared_instants"]],
                ["rotation vs calibration, deg", ext["rotation_deg"]],
                ["rotation vector (wide frame), deg", _fmt_vec(ext["rotation_vector_deg"])],
                ["translation difference, mm", ext["translation_diff_mm"]],
                ["held-out baseline, mm", ext["baseline_mm"]]]
        rows += [[f"rms px ({k})", v] for k, v in ext["rms_px"].items()]
        if ext["error"]:
            rows.append(["not solved", ext["error"]])
        parts.append(hp.section("Extrinsics from held-out board pairs (diagnostic)",
                                hp.table(["quantity", "value"], rows)))

    parts.append(hp.section("Inputs", hp.table(["input", "value"], [
        ["calibration", cal.get("file", "")], ["calibration rig", cal.get("rig", "")],
        ["calibration created (UTC)", cal.get("created_utc", "")],
        ["generator", cal.get("generator", "")],
        ["capture", data["capture"]], ["capture rig", data["capture_rig"]]])))
    return hp.page(f"Validation of {data['rig']}: {data['verdict'].upper()}", "".join(parts),
                   subtitle=f"{data['capture']}")
