"""Scaling: ``calibrate`` against the number of board images, the runtime against the number of boxes.

    python bench/scaling.py [--images 25 50 100 200] [--boxes 10 100 1000 10000]
                            [--skip-calibrate] [--skip-runtime]

Calibrate: one capture of 200 board instants and 3 scene pairs is rendered once under
$DUALCAM_BENCH_WORK (seed 602, supersample 1; real synchronised instants, so the joint
refinement and the extrinsics do their work too, which perturbed copies of a few images,
``scale_capture.py``, cannot give); the capture of n images per camera is its first n stems
(symlinks). Each size runs ``pipeline.run_calibration`` (detection cache off) in a child process
of its own and reports its wall time per stage and its own peak RSS (VmHWM at exit, so sizes
do not share a peak; see :func:`hwm_mb` for why not ``ru_maxrss``; the imported libraries are
included, and printed separately).

Runtime: ``map_boxes`` (exact chain and 4 px lookup table) and ``fuse`` on N narrow and N wide
boxes, N = 10 .. 10,000, one core, at constant box density: box sides scale as 1/sqrt(N), so
each box overlaps about as many others at every N (at a fixed size the number of overlapping
pairs, and so any algorithm's work, would grow as N^2). Peak memory by ``tracemalloc`` (numpy
reports its buffers to it).

For both, the log-log slope of time (and memory) against size is fitted and printed (1 =
linear); the plot goes to ``bench/scaling.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import results
from common import WORK

HERE = Path(__file__).resolve().parent
SEED = 602
N_INSTANTS = 200


# ------------------------------------------------------------------ calibrate
def scaling_capture(n: int) -> Path:
    """The capture of the first ``n`` board instants (made once: render, then symlinks)."""
    from dualcam_calib.sim.render import SimOptions, write_capture

    full = WORK / f"scaling-seed{SEED}-{N_INSTANTS}"
    if not (full / "ground_truth.yaml").exists():
        write_capture(full, SimOptions(seed=SEED, n_boards=N_INSTANTS, n_scenes=3, supersample=1))
    out = WORK / f"scaling-seed{SEED}-first{n}"
    if (out / "rig.yaml").exists():
        return out
    tmp = out.with_name(out.name + ".partial")
    for cam in ("narrow", "wide"):
        files = sorted((full / "boards" / cam).iterdir())[:n]
        (tmp / "boards" / cam).mkdir(parents=True, exist_ok=True)
        for f in files:
            (tmp / "boards" / cam / f.name).symlink_to(f)
    (tmp / "scene").symlink_to(full / "scene")
    (tmp / "rig.yaml").symlink_to(full / "rig.yaml")
    tmp.rename(out)
    return out


def hwm_mb() -> float:
    """This process's peak RSS (VmHWM), MB.

    Not ``getrusage().ru_maxrss``: at exec Linux keeps the high-water mark of the address space
    being replaced, which under Python's vfork start is the parent's (it read 1023 MB, the
    renderer's peak, before the child had done anything), for RUSAGE_SELF in the child and
    RUSAGE_CHILDREN in the parent alike. VmHWM belongs to the process's own address space.
    """
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def child_calibrate(capture: Path) -> None:
    """One calibration in this fresh process; prints a JSON line."""
    base_mb = hwm_mb()
    from dualcam_calib.io.capture import load_capture
    from dualcam_calib.pipeline.calibrate import run_calibration

    import_mb = hwm_mb()
    cap = load_capture(capture)
    run = run_calibration(cap, None, "bench")
    print(json.dumps({
        "images": len(cap.boards["narrow"]), "total_s": run.timings["total"], "stages": dict(run.timings),
        "peak_mb": hwm_mb(), "start_mb": base_mb, "imports_mb": import_mb,
        "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "views_used": {c: int(r.fit.view_used.sum()) for c, r in run.intrinsics.items()},
        "shared": None if run.joint.rig is None else run.joint.rig.shared_instants,
        "models": {c: r.camera.model for c, r in run.intrinsics.items()},
    }))


def slope(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def run_calibrate(sizes: list[int]) -> list[dict]:
    """One child calibration per size; its JSON rows (``load``: the load average before it)."""
    rows = []
    for n in sizes:
        cap = scaling_capture(n)
        load = os.getloadavg()[0]
        out = subprocess.run([sys.executable, __file__, "--child", str(cap)], capture_output=True,
                             text=True, cwd=HERE)
        if out.returncode != 0:
            print(f"{n:>6} failed: {out.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        r["load"] = load
        print(f"{n} images: {r['total_s']:.1f} s", flush=True)
        rows.append(r)
    return rows


def calibrate_table(rows: list[dict]) -> tuple[dict, list[str]]:
    """The calibrate rows as a table, and their log-log slopes."""
    out = []
    for r in rows:
        st = r["stages"]
        other = (r["total_s"] - st["detection"] - st["intrinsic_solves"] - st["joint_refinement"]
                 - st["homography"])
        out.append([r["images"], r["total_s"], st["detection"], st["intrinsic_solves"],
                    st["joint_refinement"], st["homography"], other, r["peak_mb"], r["imports_mb"],
                    f"{r['views_used']['narrow']}/{r['views_used']['wide']}", r["shared"],
                    f"{r['models']['narrow']}, {r['models']['wide']}", r["load"]])
    columns = [("images", ""), ("total s", ".1f"), ("detect", ".1f"), ("intr", ".1f"), ("joint", ".1f"),
               ("homog", ".1f"), ("other", ".1f"), ("peak MB", ".0f"), ("imports MB", ".0f"),
               ("views n/w", ""), ("shared", ""), ("models", ""), ("load", ".1f")]
    notes = []
    if len(rows) >= 2:
        x = [r["images"] for r in rows]
        parts = {"total": [r["total_s"] for r in rows]}
        for key in ("detection", "intrinsic_solves", "joint_refinement", "homography"):
            parts[key] = [r["stages"].get(key, 0) for r in rows]
        parts["peak RSS above imports"] = [r["peak_mb"] - r["imports_mb"] for r in rows]
        notes.append("calibrate, log-log slope (1 = linear): "
                     + ", ".join(f"{k} {slope(x, v):.2f}" for k, v in parts.items()))
        steps = [f"{x[i]}->{x[i + 1]}: {slope(x[i:i + 2], parts['total'][i:i + 2]):.2f}"
                 for i in range(len(x) - 1)]
        notes.append("calibrate total, per step: " + ", ".join(steps))
    return results.table("calibrate (seconds per stage, peak RSS)", columns, out), notes


# ------------------------------------------------------------------ runtime
def make_boxes(rig, H, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n narrow boxes and n wide boxes at the density of fusion_speed's 30 + 30 frame."""
    from dualcam_calib.runtime.mapping import map_boxes

    rng = np.random.default_rng([seed, n])
    k = np.sqrt(30.0 / n)
    w, h = rig.narrow.width - 0.5, rig.narrow.height - 0.5
    size = np.maximum(rng.uniform(20, 150, (n, 2)) * k, 1.0)
    p0 = rng.uniform(0.0, 1.0, (n, 2)) * (np.array([w, h]) - size)
    narrow = np.concatenate([p0, p0 + size], axis=1)
    half = n // 2
    mapped = map_boxes(rig.narrow, rig.wide, H, narrow[:half], 8)
    inside = mapped + rng.normal(0, 1.5 * k, mapped.shape)
    ww, wh = rig.wide.width, rig.wide.height
    sz = np.maximum(rng.uniform(15, 90, (n - half, 2)) * k, 1.0)
    q0 = rng.uniform(0.0, 1.0, (n - half, 2)) * (np.array([ww, wh]) - sz)
    wide = np.concatenate([inside, np.concatenate([q0, q0 + sz], axis=1)])
    lo, hi = np.minimum(wide[:, :2], wide[:, 2:]), np.maximum(wide[:, :2], wide[:, 2:])
    return narrow, np.concatenate([lo, hi], axis=1)


def measure(fn, repeats: int) -> tuple[float, float]:
    """(median seconds, peak traced MB of one call)."""
    fn()
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), peak


