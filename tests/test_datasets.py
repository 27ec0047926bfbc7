"""YOLO dataset tools: map-labels and fuse, through the CLI, on a calibration made from a true rig."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dualcam_calib.calib.region import region_r0
from dualcam_calib.cli import app
from dualcam_calib.export.datasets import LabelError, read_yolo, yolo_lines
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.runtime.mapping import map_narrow_to_wide
from dualcam_calib.sim.render import make_rig

runner = CliRunner()


@pytest.fixture(scope="module")
def calib_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rig = make_rig(5)
    H = rig.plane_homography([0, 0, 1], 25.0)
    cal = CalibrationFile("test-rig", "2026-12-12T00:00:00+00:00", "dualcam-calib test", rig.narrow,
                          rig.wide, H, region_r0(rig.narrow, rig.wide, H), 0.5,
                          rig.R_wide_from_narrow, rig.t_wide_from_narrow_m,
                          {"narrow": {"rms_px": 0.03}, "wide": {"rms_px": 0.04}})
    path = tmp_path_factory.mktemp("cal") / "calib.yaml"
    path.write_text(cal.dumps())
    return path


def test_yolo_round_trip_uses_the_pixel_edge_convention(tmp_path: Path) -> None:
    # a box covering the whole image has its edges at -0.5 and W - 0.5 in pixel-centre coordinates
    p = tmp_path / "full.txt"
    p.write_text("3 0.5 0.5 1.0 1.0\n")
    lab = read_yolo(p, (1920, 1080), with_scores=False)
    np.testing.assert_allclose(lab.boxes, [[-0.5, -0.5, 1919.5, 1079.5]])
    assert yolo_lines(lab.classes, lab.boxes, (1920, 1080)) == "3 0.500000 0.500000 1.000000 1.000000\n"


def test_map_labels_matches_the_mapping_of_the_box_outline(calib_path: Path, tmp_path: Path) -> None:
    rig = make_rig(5)
    H = rig.plane_homography([0, 0, 1], 25.0)
    labels, out = tmp_path / "labels", tmp_path / "out"
    labels.mkdir()
    (labels / "f1.txt").write_text("0 0.5 0.5 0.2 0.1\n7 0.9 0.1 0.05 0.08\n")
    (labels / "empty.txt").write_text("")
    result = runner.invoke(app, ["map-labels", str(calib_path), "--labels", str(labels), "--out", str(out)])
    assert result.exit_code == 0, result.output
    got = read_yolo(out / "f1.txt", rig.wide.image_size, with_scores=False)
    src = read_yolo(labels / "f1.txt", rig.narrow.image_size, with_scores=False)
    assert got.classes.tolist() == [0, 7]
    for k in range(2):
        x0, y0, x1, y1 = src.boxes[k]
        t = np.linspace(0, 1, 200)
        outline = np.concatenate([np.stack([x0 + t * (x1 - x0), np.full_like(t, y0)], 1),
                                  np.stack([x0 + t * (x1 - x0), np.full_like(t, y1)], 1),
                                  np.stack([np.full_like(t, x0), y0 + t * (y1 - y0)], 1),
                                  np.stack([np.full_like(t, x1), y0 + t * (y1 - y0)], 1)])
        m = map_narrow_to_wide(rig.narrow, rig.wide, H, outline)
        expect = [m[:, 0].min(), m[:, 1].min(), m[:, 0].max(), m[:, 1].max()]
        # 6 decimals of normalised coordinates: ~1e-3 px
        np.testing.assert_allclose(got.boxes[k], expect, atol=5e-3)
    assert (out / "empty.txt").read_text() == ""


def test_fuse_drops_wide_boxes_inside_r0_and_keeps_the_rest(calib_path: Path, tmp_path: Path) -> None:
    n, w, out = tmp_path / "n", tmp_path / "w", tmp_path / "fused"
    n.mkdir()
    w.mkdir()
    (n / "p.txt").write_text("0 0.5 0.5 0.1 0.1 0.9\n")
    # one wide box in the middle (inside R0), one in a corner (outside it)
    (w / "p.txt").write_text("0 0.5 0.5 0.04 0.04 0.8\n2 0.05 0.05 0.05 0.05 0.7\n")
    (w / "only_wide.txt").write_text("1 0.5 0.5 0.1 0.1 0.5\n")
    result = runner.invoke(app, ["fuse", str(calib_path), "--narrow", str(n), "--wide", str(w),
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    lines = (out / "p.txt").read_text().splitlines()
    assert len(lines) == 2
    assert lines[0].split()[0] == "0" and lines[0].endswith("0.900000")  # the mapped narrow box
    assert lines[1] == "2 0.050000 0.050000 0.050000 0.050000 0.700000"
    # no narrow file: a frame where the narrow detector found nothing (YOLO tools write no
    # file then); fused as such, and said so. Its one box lies inside R0: rule 1 drops it
    assert (out / "only_wide.txt").read_text() == ""
    assert "1 stem(s) only in" in result.output and "only_wide" in result.output
    again = runner.invoke(app, ["fuse", str(calib_path), "--narrow", str(n), "--wide", str(w),
                                "--out", str(out)])
    assert again.exit_code == 2 and "already exists" in again.output


@pytest.mark.parametrize(("content", "message"), [
    ("0 0.5 0.5 0.1\n", "expected 5 fields"),
    ("a 0.5 0.5 0.1 0.1\n", "not numbers"),
    ("0 0.5 nan 0.1 0.1\n", "invalid box"),
    ("0 0.5 0.5 -0.1 0.1\n", "invalid box"),
])
def test_bad_label_files_name_the_line(tmp_path: Path, content: str, message: str) -> None:
    p = tmp_path / "bad.txt"
    p.write_text(content)
    with pytest.raises(LabelError, match=message) as exc:
        read_yolo(p, (1920, 1080), with_scores=False)
    assert str(exc.value).startswith(str(p)) and "line 1" in str(exc.value)
