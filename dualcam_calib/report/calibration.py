"""``report.html``: the calibration report, drawn from ``metrics.json``'s data alone.

The data (and the verdict) come from :mod:`dualcam_calib.pipeline.metrics`; :func:`render_report`
draws the plots (:mod:`.calibration_plots`) from them (plus the capture's scene images when they
are still where the metrics say), so ``dualcam-calib report OUT`` re-renders a report from
``OUT/metrics.json`` at any time. matplotlib is used without pyplot and only inside the
plotting functions.
"""

from __future__ import annotations

import hashlib
import pickle
import re
import threading
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..io.cache import write_cache
from ..verdict import Check
from ..workers import SubprocessWorker, worker_count
from . import calibration_plots as plots
from . import html as hp


# ------------------------------------------------------------------ HTML
def _camera_rows(s: dict[str, Any]) -> list[list[Any]]:
    return [["model", s["model"]], ["RMS reprojection (px)", s["rms_px"]],
            ["held-out RMS (px)", s["heldout_rms_px"]], ["noise sigma (px)", s["sigma_px"]],
            ["views used / total", f"{s['views_used']} / {s['views_total']}"],
            ["corners used", s["corners_used"]], ["outlier share", s["outlier_share"]],
            ["projection uncertainty RMS (px), headline", _headline_text(s)],
            *_systematic_rows(s),
            ["  propagated from the covariance (px)", s.get("propagated_uncertainty_rms_px")],
            ["  two halves of the views: difference / predicted, cross-validated (px)",
             _cv_text(s.get("cross_validation") or {})],
            ["corner sigma from the detector, median (px)", s.get("corner_sigma_median_px")],
            ["normalised residual scale (1: sigmas right)", s.get("noise_scale")],
            ["joint refinement", _joint_text(s.get("joint_refinement"))],
            ["warnings", "; ".join(s["warnings"]) or "none"]]


def _systematic_rows(s: dict[str, Any]) -> list[list[Any]]:
    """The headline's statistical and systematic parts, when the misfit check added one."""
    parts = s.get("projection_uncertainty_parts_px")
    if not parts or not parts["systematic"]:
        return []
    return [["  statistical part (px)", parts["statistical"]],
            ["  systematic part: what the model cannot absorb (px)", parts["systematic"]]]


def _cv_text(cv: dict[str, Any]) -> str:
    if "ratio" not in cv:
        return f"not run: {cv.get('skipped', 'no result')}"
    return (f"{cv['diff_rms_px']:.4f} / {cv['predicted_diff_rms_px']:.4f} px = {cv['ratio']:.2f} "
            f"({cv['splits']} splits of {cv['views'][0]} + {cv['views'][1]} views), "
            f"{cv['uncertainty_rms_px']:.4f} px")


def _headline_text(s: dict[str, Any]) -> str:
    """The headline uncertainty and why it is the one shown (the larger estimate wins)."""
    src = s.get("projection_uncertainty_source", "propagated")
    why = ("the two halves differ more than their covariances predict: the propagated one scaled "
           "by that ratio" if src == "cross-validation"
           else "the two halves differ no more than their covariances predict")
    return f"{s['projection_uncertainty_rms_px']:.4f} ({src}: {why})"


def _joint_text(j: dict[str, Any] | None) -> str:
    if not j:
        return "not used (see the reason at the top)"
    return (f"with the {j['with']} camera over {j['shared_instants']} shared instants: projection "
            f"moved {j.get('moved_rms_px', float('nan')):.4f} px RMS (allowed "
            f"{j.get('allowed_rms_px', float('nan')):.4f})")


#: a figure placeholder's maker: (builder, its arguments, alt text) -> the placeholder
Figure = Callable[..., str]


