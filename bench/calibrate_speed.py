"""Speed of the whole ``calibrate`` on the sample capture, per stage, against bare OpenCV.

    cd bench && python calibrate_speed.py [CAPTURE] [--repeats 30]

``pipeline.run_calibration`` (what ``dualcam-calib calibrate`` runs) is timed per stage by
wrapping the stage functions it calls (detection, intrinsic solve, joint refinement, SIFT +
homography fit, R0, mapping uncertainty; the rest - extrinsics plane, depth budget - is
"other"), with an empty detection cache (cold) and again with it filled (warm); then what the
CLI does after it (exports, metrics.json, report.html, the files written to a temporary
folder). Baselines in the same run, on the same images:

* detection: a loop of ``cv2.aruco.CharucoDetector.detectBoard`` (one thread), ms per image;
* intrinsic solve: one ``calibrateCamera`` (narrow) / ``fisheye.calibrate`` (wide) on our
  corners (``common.plain_opencv``); ours fits three models and cross-validates (``auto``);
* SIFT + fit per pair: ``cv2.SIFT_create()`` on both images, ``BFMatcher`` 2-NN, ratio 0.75,
  ``findHomography`` RANSAC 1 px, per pair; ours pools the pairs, so its time is divided by
  their number;
* runtime mapping + fusion per frame pair (30 + 30 boxes, one core): ``fusion_speed``'s frame
  and plain-Python baseline.

Ratios are ours / baseline (below 1: ours is faster).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import cv2
import fusion_speed
import numpy as np
from common import median_s, plain_opencv
from threadpoolctl import threadpool_limits

import dualcam_calib.pipeline as pipeline
from dualcam_calib.calib.intrinsics import observations_from_detections
from dualcam_calib.calib.region import region_r0
from dualcam_calib.io.capture import load_capture
from dualcam_calib.io.images import read_grey
from dualcam_calib.runtime.fusion import fuse
from dualcam_calib.runtime.mapping import MappingLUT, map_boxes

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("detect_boards", "calibrate_intrinsics", "refine_jointly", "fit_rig_homography",
          "region_r0", "mapping_uncertainty")


class StageTimer:
    """Wraps ``pipeline``'s stage functions; accumulates wall time and calls per stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._orig = {name: getattr(pipeline, name) for name in STAGES}

    def __enter__(self) -> StageTimer:
        for name, fn in self._orig.items():
            def timed(*a, _fn=fn, _name=name, **k):
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    self.seconds[_name] += time.perf_counter() - t0
                    self.calls[_name] += 1
            setattr(pipeline, name, timed)
        return self

    def __exit__(self, *exc) -> None:
        for name, fn in self._orig.items():
            setattr(pipeline, name, fn)


def calibrate_timed(cap, cache: Path) -> tuple[object, dict[str, float], dict[str, int], float]:
    with StageTimer() as st:
        t0 = time.perf_counter()
        run = pipeline.run_calibration(cap, cache, "bench")
        total = time.perf_counter() - t0
    return run, dict(st.seconds), dict(st.calls), total


