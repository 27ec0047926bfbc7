"""Speed of mapping + fusing one frame pair (30 narrow, 30 wide boxes), against plain Python in the same run.

    python bench/fusion_speed.py [REPEATS]

One core (threadpoolctl + ``cv2.setNumThreads(1)``), median over REPEATS (default 200) runs.
The frame: rig seed 0, plane at 25 m; 30 narrow boxes (20 anywhere in the narrow image, 10
cut by its edge); 30 wide boxes: 15 jittered copies of mapped interior narrow boxes (inside
R0), 5 grown copies of mapped edge boxes (straddling R0's border: the whole object), 10
random elsewhere in the wide image.

Ours: what the detector runtime does, ``RigCalibration.load(calib.yaml)`` (the default: a lookup
table within 0.0005 px; and ``lookup_table=False``: the exact chain), then per frame pair
``cal.fuse(narrow, wide)`` (``map_boxes`` + ``fuse``); "size": ``cal.fuse(narrow, wide,
object_height_m=0.3)``, each narrow box at the depth its height gives. Baseline: what a
straightforward implementation does box by box in Python: each outline point mapped on its
own with ``map_narrow_to_wide``, containment by point-in-polygon and segment-box tests,
``G = R0 & box`` and ``G & narrow box`` by Sutherland-Hodgman on lists, shoelace areas.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import results
from common import median_s
from threadpoolctl import threadpool_limits

from dualcam_calib.calib.region import region_r0
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.runtime.fusion import fuse
from dualcam_calib.runtime.mapping import map_boxes, map_narrow_to_wide
from dualcam_calib.sim.render import make_rig

SAMPLES = 8
ZETA = 0.5


# ------------------------------------------------------------------ the frame
def make_frame(seed: int = 0):
    rig = make_rig(seed)
    H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
    rng = np.random.default_rng(seed)
    w, h = rig.narrow.width - 0.5, rig.narrow.height - 0.5
    p0 = rng.uniform([0, 0], [w - 160, h - 160], (20, 2))
    interior = np.concatenate([p0, p0 + rng.uniform(20, 150, (20, 2))], axis=1)
    edge = []
    for k in range(10):  # cut by the left, top, right, bottom edge in turn
        size = rng.uniform(30, 120, 2)
        x, y = rng.uniform(0, w - size[0]), rng.uniform(0, h - size[1])
        b = np.array([x, y, x + size[0], y + size[1]])
        side = k % 4
        if side == 0:
            b[[0, 2]] = [-0.5, -0.5 + size[0] / 2]
        elif side == 1:
            b[[1, 3]] = [-0.5, -0.5 + size[1] / 2]
        elif side == 2:
            b[[0, 2]] = [w - size[0] / 2, w]
        else:
            b[[1, 3]] = [h - size[1] / 2, h]
        edge.append(b)
    narrow = np.concatenate([interior, np.array(edge)])
    mapped = map_boxes(rig.narrow, rig.wide, H, narrow, SAMPLES)
    inside = mapped[:15] + rng.normal(0, 1.5, (15, 4))
    grown = mapped[20:25].copy()
    size = grown[:, 2:] - grown[:, :2]
    grown[:, :2] -= 0.1 * size
    grown[:, 2:] += 0.1 * size
    q0 = rng.uniform([0, 0], [rig.wide.width - 100, rig.wide.height - 100], (10, 2))
    other = np.concatenate([q0, q0 + rng.uniform(15, 90, (10, 2))], axis=1)
    wide = np.concatenate([inside, grown, other])
    lo, hi = np.minimum(wide[:, :2], wide[:, 2:]), np.maximum(wide[:, :2], wide[:, 2:])
    return rig, H, narrow, np.concatenate([lo, hi], axis=1)


# ------------------------------------------------------------------ plain-Python baseline
def _in_poly(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    inside = False
    n = len(poly)
    for k in range(n):
        (ax, ay), (bx, by) = poly[k], poly[(k + 1) % n]
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            inside = not inside
    return inside


def _segment_meets_open_box(ax, ay, bx, by, x0, y0, x1, y1) -> bool:
    """Liang-Barsky against the open box."""
    t0, t1 = 0.0, 1.0
    for p, q in ((-(bx - ax), ax - x0), (bx - ax, x1 - ax), (-(by - ay), ay - y0), (by - ay, y1 - ay)):
        if p == 0:
            if q <= 0:
                return False
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
    return t0 < t1


def _box_in_poly(b, poly) -> bool:
    x0, y0, x1, y1 = b
    n = len(poly)
    for k in range(n):
        (ax, ay), (bx, by) = poly[k], poly[(k + 1) % n]
        if _segment_meets_open_box(ax, ay, bx, by, x0, y0, x1, y1):
            return False
    return _in_poly(0.5 * (x0 + x1), 0.5 * (y0 + y1), poly)


def _clip(poly, x0, y0, x1, y1):
    for axis, value, keep_above in ((0, x0, True), (0, x1, False), (1, y0, True), (1, y1, False)):
        out = []
        n = len(poly)
        for k in range(n):
            p, q = poly[k], poly[(k + 1) % n]
            pin = p[axis] >= value if keep_above else p[axis] <= value
            qin = q[axis] >= value if keep_above else q[axis] <= value
            if pin != qin:
                t = (value - p[axis]) / (q[axis] - p[axis])
                hit = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]
                hit[axis] = value
                out.append(tuple(hit))
            if qin:
                out.append(q)
        poly = out
        if not poly:
            break
    return poly


def _area(poly) -> float:
    n = len(poly)
    return abs(0.5 * sum(poly[k][0] * poly[(k + 1) % n][1] - poly[(k + 1) % n][0] * poly[k][1]
                         for k in range(n)))


def baseline_map(rig, H, boxes):
    out = []
    for x0, y0, x1, y1 in boxes.tolist():
        pts = []
        for k in range(SAMPLES):
            t = k / SAMPLES
            pts += [(x0 + t * (x1 - x0), y0), (x1, y0 + t * (y1 - y0)), (x1 - t * (x1 - x0), y1),
                    (x0, y1 - t * (y1 - y0))]
        mapped = [map_narrow_to_wide(rig.narrow, rig.wide, H, np.array([p]))[0] for p in pts]
        xs, ys = [float(m[0]) for m in mapped], [float(m[1]) for m in mapped]
        out.append([min(xs), min(ys), max(xs), max(ys)])
    return np.array(out)


def baseline_fuse(mapped, wide, poly):
    poly = [tuple(p) for p in poly.tolist()]
    nb, wb = mapped.tolist(), wide.tolist()
    keep_w = [not _box_in_poly(b, poly) for b in wb]
    keep_n = [True] * len(nb)
    for j, bj in enumerate(wb):
        if not keep_w[j]:
            continue
        G = _clip(poly, *bj)
        g = _area(G) if len(G) >= 3 else 0.0
        for i, bi in enumerate(nb):
            if not keep_n[i]:
                continue
            inter_poly = _clip(G, *bi) if G else []
            inter = _area(inter_poly) if len(inter_poly) >= 3 else 0.0
            union = (bi[2] - bi[0]) * (bi[3] - bi[1]) + g - inter
            if union > 0 and inter / union >= ZETA:
                keep_n[i] = False
    return [i for i, k in enumerate(keep_n) if k], [j for j, k in enumerate(keep_w) if k]


# ------------------------------------------------------------------ timing
def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    load = os.getloadavg()[0]
    cv2.setNumThreads(1)
    with threadpool_limits(1), tempfile.TemporaryDirectory(prefix="dualcam-fusion-") as tmp:
        rig, H, narrow, wide = make_frame()
        region = region_r0(rig.narrow, rig.wide, H)
        path = Path(tmp) / "calib.yaml"
        path.write_text(CalibrationFile("bench", "2026-01-01T00:00:00+00:00", "bench", rig.narrow,
                                        rig.wide, H, region, ZETA, rig.R_wide_from_narrow,
                                        rig.t_wide_from_narrow_m).dumps())
        # what the detector runtime does: load calib.yaml (default: with a lookup table), then
        # per frame pair cal.fuse(narrow boxes, wide boxes) = map_boxes + fuse
        t_load = median_s(lambda: RigCalibration.load(path), max(5, repeats // 20))
        t_load_exact = median_s(lambda: RigCalibration.load(path, lookup_table=False),
                                max(5, repeats // 20))
        cal, cal_exact = RigCalibration.load(path), RigCalibration.load(path, lookup_table=False)
        lut = cal.lut
        mapped = map_boxes(rig.narrow, rig.wide, H, narrow, SAMPLES)
        mapped_lut = cal.map_boxes(narrow)
        base_mapped = baseline_map(rig, H, narrow)
        base_n, base_w = baseline_fuse(base_mapped, wide, region.polygon_px)
        agree = all(
            (r.index[r.source == 0].tolist(), r.index[r.source == 1].tolist()) == (base_n, base_w)
            for r in (cal.fuse(narrow, wide), cal_exact.fuse(narrow, wide))
        )
        notes = [f"R0 {region.polygon_px.shape[0]} vertices; narrow 30 boxes, wide 30 boxes; one core; "
                 f"median of {repeats}",
                 f"default load: lookup table {lut.shape[0]}x{lut.shape[1]} nodes, step "
                 f"{lut.step_px:.1f} px, max_error_px {lut.max_error_px:.2e}",
                 f"mapped boxes: |exact - baseline| max {np.abs(mapped - base_mapped).max():.1e} px, "
                 f"|default - exact| max {np.abs(mapped_lut - mapped).max():.1e} px",
                 f"kept: narrow {len(base_n)}/30, wide {len(base_w)}/30; "
                 f"ours (default and exact) == baseline: {agree}"]
        print("\n".join(notes))

        t_base_map = median_s(lambda: baseline_map(rig, H, narrow), max(5, repeats // 10))
        t_base_fuse = median_s(lambda: baseline_fuse(mapped, wide, region.polygon_px),
                               max(5, repeats // 10))
        steps = [
            ("map (default load)", lambda: cal.map_boxes(narrow), t_base_map),
            ("map (exact chain)", lambda: cal_exact.map_boxes(narrow), t_base_map),
            ("fuse", lambda: fuse(mapped, wide, region, ZETA), t_base_fuse),
            ("map + fuse (default)", lambda: cal.fuse(narrow, wide), t_base_map + t_base_fuse),
            ("map + fuse (exact)", lambda: cal_exact.fuse(narrow, wide), t_base_map + t_base_fuse),
            # each narrow box at the depth its height gives (a 0.3 m object), through the depth tables
            ("map + fuse (size)", lambda: cal.fuse(narrow, wide, object_height_m=0.3),
             t_base_map + t_base_fuse),
        ]
        cal.depth_lut()  # built on first use: not part of a frame's time
        rows, times = [], {}
        for name, fn, tb in steps:
            times[name] = t = median_s(fn, repeats)
            rows.append([name, t * 1e6, tb * 1e6, tb / t])
        rows += [["load (default)", t_load * 1e6, None, None],
                 ["load (exact chain)", t_load_exact * 1e6, None, None]]
    mf = times["map + fuse (default)"]
    notes.append(f"targets: map + fuse <= 100 us ({'met' if mf <= 100e-6 else 'MISSED'}: {mf * 1e6:.0f} us), "
                 f"load <= 0.2 s ({'met' if t_load <= 0.2 else 'MISSED'}: {t_load:.3f} s)")
    columns = [("step", ""), ("ours us", ".1f"), ("baseline us", ".1f"), ("base/ours", ".1f")]
    tables = [results.table("", columns, rows)]
    results.show(tables, notes[-1:])
    results.write("fusion_speed", "Runtime mapping and fusion", results.about(__doc__), tables, notes,
                  load_before=load)


if __name__ == "__main__":
    main()
