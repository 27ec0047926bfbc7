"""Box mapping and fusion of traffic lights at 20-200 m: scene-plane H, best-depth H, size prior.

    python bench/depth_mapping.py [--work DIR]

Rigs from both renderers, each rendered small (16 board instants, 1 scene pair at ~25 m) under
WORK (default ``/tmp/dualcam-bench/depth``) and calibrated by ``run_calibration`` (what
``calibrate`` runs): ``simulate`` seeds 21 and 5, rigsim seeds 31 and 12 (the second with
rigsim's strong-distortion lenses). Truth comes from ``sweep_lib.load_truth`` (the renderers'
ground truth through OpenCV's own projection, not the project's camera code).

Lights are upright rectangles 0.3 m tall and 0.12 m wide facing the narrow camera (the
issue's traffic-light housing), at depths drawn even in 1/Z within each band. Methods, each a
mapping of the narrow box (bbox of the projected light):
  scene-plane H   the SIFT homography of the scene pairs (what calib.yaml carried before)
  best-depth H    the homography calib.yaml carries now (plane at the best depth)
  size exact      ``object_height_m=0.3``: each box at the depth its height gives
  size +-20%      the prior 0.36 m and 0.24 m (a light 20% smaller / larger than assumed)
Mapping error: the largest corner distance between the mapped box and the bbox of the true wide
pixels of the narrow box's outline at the light's depth (200 lights per band anywhere in the
narrow view). Fusion (Algorithm 1, zeta 0.5, the calibration's R0 for that H): frames of three
lights 0.5 m apart straddling the narrow frame's border (narrow boxes clipped to the image, wide
boxes whole), 100 frames per band; per light, exactly one box kept is right, two is a duplicate
(wrongly kept), none is wrongly dropped. The baseline of the ratio columns is scene-plane H, run
in the same process.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import results
import sweep_lib as sl

from dualcam_calib.calib.region import region_r0
from dualcam_calib.geometry.boxes import box_outline
from dualcam_calib.io.capture import load_capture
from dualcam_calib.pipeline.calibrate import run_calibration
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.sim.render import SimOptions, write_capture

BANDS = ((20.0, 30.0), (30.0, 50.0), (50.0, 100.0), (100.0, 200.0))
HEIGHT_M, WIDTH_M = 0.3, 0.12
METHODS = ("scene-plane H", "best-depth H", "size exact", "size +20%", "size -20%")
PRIOR = {"size exact": HEIGHT_M, "size +20%": 1.2 * HEIGHT_M, "size -20%": 0.8 * HEIGHT_M}
RIGS = (("simulate", 21, ()), ("simulate", 5, ()), ("rigsim", 31, ()),
        ("rigsim", 12, ("--narrow-dist=-0.26,0.31,-0.0006,0.0009,-0.12",)))


def capture(work: Path, kind: str, seed: int, extra: tuple[str, ...]) -> Path:
    out = work / f"{kind}-{seed}"
    if (out / "rig.yaml").exists():
        return out
    if kind == "simulate":
        write_capture(out, SimOptions(seed=seed, n_boards=16, n_scenes=1, supersample=1))
    else:
        subprocess.run([sys.executable, str(sl.RIGSIM_DIR / "render.py"), str(out), "--seed", str(seed),
                        "--far", "10", "--near", "6", "--scenes", "1", "--supersample", "1", *extra],
                       check=True, capture_output=True)
    return out


def rays(lens: sl.Lens, px: np.ndarray) -> np.ndarray:
    n = lens.undistort(px)
    return np.concatenate([n, np.ones((len(n), 1))], axis=1)


def light_outline(centre: np.ndarray) -> np.ndarray:
    """(L, 64, 3) outline points of lights centred at ``centre`` (L, 3), narrow frame."""
    u = np.linspace(-0.5, 0.5, 17)[:-1]
    ox = np.concatenate([u, np.full(16, 0.5), -u, np.full(16, -0.5)]) * WIDTH_M
    oy = np.concatenate([np.full(16, -0.5), u, np.full(16, 0.5), -u]) * HEIGHT_M
    return centre[:, None, :] + np.stack([ox, oy, np.zeros(64)], axis=1)[None]


def bbox(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p.min(axis=1), p.max(axis=1)], axis=1)


def wide_px(truth: sl.Truth, X: np.ndarray) -> np.ndarray:
    return truth.wide.project(X @ truth.R_wide_from_narrow.T + truth.t_wide_from_narrow_m)


def mapping_errors(cals: dict[str, RigCalibration], truth: sl.Truth, rng: np.random.Generator,
                   n: int = 200) -> dict[str, list[dict[str, float]]]:
    W, H = truth.image_size
    out: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    for z0, z1 in BANDS:
        z = 1.0 / rng.uniform(1.0 / z1, 1.0 / z0, n)
        c = rng.uniform([40.0, 40.0], [W - 40.0, H - 40.0], (n, 2))
        X = light_outline(rays(truth.narrow, c) * z[:, None])
        nb = bbox(truth.narrow.project(X.reshape(-1, 3)).reshape(n, 64, 2))
        outline = box_outline(nb, 8)  # (n, 32, 2)
        Xo = rays(truth.narrow, outline.reshape(-1, 2)) * np.repeat(z, 32)[:, None]
        want = bbox(wide_px(truth, Xo).reshape(n, 32, 2))
        for m in METHODS:
            cal = cals["best-depth H"] if m in PRIOR else cals[m]
            got = cal.map_boxes(nb, object_height_m=PRIOR[m]) if m in PRIOR else cal.map_boxes(nb)
            e = np.abs(got - want).max(axis=1)
            out[m].append({"band_m": [z0, z1], "p50_px": float(np.median(e)),
                           "p95_px": float(np.percentile(e, 95)), "max_px": float(e.max())})
    return out


def fusion_outcomes(cals: dict[str, RigCalibration], truth: sl.Truth, rng: np.random.Generator,
                    frames: int = 100) -> dict[str, list[dict[str, float]]]:
    W, H = truth.image_size
    out: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    for z0, z1 in BANDS:
        counts = {m: {"right": 0, "wrongly_kept": 0, "wrongly_dropped": 0} for m in METHODS}
        for _ in range(frames):
            z = 1.0 / rng.uniform(1.0 / z1, 1.0 / z0)
            # a cluster centred on a random point of the narrow border, pushed out by up to half a light
            side = rng.integers(4)
            s = rng.uniform(0.1, 0.9)
            edge = [(s * W, -0.5), (W - 0.5, s * H), (s * W, H - 0.5), (-0.5, s * H)][side]
            centre = rays(truth.narrow, np.array([edge])) * z
            # across the border: one light mostly in, one cut, one mostly out (jittered)
            normal = np.array([0.0, 0.5, 0.0]) if side in (0, 2) else np.array([0.5, 0.0, 0.0])
            offsets = np.array([-1.0, 0.0, 1.0])[:, None] * normal
            offsets = offsets + rng.uniform(-0.15, 0.15, (3, 3)) * np.array([1.0, 1.0, 0.0])
            X = light_outline(centre + offsets)
            pn = truth.narrow.project(X.reshape(-1, 3)).reshape(3, 64, 2)
            pw = wide_px(truth, X.reshape(-1, 3)).reshape(3, 64, 2)
            nb = bbox(pn)
            nb[:, [0, 2]] = np.clip(nb[:, [0, 2]], -0.5, W - 0.5)
            nb[:, [1, 3]] = np.clip(nb[:, [1, 3]], -0.5, H - 0.5)
            seen = (nb[:, 2] - nb[:, 0] > 0.5) & (nb[:, 3] - nb[:, 1] > 0.5)
            if not seen.any():
                continue
            idx = seen.nonzero()[0]
            wb = bbox(pw)
            for m in METHODS:
                cal = cals["best-depth H"] if m in PRIOR else cals[m]
                res = cal.fuse(nb[idx], wb, object_height_m=PRIOR.get(m))
                kept = np.zeros(3, int)
                np.add.at(kept, idx[res.index[res.source == 0]], 1)
                np.add.at(kept, res.index[res.source == 1], 1)
                for k in idx:  # lights the narrow camera saw (part of)
                    key = {1: "right", 0: "wrongly_dropped"}.get(int(kept[k]), "wrongly_kept")
                    counts[m][key] += 1
        for m in METHODS:
            out[m].append({"band_m": [z0, z1], **counts[m]})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/dualcam-bench/depth"))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    rigs, tables = {}, []
    bands = [f"{a:g}-{b:g} m" for a, b in BANDS]
    for kind, seed, extra in RIGS:
        if kind == "rigsim" and not (sl.RIGSIM_DIR / "render.py").exists():
            print(f"{kind} {seed}: rigsim not present, skipped")
            continue
        cap = capture(args.work, kind, seed, extra)
        run = run_calibration(load_capture(cap, require_scene=True), args.work / "cache",
                              "2026-01-01T00:00:00+00:00")
        cal_file = run.calibration
        sift = run.homography.result.H_wide_from_narrow
        scene = dataclasses.replace(cal_file, H_wide_from_narrow=sift,
                                    region=region_r0(cal_file.narrow, cal_file.wide, sift))
        cals = {}
        for name, f in (("scene-plane H", scene), ("best-depth H", cal_file)):
            path = args.work / f"{kind}-{seed}-{name.split()[0]}.yaml"
            path.write_text(f.dumps())
            cals[name] = RigCalibration.load(path)
        truth = sl.load_truth(cap)
        rng = np.random.default_rng(seed)
        maps = mapping_errors(cals, truth, rng)
        fus = fusion_outcomes(cals, truth, rng)
        key = f"{kind} {seed}"
        source = cal_file.quality.get("homography_source")
        rigs[key] = {"homography_source": source, "mapping": maps, "fusion": fus}
        title = (f"{key}: calib.yaml writes {source} (plane "
                 f"{cal_file.quality.get('homography_plane_depth_m', float('nan')):.1f} m)")
        columns = [("method", "")] + [(b, "") for b in bands]
        base = [r["max_px"] for r in maps["scene-plane H"]]
        rows = [[m, *(f"{r['p95_px']:.3f} / {r['max_px']:.3f} ({r['max_px'] / b:.2f})"
                      for r, b in zip(maps[m], base, strict=True))] for m in METHODS]
        tables.append(results.table(f"{title}; box mapping error, max corner px: p95 / max per depth band "
                                    "(ratio of max to scene-plane H)", columns, rows))
        rows = [[m, *(f"{r['right']}/{r['wrongly_kept']}/{r['wrongly_dropped']}" for r in fus[m])]
                for m in METHODS]
        tables.append(results.table(f"{key}: fusion per light (right / wrongly kept / wrongly dropped) per "
                                    "depth band", columns, rows))
        results.show(tables[-2:])
    results.write("depth_mapping", "Depth: the homography written and box mapping at every depth",
                  results.about(__doc__), tables, data={"rigs": rigs}, load_before=load)


if __name__ == "__main__":
    main()