def after_calibration(run) -> dict[str, float]:
    """What calibrate does after run_calibration (pipeline.write_run), timed: the files as
    text, then the folder written and swapped in."""
    from dualcam_calib.pipeline.calibrate import atomic_directory, atomic_write_text, run_files

    out: dict[str, float] = {}
    t0 = time.perf_counter()
    files, _metrics, _warnings = run_files(run)
    out["stage JSON + exports + metrics + report"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dualcam-calspeed-out-") as tmp, \
            atomic_directory(Path(tmp) / "run") as folder:
        for name, text in files.items():
            atomic_write_text(folder / name, text)
    out["write files"] = time.perf_counter() - t0
    return out


def bare_detect_s(paths, spec) -> float:
    detector = cv2.aruco.CharucoDetector(spec.board())
    t0 = time.perf_counter()
    for p in paths:
        detector.detectBoard(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    return time.perf_counter() - t0


def bare_pair_s(pair) -> float:
    t0 = time.perf_counter()
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(read_grey(str(pair.narrow)), None)
    kb, db = sift.detectAndCompute(read_grey(str(pair.wide)), None)
    good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
            if m.distance < 0.75 * n.distance]
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("capture", nargs="?", default=str(ROOT / "sample_captures" / "dualcam-sim"))
    ap.add_argument("--repeats", type=int, default=30, help="runtime timing repeats")
    a = ap.parse_args()
    cap = load_capture(a.capture)
    n_img = {cam: len(cap.boards[cam]) for cam in ("narrow", "wide")}
    print(f"capture {cap.root}: {n_img['narrow']} + {n_img['wide']} board images, "
          f"{len(cap.scene)} scene pairs; cv2 {cv2.__version__}, cv2 threads "
          f"{cv2.getNumThreads()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} before")

    with tempfile.TemporaryDirectory(prefix="dualcam-calspeed-cache-") as cache:
        runs = {label: calibrate_timed(cap, Path(cache)) for label in ("cold", "warm")}
    run = runs["warm"][0]
    tail = after_calibration(run)

    # baselines
    t_bare = {cam: bare_detect_s(cap.boards[cam], cap.rig.target) for cam in ("narrow", "wide")}
    t_cv = 0.0
    for cam in ("narrow", "wide"):
        res = run.intrinsics[cam]
        from dualcam_calib.calib.detect import detect_images

        dets = detect_images(cap.boards[cam], cap.rig.target, None)
        _, names, _ = observations_from_detections(dets)
        used = [d for d in dets if d.path.name in names]
        t0 = time.perf_counter()
        plain_opencv(used, {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}[cam],
                     res.camera.image_size)
        t_cv += time.perf_counter() - t0
    t_pair = statistics.mean(bare_pair_s(p) for p in cap.scene)

    print(f"\n{'stage':34} {'cold s':>8} {'warm s':>8} {'baseline s':>10} {'cold/base':>9} "
          f"{'warm/base':>9}  per unit")
    n_all = sum(n_img.values())
    base_det = sum(t_bare.values())
    rows = [
        ("detection (both cameras)", "detect_boards", base_det,
         lambda s: f"{1000 * s / n_all:.1f} ms/image (bare {1000 * base_det / n_all:.1f})"),
        ("intrinsic solves (auto, 2 cameras)", "calibrate_intrinsics", t_cv,
         lambda s: "baseline: one calibrateCamera + one fisheye.calibrate"),
        ("joint refinement", "refine_jointly", None, lambda s: "no OpenCV call does this"),
        ("SIFT + homography fit", "fit_rig_homography", t_pair * len(cap.scene),
         lambda s: f"{s / len(cap.scene):.2f} s/pair (bare {t_pair:.2f})"),
        ("R0", "region_r0", None, lambda s: ""),
        ("mapping uncertainty", "mapping_uncertainty", None, lambda s: ""),
    ]
    for label, key, base, unit in rows:
        c, w = runs["cold"][1].get(key, 0.0), runs["warm"][1].get(key, 0.0)
        rc = f"{c / base:>9.2f}" if base else f"{'-':>9}"
        rw = f"{w / base:>9.2f}" if base else f"{'-':>9}"
        bs = f"{base:>10.2f}" if base else f"{'-':>10}"
        print(f"{label:34} {c:>8.2f} {w:>8.2f} {bs} {rc} {rw}  {unit(c)}")
    for label in ("cold", "warm"):
        rest = runs[label][3] - sum(runs[label][1].values())
        if label == "cold":
            rest_c = rest
        else:
            print(f"{'other (plane, depth budget, ...)':34} {rest_c:>8.2f} {rest:>8.2f}")
    tot_c, tot_w = runs["cold"][3], runs["warm"][3]
    print(f"{'run_calibration total':34} {tot_c:>8.2f} {tot_w:>8.2f}")
    for label, s in tail.items():
        print(f"{'  then ' + label:34} {'':>8} {s:>8.2f}")
    t_tail = sum(tail.values())
    print(f"{'calibrate total (as the CLI)':34} {tot_c + t_tail:>8.2f} {tot_w + t_tail:>8.2f}")

    # runtime per frame pair: fusion_speed's frame and baseline, one core
    cv2.setNumThreads(1)
    with threadpool_limits(1):
        rig, H, narrow, wide = fusion_speed.make_frame()
        region = region_r0(rig.narrow, rig.wide, H)
        lut = MappingLUT.build(rig.narrow, rig.wide, H, step_px=4.0)
        S, Z = fusion_speed.SAMPLES, fusion_speed.ZETA
        mapped = map_boxes(rig.narrow, rig.wide, H, narrow, S)
        t_exact = median_s(lambda: fuse(map_boxes(rig.narrow, rig.wide, H, narrow, S), wide, region, Z),
                           a.repeats)
        t_lut = median_s(lambda: fuse(map_boxes(rig.narrow, rig.wide, H, narrow, S, lut=lut), wide,
                                      region, Z), a.repeats)
        reps = max(3, a.repeats // 10)
        t_base = (median_s(lambda: fusion_speed.baseline_map(rig, H, narrow), reps)
                  + median_s(lambda: fusion_speed.baseline_fuse(mapped, wide, region.polygon_px), reps))
    print(f"\nruntime, one frame pair (30 + 30 boxes, one core, median of {a.repeats}; baseline "
          f"median of {reps})")
    print(f"{'step':24} {'ours us':>9} {'baseline us':>12} {'ours/base':>10}")
    for label, t in (("map + fuse (exact)", t_exact), ("map + fuse (LUT)", t_lut)):
        print(f"{label:24} {1e6 * t:>9.1f} {1e6 * t_base:>12.1f} {t / t_base:>10.4f}")
    print(f"load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
