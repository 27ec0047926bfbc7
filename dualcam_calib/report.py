"""The calibration report: every number as data (``metrics.json``), rendered to ``report.html``.

:func:`build_metrics` turns a :class:`~.pipeline.RigCalibrationRun` into plain JSON-ready data,
including the verdict (:func:`evaluate`: each check, its number, its threshold, its status).
:func:`render_report` draws the plots from that data alone (plus the capture's scene images
when they are still where the metrics say), so ``dualcam-calib report OUT`` re-renders a report
from ``OUT/metrics.json`` at any time. matplotlib is used without pyplot and only inside the
plotting functions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .calibfile import plain_data
from .camera import CameraModel
from .errors import SchemaError
from .htmlpage import Check, grade, worst
from .plotting import heat_map, image_axes, nan_array
from .targets import target_to_dict

METRICS_SCHEMA = "dualcam-calib-metrics/1"
MAP_STEP_PX = 40.0  # grid of the uncertainty, distortion and homography-difference maps


@dataclass(frozen=True)
class ReportThresholds:
    """Pass / warn limits of the verdict table: ``(pass_max, warn_max)``, above warn it fails.

    Defaults are those of a careful manual calibration of automotive cameras: reprojection
    RMS under half a pixel, sub-0.1 px projection uncertainty where the target was seen
    (mrcal's guidance), few outliers, and a narrow-to-wide mapping good to a pixel over the
    working depth range, which keeps a 20 px traffic-light box's IoU above ~0.9.
    """

    reprojection_rms_px: tuple[float, float] = (0.5, 1.0)
    heldout_over_train: tuple[float, float] = (1.3, 1.6)  # overfitting shows as a large ratio
    projection_uncertainty_rms_px: tuple[float, float] = (0.1, 0.25)
    outlier_share: tuple[float, float] = (0.03, 0.10)
    homography_min_inliers: tuple[int, int] = (200, 50)  # at least (pass, warn)
    homography_inlier_rms_px: tuple[float, float] = (1.0, 2.0)
    mapping_uncertainty_max_px: tuple[float, float] = (0.5, 1.0)
    sift_vs_extrinsics_plane_max_px: tuple[float, float] = (1.0, 3.0)
    parallax_worst_px: tuple[float, float] = (1.0, 3.0)
    # plausible ranges (min, max): outside, the units are wrong (a target spec in mm given as
    # metres makes the baseline 1000x), not the calibration
    baseline_m: tuple[float, float] = (0.002, 2.0)
    board_size_m: tuple[float, float] = (0.02, 5.0)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReportThresholds:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise SchemaError(f"unknown thresholds {sorted(unknown)}")
        return cls(**{k: tuple(v) for k, v in data.items()})


# ------------------------------------------------------------------ data
def _axis(n: int, step_px: float) -> np.ndarray:
    """Cell centres every ``step_px`` over ``0 .. n - 1``, centred in the image."""
    a = np.arange(0.0, n, step_px)
    return a + (n - 1 - a[-1]) / 2


def _grid(camera: CameraModel, step_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axes and (N, 2) points of a regular grid over the image (rows then columns)."""
    xs, ys = _axis(camera.width, step_px), _axis(camera.height, step_px)
    gx, gy = np.meshgrid(xs, ys)
    return xs, ys, np.stack([gx.ravel(), gy.ravel()], axis=1)


def distortion_displacement(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """How far distortion moves each pixel: |distorted - ideal pinhole pixel|, NaN past 90 deg."""
    ideal = camera.undistort_points(pixels)
    return np.linalg.norm(ideal - pixels, axis=1)


def _camera_metrics(result: Any, step_px: float) -> dict[str, Any]:
    from .intrinsics import projection_uncertainty

    cam = result.camera
    xs, ys, pix = _grid(cam, step_px)
    shape = (ys.size, xs.size)
    sigma = projection_uncertainty(cam, result.covariance, pix).reshape(shape)
    disp = distortion_displacement(cam, pix).reshape(shape)
    data = result.report()
    data["model"] = cam.to_dict()
    data["maps"] = {"step_px": step_px, "x_px": xs, "y_px": ys,
                    "projection_uncertainty_px": np.round(sigma, 5),
                    "distortion_px": np.round(disp, 3)}
    return data


def _homography_metrics(run: Any, capture: Any, step_px: float) -> dict[str, Any]:
    from .homography import plane_homography
    from .mapping import map_narrow_to_wide

    stage = run.homography
    narrow, wide = run.intrinsics["narrow"].camera, run.intrinsics["wide"].camera
    data = dict(stage.summary)
    data["matches"] = stage.result.matches_data()
    data["scene_pairs"] = [{"stem": p.stem, "narrow": str(Path(p.narrow).resolve()),
                            "wide": str(Path(p.wide).resolve())} for p in capture.scene]
    ext, plane = stage.extrinsics, stage.summary.get("plane")
    if ext is not None and plane is not None and plane.get("normal") is not None:
        xs, ys, pix = _grid(narrow, step_px)
        H_plane = plane_homography(narrow, wide, ext.R_wide_from_narrow, ext.t_wide_from_narrow_m,
                                   np.array(plane["normal"]), plane["distance_m"])
        diff = (map_narrow_to_wide(narrow, wide, H_plane, pix)
                - map_narrow_to_wide(narrow, wide, stage.result.H_wide_from_narrow, pix))
        data["maps"] = {"step_px": step_px, "x_px": xs, "y_px": ys,
                        "sift_vs_extrinsics_plane_px": np.round(
                            np.linalg.norm(diff, axis=1).reshape(ys.size, xs.size), 5)}
    return data


def build_metrics(run: Any, capture: Any, thresholds: ReportThresholds | None = None,
                  files: dict[str, str] | None = None, step_px: float = MAP_STEP_PX) -> dict[str, Any]:
    """All numbers of a calibration run as JSON-ready data, with the verdict.

    ``run`` is a :class:`~.pipeline.RigCalibrationRun`, ``capture`` the :class:`~.capture.Capture`
    it came from; ``files`` names the outputs written beside the report (listed in it).
    """
    th = thresholds or ReportThresholds()
    cal = run.calibration
    metrics: dict[str, Any] = {
        "schema": METRICS_SCHEMA,
        "rig": cal.rig, "created_utc": cal.created_utc, "generator": cal.generator,
        "capture": str(Path(capture.root).resolve()),
        "calibration": cal.to_data(),
        "cameras": {cam: _camera_metrics(res, step_px) for cam, res in run.intrinsics.items()},
        "joint_refinement": run.intrinsics["narrow"].joint,
        "homography": _homography_metrics(run, capture, step_px),
        "target": target_to_dict(capture.rig.target),
        "thresholds": asdict(th),
        "files": dict(files or {}),
    }
    metrics = plain_data(metrics, non_finite="null")
    metrics["checks"] = [c.to_dict() for c in evaluate(metrics, th)]
    return metrics


def _rule(limits: tuple[float, float], unit: str, at_least: bool = False) -> str:
    op = ">=" if at_least else "<="
    return f"{op} {limits[0]:g} {unit} (warn {op} {limits[1]:g})".replace("  ", " ")


def _plausible(name: str, value: float, limits: tuple[float, float], unit: str, scale: float,
               note: str) -> Check:
    lo, hi = limits
    ok = lo <= value <= hi
    return Check(name, value * scale, unit, f"{lo * scale:g}-{hi * scale:g} {unit}",
                 "pass" if ok else "fail", "" if ok else note)


def evaluate(metrics: dict[str, Any], th: ReportThresholds) -> list[Check]:
    """The verdict table: each check, its number, its threshold and pass / warn / fail."""
    checks: list[Check] = []
    target = metrics.get("target")
    if target:
        side = max(target["squares_x"], target["squares_y"]) * target["square_size_m"]
        checks.append(_plausible("target: board size", side, th.board_size_m, "m", 1.0,
                                 "implausible for a printed target: is square_size_m in metres?"))
    for cam in ("narrow", "wide"):
        s = metrics["cameras"][cam]["camera"]
        rms, held = s["rms_px"], s.get("heldout_rms_px")
        checks.append(Check(f"{cam}: reprojection RMS", rms, "px",
                            _rule(th.reprojection_rms_px, "px"), grade(rms, *th.reprojection_rms_px),
                            f"{s['corners_used']} corners in {s['views_used']} views, {s['model']}"))
        # both from the camera's own solve (the reported RMS may be after the joint refinement)
        train = metrics["cameras"][cam]["model_selection"].get(s["model"], {}).get("train_rms_px")
        ratio = held / train if held is not None and train else None
        checks.append(Check(f"{cam}: held-out / training RMS", ratio, "",
                            _rule(th.heldout_over_train, ""), grade(ratio, *th.heldout_over_train),
                            "5-fold cross-validation of the chosen model; large means overfitting"))
        unc = s["projection_uncertainty_rms_px"]
        checks.append(Check(f"{cam}: projection uncertainty RMS", unc, "px",
                            _rule(th.projection_uncertainty_rms_px, "px"),
                            grade(unc, *th.projection_uncertainty_rms_px),
                            "1-sigma, where the target was seen, rotation compensated"))
        share = s["outlier_share"]
        checks.append(Check(f"{cam}: outlier corners", share, "",
                            _rule(th.outlier_share, ""), grade(share, *th.outlier_share),
                            "share of corners rejected by the robust solve"))
        checks.append(Check(f"{cam}: image corners covered", bool(s["corners_covered"]), "",
                            "target seen in every corner cell", "pass" if s["corners_covered"] else "warn",
                            "" if s["corners_covered"] else "add views with the board in the corners"))
        mono = metrics["cameras"][cam]["monotonic"]
        checks.append(Check(f"{cam}: distortion monotonic", bool(mono["ok"]), "",
                            "no fold inside the image", "pass" if mono["ok"] else "fail",
                            f"smallest outward step {mono['min_step_px']:.3g} px"))
    h = metrics["homography"]
    m = h["matching"]
    lo_pass, lo_warn = th.homography_min_inliers
    n = m["inliers"]
    checks.append(Check("homography: SIFT inliers", n, "", _rule((lo_pass, lo_warn), "", True),
                        "pass" if n >= lo_pass else "warn" if n >= lo_warn else "fail",
                        f"of {m['matches']} matches over {len(m['pairs'])} scene pairs"))
    checks.append(Check("homography: inlier transfer RMS", m["inlier_rms_px"], "px",
                        _rule(th.homography_inlier_rms_px, "px"),
                        grade(m["inlier_rms_px"], *th.homography_inlier_rms_px),
                        f"match noise sigma {m['noise_sigma_px']:.3g} px"))
    mu = h["mapping_uncertainty"]["max_px"]
    checks.append(Check("homography: mapping uncertainty (max)", mu, "px",
                        _rule(th.mapping_uncertainty_max_px, "px"),
                        grade(mu, *th.mapping_uncertainty_max_px), "1-sigma, over the narrow image"))
    if "sift_vs_extrinsics_plane" in h:
        d = h["sift_vs_extrinsics_plane"]["max_px"]
        checks.append(Check("SIFT H vs extrinsics-plane H (max)", d, "px",
                            _rule(th.sift_vs_extrinsics_plane_max_px, "px"),
                            grade(d, *th.sift_vs_extrinsics_plane_max_px),
                            "boards (extrinsics) and scene (SIFT) agree on the plane"))
        budget = h["depth_budget"]
        zmin, zmax = budget["depth_range_m"]
        worst_best = max(r["max_px"] for r in budget["best"]["rows"])
        checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the best plane", worst_best, "px",
                            _rule(th.parallax_worst_px, "px"), grade(worst_best, *th.parallax_worst_px),
                            f"best plane at {budget['best_plane_depth_m']:.1f} m"))
        if budget.get("fitted"):
            worst_fit = max(r["max_px"] for r in budget["fitted"]["rows"])
            checks.append(Check(f"parallax {zmin:g}-{zmax:g} m with the fitted plane", worst_fit, "px",
                                "reported", "info",
                                f"scene plane at {h['plane']['distance_m']:.1f} m; calib.yaml uses "
                                "the SIFT homography of that plane"))
        e = h["wide_from_narrow"]
        base = _plausible("extrinsics: baseline", e["baseline_m"], th.baseline_m, "mm", 1000.0,
                          "implausible for a two-camera rig: check the target's size units")
        spread = (f"+- {e['std_translation_mm']:.2f} mm, rotation +- {e['std_rotation_deg']:.3f} "
                  f"deg, {e['shared_instants']} shared views")
        checks.append(replace(base, note="; ".join(n for n in (base.note, spread) if n)))
    return checks


