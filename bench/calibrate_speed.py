"""Speed of the whole ``calibrate`` on a capture, per stage, cold and warm, against a plain
OpenCV script run in the same process on the same capture.

    python bench/calibrate_speed.py [CAPTURE] [--repeats 2]

Ours: ``pipeline.run_calibration`` + ``pipeline.write_run`` (what ``dualcam-calib calibrate``
runs, files written to a temporary folder), with an empty cache (cold) and again with it
filled (warm: board detections, SIFT keypoints and report figures come from the cache). The
stage rows are the wall times the pipeline records itself (``RigCalibrationRun.timings``): the
scene SIFT runs in a thread beside the intrinsics, and the wide camera's solve in a second
process beside the narrow one's, so the rows overlap. The best of ``--repeats`` runs is
printed for each (the machine's other load only adds).

The baseline, the plain OpenCV script of ``baselines.py`` as a user writes it:
``CharucoDetector.detectBoard`` on every board image, ``calibrateCamera`` (narrow) and
``fisheye.calibrate`` (wide, started from the nominal field of view), then per scene pair
``SIFT_create().detectAndCompute`` on both images, 2-NN ``BFMatcher`` with Lowe's ratio 0.75
and ``findHomography`` RANSAC 1 px on the undistorted points. Ratios are ours / baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import baselines as bl
import cv2
import results

from dualcam_calib.io.capture import Capture, load_capture
from dualcam_calib.pipeline.calibrate import run_calibration, write_run

ROOT = Path(__file__).resolve().parents[1]
#: RigCalibrationRun.timings keys (and write_run), with the label of their row
STAGES = {
    "scene_features": "scene pairs + SIFT keypoints (beside the intrinsics)",
    "detection": "board detection, both cameras",
    "intrinsic_solves": "intrinsic solves, model auto (both cameras at once)",
    "joint_refinement": "joint refinement",
    "homography": "homography stage (extrinsics, SIFT fit, choice, R0, uncertainty)",
    "total": "run_calibration",
    "write_run": "write_run (exports, metrics, report, files)",
}


def calibrate_once(cap: Capture, cache: Path) -> tuple[dict[str, float], float]:
    """One whole calibrate (run + files written); (seconds per stage, total seconds)."""
    with tempfile.TemporaryDirectory(prefix="dualcam-calspeed-out-") as out:
        run = run_calibration(cap, cache, "bench")
        t0 = time.perf_counter()
        write_run(run, Path(out) / "run", cache_dir=cache)
        stages = {**run.timings, "write_run": time.perf_counter() - t0}
    return stages, stages["total"] + stages["write_run"]


def plain_script(cap: Capture) -> float:
    """Seconds of the plain OpenCV script (module docstring) on ``cap``."""
    t0 = time.perf_counter()
    target = dataclasses.asdict(cap.rig.target)
    cams = {}
    for cam, model in (("narrow", "opencv-radtan"), ("wide", "opencv-fisheye")):
        images = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in cap.boards[cam])
        views = bl.plain_views((bl.plain_corners(img, target) for img in images), target)
        cams[cam] = bl.plain_calibration(views, model, cap.image_size(cam), bl.NOMINAL_HFOV_DEG[cam])
    pairs = [(cv2.imread(str(p.narrow), cv2.IMREAD_GRAYSCALE), cv2.imread(str(p.wide), cv2.IMREAD_GRAYSCALE))
             for p in cap.scene]
    bl.plain_homography(cams["narrow"], cams["wide"], pairs)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("capture", nargs="?", default=str(ROOT / "sample_captures" / "dualcam-sim"))
    ap.add_argument("--repeats", type=int, default=2, help="runs of each; the best is printed")
    a = ap.parse_args()
    load = os.getloadavg()[0]
    cap = load_capture(a.capture)
    n_img = {cam: len(cap.boards[cam]) for cam in ("narrow", "wide")}
    header = (f"capture {results.relative(a.capture)}: {n_img['narrow']} + {n_img['wide']} board images, "
              f"{len(cap.scene)} scene pairs; cv2 threads {cv2.getNumThreads()}")
    print(header)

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
    tc, tw = best["cold"][1], best["warm"][1]
    rows = [[label, best["cold"][0].get(key), best["warm"][0].get(key)] for key, label in STAGES.items()]
    rows += [["calibrate total", tc, tw],
             ["plain OpenCV script (same process, same capture)", base, base],
             ["ratio ours / plain OpenCV", tc / base, tw / base]]
    tables = [results.table("", [("stage", ""), ("cold s", ".2f"), ("warm s", ".2f")], rows)]
    met = {True: "met", False: "MISSED"}
    notes = [header,
             f"targets: cold <= 12 s ({met[tc <= 12]}), warm <= 6 s ({met[tw <= 6]}), "
             f"cold <= 3x plain ({met[tc <= 3 * base]})",
             f"best of {a.repeats}"]
    results.show(tables, notes)
    results.write("calibrate_speed", "Whole `calibrate`, per stage", results.about(__doc__),
                  tables, notes, data={"cold": best["cold"][0], "warm": best["warm"][0], "plain_s": plain},
                  load_before=load)


if __name__ == "__main__":
    main()
