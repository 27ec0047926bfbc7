"""Speed of detection + intrinsic solve on the sample capture, against bare OpenCV in the same run.

    python bench/intrinsics_speed.py [CAPTURE]

Baseline: a loop of ``cv2.aruco.CharucoDetector.detectBoard`` over the images (one thread) and
one ``cv2.calibrateCamera`` / ``cv2.fisheye.calibrate``. Ours: ``detect_images`` (refined
corners, threads, cache off, then cache on) and ``calibrate_intrinsics`` with the model forced
and with ``auto`` (which fits three models and cross-validates them).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
from common import plain_opencv

from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.intrinsics import (
    IntrinsicsOptions,
    calibrate_intrinsics,
    observations_from_detections,
)
from dualcam_calib.io.capture import load_capture

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> None:
    cap = load_capture(sys.argv[1] if len(sys.argv) > 1 else ROOT / "sample_captures" / "dualcam-sim")
    spec = cap.rig.target
    print(f"capture {cap.root}  (cv2 {cv2.__version__}, threads {cv2.getNumThreads()})")
    print(f"{'camera':7} {'step':28} {'baseline s':>10} {'ours s':>8} {'ratio':>6} {'ms/image':>9}")
    for cam, model in MODELS.items():
        paths = cap.boards[cam]
        size = cap.image_size(cam)
        detector = cv2.aruco.CharucoDetector(spec.board())

        def bare_detect(paths=paths, detector=detector):
            return [detector.detectBoard(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in paths]

        _, t_base = timed(bare_detect)
        with tempfile.TemporaryDirectory() as cache:
            dets, t_ours = timed(detect_images, paths, spec, Path(cache))
            _, t_cached = timed(detect_images, paths, spec, Path(cache))
        n = len(paths)
        print(f"{cam:7} {'detect':28} {t_base:>10.2f} {t_ours:>8.2f} {t_ours / t_base:>6.2f} "
              f"{1000 * t_ours / n:>9.1f}")
        print(f"{cam:7} {'detect (cached rerun)':28} {t_base:>10.2f} {t_cached:>8.2f} "
              f"{t_cached / t_base:>6.2f} {1000 * t_cached / n:>9.1f}")
        _, names, _ = observations_from_detections(dets)
        used = [d for d in dets if d.path.name in names]
        _, t_cv = timed(plain_opencv, used, model, size)
        _, t_solve = timed(calibrate_intrinsics, dets, size, IntrinsicsOptions(model=model))
        _, t_auto = timed(calibrate_intrinsics, dets, size, IntrinsicsOptions(model="auto"))
        print(f"{cam:7} {'solve ' + model:28} {t_cv:>10.2f} {t_solve:>8.2f} {t_solve / t_cv:>6.1f}")
        print(f"{cam:7} {'solve auto (3 models, 5-fold)':28} {t_cv:>10.2f} {t_auto:>8.2f} "
              f"{t_auto / t_cv:>6.1f}")


if __name__ == "__main__":
    main()
