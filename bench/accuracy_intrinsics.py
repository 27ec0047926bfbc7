"""Intrinsics accuracy against ground truth: dualcam-calib vs plain OpenCV, on rendered rigs.

    python bench/accuracy_intrinsics.py [--seeds 301 302 303]

For every seed a capture is rendered (once, under $DUALCAM_BENCH_WORK or /tmp/dualcam-bench;
seed 303 with strong distortion, more noise and blur), both cameras are calibrated by
dualcam-calib (refined corners, robust bundle adjustment, the true lens model forced so the
comparison is like for like; then the joint refinement of both cameras through the rig; the
model ``auto`` would pick is reported too) and by plain OpenCV on OpenCV's own ChArUco
detections (only views with a 2-D spread of corners, so that calibrateCamera runs).
The error is mrcal's projection diff against the true model, after the best-fit rotation,
over the observed region.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import plain_opencv, rendered_capture, truth

from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.intrinsics import (
    IntrinsicsOptions,
    calibrate_intrinsics,
    observations_from_detections,
)
from dualcam_calib.calib.rig import refine_jointly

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
    print(f"{'seed':>5} {'camera':7} {'views':>5} {'opencv px':>10} {'separate':>9} {'joint':>8} "
          f"{'opencv/joint':>12} {'predicted':>9} {'auto model':>16} {'solve s':>7}")
    for seed in args.seeds:
        cap = rendered_capture(seed, **VARIANTS.get(seed, {}))
        rig, _ = truth(cap)
        spec = cap_target(cap)
        base, ours, autos, secs = {}, {}, {}, {}
        for cam in ("narrow", "wide"):
            true = rig.camera(cam)
            paths = sorted((cap / "boards" / cam).glob("*"))
            plain = detect_images(paths, spec, None, refine=False)
            _, names, _ = observations_from_detections(plain)
            base[cam] = plain_opencv([d for d in plain if d.path.name in names], true.model,
                                     true.image_size)
            t0 = time.perf_counter()
            dets = detect_images(paths, spec, None)
            ours[cam] = calibrate_intrinsics(dets, true.image_size, IntrinsicsOptions(model=true.model))
            secs[cam] = time.perf_counter() - t0
            autos[cam] = calibrate_intrinsics(dets, true.image_size, IntrinsicsOptions()).camera.model
        t0 = time.perf_counter()
        joint = refine_jointly(ours["narrow"], ours["wide"])
        t_joint = time.perf_counter() - t0
        for cam in ("narrow", "wide"):
            true = rig.camera(cam)
            sep = ours[cam]
            jr = getattr(joint, cam)
            pix = observed_pixels(sep.camera, sep.coverage)
            e_base = rms(projection_diff(base[cam], true, pix)[0])
            e_sep = rms(projection_diff(sep.camera, true, pix)[0])
            e_joint = rms(projection_diff(jr.camera, true, pix)[0])
            print(f"{seed:>5} {cam:7} {len(sep.view_names):>5} {e_base:>10.4f} {e_sep:>9.4f} "
                  f"{e_joint:>8.4f} {e_base / e_joint:>12.2f} {jr.uncertainty.rms_px:>9.4f} "
                  f"{autos[cam]:>16} {secs[cam] + t_joint / 2:>7.1f}")
        if joint.joint:
            info = joint.rig
            dR = info.R_wide_from_narrow @ rig.R_wide_from_narrow.T
            ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            dt = 1000 * np.linalg.norm(info.t_wide_from_narrow_m - rig.t_wide_from_narrow_m)
            print(f"{seed:>5} rig     shared {info.shared_instants:>3}: rotation error {ang:.4f} deg, "
                  f"translation error {dt:.2f} mm")


def cap_target(cap):
    from dualcam_calib.io.capture import load_rig

    return load_rig(cap / "rig.yaml").target


if __name__ == "__main__":
    main()