def render_report(metrics: dict[str, Any], progress: Callable[[str], None] | None = None,
                  cache_dir: Path | None = None) -> str:
    """The HTML report of ``metrics`` (one self-contained file).

    ``cache_dir``: the run's cache; each figure's PNG is kept there under the hash of its
    builder and data, so a rerun whose data did not change redraws nothing.
    """
    say = progress or (lambda _m: None)
    jobs: list[tuple[str, tuple[Any, ...], str, str]] = []

    def fig(builder: Callable[..., Any], args: tuple[Any, ...], alt: str, caption: str = "") -> str:
        """A placeholder for the figure ``builder(*args)``; all are rendered at the end, on
        both cores (:func:`render_figures`)."""
        jobs.append((builder.__name__, args, alt, caption))
        return f"\x00figure {len(jobs) - 1}\x00"

    cal = metrics["calibration"]
    h = metrics["homography"]
    body = [hp.section("Verdict", hp.verdict_table([Check.from_dict(c) for c in metrics["checks"]]),
                       hp.paragraph(f"Joint refinement: {metrics.get('joint_reason', 'not recorded')}."))]
    body += [_camera_section(fig, cam, metrics["cameras"][cam]) for cam in ("narrow", "wide")]
    if metrics.get("board_sag_mm") is not None and metrics.get("target"):
        body.append(hp.section("Board shape", fig(plots.plot_board_shape,
                                                  (metrics["board_sag_mm"], metrics["target"]),
                                                  "the board's fitted shape")))
    stem, img_n, img_w = plots.pair_images(h)
    body.append(_homography_section(fig, metrics, stem, img_n, img_w))
    body.append(hp.section(
        "Region R0", hp.paragraph("R0 bbox (px): " + ", ".join(f"{v:.1f}" for v in cal["R0"]["bbox_px"])),
        fig(plots.plot_r0, (metrics, img_n, img_w), "R0 on the wide image")))
    if "depth_budget" in h:
        body.append(_parallax_section(fig, h))
    if metrics.get("files"):
        body.append(hp.section("Files", hp.table(["file", "content"], sorted(metrics["files"].items()))))
    title = f"dualcam-calib report: {metrics['rig']}"
    sub = (f"created {metrics['created_utc']} by {metrics['generator']}; capture {metrics['capture']}; "
           f"{len(jobs)} plots")
    page = hp.page(title, "".join(body), sub)
    pngs = render_figures([(name, args) for name, args, _, _ in jobs], lambda k: say(jobs[k][2]),
                          cache_dir)
    images = [hp.image(png, alt, caption) for png, (_, _, alt, caption) in zip(pngs, jobs, strict=True)]
    return re.sub("\x00figure (\\d+)\x00", lambda m: images[int(m.group(1))], page)


def _camera_section(fig: Figure, cam: str, data: dict[str, Any]) -> str:
    sel = data["model_selection"]
    models = [[m, e.get("train_rms_px"), e.get("heldout_rms_px"), e.get("n_params"),
               e.get("error") or e.get("skipped") or ""] for m, e in sel.items()]
    skipped = [[v["name"], v["reason"]] for v in data.get("skipped", [])]
    return hp.section(
        f"{cam} camera",
        hp.table(["quantity", "value"], _camera_rows(data["camera"])),
        hp.table(["model", "train RMS (px)", "held-out RMS (px)", "parameters", "note"], models),
        (hp.paragraph(f"{len(skipped)} board image(s) skipped:")
         + hp.table(["image", "reason"], skipped)) if skipped else "",
        fig(plots.plot_view_rms, (cam, data), f"{cam} per-view RMS"),
        fig(plots.plot_residual_vectors, (cam, data), f"{cam} residual vectors"),
        fig(plots.plot_residual_radius, (cam, data), f"{cam} residual against radius"),
        fig(plots.plot_coverage, (cam, data), f"{cam} coverage"),
        fig(plots.plot_uncertainty, (cam, data), f"{cam} projection uncertainty"),
        fig(plots.plot_distortion, (cam, data), f"{cam} distortion"),
        *_misfit_figures(fig, cam, data),
    )


def _misfit_figures(fig: Figure, cam: str, data: dict[str, Any]) -> list[str]:
    """The misfit fields' figures (none in metrics from before them)."""
    fields = data.get("misfit_fields")
    if fields is None:
        return []
    out = [fig(plots.plot_misfit_image, (cam, data), f"{cam} residuals binned over the image")]
    if fields.get("board") is not None:
        out.append(fig(plots.plot_misfit_board, (cam, data), f"{cam} residuals on the board"))
    return out