def run_runtime(sizes: list[int]) -> list[dict]:
    import cv2
    from threadpoolctl import threadpool_limits

    from dualcam_calib.calib.region import region_r0
    from dualcam_calib.runtime.fusion import fuse
    from dualcam_calib.runtime.mapping import MappingLUT, map_boxes
    from dualcam_calib.sim.render import make_rig

    cv2.setNumThreads(1)
    rows = []
    with threadpool_limits(1):
        rig = make_rig(0)
        H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
        region = region_r0(rig.narrow, rig.wide, H)
        lut = MappingLUT.build(rig.narrow, rig.wide, H, step_px=4.0)
        for n in sizes:
            narrow, wide = make_boxes(rig, H, n, SEED)
            mapped = map_boxes(rig.narrow, rig.wide, H, narrow, 8)
            reps = max(3, min(200, int(2000 / n)))
            t_map, m_map = measure(lambda b=narrow: map_boxes(rig.narrow, rig.wide, H, b, 8), reps)
            t_lut, m_lut = measure(lambda b=narrow: map_boxes(rig.narrow, rig.wide, H, b, 8, lut=lut),
                                   reps)
            t_fuse, m_fuse = measure(lambda m=mapped, w=wide: fuse(m, w, region, 0.5), reps)
            res = fuse(mapped, wide, region, 0.5)
            kept = f"{int((res.source == 0).sum())}/{int((res.source == 1).sum())}"
            print(f"{n} boxes: map {1e6 * t_map:.1f} us, fuse {1e6 * t_fuse:.1f} us", flush=True)
            rows.append({"boxes": n, "map_s": t_map, "lut_s": t_lut, "fuse_s": t_fuse,
                         "map_mb": m_map, "lut_mb": m_lut, "fuse_mb": m_fuse, "kept": kept})
    return rows


