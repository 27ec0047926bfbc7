"""Speed of detection + intrinsic solve on the sample capture, against bare OpenCV in the same run.

    python bench/intrinsics_speed.py [CAPTURE]

Baseline (``baselines.py``): a loop of ``cv2.aruco.CharucoDetector.detectBoard`` over the images
(one thread) and one ``cv2.calibrateCamera`` / ``cv2.fisheye.calibrate`` on the views it found.
Ours: ``detect_images`` (refined corners, threads, cache off, then cache on) and
``calibrate_intrinsics`` with the model forced and with ``auto`` (which fits three models and
cross-validates them). Ratio = ours / baseline.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import baselines as bl
import cv2
import results

from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from dualcam_calib.io.capture import load_capture

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> None:
    load = os.getloadavg()[0]
    capture = sys.argv[1] if len(sys.argv) > 1 else ROOT / "sample_captures" / "dualcam-sim"
    cap = load_capture(capture)
    target = dataclasses.asdict(cap.rig.target)
    header = f"capture {results.relative(capture)} (cv2 threads {cv2.getNumThreads()})"
    print(header)
    rows = []
    for cam, model in MODELS.items():
        paths = cap.boards[cam]
        size = cap.image_size(cam)

        def bare_detect(paths=paths):
            return [bl.plain_corners(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), target) for p in paths]

        corners, t_base = timed(bare_detect)
        with tempfile.TemporaryDirectory() as cache:
            dets, t_ours = timed(detect_images, paths, cap.rig.target, Path(cache))
            _, t_cached = timed(detect_images, paths, cap.rig.target, Path(cache))
        n = len(paths)
        views = bl.plain_views(corners, target)
        _, t_cv = timed(bl.plain_calibration, views, model, size, bl.NOMINAL_HFOV_DEG[cam])
        _, t_solve = timed(calibrate_intrinsics, dets, size, IntrinsicsOptions(model=model))
        _, t_auto = timed(calibrate_intrinsics, dets, size, IntrinsicsOptions(model="auto"))
        rows += [[cam, "detect", t_base, t_ours, t_ours / t_base, 1000 * t_ours / n],
                 [cam, "detect (cached rerun)", t_base, t_cached, t_cached / t_base, 1000 * t_cached / n],
                 [cam, f"solve {model}", t_cv, t_solve, t_solve / t_cv, None],
                 [cam, "solve auto (3 models, 5-fold)", t_cv, t_auto, t_auto / t_cv, None]]
    tables = [results.table("", [("camera", ""), ("step", ""), ("baseline s", ".2f"), ("ours s", ".2f"),
                                 ("ratio", ".2f"), ("ms/image", ".1f")], rows)]
    results.show(tables)
    results.write("intrinsics_speed", "Speed of detection + intrinsic solve", results.about(__doc__),
                  tables, [header], load_before=load)


if __name__ == "__main__":
    main()
