"""Shared pieces of the benchmarks: rendered captures on demand and the plain-OpenCV baseline."""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from dualcam_calib.calib.detect import Detection
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.sim.render import SimOptions, load_ground_truth, write_capture

WORK = Path(os.environ.get("DUALCAM_BENCH_WORK", "/tmp/dualcam-bench"))


def rendered_capture(seed: int, **options: object) -> Path:
    """A capture rendered by ``simulate`` under WORK, made once per (seed, options)."""
    tag = "-".join(f"{k}={v}" for k, v in sorted(options.items()))
    out = WORK / f"seed{seed}{'-' + tag if tag else ''}"
    if not (out / "ground_truth.yaml").exists():
        write_capture(out, SimOptions(seed=seed, n_scenes=0, **options))  # type: ignore[arg-type]
    return out


def truth(capture: Path):
    return load_ground_truth(yaml.safe_load((capture / "ground_truth.yaml").read_text()))


def plain_opencv(detections: list[Detection], model: str, size: tuple[int, int]) -> CameraModel:
    """What a careful user writes with bare OpenCV: calibrateCamera / fisheye.calibrate.

    The fisheye solve is seeded with the nominal field of view (it diverges from OpenCV's own
    default start on a 125 deg lens).
    """
    objs = [d.object_points.astype(np.float32) for d in detections]
    imgs = [d.image_points.astype(np.float32) for d in detections]
    w, h = size
    if model == "opencv-fisheye":
        f = (w / 2) / np.radians(62.5)
        K0 = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        flags = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
                 | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS)
        _, K, D, _, _ = cv2.fisheye.calibrate(
            [o.reshape(-1, 1, 3).astype(np.float64) for o in objs],
            [i.reshape(-1, 1, 2).astype(np.float64) for i in imgs], size, K0, np.zeros(4),
            flags=flags)
        return CameraModel(model, w, h, K, D.ravel())
    flags = cv2.CALIB_RATIONAL_MODEL if model == "opencv-rational" else 0
    _, K, D, _, _ = cv2.calibrateCamera(objs, imgs, size, None, None, flags=flags)
    n = 8 if model == "opencv-rational" else 5
    return CameraModel(model, w, h, K, D.ravel()[:n])


def median_s(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
