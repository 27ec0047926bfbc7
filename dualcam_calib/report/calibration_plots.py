"""The figures of ``report.html``, each drawn from ``metrics.json``'s data alone.

Each ``plot_*`` function returns a ``matplotlib.figure.Figure`` (no pyplot); matplotlib is
imported inside them only (the rest of the package does not pay its start-up).
:func:`.calibration.render_report` names them and renders them on both cores.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..geometry.camera import CameraModel
from ..io.images import read_colour
from ..runtime.mapping import apply_homography
from .plotting import heat_map, image_axes, nan_array


def _figure(w: float = 7.0, h: float = 4.2, bottom_in: float = 0.55, top_in: float = 0.4) -> Any:
    """A figure with fixed margins (inches): a layout engine measures every label again on
    each draw, which made the report's figures take seconds."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    fig.subplots_adjust(left=0.8 / w, right=1 - 0.15 / w, bottom=bottom_in / h, top=1 - top_in / h,
                        wspace=0.9 / w * 2)
    return fig


def plot_view_rms(cam: str, data: dict[str, Any]) -> Any:
    views = data["views"]
    fig = _figure(7.0, 3.2, bottom_in=1.1 if len(views) <= 40 else 0.55)
    ax = fig.add_subplot()
    rms = np.array([np.nan if v["rms_px"] is None else v["rms_px"] for v in views])
    used = np.array([v["used"] for v in views], dtype=bool)
    x = np.arange(len(views))
    ax.bar(x[used], rms[used], color="tab:blue", label="used")
    if (~used).any():
        ax.bar(x[~used], np.nan_to_num(rms[~used]), color="tab:red", label="dropped (outlier view)")
    ax.axhline(data["camera"]["rms_px"], color="k", lw=0.8, ls="--", label="overall RMS")
    ax.set_xlabel("board view")
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title(f"{cam}: per-view RMS ({int(used.sum())} of {len(views)} views used)")
    if len(views) <= 40:
        ax.set_xticks(x, [v["name"] for v in views], rotation=90, fontsize=6)
    ax.legend(fontsize=8)
    return fig


