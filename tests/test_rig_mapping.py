"""The rig mapping computed once: calib.yaml, metrics.json, homography.json and the report agree.

Read from the files ``calibrate`` wrote for the shared ``small_calibrated`` run (seed 21): every
figure present in calib.yaml and in metrics.json is the same number, and the parallax the
verdict grades is the worst case of the homography calib.yaml carries, measured again here from
calib.yaml alone on the stage's grid and depths.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import Calibrated, SampleRun

from dualcam_calib.calib.depth import depth_samples, frame_grid, worst_error_over_depths
from dualcam_calib.calib.rig_mapping import GRID_STEP_PX
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import read_calibration
from dualcam_calib.verdict import worst

CORPUS = Path(__file__).resolve().parent / "corpus"
#: calib.yaml's quality keys before the rig mapping was computed once (issue 24): the
#: harmonic-midpoint plane and the SIFT homography's worst case on a grid of their own
REMOVED = ("parallax_worst_px_at_fitted_plane", "best_plane_depth_m", "parallax_worst_px_at_best_plane")


@pytest.fixture(scope="module")
def files(small_calibrated: Calibrated) -> dict[str, Any]:
    folder = small_calibrated.folder
    return {"calib": yaml.safe_load((folder / "calib.yaml").read_text(encoding="utf-8")),
            "metrics": json.loads((folder / "metrics.json").read_text()),
            "homography": json.loads((folder / "homography.json").read_text()),
            "report": (folder / "report.html").read_text(encoding="utf-8")}


#: (calib.yaml's figure, where metrics.json reports it), as dotted paths; ``{source}``: the
#: homography written
SAME = [
    ("H_wide_from_narrow", "homography.H_wide_from_narrow"), ("R0", "homography.R0"),
    ("wide_from_narrow.R", "homography.wide_from_narrow.R"),
    ("wide_from_narrow.t_m", "homography.wide_from_narrow.t_m"),
    ("depth_range_m", "homography.depth_budget.depth_range_m"),
    ("quality.depth_range_m", "homography.written.depth_range_m"),
    ("quality.narrow_rms_px", "cameras.narrow.camera.rms_px"),
    ("quality.wide_rms_px", "cameras.wide.camera.rms_px"),
    ("quality.homography_inliers", "homography.matching.inliers"),
    ("quality.homography_inlier_rms_px", "homography.matching.inlier_rms_px"),
    ("quality.mapping_uncertainty_rms_px", "homography.mapping_uncertainty.rms_px"),
    ("quality.mapping_uncertainty_max_px", "homography.mapping_uncertainty.max_px"),
    ("quality.homography_source", "homography.depth_budget.source"),
    ("quality.homography_plane_depth_m", "homography.depth_budget.plane_at_best_depth.plane_depth_m"),
    ("quality.worst_mapping_px_over_depth_range.written", "homography.depth_budget.{source}.worst_px"),
    ("quality.worst_mapping_px_over_depth_range.sift", "homography.depth_budget.sift.worst_px"),
    ("quality.worst_mapping_px_over_depth_range.plane_at_best_depth",
     "homography.depth_budget.plane_at_best_depth.worst_px"),
    ("quality.rotation_check_px", "homography.sift_vs_extrinsics_plane.max_px"),
    ("quality.plane_distance_m", "homography.plane.distance_m"),
    ("quality.board_sag_mm", "board_sag_mm.sag_mm"),
    ("quality.plane_distance_m", "homography.depth_budget.sift.plane_depth_m"),
] + [(f"cameras.{cam}.{key}", f"cameras.{cam}.camera.{key}") for cam in ("narrow", "wide")
     for key in ("rms_px", "heldout_rms_px", "projection_uncertainty_rms_px", "views_used", "outlier_share")
     ] + [(f"cameras.{cam}.{key}", f"cameras.{cam}.model.{key}") for cam in ("narrow", "wide")
          for key in ("model", "image_size", "camera_matrix", "distortion")]


def _at(data: Any, path: str) -> Any:
    for key in path.split("."):
        data = data[key]
    return data


def test_every_figure_of_calib_yaml_is_the_one_metrics_json_reports(files: dict[str, Any]) -> None:
    calib, metrics = files["calib"], files["metrics"]
    source = calib["quality"]["homography_source"]
    pairs = [(a, b.format(source=source)) for a, b in SAME]
    assert [(a, b) for a, b in pairs if _at(calib, a) != _at(metrics, b)] == []
    # every quality figure is one of those (a new key needs its counterpart here)
    derived = {"verdict", "failed_checks"}  # the checks' verdict, asserted below
    assert set(calib["quality"]) == {a.split(".")[1] for a, _ in pairs if a.startswith("quality.")} | derived
    assert calib["quality"]["verdict"] == worst(c["status"] for c in metrics["checks"])
    failed = [c["name"] for c in metrics["checks"] if c["status"] == "fail"]
    assert calib["quality"]["failed_checks"] == failed
    assert not set(REMOVED) & set(calib["quality"])
    # the metrics' copy of calib.yaml is calib.yaml, and homography.json is the metrics' block
    assert metrics["calibration"] == calib
    h = metrics["homography"]
    assert files["homography"] == {k: v for k, v in h.items() if k not in ("scene_pairs", "maps")}
    # the rotation check's map is the same computation, on the same grid
    grid = np.array(h["maps"]["sift_vs_extrinsics_plane_px"], dtype=float)
    assert grid.max() == pytest.approx(calib["quality"]["rotation_check_px"], abs=1e-5)
    assert len(h["maps"]["x_px"]) * len(h["maps"]["y_px"]) == grid.size
    # and each depth budget's worst case is the largest of its rows
    for key in ("sift", "plane_at_best_depth"):
        b = h["depth_budget"][key]
        assert b["worst_px"] == max(r["max_px"] for r in b["rows"])


def test_the_verdict_grades_the_written_homography(files: dict[str, Any], small_calibrated: Calibrated
                                                    ) -> None:
    metrics = files["metrics"]
    cal = read_calibration(small_calibrated.folder / "calib.yaml")
    q = cal.quality
    checks = {c["name"]: c for c in metrics["checks"]}
    graded = checks["parallax 20-200 m with the written homography"]
    assert graded["status"] in ("pass", "warn", "fail")
    assert graded["value"] == q["worst_mapping_px_over_depth_range"]["written"]
    assert q["homography_source"] == "plane_at_best_depth"
    assert f"{q['homography_plane_depth_m']:.1f} m" in graded["note"]
    other = checks["parallax 20-200 m with the SIFT homography"]
    assert other["status"] == "info" and other["value"] == q["worst_mapping_px_over_depth_range"]["sift"]
    assert "not written" in other["note"] and "calib.yaml uses" not in other["note"]
    # measured again from calib.yaml alone: its homography's worst case over the range, on the
    # stage's grid and depths, is the graded number; the SIFT homography's is not
    grid = frame_grid(cal.narrow, GRID_STEP_PX)
    depths = depth_samples(cal.depth_range_m, also=[q["homography_plane_depth_m"], q["plane_distance_m"]])
    R, t = cal.R_wide_from_narrow, cal.t_wide_from_narrow_m
    worst = worst_error_over_depths(cal.narrow, cal.wide, cal.H_wide_from_narrow, R, t, depths, grid).max()
    assert worst == pytest.approx(graded["value"], rel=1e-12)
    H_sift = np.array(metrics["homography"]["H_wide_from_narrow_sift"])
    worst_sift = worst_error_over_depths(cal.narrow, cal.wide, H_sift, R, t, depths, grid).max()
    assert worst_sift == pytest.approx(other["value"], rel=1e-12)
    assert abs(worst_sift - worst) > 0.1
    # the mapping uncertainty the verdict grades is the written homography's too
    unc = checks["mapping uncertainty (max over the narrow frame)"]
    assert metrics["homography"]["mapping_uncertainty"]["homography"] == q["homography_source"]
    assert unc["value"] == q["mapping_uncertainty_max_px"] and "(calib.yaml's)" in unc["note"]


def test_the_report_says_what_was_written(files: dict[str, Any]) -> None:
    page, q = files["report"], files["calib"]["quality"]
    assert "mean of 1/Z_min" not in page and "calib.yaml uses the SIFT homography" not in page
    text = re.sub(r"<[^>]+>", " ", page)
    assert "calib.yaml carries the plane at best depth homography (plane at " in text
    assert f"is {q['worst_mapping_px_over_depth_range']['written']:.3f} px" in text


def test_the_terminal_summary_prints_the_written_figures(sample_cli: SampleRun) -> None:
    q = read_calibration(sample_cli.folder / "calib.yaml").quality
    out = sample_cli.calibrated.stdout  # a table: words of a cell may wrap, numbers do not
    worst = q["worst_mapping_px_over_depth_range"]
    for figure in (worst["written"], worst["sift"], worst["plane_at_best_depth"]):
        assert f"{figure:.3f}" in out, figure
    assert f"{q['plane_distance_m']:.1f} m" in out
    assert "best plane" not in out


def test_files_with_the_removed_quality_keys_still_load(small_calibrated: Calibrated, tmp_path: Path) -> None:
    # the sample's calib.yaml as written before depth ranges (its quality has the removed keys)
    old = read_calibration(CORPUS / "calib_before_depth.yaml")
    assert set(REMOVED) <= set(old.quality)
    # and this calibration as the version before this one wrote it: the same file with them
    text = (small_calibrated.folder / "calib.yaml").read_text(encoding="utf-8")
    line = re.search(r"(?m)^  plane_distance_m: .*\n", text)
    assert line is not None
    before = text[:line.end()] + "".join(f"  {k}: 1.25\n" for k in REMOVED) + text[line.end():]
    path = tmp_path / "calib.yaml"
    path.write_text(before, encoding="utf-8")
    then, now = RigCalibration.load(path), RigCalibration.load(small_calibrated.folder / "calib.yaml")
    assert {k: then.calibration.quality[k] for k in REMOVED} == dict.fromkeys(REMOVED, 1.25)
    boxes = np.array([[900.0, 500.0, 960.0, 560.0], [10.0, 20.0, 60.0, 90.0]])
    np.testing.assert_array_equal(then.map_boxes(boxes), now.map_boxes(boxes))
