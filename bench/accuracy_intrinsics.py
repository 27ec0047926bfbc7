"""Intrinsics accuracy against ground truth: dualcam-calib vs plain OpenCV, on rendered rigs.

    python bench/accuracy_intrinsics.py [--seeds 301 302 303]

For every seed a capture is rendered (once, under $DUALCAM_BENCH_WORK or /tmp/dualcam-bench;
seed 303 with strong distortion, more noise and blur), both cameras are calibrated by
dualcam-calib (refined corners, robust bundle adjustment, the true lens model forced so the
comparison is like for like; ``auto`` is reported too) and by plain OpenCV on OpenCV's own
ChArUco detections (only views with a 2-D spread of corners, so that calibrateCamera runs).
The error is mrcal's projection diff against the true model, after the best-fit rotation,
over the observed region.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import plain_opencv, rendered_capture, truth

from dualcam_calib.detect import detect_images
from dualcam_calib.intrinsics import (
    IntrinsicsOptions,
    calibrate_intrinsics,
    observations_from_detections,
    observed_pixels,
    projection_diff,
)

VARIANTS = {
    301: {},
    302: {"n_boards": 17},
    303: {"strong_distortion": True, "noise_dn": 3.0, "blur_px": 1.0},
}


def rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    print(f"{'seed':>5} {'camera':7} {'views':>5} {'opencv px':>10} {'ours px':>8} {'ratio':>6} "
          f"{'predicted':>9} {'auto':>16} {'ours s':>7}")
    for seed in args.seeds:
        cap = rendered_capture(seed, **VARIANTS.get(seed, {}))
        rig, _ = truth(cap)
        for cam in ("narrow", "wide"):
            true = rig.camera(cam)
            paths = sorted((cap / "boards" / cam).glob("*"))
            plain = detect_images(paths, cap_target(cap), None, refine=False)
            _, names, _ = observations_from_detections(plain)
            base = plain_opencv([d for d in plain if d.path.name in names], true.model,
                                true.image_size)
            t0 = time.perf_counter()
            dets = detect_images(paths, cap_target(cap), None)
            ours = calibrate_intrinsics(dets, true.image_size, IntrinsicsOptions(model=true.model))
            dt = time.perf_counter() - t0
            auto = calibrate_intrinsics(dets, true.image_size, IntrinsicsOptions(model="auto"))
            pix = observed_pixels(ours.camera, ours.coverage)
            e_ours = rms(projection_diff(ours.camera, true, pix)[0])
            e_base = rms(projection_diff(base, true, pix)[0])
            print(f"{seed:>5} {cam:7} {len(ours.view_names):>5} {e_base:>10.4f} {e_ours:>8.4f} "
                  f"{e_base / e_ours:>6.2f} {ours.uncertainty['rms_px']:>9.4f} "
                  f"{auto.camera.model:>16} {dt:>7.1f}")


def cap_target(cap):
    from dualcam_calib.capture import load_rig

    return load_rig(cap / "rig.yaml").target


if __name__ == "__main__":
    main()