def _written_text(w: dict[str, Any]) -> str:
    """Which homography calib.yaml carries, why, and the worst cases the choice compared."""
    text = f"calib.yaml carries the {w['source'].replace('_', ' ')} homography: {w['reason']}."
    if w["plane_depth_m"] is not None and w["worst_px_sift"] is None:  # boards only
        z0, z1 = w["depth_range_m"]
        text += (f" Worst mapping error over {z0:g}-{z1:g} m and the whole narrow frame: "
                 f"{w['worst_px_written']:.3f} px. The capture has no scene pairs, so no SIFT "
                 "homography checks the extrinsics' rotation.")
    elif w["plane_depth_m"] is not None:
        z0, z1 = w["depth_range_m"]
        text += (f" Worst mapping error over {z0:g}-{z1:g} m and the whole narrow frame: written "
                 f"{w['worst_px_written']:.3f} px, SIFT {w['worst_px_sift']:.3f} px, plane at the best "
                 f"depth {w['worst_px_plane_at_best_depth']:.3f} px. The extrinsics and the SIFT "
                 f"homography disagree by {w['rotation_check_px']:.3f} px beyond a plane. Box "
                 f"mapping at a known depth or from an object "
                 f"size (the runtime's depth_m / object_height_m) is exact at every depth.")
    return text


def _homography_section(fig: Figure, metrics: dict[str, Any], stem: str, img_n: np.ndarray | None,
                        img_w: np.ndarray | None) -> str:
    h = metrics["homography"]
    cal = metrics["calibration"]
    sizes = {c: cal["cameras"][c]["image_size"] for c in ("narrow", "wide")}
    m = h["matching"]
    if m is None:
        missing = hp.paragraph("Boards only: the capture has no scene pairs, so there are no SIFT "
                               "matches (and no figures of them).")
    else:
        missing = ("" if img_n is not None and img_w is not None else
                   hp.paragraph(f"The scene images of the capture ({metrics['capture']}) were not "
                                "found: plots are drawn without them."))
    rows = [] if m is None else [
        ["estimator", m["estimator"]], ["threshold (px)", m["threshold_px"]],
        ["matches / inliers", f"{m['matches']} / {m['inliers']}"],
        ["inlier transfer RMS (px)", m["inlier_rms_px"]]]
    rows.append([f"mapping uncertainty RMS / max (px), {h['mapping_uncertainty']['homography']} homography",
                 f"{h['mapping_uncertainty']['rms_px']:.4f} / {h['mapping_uncertainty']['max_px']:.4f}"])
    if m is not None:
        rows += [[f"pair {k}", f"{v['inliers']} of {v['matches']}"] for k, v in m["pairs"].items()]
    rows += [[f"pair {v['name']}", f"skipped: {v['reason']}"] for v in h.get("skipped_pairs", [])]
    parts = [hp.paragraph(_written_text(h["written"])), missing, hp.table(["quantity", "value"], rows)]
    if stem:
        parts.append(fig(plots.plot_matches, (h, stem, img_n, img_w, sizes), "SIFT inliers on a scene pair"))
    if m is not None:
        parts.append(fig(plots.plot_transfer, (h, sizes["narrow"]), "transfer residuals"))
    if h["mapping_uncertainty"].get("map"):
        parts.append(fig(plots.plot_mapping_uncertainty, (h, sizes["narrow"], metrics["cameras"]["narrow"]),
                         "mapping uncertainty over the narrow frame"))
    if "maps" in h:
        parts.append(fig(plots.plot_h_difference, (h, sizes["narrow"]),
                         "SIFT vs extrinsics-plane homography"))
    return hp.section("Homography H_wide_from_narrow", *parts)