def runtime_table(rows: list[dict]) -> tuple[dict, list[str]]:
    """The runtime rows as a table, and their log-log slopes."""
    out = [[r["boxes"], 1e6 * r["map_s"], 1e6 * r["lut_s"], 1e6 * r["fuse_s"], r["fuse_mb"],
            1e6 * r["map_s"] / r["boxes"], 1e6 * r["fuse_s"] / r["boxes"], r.get("kept")] for r in rows]
    columns = [("boxes", ""), ("map us", ".1f"), ("map LUT us", ".1f"), ("fuse us", ".1f"),
               ("fuse MB", ".1f"), ("us/box map", ".2f"), ("us/box fuse", ".2f"), ("kept n/w", "")]
    notes = []
    if len(rows) >= 2:
        x = [r["boxes"] for r in rows]
        for key in ("map_s", "lut_s", "fuse_s", "fuse_mb"):
            ys = [r[key] for r in rows]
            steps = ", ".join(f"{x[i]}->{x[i + 1]} {slope(x[i:i + 2], ys[i:i + 2]):.2f}"
                              for i in range(len(x) - 1))
            notes.append(f"runtime, log-log slope {key}: overall {slope(x, ys):.2f}; per step {steps}")
    return results.table("runtime, one frame pair, one core (us; fuse peak MB)", columns, out), notes


