"""Intrinsics accuracy against ground truth: dualcam-calib vs plain OpenCV, on rendered rigs.

    python bench/accuracy_intrinsics.py [--seeds 301 302 303]

For every seed a capture is rendered (once, under $DUALCAM_BENCH_WORK or /tmp/dualcam-bench;
seed 303 with strong distortion, more noise and blur), both cameras are calibrated by
dualcam-calib (refined corners, robust bundle adjustment, the true lens model forced so the
comparison is like for like; then the joint refinement of both cameras through the rig; the
model ``auto`` would pick is reported too) and by the plain OpenCV baseline of ``baselines.py``
(OpenCV's own ChArUco corners, the views whose corners span the board, ``calibrateCamera`` /
``fisheye.calibrate`` started from the nominal field of view).
The error is mrcal's projection diff against the true model, after the best-fit rotation,
over the observed region.
"""

from __future__ import annotations

import argparse
import os
import time

import baselines as bl
import numpy as np
import results
from common import camera_model, plain_opencv, rendered_capture, truth

from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from dualcam_calib.calib.rig import refine_jointly
from dualcam_calib.io.capture import load_rig

VARIANTS = {
    301: {},
    302: {"n_boards": 17},
    303: {"strong_distortion": True, "noise_dn": 3.0, "blur_px": 1.0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rows, notes = [], []
    for seed in args.seeds:
        cap = rendered_capture(seed, **VARIANTS.get(seed, {}))
        rig, _ = truth(cap)
        spec = load_rig(cap / "rig.yaml").target
        base, n_base, ours, autos, secs = {}, {}, {}, {}, {}
        for cam in ("narrow", "wide"):
            true = rig.camera(cam)
            paths = sorted((cap / "boards" / cam).glob("*"))
            plain, n_base[cam] = plain_opencv(paths, spec, true.model, true.image_size,
                                              bl.NOMINAL_HFOV_DEG[cam])
            base[cam] = camera_model(plain, true.image_size)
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
            e_base = bl.rms(projection_diff(base[cam], true, pix)[0])
            e_sep = bl.rms(projection_diff(sep.camera, true, pix)[0])
            e_joint = bl.rms(projection_diff(jr.camera, true, pix)[0])
            rows.append([seed, cam, len(sep.view_names), n_base[cam], e_base, e_sep, e_joint,
                         e_base / e_joint, jr.uncertainty.rms_px, autos[cam], secs[cam] + t_joint / 2])
        if joint.joint:
            info = joint.rig
            dR = info.R_wide_from_narrow @ rig.R_wide_from_narrow.T
            ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
            dt = 1000 * np.linalg.norm(info.t_wide_from_narrow_m - rig.t_wide_from_narrow_m)
            notes.append(f"seed {seed} rig, {info.shared_instants} shared instants: rotation error "
                         f"{ang:.4f} deg, translation error {dt:.2f} mm")
    columns = [("seed", ""), ("camera", ""), ("views", ""), ("opencv views", ""), ("opencv px", ".4f"),
               ("separate px", ".4f"), ("joint px", ".4f"), ("opencv/joint", ".2f"), ("predicted px", ".4f"),
               ("auto model", ""), ("solve s", ".1f")]
    tables = [results.table("", columns, rows)]
    results.show(tables, notes)
    results.write("accuracy_intrinsics", "Intrinsics accuracy", results.about(__doc__), tables, notes,
                  load_before=load)


if __name__ == "__main__":
    main()
