"""End-to-end narrow-to-wide mapping accuracy against ground truth, on rendered rigs.

    python bench/accuracy_homography.py [--seeds 401 402 403]

Each seed renders a full capture (30 board instants, 3 scene pairs; 402 with a facade's window
grid and a pole in front of the plane, 403 with strong lighting differences too), calibrates it
with ``run_calibration`` (what ``calibrate`` runs: joint intrinsics, extrinsics, the homography
stage) and measures the stage's SIFT homography of the scene plane over the whole narrow image
(10 px grid): distorted narrow pixel -> distorted wide pixel against the true mapping for points
on the scene plane, and the IoU of that homography's R0 with the true region. (calib.yaml
carries the homography chosen for the rig's depth range, which is not the scene plane's:
``depth_mapping.py`` measures that one.)

Baseline in the same run: the original research approach of ``baselines.py``, SIFT (ratio 0.7)
+ RANSAC at 5 px on the raw distorted pixels of a single pair, no intrinsics.
"""

from __future__ import annotations

import argparse
import os

import baselines as bl
import numpy as np
import results
from common import full_capture, truth

from dualcam_calib.calib.region import region_r0
from dualcam_calib.geometry.polygon import polygon_iou
from dualcam_calib.io.capture import load_capture
from dualcam_calib.io.images import read_grey
from dualcam_calib.pipeline.calibrate import run_calibration
from dualcam_calib.runtime.mapping import apply_homography, map_narrow_to_wide

VARIANTS = {
    401: {},
    402: {"scene_facade": True, "scene_pole": True},
    403: {"scene_facade": True, "scene_pole": True, "scene_lighting": 1.0, "noise_dn": 2.5},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rows = []
    for seed in args.seeds:
        opts = VARIANTS.get(seed, {})
        path = full_capture(seed, **opts)
        rig, gt = truth(path)
        H_true = np.array(gt["H_wide_from_narrow"])
        cap = load_capture(path)
        run = run_calibration(cap, None, "bench")
        narrow, wide = run.calibration.narrow, run.calibration.wide
        H_fit = run.homography.result.H_wide_from_narrow
        grid = rig.narrow.pixel_grid(10.0, margin_px=0.5)
        true_px = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
        e = np.linalg.norm(map_narrow_to_wide(narrow, wide, H_fit, grid) - true_px, axis=1)
        iou = polygon_iou(region_r0(narrow, wide, H_fit).polygon_px,
                          region_r0(rig.narrow, rig.wide, H_true).polygon_px)
        pair = cap.scene[0]
        H_raw = bl.research_homography(read_grey(pair.narrow), read_grey(pair.wide))
        eb = np.linalg.norm(apply_homography(H_raw, grid) - true_px, axis=1)
        tag = ",".join(f"{k}={v}" for k, v in opts.items()) or "default"
        rows.append([seed, tag, bl.rms(e), float(e.max()), iou, bl.rms(eb), float(eb.max()),
                     bl.rms(eb) / bl.rms(e), run.homography.summary["matching"]["inliers"],
                     run.timings["total"]])
    columns = [("seed", ""), ("options", ""), ("ours rms px", ".4f"), ("ours max px", ".4f"),
               ("R0 IoU", ".5f"), ("research rms px", ".3f"), ("research max px", ".2f"),
               ("research/ours rms", ".0f"), ("inliers", ""), ("calibrate s", ".1f")]
    tables = [results.table("", columns, rows)]
    results.show(tables)
    results.write("accuracy_homography", "Narrow-to-wide mapping accuracy", results.about(__doc__), tables,
                  load_before=load)


if __name__ == "__main__":
    main()
