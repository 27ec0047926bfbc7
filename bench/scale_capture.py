"""Scale: detection and the intrinsics solve on 500 board images per camera, against 50.

    python bench/scale_capture.py [--images 500] [--baseline 50]

The capture is generated (under ``$DUALCAM_BENCH_WORK``, made once): ten board instants
rendered by ``simulate`` (seed 601, supersample 1), then copies under distinct stems, each the
view of the camera turned about its centre by a random rotation of up to 3 deg (an exact remap
through the true lens model, on an 8 px grid interpolated bilinearly: a new, consistent board
pose) with fresh sensor noise (1.5 DN) and JPEG 92, so detection does real work on every image
and the solve sees one real camera. The rotation of copy k is drawn from seed [601, camera, k].

Every measurement runs in a child process of its own, so that its peak memory (VmHWM, which
includes the ~100 MB of imported libraries) is its own: detection with the cache off and the
default thread pool (ms per image; CPU time over wall time, 2.0 = both cores busy), then
``calibrate_intrinsics`` with the camera's model forced. Baseline: the same on the first 50
images, in the same run; the ratio column is 500 / 50. Detection with one worker on the
baseline images shows what the threads add.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import results
import yaml
from common import WORK, rendered_capture, truth

from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.poses import rotation_from_rotvec

SEED = 601
MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}
GRID_PX = 8


def _hwm_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _rotation_map(camera: CameraModel, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps of the camera turned by R (new_from_old) about its centre."""
    w, h = camera.image_size
    gx, gy = np.meshgrid(np.arange(0, w + GRID_PX, GRID_PX, dtype=np.float64),
                         np.arange(0, h + GRID_PX, GRID_PX, dtype=np.float64))
    rays_new = camera.unproject(np.stack([gx.ravel(), gy.ravel()], axis=1))
    src = camera.project(rays_new @ R)  # old-frame rays: R^T applied to each row
    src[~np.all(np.isfinite(src), axis=1)] = -1000.0
    mx = src[:, 0].reshape(gx.shape).astype(np.float32)
    my = src[:, 1].reshape(gx.shape).astype(np.float32)
    # pixel (x, y) interpolates the nodes around (x, y) / GRID_PX: a remap of the coarse maps
    # (x / 8 is a multiple of 1/32, remap's weight step, so the interpolation is exact)
    fx, fy = np.meshgrid(np.arange(w, dtype=np.float32) / GRID_PX,
                         np.arange(h, dtype=np.float32) / GRID_PX)
    return cv2.remap(mx, fx, fy, cv2.INTER_LINEAR), cv2.remap(my, fx, fy, cv2.INTER_LINEAR)


def scale_capture(n_images: int) -> Path:
    """The generated capture of ``n_images`` per camera (made once under WORK)."""
    out = WORK / f"scale-seed{SEED}-{n_images}"
    if (out / "rig.yaml").exists():
        return out
    src = rendered_capture(SEED, n_boards=10, supersample=1)
    rig, _ = truth(src)
    tmp = out.with_name(out.name + ".partial")
    for cam_index, cam in enumerate(("narrow", "wide")):
        camera = rig.camera(cam)
        sources = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                   for p in sorted((src / "boards" / cam).iterdir())]
        folder = tmp / "boards" / cam
        folder.mkdir(parents=True, exist_ok=True)
        for k in range(n_images):
            rng = np.random.default_rng([SEED, cam_index, k])
            axis = rng.normal(size=3)
            angle = np.radians(rng.uniform(0.0, 3.0))
            R = rotation_from_rotvec(angle * axis / np.linalg.norm(axis))[0]
            mx, my = _rotation_map(camera, R)
            img = sources[k % len(sources)]
            bg = float(np.median(img))
            warped = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=bg).astype(np.float32)
            noisy = np.clip(warped + rng.normal(0.0, 1.5, warped.shape), 0, 255).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 92])
            assert ok
            (folder / f"{k:04d}.jpg").write_bytes(buf.tobytes())
    rig_yaml = yaml.safe_load((src / "rig.yaml").read_text())
    rig_yaml["name"] = f"scale-{n_images}"
    (tmp / "rig.yaml").write_text(yaml.safe_dump(rig_yaml, sort_keys=False))
    tmp.rename(out)
    return out