def _corners(data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners of the views the solve used: observed px, residual px, inlier mask."""
    c = data["corners"]
    used = np.array([v["used"] for v in data["views"]], dtype=bool)
    keep = used[np.array(c["view"], dtype=np.int64)] if used.size else np.zeros(0, bool)
    return (np.array(c["observed_px"], dtype=np.float64).reshape(-1, 2)[keep],
            np.array(c["residual_px"], dtype=np.float64).reshape(-1, 2)[keep],
            np.array(c["inlier"], dtype=bool)[keep])


def plot_residual_vectors(cam: str, data: dict[str, Any]) -> Any:
    size = data["model"]["image_size"]
    p, r, inl = _corners(data)
    fig = _figure(7.0, 4.4)
    ax = fig.add_subplot()
    rmag = np.linalg.norm(r[inl], axis=1)
    scale_px = float(np.percentile(rmag, 95)) if rmag.size else 1.0
    # arrows drawn so that the 95th-percentile residual is 60 image pixels long
    gain = 60.0 / max(scale_px, 1e-9)
    ax.quiver(p[inl, 0], p[inl, 1], r[inl, 0] * gain, r[inl, 1] * gain, angles="xy",
              scale_units="xy", scale=1.0, width=0.0015, color="tab:blue")
    if (~inl).any():
        ax.plot(p[~inl, 0], p[~inl, 1], "x", color="tab:red", ms=4, label=f"outliers ({(~inl).sum()})")
        ax.legend(fontsize=8, loc="lower right")
    image_axes(ax, size["width"], size["height"])
    ax.set_title(f"{cam}: residual vectors, x{gain:.0f} (60 px arrow = {scale_px:.3f} px)")
    return fig


def plot_residual_radius(cam: str, data: dict[str, Any]) -> Any:
    K = np.array(data["model"]["camera_matrix"])
    p, r, inl = _corners(data)
    rad = np.hypot(p[:, 0] - K[0, 2], p[:, 1] - K[1, 2])
    mag = np.linalg.norm(r, axis=1)
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot()
    ax.plot(rad[inl], mag[inl], ".", ms=2, alpha=0.4, color="tab:blue", label="inlier corners")
    if (~inl).any():
        ax.plot(rad[~inl], mag[~inl], "x", ms=4, color="tab:red", label="outliers")
    if inl.sum() > 20:
        edges = np.linspace(0, rad[inl].max() + 1e-9, 13)
        idx = np.digitize(rad[inl], edges) - 1
        centres, vals = [], []
        for k in range(edges.size - 1):
            sel = idx == k
            if sel.sum() >= 5:
                centres.append(0.5 * (edges[k] + edges[k + 1]))
                vals.append(np.sqrt(np.mean(mag[inl][sel] ** 2)))
        ax.plot(centres, vals, "-o", color="k", ms=3, label="RMS per radius bin")
    top = np.percentile(mag[inl], 99.5) * 1.3 if inl.any() else 1.0
    ax.set_ylim(0, top)
    above = int((mag > top).sum())
    if above:
        ax.text(0.01, 0.97, f"{above} outliers above the plot", transform=ax.transAxes, va="top",
                fontsize=8, color="tab:red")
    ax.set_xlabel("distance from the principal point (px)")
    ax.set_ylabel("|residual| (px)")
    ax.set_title(f"{cam}: residual against radius (lean models fail at the edges)")
    ax.legend(fontsize=8)
    return fig


def plot_coverage(cam: str, data: dict[str, Any]) -> Any:
    size = data["model"]["image_size"]
    grid = np.array(data["coverage"]["grid"], dtype=np.float64)
    fig = _figure(6.2, 3.8)
    ax = fig.add_subplot()
    im = ax.imshow(grid, extent=(-0.5, size["width"] - 0.5, size["height"] - 0.5, -0.5),
                   cmap="viridis", interpolation="nearest")
    for (i, j), v in np.ndenumerate(grid):
        cx = (j + 0.5) * size["width"] / grid.shape[1]
        cy = (i + 0.5) * size["height"] / grid.shape[0]
        ax.text(cx, cy, f"{int(v)}", ha="center", va="center", fontsize=6,
                color="w" if v < grid.max() / 2 else "k")
    fig.colorbar(im, ax=ax, label="inlier corners per cell")
    image_axes(ax, size["width"], size["height"])
    ok = data["coverage"]["corners_covered"]
    ax.set_title(f"{cam}: coverage (image corners {'covered' if ok else 'NOT covered'})")
    return fig


def _heat(ax: Any, fig: Any, maps: dict[str, Any], key: str, size: dict[str, int], label: str,
          log: bool = False, cmap: str = "magma") -> None:
    heat_map(fig, ax, maps["x_px"], maps["y_px"], nan_array(maps[key]), label, log=log, cmap=cmap)
    image_axes(ax, size["width"], size["height"])


def plot_uncertainty(cam: str, data: dict[str, Any]) -> Any:
    size = data["model"]["image_size"]
    fig = _figure(6.6, 3.8)
    ax = fig.add_subplot()
    _heat(ax, fig, data["maps"], "projection_uncertainty_px", size, "1-sigma (px)", log=True,
          cmap="viridis")
    obs = np.array(data["uncertainty"]["pixels"], dtype=np.float64).reshape(-1, 2)
    if obs.size:
        ax.plot(obs[:, 0], obs[:, 1], ".", ms=1, color="w", alpha=0.5)
    ax.set_title(f"{cam}: projection uncertainty, 1-sigma\n(dots: where the target was seen; "
                 f"RMS there {data['uncertainty']['rms_px']:.4f} px)", fontsize=9)
    return fig


def plot_mapping_uncertainty(h: dict[str, Any], size: dict[str, int],
                             narrow: dict[str, Any]) -> Any | None:
    """The whole mapping's 1-sigma over the narrow frame, with where the narrow camera saw the
    target (outside those dots the narrow model is extrapolated)."""
    unc = h["mapping_uncertainty"]
    m = unc.get("map")
    if not m:
        return None
    fig = _figure(6.6, 4.2, top_in=0.75)
    ax = fig.add_subplot()
    heat_map(fig, ax, m["x_px"], m["y_px"], nan_array(m["total_px"]), "1-sigma (wide px)", log=True,
             cmap="viridis")
    image_axes(ax, size["width"], size["height"])
    obs = np.array(narrow["uncertainty"]["pixels"], dtype=np.float64).reshape(-1, 2)
    if obs.size:
        ax.plot(obs[:, 0], obs[:, 1], ".", ms=1, color="w", alpha=0.5)
    parts = ", ".join(f"{k.replace('_', ' ')} {v['max_px']:.3f}" for k, v in unc.get("parts", {}).items())
    ax.set_title(f"narrow -> wide mapping uncertainty, whole narrow frame (max {unc['max_px']:.3f} px)"
                 f"\nmax by source: {parts} px\ndots: narrow observations", fontsize=8)
    return fig


def plot_distortion(cam: str, data: dict[str, Any]) -> Any:
    size = data["model"]["image_size"]
    mono = data["monotonic"]
    fig = _figure(6.6, 3.8)
    ax = fig.add_subplot()
    _heat(ax, fig, data["maps"], "distortion_px", size, "|distorted - pinhole| (px)", log=True)
    if mono.get("fold_at_px"):
        ax.plot(*mono["fold_at_px"], "c*", ms=12, label="fold")
        ax.legend(fontsize=8)
    verdict = "monotonic" if mono["ok"] else "NOT monotonic"
    ax.set_title(f"{cam} ({data['model']['model']}): how far distortion moves each pixel\n"
                 f"({verdict} over the image)", fontsize=9)
    return fig


# images of the scene pairs, read when the metrics' paths still exist
def _thumb(img: np.ndarray, max_width: int = 800) -> np.ndarray:
    """``img`` reduced (area average) to at most ``max_width`` columns: about twice what a
    figure panel shows, so that matplotlib does not resample a full frame on every draw (the
    caller keeps the full-size extent)."""
    if img.shape[1] <= max_width:
        return img
    f = max_width / img.shape[1]
    return cv2.resize(img, (max_width, max(round(img.shape[0] * f), 1)),
                      interpolation=cv2.INTER_AREA)


def _read_colour(path: str) -> np.ndarray | None:
    """The capture's image as RGB for a figure; None when it is gone or unreadable."""
    img = read_colour(path) if Path(path).is_file() else None
    return None if img is None else img[:, :, ::-1]


def pair_images(h: dict[str, Any]) -> tuple[str, np.ndarray | None, np.ndarray | None]:
    pairs = h.get("scene_pairs") or []
    if not pairs:
        return "", None, None
    stats = h["matching"]["pairs"]
    best = max(pairs, key=lambda p: stats.get(p["stem"], {}).get("inliers", 0))
    return best["stem"], _read_colour(best["narrow"]), _read_colour(best["wide"])


def plot_matches(h: dict[str, Any], stem: str, img_n: np.ndarray | None, img_w: np.ndarray | None,
                 sizes: dict[str, dict[str, int]], seed: int = 0) -> Any:
    m = h["matches"]
    sel = np.array([p == stem for p in m["pair"]], dtype=bool)
    n = np.array(m["narrow_px"], dtype=np.float64).reshape(-1, 2)[sel]
    w = np.array(m["wide_px"], dtype=np.float64).reshape(-1, 2)[sel]
    inl = np.array(m["inlier"], dtype=bool)[sel]
    fig = _figure(10.0, 3.2)
    axes = fig.subplots(1, 2)
    for ax, img, cam in ((axes[0], img_n, "narrow"), (axes[1], img_w, "wide")):
        if img is not None:
            ax.imshow(_thumb(img), extent=(-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
        image_axes(ax, sizes[cam]["width"], sizes[cam]["height"])
        ax.set_title(f"{cam} {stem}", fontsize=9)
    from matplotlib.patches import ConnectionPatch

    rng = np.random.default_rng(seed)  # which lines to draw: a fixed, explicit choice
    idx = np.nonzero(inl)[0]
    for k in rng.permutation(idx)[:60]:
        fig.add_artist(ConnectionPatch(n[k], w[k], "data", "data", axesA=axes[0], axesB=axes[1],
                                       color="lime", lw=0.5, alpha=0.7))
    shown_in = rng.permutation(idx)[:600]
    shown_out = rng.permutation(np.nonzero(~inl)[0])[:200]
    for ax, pts in ((axes[0], n), (axes[1], w)):
        ax.plot(pts[shown_out, 0], pts[shown_out, 1], "x", ms=3, color="red", alpha=0.8)
        ax.plot(pts[shown_in, 0], pts[shown_in, 1], ".", ms=2, color="lime")
    fig.suptitle(f"SIFT matches of scene pair {stem}: {int(inl.sum())} inliers (green; "
                 f"{shown_in.size} drawn, 60 linked), {int((~inl).sum())} rejected (red; "
                 f"{shown_out.size} drawn)", fontsize=9)
    return fig


def plot_transfer(h: dict[str, Any], size: dict[str, int]) -> Any:
    m = h["matches"]
    n = np.array(m["narrow_px"], dtype=np.float64).reshape(-1, 2)
    t = np.array(m["transfer_px"], dtype=np.float64).reshape(-1, 2)
    inl = np.array(m["inlier"], dtype=bool)
    mag = np.linalg.norm(t[inl], axis=1)
    fig = _figure(11.0, 3.6)
    ax, ax2 = fig.subplots(1, 2)
    sc = ax.scatter(n[inl, 0], n[inl, 1], c=mag, s=3, cmap="plasma",
                    vmax=float(np.percentile(mag, 99)) if mag.size else None)
    fig.colorbar(sc, ax=ax, label="|mapped - matched| (wide px)")
    ax.set_title(f"transfer residuals of the inliers (RMS {h['matching']['inlier_rms_px']:.3f} px)",
                 fontsize=9)
    # the mean residual per cell: a systematic pattern (a wrong H or lens model) stands out
    # of the match noise, which averages away as 1/sqrt(matches per cell)
    cols, rows = 8, 5
    ci = np.clip((n[inl, 0] + 0.5) / size["width"] * cols, 0, cols - 1e-9).astype(int)
    ri = np.clip((n[inl, 1] + 0.5) / size["height"] * rows, 0, rows - 1e-9).astype(int)
    cells = []
    for r in range(rows):
        for c in range(cols):
            sel = (ri == r) & (ci == c)
            if sel.sum() >= 5:
                cells.append(((c + 0.5) * size["width"] / cols, (r + 0.5) * size["height"] / rows,
                              *t[inl][sel].mean(axis=0), sel.sum()))
    if cells:
        a = np.array(cells)
        longest = max(float(np.hypot(a[:, 2], a[:, 3]).max()), 1e-9)
        gain = 0.4 * size["width"] / cols / longest
        ax2.quiver(a[:, 0], a[:, 1], a[:, 2] * gain, a[:, 3] * gain, angles="xy", scale_units="xy",
                   scale=1.0, color="tab:purple", width=0.004)
        ax2.set_title(f"mean residual per cell (longest arrow {longest:.3f} px)", fontsize=9)
    for a_ in (ax, ax2):
        image_axes(a_, size["width"], size["height"])
    return fig


def plot_h_difference(h: dict[str, Any], size: dict[str, int]) -> Any:
    fig = _figure(6.6, 3.8)
    ax = fig.add_subplot()
    _heat(ax, fig, h["maps"], "sift_vs_extrinsics_plane_px", size, "difference (wide px)",
          cmap="viridis")
    d = h["sift_vs_extrinsics_plane"]
    ax.set_title(f"SIFT H vs extrinsics-plane H (the rotation check): RMS {d['rms_px']:.3f}, "
                 f"max {d['max_px']:.3f} px", fontsize=9)
    return fig


def _warp_narrow_into_wide(cal: dict[str, Any], img_n: np.ndarray,
                           box: tuple[int, int, int, int]) -> np.ndarray:
    """The narrow image resampled at the wide pixels of ``box`` (x0, y0, x1, y1), inverse mapping."""
    narrow = CameraModel.from_dict(cal["cameras"]["narrow"])
    wide = CameraModel.from_dict(cal["cameras"]["wide"])
    H = np.array(cal["H_wide_from_narrow"], dtype=np.float64)
    x0, y0, x1, y1 = box
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    pix = np.stack([gx.ravel(), gy.ravel()], 1)
    src = narrow.distort_points(apply_homography(np.linalg.inv(H), wide.undistort_points(pix)))
    maps = src.reshape(y1 - y0, x1 - x0, 2).astype(np.float32)
    maps[~np.isfinite(maps)] = -1e4
    return cv2.remap(img_n, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def plot_r0(metrics: dict[str, Any], img_n: np.ndarray | None, img_w: np.ndarray | None) -> Any:
    cal = metrics["calibration"]
    size = cal["cameras"]["wide"]["image_size"]
    poly = np.array(cal["R0"]["polygon_px"], dtype=np.float64)
    fig = _figure(10.0, 3.5, top_in=0.55)
    axes = fig.subplots(1, 2)
    if img_w is not None:
        axes[0].imshow(_thumb(img_w), extent=(-0.5, img_w.shape[1] - 0.5, img_w.shape[0] - 0.5, -0.5))
    closed = np.vstack([poly, poly[:1]])
    axes[0].plot(closed[:, 0], closed[:, 1], "-", color="yellow", lw=1.2)
    axes[0].set_title(f"R0 on the wide image ({len(poly)} vertices)", fontsize=9)
    for ax in axes:
        image_axes(ax, size["width"], size["height"])
    if img_w is not None and img_n is not None:
        # full resolution over R0's box, as an anaglyph: red = the narrow image warped by the
        # calibration, green + blue = the wide image; aligned detail is grey, a misalignment
        # shows as red / cyan fringes
        x0, y0, x1, y1 = (int(v) for v in np.round(cal["R0"]["bbox_px"]))
        x0, y0 = max(x0 - 20, 0), max(y0 - 20, 0)
        x1, y1 = min(x1 + 20, img_w.shape[1]), min(y1 + 20, img_w.shape[0])
        warped = _warp_narrow_into_wide(cal, img_n, (x0, y0, x1, y1)).mean(axis=2)
        crop = img_w[y0:y1, x0:x1].mean(axis=2)
        inside = warped > 0
        if inside.any():  # match the exposures, so that brightness does not read as colour
            warped = warped * (crop[inside].mean() / max(warped[inside].mean(), 1e-9))
        red = np.where(inside, warped, crop)
        anaglyph = np.clip(np.stack([red, crop, crop], axis=2), 0, 255).astype(np.uint8)
        axes[1].imshow(anaglyph, extent=(x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5))
        axes[1].plot(closed[:, 0], closed[:, 1], "-", color="yellow", lw=0.8)
        axes[1].set_xlim(x0 - 0.5, x1 - 0.5)
        axes[1].set_ylim(y1 - 0.5, y0 - 0.5)
        axes[1].set_title("inside R0: red = narrow warped by the calibration, cyan = wide\n"
                          "(aligned: grey; misaligned: colour fringes)", fontsize=8)
    else:
        axes[1].set_axis_off()
        axes[1].text(0.5, 0.5, "scene images not found", ha="center", transform=axes[1].transAxes)
    return fig



def plot_depth_budget(h: dict[str, Any]) -> Any:
    """Both candidates' mapping error against depth (the written one first), exact over the
    narrow frame and as ``f_w b |1/Z - 1/d|``."""
    budget = h["depth_budget"]
    fig = _figure(7.0, 3.8)
    ax = fig.add_subplot()
    labels = {"plane_at_best_depth": "plane at the best depth", "sift": "SIFT homography"}
    # boards only: the written candidate alone (no SIFT homography to compare)
    order = [budget["source"], *(k for k in labels if k != budget["source"] and k in budget)]
    for key, colour in zip(order, ("tab:green", "tab:blue"), strict=False):
        b = budget[key]
        d = f"{b['plane_depth_m']:.1f} m" if b["plane_depth_m"] is not None else "infinity"
        label = f"{labels[key]} (plane {d}){', written' if key == budget['source'] else ''}"
        rows = b["rows"]
        z = [r["depth_m"] for r in rows]
        ax.plot(z, [r["max_px"] for r in rows], "-o", ms=3, color=colour, label=f"{label}: max")
        ax.plot(z, [r["rms_px"] for r in rows], "--", color=colour, label=f"{label}: RMS")
        ax.plot(z, [r["approx_px"] for r in rows], ":", color=colour,
                label=f"{labels[key]}: f_w b |1/Z - 1/d|")
    from matplotlib.ticker import ScalarFormatter

    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(ScalarFormatter())
    ax.tick_params(axis="x", which="minor", labelsize=7)
    ax.set_xlabel("depth Z of the object (m, narrow camera axis)")
    ax.set_ylabel("mapping error from parallax (px)")
    ax.set_title(f"error budget against depth over the whole narrow frame (baseline "
                 f"{1000 * budget[budget['source']]['baseline_m']:.1f} mm)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    return fig


def _arrows(ax: Any, xs: np.ndarray, ys: np.ndarray, u: np.ndarray, v: np.ndarray, length: float,
            unit: str) -> str:
    """Arrows of (u, v) at cell centres, the 95th-percentile one ``length`` axis units long
    (one outlying cell would shrink the rest to dots); their key."""
    mag = np.hypot(u, v)
    top = float(np.nanpercentile(mag, 95)) if np.isfinite(mag).any() else 0.0
    if top <= 0:
        return "no arrows: all zero"
    gain = length / top
    gx, gy = np.meshgrid(xs, ys)
    ok = np.isfinite(mag)
    ax.quiver(gx[ok], gy[ok], u[ok] * gain, v[ok] * gain, angles="xy", scale_units="xy",
              scale=1.0, width=0.003, color="tab:cyan")
    return f"a cell's length = {top:.3g} {unit}"


def _field_figure(data: dict[str, Any], which: str, width: float) -> tuple[Any, Any, Any, Any]:
    """(the field's data, the check's, figure, axes) of a misfit figure."""
    fig = _figure(width, 4.4, top_in=0.6)
    return data["misfit_fields"][which], data["camera"]["misfit"], fig, fig.add_subplot()


def plot_misfit_image(cam: str, data: dict[str, Any]) -> Any:
    """The residuals binned over the image: each cell's significance (colour, referred to the
    cell alone) and its mean residual (arrows); cells failing the check circled."""
    size = data["model"]["image_size"]
    f, mf, fig, ax = _field_figure(data, "image", 7.0)
    xs, ys = np.array(f["x_px"]), np.array(f["y_px"])
    sigma = nan_array(f["sigma"])
    heat_map(fig, ax, xs, ys, np.minimum(sigma, 10.0), "cell significance (sigma, cut at 10)",
             contours=False, cmap="magma", vmin=0.0)
    mean = nan_array(f["mean_px"])
    key = _arrows(ax, xs, ys, mean[..., 0], mean[..., 1], 0.9 * float(f["cell_px"][0]), "px")
    _circle_failing(ax, xs, ys, nan_array(f["sigma_check"]), np.hypot(mean[..., 0], mean[..., 1]), mf)
    image_axes(ax, size["width"], size["height"])
    ax.set_title(f"{cam}: mean residual per {f['cell_px'][0]:.0f} px cell ({key});\n"
                 f"check {mf['status'].upper()}: {mf['diagnosis']}", fontsize=9)
    return fig


def _circle_failing(ax: Any, xs: np.ndarray, ys: np.ndarray, sigma_check: np.ndarray, px: np.ndarray,
                    mf: dict[str, Any]) -> None:
    """Rings on the cells past both limits of the check."""
    lim = mf["limits"]
    with np.errstate(invalid="ignore"):
        bad = (sigma_check > lim["sigma"]) & (px > lim["px"])
    gx, gy = np.meshgrid(xs, ys)
    if bad.any():
        ax.plot(gx[bad], gy[bad], "o", mfc="none", mec="lime", ms=9, mew=1.2,
                label=f"past {lim['sigma']:g} sigma and {lim['px']:g} px ({int(bad.sum())})")
        ax.legend(fontsize=7, loc="lower right")


def plot_misfit_board(cam: str, data: dict[str, Any]) -> Any:
    """The residuals expressed on the board: each cell's displacement out of the board's
    plane (colour, mm) and in it (arrows), as seen by this camera; failing cells ringed."""
    f, mf, fig, ax = _field_figure(data, "board", 6.6)
    xs, ys = np.array(f["x_m"]), np.array(f["y_m"])
    delta = nan_array(f["delta_mm"])
    z = delta[..., 2]
    lim = float(np.nanmax(np.abs(z))) if np.isfinite(z).any() else 1.0
    im = ax.imshow(np.ma.masked_invalid(z), extent=(xs[0] - f["cell_m"] / 2, xs[-1] + f["cell_m"] / 2,
                                                    ys[-1] + f["cell_m"] / 2, ys[0] - f["cell_m"] / 2),
                   cmap="coolwarm", vmin=-lim, vmax=lim, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="displacement along the normal (mm)", shrink=0.9)
    key = _arrows(ax, xs, ys, delta[..., 0], delta[..., 1], 0.9 * f["cell_m"], "mm")
    _circle_failing(ax, xs, ys, nan_array(f["sigma_check"]), nan_array(f["px"]), mf)
    ax.set_aspect("equal")
    ax.set_xlabel("board x (m)")
    ax.set_ylabel("board y (m)")
    ax.set_title(f"{cam}: the board displacement that explains the residuals\n(arrows: in its "
                 f"plane, {key}; per {f['cell_m'] * 100:.0f} cm cell)", fontsize=9)
    return fig


def plot_board_shape(sag: dict[str, Any], target: dict[str, Any]) -> Any:
    """The board's fitted shape (mrcal's two parabolas, :mod:`..geometry.board`): its bend
    (mm) over the board and the bend's 1-sigma (the two coefficients' 1-sigma combined as if
    independent: metrics.json keeps no correlation)."""
    w = target["squares_x"] * target["square_size_m"]
    h = target["squares_y"] * target["square_size_m"]
    x, y = np.linspace(0, w, 57), np.linspace(0, h, 41)
    gx, gy = np.meshgrid(x, y)
    bx, by = 1 - (2 * gx / w - 1) ** 2, 1 - (2 * gy / h - 1) ** 2
    sx, sy = sag["sag_mm"]
    std = np.nan_to_num(np.array(sag["std_mm"], dtype=np.float64))
    z = sx * bx + sy * by
    fig = _figure(10.0, 3.6, top_in=0.6)
    for k, (field, label) in enumerate(((z, "bend (mm)"), (np.hypot(std[0] * bx, std[1] * by),
                                                           "1-sigma (mm)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        im = ax.imshow(field, extent=(0, w, h, 0), cmap="coolwarm" if k == 0 else "viridis",
                       interpolation="bilinear")
        if np.ptp(field) > 0:
            cs = ax.contour(x, y, field, levels=5, colors="k", linewidths=0.5)
            ax.clabel(cs, fontsize=6, fmt="%.2f")
        fig.colorbar(im, ax=ax, label=label, shrink=0.9)
        ax.set_aspect("equal")
        ax.set_xlabel("board x (m)")
        ax.set_ylabel("board y (m)")
    state = (f"bends {sag['centre_mm']:.2f} +- {sag['centre_std_mm']:.2f} mm at its centre"
             if sag["kept"] else "modelled as a plane")
    fig.suptitle(f"board shape: {state} (parabolas {sx:+.2f}, {sy:+.2f} mm)", fontsize=9)
    return fig