# ------------------------------------------------------------------ plot
def plot(cal: list[dict], rt: list[dict], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = bool(cal) + bool(rt)
    if not n:
        return
    fig = Figure(figsize=(5.5 * n, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(np.atleast_1d(fig.subplots(1, n)))
    if cal:
        ax = axes.pop(0)
        x = np.array([r["images"] for r in cal], float)
        t = np.array([r["total_s"] for r in cal])
        ax.loglog(x, t, "o-", label=f"calibrate wall s (slope {slope(x, t):.2f})")
        for key, lab in (("detection", "detection"), ("intrinsic_solves", "intrinsic solves"),
                         ("joint_refinement", "joint refinement")):
            y = np.array([r["stages"].get(key, np.nan) for r in cal])
            ax.loglog(x, y, ".--", label=f"{lab} (slope {slope(x, y):.2f})")
        mem = np.array([r["peak_mb"] for r in cal])
        ax.loglog(x, mem, "s-", color="k", label=f"peak RSS MB (slope {slope(x, mem):.2f})")
        ax.loglog(x, t[0] * x / x[0], ":", color="grey", label="linear")
        ax.set_xlabel("board images per camera")
        ax.set_title("calibrate (seconds; peak RSS in MB)")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(True, which="both", alpha=0.3)
    if rt:
        ax = axes.pop(0)
        x = np.array([r["boxes"] for r in rt], float)
        for key, lab in (("map_s", "map_boxes exact"), ("lut_s", "map_boxes LUT"), ("fuse_s", "fuse")):
            y = np.array([r[key] for r in rt]) * 1e6
            ax.loglog(x, y, "o-", label=f"{lab} us (slope {slope(x, y):.2f})")
        y = np.array([r["fuse_mb"] for r in rt])
        ax.loglog(x, y, "s-", color="k", label=f"fuse peak MB (slope {slope(x, y):.2f})")
        y0 = rt[0]["map_s"] * 1e6
        ax.loglog(x, y0 * x / x[0], ":", color="grey", label="linear")
        f1 = rt[-1]["fuse_s"] * 1e6
        ax.loglog(x, f1 * (x / x[-1]) ** 2, "--", color="grey", lw=0.8, label="quadratic")
        ax.set_xlabel("boxes per camera (constant density)")
        ax.set_title("runtime, one frame pair, one core (us; fuse peak in MB)")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, nargs="*", default=[25, 50, 100, 200])
    ap.add_argument("--boxes", type=int, nargs="*", default=[10, 100, 1000, 10000])
    ap.add_argument("--skip-calibrate", action="store_true")
    ap.add_argument("--skip-runtime", action="store_true")
    ap.add_argument("--plot", default=str(HERE / "scaling.png"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child_calibrate(Path(a.child))
        return
    load = os.getloadavg()[0]
    # a part skipped keeps its rows (and their date) from the last record, for the plot and the section
    saved = results.RESULTS_DIR / "scaling.json"
    old = json.loads(saved.read_text()).get("data", {}) if saved.exists() else {}
    today = results.environment()["date"]
    parts = dict(old)
    if not a.skip_calibrate:
        t0 = time.perf_counter()
        scaling_capture(max(a.images))
        print(f"capture {WORK}/scaling-seed{SEED}-{N_INSTANTS} ({time.perf_counter() - t0:.0f} s to make "
              "or find)")
        parts["calibrate"] = {"date": today, "rows": run_calibrate(a.images)}
    if not a.skip_runtime:
        parts["runtime"] = {"date": today, "rows": run_runtime(a.boxes)}
    tables, notes = [], []
    for key, make in (("calibrate", calibrate_table), ("runtime", runtime_table)):
        if key in parts:
            t, n = make(parts[key]["rows"])
            t["title"] += f", measured {parts[key]['date']}"
            tables.append(t)
            notes += n
    plot(parts.get("calibrate", {}).get("rows", []), parts.get("runtime", {}).get("rows", []), Path(a.plot))
    notes.append(f"plot: {results.relative(a.plot)}")
    results.show(tables, notes)
    results.write("scaling", "Scaling", results.about(__doc__), tables, notes, data=parts, load_before=load)


if __name__ == "__main__":
    main()