def child(capture: Path, cam: str, n: int, workers: int | None, solve: bool) -> None:
    """One measurement in this (fresh) process; prints a JSON line."""
    from dualcam_calib.calib.detect import detect_images
    from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
    from dualcam_calib.io.capture import load_capture

    cap = load_capture(capture)
    paths = cap.boards[cam][:n]
    size = cap.image_size(cam)
    hwm_start = _hwm_mb()
    w0, c0 = time.perf_counter(), time.process_time()
    dets = detect_images(paths, cap.rig.target, None, workers=workers)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    row = {"camera": cam, "images": len(paths), "found": sum(d.found for d in dets),
           "detect_s": wall, "ms_per_image": 1000 * wall / len(paths), "cpu_over_wall": cpu / wall,
           "hwm_start_mb": hwm_start, "hwm_detect_mb": _hwm_mb()}
    if solve:
        t0 = time.perf_counter()
        res = calibrate_intrinsics(dets, size, IntrinsicsOptions(model=MODELS[cam]))
        row.update({"solve_s": time.perf_counter() - t0, "hwm_mb": _hwm_mb(), "rms_px": res.rms_px,
                    "views_used": int(res.fit.view_used.sum())})
    print(json.dumps(row))


def _run_child(capture: Path, cam: str, n: int, workers: int | None = None, solve: bool = True) -> dict:
    args = [sys.executable, __file__, "--child", str(capture), cam, str(n), str(workers or 0),
            str(int(solve))]
    out = subprocess.run(args, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=500)
    parser.add_argument("--baseline", type=int, default=50)
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    a = parser.parse_args()
    if a.child:
        capture, cam, n, workers, solve = a.child
        child(Path(capture), cam, int(n), int(workers) or None, bool(int(solve)))
        return
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    capture = scale_capture(a.images)
    header = (f"capture {capture.name} ({a.images} images per camera; {time.perf_counter() - t0:.0f} s to "
              f"make or find); cv2 threads {cv2.getNumThreads()}")
    print(header)
    rows, found = [], {}
    for cam in MODELS:
        one = _run_child(capture, cam, a.baseline, workers=1, solve=False)
        rows.append([cam, one["images"], one["found"], one["ms_per_image"], one["cpu_over_wall"],
                     one["hwm_detect_mb"], None, None, None, None, "detection, 1 worker"])
        for n in (a.baseline, a.images):
            r = found[cam, n] = _run_child(capture, cam, n)
            rows.append([cam, r["images"], r["found"], r["ms_per_image"], r["cpu_over_wall"],
                         r["hwm_detect_mb"], r["solve_s"], r["hwm_mb"], r["rms_px"], r["views_used"], ""])
        b, s = found[cam, a.baseline], found[cam, a.images]
        ratios = [s[k] / b[k] for k in ("ms_per_image", "hwm_detect_mb", "solve_s", "hwm_mb")]
        rows.append([cam, "ratio", None, *(f"{x:.2f}" for x in ratios[:1]), None,
                     *(f"{x:.2f}" for x in ratios[1:]), None, None,
                     f"threads vs 1 worker: {one['ms_per_image'] / b['ms_per_image']:.2f}x"])
    columns = [("camera", ""), ("images", ""), ("found", ""), ("ms/image", ".1f"), ("cpu/wall", ".2f"),
               ("peak MB detect", ".0f"), ("solve s", ".1f"), ("peak MB", ".0f"), ("rms px", ".3f"),
               ("views", ""), ("note", "")]
    tables = [results.table("", columns, rows)]
    results.show(tables)
    results.write("scale_capture", "Scale: 500 board images per camera", results.about(__doc__), tables,
                  [header], load_before=load)


if __name__ == "__main__":
    main()
