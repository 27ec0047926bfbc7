"""End-to-end narrow-to-wide mapping accuracy against ground truth, on rendered rigs.

    python bench/accuracy_homography.py [--seeds 401 402 403]

Each seed renders a full capture (boards and scene pairs; 402 with a facade's window grid and a
pole in front of the plane, 403 with strong lighting differences too), calibrates it with
dualcam-calib (joint intrinsics, then the homography stage) and measures, over the whole narrow
image, distorted narrow pixel -> distorted wide pixel against the true mapping for points on
the scene plane, and the IoU of R0 with the true region.

Baseline in the same run: the original research approach, SIFT (ratio 0.7) + RANSAC at 5 px
on the raw distorted pixels of a single pair, no intrinsics.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from common import WORK, truth

from dualcam_calib.calib.region import region_r0
from dualcam_calib.geometry.polygon import polygon_iou
from dualcam_calib.io.capture import load_capture
from dualcam_calib.io.images import read_grey
from dualcam_calib.pipeline.calibrate import run_homography, run_rig_intrinsics
from dualcam_calib.runtime.mapping import apply_homography, map_narrow_to_wide

VARIANTS = {
    401: {},
    402: {"scene_facade": True, "scene_pole": True},
    403: {"scene_facade": True, "scene_pole": True, "scene_lighting": 1.0, "noise_dn": 2.5},
}


def capture_for(seed: int, options: dict) -> object:
    from dualcam_calib.sim.render import SimOptions, write_capture

    tag = "-".join(f"{k}={v}" for k, v in sorted(options.items()))
    out = WORK / f"full{seed}{'-' + tag if tag else ''}"
    if not (out / "ground_truth.yaml").exists():
        write_capture(out, SimOptions(seed=seed, n_boards=30, n_scenes=3, **options))
    return out


def research_baseline(narrow_img: np.ndarray, wide_img: np.ndarray) -> np.ndarray:
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(narrow_img, None)
    kb, db = sift.detectAndCompute(wide_img, None)
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
    good = [m for m, n in flann.knnMatch(da, db, k=2) if m.distance < 0.7 * n.distance]
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
    return H


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    print(f"{'seed':>5} {'options':40} {'ours rms':>9} {'ours max':>9} {'R0 IoU':>8} "
          f"{'research rms':>12} {'research max':>12} {'inliers':>8} {'calib s':>8}")
    for seed in args.seeds:
        opts = VARIANTS.get(seed, {})
        path = capture_for(seed, opts)
        rig, gt = truth(path)
        H_true = np.array(gt["H_wide_from_narrow"])
        cap = load_capture(path)
        t0 = time.perf_counter()
        joint = run_rig_intrinsics(cap, None)
        results = {"narrow": joint.narrow, "wide": joint.wide}
        ext = None
        stage = run_homography(cap, results["narrow"].camera, results["wide"].camera, None,
                               extrinsics=ext)
        secs = time.perf_counter() - t0
        grid = rig.narrow.pixel_grid(10.0, margin_px=0.5)
        true_px = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
        ours = map_narrow_to_wide(results["narrow"].camera, results["wide"].camera,
                                  stage.result.H_wide_from_narrow, grid)
        e = np.linalg.norm(ours - true_px, axis=1)
        iou = polygon_iou(stage.region.polygon_px, region_r0(rig.narrow, rig.wide, H_true).polygon_px)
        pair = cap.scene[0]
        H_raw = research_baseline(read_grey(str(pair.narrow)), read_grey(str(pair.wide)))
        eb = np.linalg.norm(apply_homography(H_raw, grid) - true_px, axis=1)
        tag = ",".join(f"{k}={v}" for k, v in opts.items()) or "default"
        print(f"{seed:>5} {tag:40} {np.sqrt(np.mean(e**2)):>9.4f} {e.max():>9.4f} {iou:>8.5f} "
              f"{np.sqrt(np.mean(eb**2)):>12.3f} {eb.max():>12.2f} "
              f"{stage.summary['matching']['inliers']:>8} {secs:>8.1f}")


if __name__ == "__main__":
    main()