def overall_status(metrics: dict[str, Any]) -> str:
    return worst(c["status"] for c in metrics["checks"])


def check_metrics(data: Any, source: str | Path) -> dict[str, Any]:
    """``metrics.json`` content validated enough to render (SchemaError naming the file)."""
    if not isinstance(data, dict) or data.get("schema") != METRICS_SCHEMA:
        found = data.get("schema") if isinstance(data, dict) else type(data).__name__
        raise SchemaError(f"not a {METRICS_SCHEMA} file (schema: {found!r})", source)
    missing = [k for k in ("rig", "cameras", "homography", "checks", "calibration") if k not in data]
    if missing:
        raise SchemaError(f"missing keys {missing}", source)
    return data


# ------------------------------------------------------------------ plots
def _figure(w: float = 7.0, h: float = 4.2) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), layout="constrained")


def plot_view_rms(cam: str, data: dict[str, Any]) -> Any:
    fig = _figure(7.0, 3.2)
    ax = fig.add_subplot()
    views = data["views"]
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
def _read_colour(path: str) -> np.ndarray | None:
    import cv2

    if not Path(path).is_file():
        return None
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    return None if img is None else img[:, :, ::-1]


def _pair_images(h: dict[str, Any]) -> tuple[str, np.ndarray | None, np.ndarray | None]:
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
            ax.imshow(img, extent=(-0.5, img.shape[1] - 0.5, img.shape[0] - 0.5, -0.5))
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
    ax.set_title(f"SIFT H vs extrinsics-plane H over the narrow image: RMS {d['rms_px']:.3f}, "
                 f"max {d['max_px']:.3f} px", fontsize=9)
    return fig