def _parallax_section(fig: Figure, h: dict[str, Any]) -> str:
    """The written homography's error against depth, and why its plane is where it is."""
    b = h["depth_budget"]
    written = b[b["source"]]
    z0, z1 = b["depth_range_m"]
    d = written["plane_depth_m"]
    text = (f"A planar homography is exact only on its plane. With the baseline b = "
            f"{1000 * written['baseline_m']:.1f} mm, a point at depth Z mapped with the homography of "
            f"a plane at depth d is off by about f_wide * b * |1/Z - 1/d| px. calib.yaml carries the "
            f"{b['source'].replace('_', ' ')} homography (plane at "
            + (f"{d:.1f} m" if d is not None else "infinity")
            + f"): its worst error over {z0:g}-{z1:g} m and the whole narrow frame is "
            f"{written['worst_px']:.3f} px (the table: its error at each depth; the figure: both "
            "candidates).")
    if b["source"] == "plane_at_best_depth":
        text += (" That depth minimises the worst case over the range and the frame (a bounded "
                 "search over 1/d: near the harmonic midpoint of the range, which lens distortion "
                 "moves).")
    rows = [[r["depth_m"], r["rms_px"], r["max_px"], r["approx_px"]] for r in written["rows"]]
    return hp.section("Parallax: mapping error against depth", hp.paragraph(text),
                      hp.table(["depth (m)", "RMS (px)", "max (px)", "approx (px)"], rows),
                      fig(plots.plot_depth_budget, (h,), "depth budget"))


def _render_job(name: str, args: tuple[Any, ...]) -> bytes:
    """PNG bytes of the figure builder ``name`` of :mod:`.calibration_plots` on ``args``."""
    return hp.figure_png(getattr(plots, name)(*args))


#: bump when a figure changes for the same data (the figure cache's key)
FIGURES_VERSION = "1"


def _figure_key(name: str, args: tuple[Any, ...]) -> str:
    import matplotlib  # here: only the figure cache needs it, and it is slow to import

    h = hashlib.sha256(pickle.dumps((name, args), protocol=4))
    h.update(f"{FIGURES_VERSION} {__version__} matplotlib {matplotlib.__version__}".encode())
    return h.hexdigest()


def render_figures(jobs: Sequence[tuple[str, tuple[Any, ...]]],
                   done: Callable[[int], None] | None = None,
                   cache_dir: Path | None = None) -> list[bytes]:
    """PNGs of the figure jobs ``(builder name, args)``, in order, on both cores.

    matplotlib holds the interpreter lock while it draws, so a second core needs a second
    process (:class:`..workers.SubprocessWorker`), fed by a helper thread. This process
    draws from the front of the list while the worker starts, the worker from the back.
    Without a worker (one core, or it fails) everything is drawn here.
    """
    say = done or (lambda _k: None)
    out: dict[int, bytes] = {}
    files: dict[int, Path] = {}
    if cache_dir is not None:
        for k, job in enumerate(jobs):
            key = _figure_key(*job)
            files[k] = cache_dir / "figures" / key[:2] / f"{key}.png"
            if files[k].is_file():
                try:
                    out[k] = files[k].read_bytes()
                    say(k)
                except OSError:
                    pass  # recomputed
    todo = deque(k for k in range(len(jobs)) if k not in out)
    lock = threading.Lock()
    worker = SubprocessWorker.start() if len(todo) >= 4 and worker_count() > 1 else None

    def helper() -> None:
        while True:
            with lock:
                if not todo:
                    return
                k = todo.pop()
            try:
                out[k] = worker.call(_render_job, *jobs[k])
            except Exception:  # a broken worker: this process draws the rest
                with lock:
                    todo.append(k)
                return
            say(k)

    thread = threading.Thread(target=helper, daemon=True) if worker is not None else None
    if thread is not None:
        thread.start()
    try:
        while True:
            with lock:
                if not todo:
                    break
                k = todo.popleft()
            out[k] = _render_job(*jobs[k])
            say(k)
        if thread is not None:
            thread.join()
        for k in sorted(set(range(len(jobs))) - set(out)):  # left by a failed worker
            out[k] = _render_job(*jobs[k])
            say(k)
    finally:
        if worker is not None:
            worker.close()
    for k, path in files.items():
        if not path.is_file():
            write_cache(path, out[k])
    return [out[k] for k in range(len(jobs))]
