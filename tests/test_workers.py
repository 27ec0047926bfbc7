"""The second interpreter that solves and draws beside this one, and the content caches.

A call in :class:`SubprocessWorker` returns what the same call returns here (bit for bit: the
wide camera's solve runs there in ``calibrate``) and raises the exception it raises here, with
its type, message and attributes; a call the worker cannot take or answer is a ``WorkerError``.
SIFT keypoints and report figures come back from their caches identical to a fresh
computation, and a changed input misses the cache.
"""

from __future__ import annotations

import importlib
import math
import pickle
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from dualcam_calib.calib.features import SiftOptions, detect_features, features_cached
from dualcam_calib.errors import CameraModelError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.monotonic import check_monotonic
from dualcam_calib.workers import SubprocessWorker, WorkerError, _reply, parallel_map


def _camera() -> CameraModel:
    K = np.array([[880.0, 0.0, 961.0], [0.0, 879.0, 539.0], [0.0, 0.0, 1.0]])
    return CameraModel("opencv-fisheye", 1920, 1080, K, np.array([0.02, -0.01, 0.003, -0.0005]))


def test_worker_call_equals_the_local_call_and_reports_errors() -> None:
    worker = SubprocessWorker.start()
    assert worker is not None
    try:
        cam = _camera()
        pts = np.random.default_rng(3).uniform([-0.5, -0.5], [1919.5, 1079.5], (500, 2))
        there = worker.call(check_monotonic, cam)
        assert there == check_monotonic(cam) and there.ok
        # a method, by reference: undistortion of 500 pixels, bit for bit
        np.testing.assert_array_equal(worker.call(cam.unproject, pts), cam.unproject(pts))
        with pytest.raises(CameraModelError, match="unknown lens model") as err:
            worker.call(CameraModel, "no-such-model", 1, 1, np.eye(3), np.zeros(4))
        assert "unknown lens model" in err.value.detail and err.value.path is None
        with pytest.raises(WorkerError, match="cannot read the call: ModuleNotFoundError"):
            worker.call(math.hypot, _Unimportable(), 1.0)
        # still serving after an error
        assert worker.call(math.hypot, 3.0, 4.0) == 5.0
    finally:
        worker.close()
    assert worker.proc.returncode == 0


class _Unimportable:
    """Unpickled by importing a module that does not exist."""

    def __reduce__(self) -> tuple[Any, ...]:
        return importlib.import_module, ("dualcam_calib.no_such_module",)


class _UnpicklableError(Exception):
    def __init__(self, n: int, unit: str) -> None:  # args holds the message alone: no unpickling
        super().__init__(f"{n} {unit}")


def test_an_outcome_that_cannot_travel_back_is_a_message() -> None:
    assert pickle.loads(_reply("raised", _UnpicklableError(7, "things"))) == (
        "failed", "the worker cannot send back _UnpicklableError: 7 things")
    assert pickle.loads(_reply("ok", lambda: 0)) == ("failed", "the worker cannot send back a function")
    assert pickle.loads(_reply("raised", ValueError("bad")))[0] == "raised"


def test_parallel_map_keeps_order_and_raises_the_first_error() -> None:
    assert parallel_map(lambda x: x * x, list(range(7))) == [x * x for x in range(7)]

    def boom(x: int) -> int:
        if x in (2, 5):
            raise ValueError(f"bad {x}")
        return x

    with pytest.raises(ValueError, match="bad 2"):
        parallel_map(boom, list(range(7)))


def test_sift_cache_returns_what_detection_computes(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    img = (rng.random((240, 320)) * 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    opt = SiftOptions()
    fresh = detect_features(img, opt)
    first, cached1 = features_cached(img, opt, tmp_path)
    again, cached2 = features_cached(img, opt, tmp_path)
    assert (cached1, cached2) == (False, True) and len(fresh) > 50
    for f in (first, again):
        np.testing.assert_array_equal(f.points_px, fresh.points_px)
        np.testing.assert_array_equal(f.descriptors, fresh.descriptors)
        np.testing.assert_array_equal(f.sizes, fresh.sizes)
    # other options or other pixels are other entries
    assert features_cached(img, SiftOptions(contrast_threshold=0.04), tmp_path)[1] is False
    other = img.copy()
    other[0, 0] ^= 1
    assert features_cached(other, opt, tmp_path)[1] is False
    assert len(list((tmp_path / "sift").rglob("*.npz"))) == 3


def test_figure_cache_redraws_nothing_for_the_same_data(tmp_path: Path) -> None:
    from dualcam_calib.report import calibration as rc

    jobs = [("plot_depth_budget", (_budget(),))] * 2 + [("plot_depth_budget", (_budget(2.0),))]
    drawn = rc.render_figures(jobs, cache_dir=tmp_path)
    assert drawn[0] == drawn[1] and drawn[0] != drawn[2]
    assert len(list((tmp_path / "figures").rglob("*.png"))) == 2
    calls = []
    original = rc._render_job
    rc._render_job = lambda *a: calls.append(a) or original(*a)
    try:
        again = rc.render_figures(jobs, cache_dir=tmp_path)
    finally:
        rc._render_job = original
    assert again == drawn and calls == []  # every figure from the cache


def _budget(scale: float = 1.0) -> dict:
    depths = [20.0, 30.0, 50.0, 100.0, 200.0]
    rows = [{"depth_m": z, "rms_px": scale * abs(1 / z - 1 / 36.4) * 21.0,
             "max_px": scale * abs(1 / z - 1 / 36.4) * 25.0, "approx_px": abs(1 / z - 1 / 36.4) * 24.0}
            for z in depths]
    block = {"baseline_m": 0.042, "plane_depth_m": 36.4, "worst_px": max(r["max_px"] for r in rows),
             "rows": rows}
    return {"depth_budget": {"sift": dict(block, plane_depth_m=25.1), "plane_at_best_depth": block,
                             "depth_range_m": [20.0, 200.0], "source": "plane_at_best_depth"}}


def test_figures_drawn_by_the_worker_equal_those_drawn_here() -> None:
    from dualcam_calib.report import calibration as rc

    jobs = [("plot_depth_budget", (_budget(1.0 + 0.5 * k),)) for k in range(6)]
    here = [rc._render_job(*job) for job in jobs]
    assert rc.render_figures(jobs) == here  # 6 jobs: this process and the worker share them
