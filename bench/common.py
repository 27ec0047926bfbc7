"""Shared pieces of the benchmarks that use the package: rendered captures on demand, the plain
OpenCV baseline as a package camera, timing.

The baselines themselves are in ``baselines.py`` (numpy and OpenCV only); each bench's record
is written and rendered by ``results.py``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import baselines as bl
import yaml

from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.io.images import read_grey
from dualcam_calib.io.targets import TargetSpec
from dualcam_calib.sim.render import SimOptions, load_ground_truth, write_capture

WORK = Path(os.environ.get("DUALCAM_BENCH_WORK", "/tmp/dualcam-bench"))
ROOT = Path(__file__).resolve().parents[1]


def rendered_capture(seed: int, **options: object) -> Path:
    """A capture rendered by ``simulate`` under WORK (no scene pairs unless ``n_scenes`` says),
    made once per (seed, options)."""
    tag = "-".join(f"{k}={v}" for k, v in sorted(options.items()))
    out = WORK / f"seed{seed}{'-' + tag if tag else ''}"
    if not (out / "ground_truth.yaml").exists():
        write_capture(out, SimOptions(seed=seed, **{"n_scenes": 0, **options}))  # type: ignore[arg-type]
    return out


def full_capture(seed: int, **options: object) -> Path:
    """A whole rig capture (30 board instants, 3 scene pairs) rendered once under WORK."""
    return rendered_capture(seed, **{"n_boards": 30, "n_scenes": 3, **options})


def truth(capture: Path):
    return load_ground_truth(yaml.safe_load((capture / "ground_truth.yaml").read_text()))


def camera_model(plain: bl.PlainCamera, size: tuple[int, int]) -> CameraModel:
    """A baseline's lens as the package's camera type (to score it with the package's tools)."""
    return CameraModel(plain.model, size[0], size[1], plain.K, plain.D)


def plain_opencv(paths: Sequence[Path], target: TargetSpec, model: str, size: tuple[int, int],
                 hfov_deg: float) -> tuple[bl.PlainCamera, int]:
    """The plain-OpenCV baseline (``baselines.py``) on these board images: (lens, views used)."""
    spec = dataclasses.asdict(target)
    views = bl.plain_views((bl.plain_corners(read_grey(p), spec) for p in paths), spec)
    return bl.plain_calibration(views, model, size, hfov_deg), len(views)


def median_s(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
