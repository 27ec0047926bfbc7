"""The C++ runtime (``dualcam_runtime.hpp``, -O2) against the Python runtime in the same run.

    python bench/cpp_runtime.py [REPEATS]

The frame pair of ``bench/fusion_speed.py`` (rig seed 0, plane at 25 m; 30 narrow boxes, 20
anywhere in the narrow image and 10 cut by its edge; 30 wide boxes, 15 jittered copies of
mapped narrow boxes inside R0, 5 grown copies straddling its border, 10 elsewhere) and its
calib.yaml. C++: ``bench/cpp/runtime_bench.cpp``, compiled here with ``g++ -std=c++17 -O2``
(single-threaded); Python: ``RigCalibration`` on one core (threadpoolctl and
``cv2.setNumThreads(1)``). Each time is a median over REPEATS runs (default 300; the C++ runs
of 10 calls each). "default" is what ``load`` gives by default in both runtimes, the bicubic
lookup table within 0.0005 px; "exact" the exact chain for every point. Per point: 20,000
random pixels of the narrow image. "size": each narrow box at the depth its 0.3 m height gives
(Python through its depth tables, C++ by the exact chain at that depth). Both runtimes must
keep the same boxes.

Per point by lens pairing: the same rig (seed 0) and points with the narrow and wide lenses
replaced by the other models (``make_rig``'s ``narrow_distortion``, ``wide_tangential``,
``wide_thin_prism``; the coefficients of tests/pairings.py), the exact chain in both runtimes and
the C++ default (table); the mapping undistorts with the narrow model (Newton) and distorts with
the wide one (closed form).

Targets (issue 29): map + fuse <= 20 us per frame pair on one core, >= 25x the Python runtime
and >= 50x the DualCam authors' ~1 ms fusion; per point <= 0.2 us; load <= 50 ms.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

# this checkout's package and header (the ones its commit names), not an installed copy's
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import results
from common import median_s
from fusion_speed import ZETA, make_frame
from threadpoolctl import threadpool_limits

from dualcam_calib.calib.region import region_r0
from dualcam_calib.runtime import RigCalibration, cpp_include_dir
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.runtime.fusion import fuse
from dualcam_calib.runtime.mapping import map_narrow_to_wide
from dualcam_calib.sim.render import RigTruth, make_rig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PAPER_US = 1000.0  # the DualCam authors' fusion per frame pair
RATIONAL = (-0.12, 0.09, 0.0005, -0.0003, 0.0, 0.02, -0.01, 0.003)
THINPRISM = (*RATIONAL, 4e-3, -1e-3, -2.5e-3, 6e-3)
TILTED = (*RATIONAL, 3e-3, -1.5e-3, -2e-3, 1e-3, 0.006, -0.004)
#: lens pairing -> make_rig's lens options (tests/pairings.py's coefficients)
LENS_PAIRINGS: dict[str, dict[str, Any]] = {
    "opencv-radtan x opencv-fisheye": {},
    "opencv-rational x opencv-fisheye": {"narrow_distortion": RATIONAL},
    "opencv-thinprism x opencv-fisheye": {"narrow_distortion": THINPRISM},
    "opencv-tilted x opencv-fisheye": {"narrow_distortion": TILTED},
    "opencv-tilted x fisheye-radtan-thinprism": {"narrow_distortion": TILTED,
                                                 "wide_tangential": (1.5e-4, -1e-4),
                                                 "wide_thin_prism": (1e-4, -5e-5, -1.2e-4, 4e-5)},
}


def compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if not cxx:
        sys.exit("no C++ compiler: install g++")
    return cxx


def cpp_times(folder: Path, calib: Path, frame: Path, repeats: int) -> dict[str, Any]:
    """Compile bench/cpp/runtime_bench.cpp with -O2 and run it: its JSON (microseconds)."""
    exe = folder / "runtime_bench"
    subprocess.run([compiler(), "-std=c++17", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{cpp_include_dir()}",
                    str(HERE / "cpp" / "runtime_bench.cpp"), "-o", str(exe)], check=True)
    out = subprocess.run([str(exe), str(calib), str(frame), str(repeats)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


def write_calib(path: Path, rig: RigTruth, H: np.ndarray) -> Path:
    path.write_text(CalibrationFile("bench", "2026-01-01T00:00:00+00:00", "bench", rig.narrow, rig.wide, H,
                                    region_r0(rig.narrow, rig.wide, H), ZETA, rig.R_wide_from_narrow,
                                    rig.t_wide_from_narrow_m).dumps())
    return path


def lens_pairing_times(folder: Path, exe: Path, points: np.ndarray, repeats: int) -> list[dict[str, Any]]:
    """Per-point times of every lens pairing (LENS_PAIRINGS): C++ exact chain and table, Python
    exact chain, microseconds."""
    pts = folder / "points.txt"
    pts.write_text(" ".join(map(repr, [points.shape[0], *points.ravel().tolist()])) + "\n")
    out = []
    for k, (name, options) in enumerate(LENS_PAIRINGS.items()):
        rig = make_rig(0, **options)
        H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), 25.0)
        path = write_calib(folder / f"lens{k}.yaml", rig, H)
        run = subprocess.run([str(exe), "points", str(path), str(pts), str(repeats)], capture_output=True,
                             text=True, check=True)
        cpp = json.loads(run.stdout)
        n, w = rig.narrow, rig.wide
        py = median_s(lambda n=n, w=w, H=H: map_narrow_to_wide(n, w, H, points), max(5, repeats // 30))
        out.append({"pairing": name, "narrow": n.model, "wide": w.model,
                    "cpp_exact_us": cpp["point_exact_us"], "cpp_lut_us": cpp["point_lut_us"],
                    "python_exact_us": py * 1e6 / points.shape[0],
                    "lut_max_error_px": cpp["lut_max_error_px"]})
    return out


def python_times(path: Path, narrow: np.ndarray, wide: np.ndarray, points: np.ndarray,
                 repeats: int) -> tuple[dict[str, float], dict[str, list[list[int]]]]:
    """Microseconds per step of the Python runtime, and the boxes it keeps ([source, index])."""
    cal, exact = RigCalibration.load(path), RigCalibration.load(path, lookup_table=False)
    c = cal.calibration
    mapped = cal.map_boxes(narrow)
    cal.depth_lut()  # built on first use: not part of a frame's time
    few, fewer = max(5, repeats // 10), max(5, repeats // 30)
    seconds = {
        "load": median_s(lambda: RigCalibration.load(path), max(5, repeats // 20)),
        "load_exact": median_s(lambda: RigCalibration.load(path, lookup_table=False), max(5, repeats // 20)),
        "map": median_s(lambda: cal.map_boxes(narrow), repeats),
        "map_exact": median_s(lambda: exact.map_boxes(narrow), few),
        "fuse": median_s(lambda: fuse(mapped, wide, c.region, ZETA), repeats),
        "map_fuse": median_s(lambda: cal.fuse(narrow, wide), repeats),
        "map_fuse_exact": median_s(lambda: exact.fuse(narrow, wide), few),
        "map_fuse_size": median_s(lambda: cal.fuse(narrow, wide, object_height_m=0.3), few),
        "point_lut": median_s(lambda: cal.map_points(points), few) / points.shape[0],
        "point_exact": median_s(lambda: map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, points),
                                fewer) / points.shape[0],
    }
    kept = {name: np.stack([r.source, r.index], axis=1).tolist()
            for name, r in (("default", cal.fuse(narrow, wide)), ("exact", exact.fuse(narrow, wide)))}
    return {k: v * 1e6 for k, v in seconds.items()}, kept


def targets(cpp: dict[str, Any], py: dict[str, float]) -> dict[str, dict[str, Any]]:
    mf = cpp["map_fuse_us"]
    return {
        "map + fuse <= 20 us": {"measured": mf, "met": mf <= 20.0, "unit": "us"},
        ">= 25x Python": {"measured": py["map_fuse"] / mf, "met": py["map_fuse"] / mf >= 25.0, "unit": "x"},
        ">= 50x the paper's 1 ms": {"measured": PAPER_US / mf, "met": PAPER_US / mf >= 50.0, "unit": "x"},
        "per point <= 0.2 us (exact chain)": {"measured": cpp["point_exact_us"],
                                              "met": cpp["point_exact_us"] <= 0.2, "unit": "us"},
        "per point <= 0.2 us (table)": {"measured": cpp["point_lut_us"], "met": cpp["point_lut_us"] <= 0.2,
                                        "unit": "us"},
        "load <= 50 ms": {"measured": cpp["load_us"] / 1e3, "met": cpp["load_us"] <= 50e3, "unit": "ms"},
    }


def compiler_version() -> str:
    version = subprocess.run([compiler(), "--version"], capture_output=True, text=True).stdout.splitlines()
    return version[0] if version else compiler()


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 300
    load_before = os.getloadavg()[0]
    cv2.setNumThreads(1)
    with threadpool_limits(1), tempfile.TemporaryDirectory(prefix="dualcam-cpp-") as tmp:
        folder = Path(tmp)
        rig, H, narrow, wide = make_frame()
        path = write_calib(folder / "calib.yaml", rig, H)
        points = np.random.default_rng(0).uniform([-0.5, -0.5], [1919.5, 1079.5], (20000, 2))
        frame = folder / "frame.txt"
        numbers = np.concatenate([[narrow.shape[0], wide.shape[0]], narrow.ravel(), wide.ravel(),
                                  [points.shape[0]], points.ravel()])
        frame.write_text(" ".join(map(repr, numbers.tolist())) + "\n")
        cpp = cpp_times(folder, path, frame, repeats)
        py, kept = python_times(path, narrow, wide, points, repeats)
        lenses = lens_pairing_times(folder, folder / "runtime_bench", points, repeats)
    same = cpp["kept"] == kept["default"] and cpp["kept_exact"] == kept["exact"]
    steps = [("load (default)", "load_us", "load"), ("load (exact chain)", "load_exact_us", "load_exact"),
             ("map (default)", "map_us", "map"), ("map (exact chain)", "map_exact_us", "map_exact"),
             ("fuse", "fuse_us", "fuse"), ("map + fuse (default)", "map_fuse_us", "map_fuse"),
             ("map + fuse (exact chain)", "map_fuse_exact_us", "map_fuse_exact"),
             ("map + fuse (size)", "map_fuse_size_exact_us", "map_fuse_size"),
             ("per point (default)", "point_lut_us", "point_lut"),
             ("per point (exact chain)", "point_exact_us", "point_exact")]
    table = {"title": "", "columns": [["step", ""], ["C++ us", ".3f"], ["Python us", ".2f"],
                                      ["Python / C++", ".1f"]],
             "rows": [[name, cpp[c], py[p], py[p] / cpp[c]] for name, c, p in steps]}
    base = lenses[0]["cpp_exact_us"]
    lens_table = {"title": "Per point by lens pairing (exact chain unless named):",
                  "columns": [["narrow x wide", ""], ["C++ us", ".3f"], ["C++ / radtan x fisheye", ".2f"],
                              ["C++ table us", ".3f"], ["Python us", ".2f"], ["Python / C++", ".1f"]],
                  "rows": [[r["pairing"], r["cpp_exact_us"], r["cpp_exact_us"] / base, r["cpp_lut_us"],
                            r["python_exact_us"], r["python_exact_us"] / r["cpp_exact_us"]] for r in lenses]}
    goals = targets(cpp, py)
    notes = [
        f"lookup table: {cpp['lut_nodes'][0]} x {cpp['lut_nodes'][1]} nodes, "
        f"step {cpp['lut_step_px']:.1f} px, max_error_px {cpp['lut_max_error_px']:.2e}; "
        f"mapped boxes, table - exact chain: {cpp['lut_vs_exact_boxes_px']:.1e} px",
        f"kept: narrow {cpp['kept_narrow']}/30, wide {cpp['kept_wide']}/30; "
        f"C++ == Python (default and exact chain): {same}",
        "targets: " + "; ".join(f"{name} ({'met' if g['met'] else 'MISSED'}: {g['measured']:.3g} {g['unit']})"
                                for name, g in goals.items()),
    ]
    tables = [table, lens_table]
    results.show(tables, notes)
    results.write("cpp_runtime", "C++ runtime against the Python runtime (issue 29)", results.about(__doc__),
                  tables, notes, data={"cpp": cpp, "python_us": py, "targets": goals, "same_kept": same,
                                       "lens_pairings": lenses},
                  load_before=load_before, tools={"compiler": compiler_version()})


if __name__ == "__main__":
    main()