def _warp_narrow_into_wide(cal: dict[str, Any], img_n: np.ndarray,
                           box: tuple[int, int, int, int]) -> np.ndarray:
    """The narrow image resampled at the wide pixels of ``box`` (x0, y0, x1, y1), inverse mapping."""
    import cv2

    from .mapping import apply_homography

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
    fig = _figure(10.0, 3.3)
    axes = fig.subplots(1, 2)
    if img_w is not None:
        axes[0].imshow(img_w, extent=(-0.5, img_w.shape[1] - 0.5, img_w.shape[0] - 0.5, -0.5))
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
        axes[1].set_title("inside R0: red = narrow warped by the calibration, cyan = wide "
                          "(aligned: grey; misaligned: colour fringes)", fontsize=8)
    else:
        axes[1].set_axis_off()
        axes[1].text(0.5, 0.5, "scene images not found", ha="center", transform=axes[1].transAxes)
    return fig



def plot_depth_budget(h: dict[str, Any]) -> Any:
    budget = h["depth_budget"]
    fig = _figure(7.0, 3.8)
    ax = fig.add_subplot()
    series = [("best", f"best plane {budget['best_plane_depth_m']:.1f} m", "tab:green")]
    if budget.get("fitted"):
        series.insert(0, ("fitted", f"fitted plane {budget['fitted']['plane_depth_m']:.1f} m",
                          "tab:blue"))
    for key, label, colour in series:
        rows = budget[key]["rows"]
        z = [r["depth_m"] for r in rows]
        ax.plot(z, [r["max_px"] for r in rows], "-o", ms=3, color=colour, label=f"{label}: max")
        ax.plot(z, [r["rms_px"] for r in rows], "--", color=colour, label=f"{label}: RMS")
        ax.plot(z, [r["approx_px"] for r in rows], ":", color=colour,
                label=f"{label}: f_w b |1/Z - 1/d|")
    from matplotlib.ticker import ScalarFormatter

    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(ScalarFormatter())
    ax.tick_params(axis="x", which="minor", labelsize=7)
    ax.set_xlabel("depth Z of the object (m, narrow camera axis)")
    ax.set_ylabel("mapping error from parallax (px)")
    ax.set_title(f"error budget against depth (baseline {1000 * budget['best']['baseline_m']:.1f} mm)",
                 fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    return fig


# ------------------------------------------------------------------ HTML
def _camera_rows(s: dict[str, Any]) -> list[list[Any]]:
    return [["model", s["model"]], ["RMS reprojection (px)", s["rms_px"]],
            ["held-out RMS (px)", s["heldout_rms_px"]], ["noise sigma (px)", s["sigma_px"]],
            ["views used / total", f"{s['views_used']} / {s['views_total']}"],
            ["corners used", s["corners_used"]], ["outlier share", s["outlier_share"]],
            ["projection uncertainty RMS (px)", s["projection_uncertainty_rms_px"]],
            ["warnings", "; ".join(s["warnings"]) or "none"]]


def render_report(metrics: dict[str, Any], progress: Callable[[str], None] | None = None) -> str:
    """The HTML report of ``metrics`` (one self-contained file)."""
    from . import htmlpage as hp

    say = progress or (lambda _m: None)
    figs: list[str] = []

    def fig(f: Any, alt: str, caption: str = "") -> str:
        say(alt)
        png = hp.figure_png(f)
        figs.append(alt)
        return hp.image(png, alt, caption)

    cal = metrics["calibration"]
    h = metrics["homography"]
    sizes = {c: cal["cameras"][c]["image_size"] for c in ("narrow", "wide")}
    body = [hp.section("Verdict", hp.verdict_table([Check.from_dict(c) for c in metrics["checks"]]))]
    for cam in ("narrow", "wide"):
        data = metrics["cameras"][cam]
        sel = data["model_selection"]
        models = [[m, e.get("train_rms_px"), e.get("heldout_rms_px"), e.get("n_params"),
                   e.get("error") or e.get("skipped") or ""] for m, e in sel.items()]
        skipped = [[v["name"], v["reason"]] for v in data.get("skipped", [])]
        body.append(hp.section(
            f"{cam} camera",
            hp.table(["quantity", "value"], _camera_rows(data["camera"])),
            hp.table(["model", "train RMS (px)", "held-out RMS (px)", "parameters", "note"], models),
            (hp.paragraph(f"{len(skipped)} board image(s) skipped:")
             + hp.table(["image", "reason"], skipped)) if skipped else "",
            fig(plot_view_rms(cam, data), f"{cam} per-view RMS"),
            fig(plot_residual_vectors(cam, data), f"{cam} residual vectors"),
            fig(plot_residual_radius(cam, data), f"{cam} residual against radius"),
            fig(plot_coverage(cam, data), f"{cam} coverage"),
            fig(plot_uncertainty(cam, data), f"{cam} projection uncertainty"),
            fig(plot_distortion(cam, data), f"{cam} distortion"),
        ))
    stem, img_n, img_w = _pair_images(h)
    missing = ("" if img_n is not None and img_w is not None else
               hp.paragraph(f"The scene images of the capture ({metrics['capture']}) were not found: "
                            "plots are drawn without them."))
    m = h["matching"]
    rows = [["estimator", m["estimator"]], ["threshold (px)", m["threshold_px"]],
            ["matches / inliers", f"{m['matches']} / {m['inliers']}"],
            ["inlier transfer RMS (px)", m["inlier_rms_px"]],
            ["mapping uncertainty RMS / max (px)",
             f"{h['mapping_uncertainty']['rms_px']:.4f} / {h['mapping_uncertainty']['max_px']:.4f}"]]
    rows += [[f"pair {k}", f"{v['inliers']} of {v['matches']}"] for k, v in m["pairs"].items()]
    rows += [[f"pair {v['name']}", f"skipped: {v['reason']}"] for v in h.get("skipped_pairs", [])]
    parts = [missing, hp.table(["quantity", "value"], rows)]
    if stem:
        parts.append(fig(plot_matches(h, stem, img_n, img_w, sizes), "SIFT inliers on a scene pair"))
    parts.append(fig(plot_transfer(h, sizes["narrow"]), "transfer residuals"))
    if "maps" in h:
        parts.append(fig(plot_h_difference(h, sizes["narrow"]), "SIFT vs extrinsics-plane homography"))
    body.append(hp.section("Homography H_wide_from_narrow", *parts))
    body.append(hp.section(
        "Region R0", hp.paragraph("R0 bbox (px): " + ", ".join(f"{v:.1f}" for v in cal["R0"]["bbox_px"])),
        fig(plot_r0(metrics, img_n, img_w), "R0 on the wide image")))
    if "depth_budget" in h:
        b = h["depth_budget"]
        rows = [[r["depth_m"], r["rms_px"], r["max_px"], r["approx_px"]] for r in b["best"]["rows"]]
        body.append(hp.section(
            "Parallax: mapping error against depth",
            hp.paragraph(f"A planar homography is exact only on its plane. With the baseline b = "
                         f"{1000 * b['best']['baseline_m']:.1f} mm, a point at depth Z mapped with the "
                         f"homography of a plane at depth d is off by about f_wide * b * |1/Z - 1/d| px. "
                         f"The best plane for {b['depth_range_m'][0]:g}-{b['depth_range_m'][1]:g} m is "
                         f"at {b['best_plane_depth_m']:.1f} m (1/d = mean of 1/Z_min, 1/Z_max)."),
            hp.table(["depth (m)", "RMS (px)", "max (px)", "approx (px)"], rows),
            fig(plot_depth_budget(h), "depth budget")))
    if metrics.get("files"):
        body.append(hp.section("Files", hp.table(["file", "content"], sorted(metrics["files"].items()))))
    title = f"dualcam-calib report: {metrics['rig']}"
    sub = (f"created {metrics['created_utc']} by {metrics['generator']}; capture {metrics['capture']}; "
           f"{len(figs)} plots")
    return hp.page(title, "".join(body), sub)
