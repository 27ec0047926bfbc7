"""Speed of the whole ``calibrate`` on a capture, per stage, cold and warm, against a plain
OpenCV script run in the same process on the same capture.

    python bench/calibrate_speed.py [CAPTURE] [--repeats 2]

Ours: ``pipeline.run_calibration`` + ``pipeline.write_run`` (what ``dualcam-calib calibrate``
runs, files written to a temporary folder), with an empty cache (cold) and again with it
filled (warm: board detections, SIFT keypoints and report figures come from the cache). Stage times are wall
times of the functions the pipeline calls, wrapped (the two cameras run on a core each, so
the per-camera rows overlap in time; "sum over cameras" says so). The best of ``--repeats``
runs is printed for each (the machine's other load only adds).

The baseline, a plain OpenCV script as a user writes it: ``CharucoDetector.detectBoard`` on
every board image, ``calibrateCamera`` (narrow) and ``fisheye.calibrate`` (wide, started from
the nominal field of view), then per scene pair ``SIFT_create().detectAndCompute`` on both
images, 2-NN ``BFMatcher`` with Lowe's ratio 0.75 and ``findHomography`` RANSAC 1 px on
undistorted points. Ratios are ours / baseline.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from common import plain_opencv

import dualcam_calib.pipeline.calibrate as pipeline
from dualcam_calib.io.capture import load_capture

ROOT = Path(__file__).resolve().parents[1]
#: pipeline-module functions wrapped, with the label of their row
STAGES = {
    "scene_features": "scene pairs + SIFT keypoints (beside the intrinsics)",
    "run_rig_intrinsics": "intrinsics, both cameras (detection + solve + joint)",
    "detect_boards": "  detection (sum over cameras)",
    "calibrate_intrinsics": "  intrinsic solve, model auto (sum over cameras)",
    "refine_jointly": "  joint refinement",
    "run_homography": "homography stage",
    "fit_rig_homography": "  SIFT + robust fit + refinement",
    "region_r0": "  R0",
    "chain_mapping_uncertainty": "  mapping uncertainty",
    "write_run": "write_run (exports, metrics, report, files)",
    "render_report": "  report.html (figures)",
}


class StageTimer:
    """Wraps ``pipeline``'s module-level functions; sums wall time per function (thread-safe
    enough: a float add per call)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._orig = {name: getattr(pipeline, name) for name in STAGES}

    def __enter__(self) -> StageTimer:
        for name, fn in self._orig.items():
            def timed(*a, _fn=fn, _name=name, **k):
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    self.seconds[_name] += time.perf_counter() - t0
            setattr(pipeline, name, timed)
        return self

    def __exit__(self, *exc) -> None:
        for name, fn in self._orig.items():
            setattr(pipeline, name, fn)


def calibrate_once(cap, cache: Path) -> tuple[dict[str, float], float]:
    """One whole calibrate (run + files written); (seconds per stage, total seconds)."""
    with StageTimer() as st, tempfile.TemporaryDirectory(prefix="dualcam-calspeed-out-") as out:
        t0 = time.perf_counter()
        run = pipeline.run_calibration(cap, cache, "bench")
        pipeline.write_run(run, Path(out) / "run", cache_dir=cache)
        total = time.perf_counter() - t0
    return dict(st.seconds), total


def calibrate_timed(cap, cache: Path | None) -> tuple[object, dict[str, float], dict[str, int], float]:
    """``pipeline.run_calibration`` alone, timed per stage (for ``scaling.py``): (run, seconds
    per stage, calls per stage (empty), total seconds)."""
    with StageTimer() as st:
        t0 = time.perf_counter()
        run = pipeline.run_calibration(cap, cache, "bench")
        total = time.perf_counter() - t0
    return run, dict(st.seconds), {}, total


def plain_script(cap) -> float:
    """Seconds of the plain OpenCV script (module docstring) on ``cap``."""
    t0 = time.perf_counter()
    spec = cap.rig.target
    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    cams = {}
    for cam, model in (("narrow", "opencv-radtan"), ("wide", "opencv-fisheye")):
        views = []
        for p in cap.boards[cam]:
            corners, ids, _, _ = detector.detectBoard(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
            if ids is None or len(ids) < 8:
                continue
            obj, img = board.matchImagePoints(corners, ids)
            views.append(SimpleNamespace(object_points=obj.reshape(-1, 3), image_points=img.reshape(-1, 2)))
        cams[cam] = plain_opencv(views, model, cap.image_size(cam))
    sift = cv2.SIFT_create()
    for pair in cap.scene:
        a = cv2.imread(str(pair.narrow), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(pair.wide), cv2.IMREAD_GRAYSCALE)
        ka, da = sift.detectAndCompute(a, None)
        kb, db = sift.detectAndCompute(b, None)
        good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
                if m.distance < 0.75 * n.distance]
        src = np.float64([ka[m.queryIdx].pt for m in good]).reshape(-1, 1, 2)
        dst = np.float64([kb[m.trainIdx].pt for m in good]).reshape(-1, 1, 2)
        n, w = cams["narrow"], cams["wide"]
        src = cv2.undistortPoints(src, n.camera_matrix, n.opencv_distortion(), P=n.camera_matrix)
        dst = cv2.fisheye.undistortPoints(dst, w.camera_matrix, w.opencv_distortion(), P=w.camera_matrix)
        cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("capture", nargs="?", default=str(ROOT / "sample_captures" / "dualcam-sim"))
    ap.add_argument("--repeats", type=int, default=2, help="runs of each; the best is printed")
    a = ap.parse_args()
    cap = load_capture(a.capture)
    n_img = {cam: len(cap.boards[cam]) for cam in ("narrow", "wide")}
    print(f"capture {cap.root}: {n_img['narrow']} + {n_img['wide']} board images, "
          f"{len(cap.scene)} scene pairs; cv2 {cv2.__version__}, cv2 threads "
          f"{cv2.getNumThreads()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} before")

    best: dict[str, tuple[dict[str, float], float]] = {}
    plain = []
    for _ in range(a.repeats):
        plain.append(plain_script(cap))
        with tempfile.TemporaryDirectory(prefix="dualcam-calspeed-cache-") as cache:
            for label in ("cold", "warm"):
                stages, total = calibrate_once(cap, Path(cache))
                if label not in best or total < best[label][1]:
                    best[label] = (stages, total)
    base = min(plain)

    print(f"\n{'stage':52} {'cold s':>7} {'warm s':>7}")
    for key, label in STAGES.items():
        c, w = best["cold"][0].get(key, 0.0), best["warm"][0].get(key, 0.0)
        print(f"{label:52} {c:>7.2f} {w:>7.2f}")
    tc, tw = best["cold"][1], best["warm"][1]
    print(f"{'calibrate total':52} {tc:>7.2f} {tw:>7.2f}")
    print(f"{'plain OpenCV script (same process, same capture)':52} {base:>7.2f} {base:>7.2f}")
    print(f"{'ratio ours / plain OpenCV':52} {tc / base:>7.2f} {tw / base:>7.2f}")
    print(f"targets: cold <= 12 s ({'met' if tc <= 12 else 'MISSED'}), warm <= 6 s "
          f"({'met' if tw <= 6 else 'MISSED'}), cold <= 3x plain ({'met' if tc <= 3 * base else 'MISSED'})")
    print(f"best of {a.repeats}; load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
