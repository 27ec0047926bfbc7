"""Bad input through the CLI in a real process: exit 2 (or the case's code), one line naming the
file, nothing written.

Static inputs live in ``tests/corpus/`` (one README line per file); the rest is made here, tiny
(64 x 48 images). Every case runs ``python -m dualcam_calib ...`` (the user's path, with the
entry point's signal handler and OpenCV's logging silenced) and checks the same three things:
the case's exit code (2 unless it says otherwise); exactly one line of output, naming the
offending file and the problem, and no traceback; and a snapshot (paths and bytes) of the case's
folder, detection cache aside, equal before and after: nothing written, nothing changed. Where
a command replaces outputs, the case gives ``--force`` over a previous result, which must
survive the failed run.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

CORPUS = Path(__file__).resolve().parent / "corpus"
TARGET = {"type": "charuco", "squares_x": 5, "squares_y": 4, "square_size_m": 0.04,
          "marker_size_m": 0.03, "dictionary": "DICT_4X4_50"}
SIZE = (64, 48)


@dataclass(frozen=True)
class Case:
    """A command line, the file its error must name, the problem (a regex) it must state, and
    the exit code (2: bad input; 1: a failed calibration refused)."""

    args: list[str]
    names: Path
    problem: str
    code: int = 2


# ------------------------------------------------------------------ inputs made at test time
def _texture(path: Path, seed: int, size: tuple[int, int] = SIZE) -> Path:
    """A small image with texture everywhere (never blank) and no target in it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8), (0, 0), 1.0)
    assert cv2.imwrite(str(path), img)
    return path


def _capture(root: Path, boards: tuple[str, ...] = ("000", "001", "002"),
             scene: tuple[str, ...] = ("s0",), target: object = None) -> Path:
    """A capture of textured images, ``.jpg``, boards in both cameras and scene pairs."""
    root.mkdir(parents=True)
    rig = {"name": "corpus", "target": TARGET if target is None else target}
    (root / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    for k, stem in enumerate(boards):
        for cam in ("narrow", "wide"):
            _texture(root / "boards" / cam / f"{stem}.jpg", 10 * k + (cam == "wide"))
    for k, stem in enumerate(scene):
        for cam in ("narrow", "wide"):
            _texture(root / "scene" / cam / f"{stem}.jpg", 100 + 10 * k + (cam == "wide"))
    return root


def _previous_result(out: Path) -> Path:
    """A folder holding an earlier calibrate result (what ``--force`` would replace)."""
    out.mkdir(parents=True)
    for name in ("calib.yaml", "metrics.json", "report.html", "intrinsics_narrow.json"):
        (out / name).write_text(f"previous {name}\n")
    return out


def _good_calibration(path: Path) -> Path:
    from test_calibfile import _calibration

    path.write_text(_calibration().dumps(), encoding="utf-8")
    return path


def _detections(root: Path, narrow_line: str, wide_line: str = "0 0.5 0.5 0.1 0.1 0.5"
                ) -> tuple[Path, Path, Path]:
    n, w = root / "det_narrow", root / "det_wide"
    n.mkdir()
    w.mkdir()
    (n / "p.txt").write_text(narrow_line + "\n")
    (w / "p.txt").write_text(wide_line + "\n")
    out = root / "fused"
    out.mkdir()
    (out / "p.txt").write_text("previous fused boxes\n")
    return n, w, out


def _calibrate(root: Path, cap: Path) -> list[str]:
    out = _previous_result(root / "out")
    return ["calibrate", str(cap), "--out", str(out), "--force", "--cache", str(root / "cache")]


def _intrinsics(root: Path, cap: Path) -> list[str]:
    out = root / "out"
    out.mkdir()
    (out / "narrow.yaml").write_text("previous camera block\n")
    return ["intrinsics", str(cap), "--camera", "narrow", "--no-joint", "--model", "opencv-radtan",
            "--out", str(out / "narrow.yaml"), "--force", "--cache", str(root / "cache")]


# ------------------------------------------------------------------ the cases
def empty_capture(root: Path) -> Case:
    cap = root / "cap"
    cap.mkdir()
    return Case(_calibrate(root, cap), cap / "rig.yaml", "missing rig.yaml")


def empty_boards_folder(root: Path) -> Case:
    cap = _capture(root / "cap")
    shutil.rmtree(cap / "boards" / "narrow")
    (cap / "boards" / "narrow").mkdir()
    return Case(_intrinsics(root, cap), cap / "boards" / "narrow", re.escape("no images (.png, .jpg)"))


def empty_scene_folders(root: Path) -> Case:
    cap = _capture(root / "cap", scene=())
    for cam in ("narrow", "wide"):
        (cap / "scene" / cam).mkdir(parents=True)
    return Case(_calibrate(root, cap), cap / "scene" / "narrow", re.escape("no images (.png, .jpg)"))


# an unusable frame is skipped and reported, never fatal by itself: these captures (textured
# images, no target) are refused because no view is usable, and the line counts each reason
# with an example file
_NO_VIEW = r"only 0 of 3 images usable \(need 4\); skipped: "


def zero_byte_jpg(root: Path) -> Case:
    cap = _capture(root / "cap")
    bad = cap / "boards" / "narrow" / "001.jpg"
    shutil.copyfile(CORPUS / "zero_byte.jpg", bad)
    return Case(_calibrate(root, cap), bad.parent,
                _NO_VIEW + ".*" + re.escape("1 unreadable image (e.g. 001.jpg)"))


def zero_byte_jpg_default_layout(root: Path) -> Case:
    # no --out: nothing may appear under the CWD's outputs/ either
    cap = _capture(root / "cap")
    shutil.copyfile(CORPUS / "zero_byte.jpg", cap / "scene" / "wide" / "s0.jpg")
    return Case(["calibrate", str(cap), "--cache", str(root / "cache")], cap / "boards" / "narrow",
                _NO_VIEW + re.escape("3 target not found (e.g. 000.jpg)"))


def truncated_jpg(root: Path) -> Case:
    # the header is intact (64 x 48, like the others): the decoder is what finds it
    cap = _capture(root / "cap")
    bad = cap / "boards" / "narrow" / "001.jpg"
    shutil.copyfile(CORPUS / "truncated.jpg", bad)
    return Case(_calibrate(root, cap), bad.parent,
                _NO_VIEW + ".*" + re.escape("1 unreadable image (e.g. 001.jpg)"))


def truncated_jpg_intrinsics(root: Path) -> Case:
    cap = _capture(root / "cap")
    bad = cap / "boards" / "narrow" / "002.jpg"
    shutil.copyfile(CORPUS / "truncated.jpg", bad)
    return Case(_intrinsics(root, cap), bad.parent,
                _NO_VIEW + ".*" + re.escape("1 unreadable image (e.g. 002.jpg)"))


def text_named_png(root: Path) -> Case:
    cap = _capture(root / "cap")
    (cap / "boards" / "narrow" / "003.png").write_bytes((CORPUS / "text_named.png").read_bytes())
    return Case(_intrinsics(root, cap), cap / "boards" / "narrow",
                r"only 0 of 4 images usable .*1 unreadable image \(e\.g\. 003\.png\)")


def two_image_sizes(root: Path) -> Case:
    cap = _capture(root / "cap")
    bad = _texture(cap / "boards" / "wide" / "002.jpg", 7, (80, 60))
    return Case(_calibrate(root, cap), bad,
                re.escape("image size 80x60 differs from 64x48 of boards/wide/000.jpg"))


def _grey(path: Path, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    grey = np.clip(128 + rng.normal(0, 2, (SIZE[1], SIZE[0])), 0, 255).astype(np.uint8)
    assert cv2.imwrite(str(path), grey)
    return path


def grey_board_image(root: Path) -> Case:
    # one blank frame among three: skipped and counted, the rest decide
    cap = _capture(root / "cap")
    (cap / "boards" / "narrow" / "001.jpg").unlink()
    _grey(cap / "boards" / "narrow" / "001.png", 3)
    return Case(_intrinsics(root, cap), cap / "boards" / "narrow",
                _NO_VIEW + ".*" + re.escape("1 blank image (e.g. 001.png)"))


def lens_cap(root: Path) -> Case:
    # most frames blank: the capture went wrong, and the line says so (not "too few views")
    cap = _capture(root / "cap", boards=("000", "001", "002", "003", "004"))
    for k in range(3):
        (cap / "boards" / "wide" / f"00{k}.jpg").unlink()
        _grey(cap / "boards" / "wide" / f"00{k}.png", 10 + k)
    out = root / "out"
    out.mkdir()
    return Case(["intrinsics", str(cap), "--camera", "wide", "--no-joint", "--out", str(out / "wide.yaml"),
                 "--cache", str(root / "cache")], cap / "boards" / "wide",
                re.escape("most images are blank (3 of 5, e.g. 000.png): a lens cap or a failed "
                          "exposure?"))


def blank_scene_pairs(root: Path) -> Case:
    # the scene pairs' rule is the boards' rule: here the only pair is blank
    cap = _capture(root / "cap")
    (cap / "scene" / "narrow" / "s0.jpg").unlink()
    _grey(cap / "scene" / "narrow" / "s0.png", 4)
    narrow, wide = _good_camera(root)
    return Case(["homography", str(cap), "--narrow", str(narrow), "--wide", str(wide), "--out",
                 str(root / "H.yaml"), "--cache", str(root / "cache")], cap / "scene",
                re.escape("most scene pairs are blank (1 of 1, e.g. s0)"))


def zeta_above_one(root: Path) -> Case:
    # refused before any work, by the rule calib.yaml's reader applies
    cap = _capture(root / "cap")
    return Case([*_calibrate(root, cap), "--zeta", "1.5"], Path("--zeta"),
                re.escape("must be a number in (0, 1], got 1.5"))


def zeta_zero(root: Path) -> Case:
    cap = _capture(root / "cap")
    return Case([*_calibrate(root, cap), "--zeta", "0"], Path("--zeta"),
                re.escape("must be a number in (0, 1], got 0.0"))


def out_under_a_file(root: Path) -> Case:
    cap = _capture(root / "cap")
    (root / "existing_file").write_text("not a folder\n")
    return Case(["calibrate", str(cap), "--out", str(root / "existing_file" / "sub"), "--cache",
                 str(root / "cache")], root / "existing_file",
                re.escape(f"is not a folder, so it cannot hold {root / 'existing_file' / 'sub'}"))


def rig_name_escapes(root: Path) -> Case:
    cap = _capture(root / "cap")
    rig = yaml.safe_load((cap / "rig.yaml").read_text())
    (cap / "rig.yaml").write_text(yaml.safe_dump({**rig, "name": "../../escape"}))
    return Case(["calibrate", str(cap), "--cache", str(root / "cache")], cap / "rig.yaml",
                re.escape("'name' must be one folder name (letters, digits, '.', '_', '-'; at most "
                          "100, starting with a letter or digit), got '../../escape'"))


def rig_name_nested(root: Path) -> Case:
    cap = _capture(root / "cap")
    rig = yaml.safe_load((cap / "rig.yaml").read_text())
    (cap / "rig.yaml").write_text(yaml.safe_dump({**rig, "name": "front/left cam"}))
    return Case(_intrinsics(root, cap), cap / "rig.yaml",
                re.escape("'name' must be one folder name") + ".*" + re.escape("'front/left cam'"))


def calib_rig_escapes(root: Path) -> Case:
    # a calib.yaml's rig name becomes outputs/<rig>/validate-*/: refused the same way
    calib = root / "calib.yaml"
    text = _good_calibration(root / "good.yaml").read_text()
    assert 'rig: "dualcam-test"' in text
    calib.write_text(text.replace('rig: "dualcam-test"', 'rig: "../dualcam-test"'), encoding="utf-8")
    cap = _capture(root / "cap")
    return Case(["validate", str(calib), str(cap), "--cache", str(root / "cache")], calib,
                re.escape("rig name must be one folder name"))


def map_labels_onto_itself(root: Path) -> Case:
    good = _good_calibration(root / "calib.yaml")
    labels = root / "labels"
    labels.mkdir()
    (labels / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    return Case(["map-labels", str(good), "--labels", str(labels), "--out", str(labels), "--force"],
                labels, re.escape("--out is the --labels folder: the outputs would overwrite the inputs"))


def _good_camera(root: Path) -> tuple[Path, Path]:
    """Camera blocks (YAML) of the test calibration's narrow and wide cameras."""
    from test_calibfile import _calibration

    cal = _calibration()
    paths = root / "narrow.yaml", root / "wide.yaml"
    for path, cam in zip(paths, (cal.narrow, cal.wide), strict=True):
        path.write_text(yaml.safe_dump({**cam.to_dict(), "image_size": {"width": SIZE[0],
                                                                         "height": SIZE[1]}}))
    return paths


def scene_stem_in_one_camera(root: Path) -> Case:
    cap = _capture(root / "cap", scene=("s0", "s1"))
    (cap / "scene" / "wide" / "s1.jpg").unlink()
    return Case(_calibrate(root, cap), cap / "scene" / "narrow" / "s1.jpg",
                re.escape("scene stem 's1' has no partner in scene/wide"))


def no_scene_and_no_shared_board(root: Path) -> Case:
    # boards only is a calibration (the extrinsics' plane) when both cameras saw some boards
    cap = _capture(root / "cap", boards=(), scene=())
    for k, (cam, stem) in enumerate((("narrow", "n0"), ("narrow", "n1"), ("wide", "w0"))):
        _texture(cap / "boards" / cam / f"{stem}.jpg", 10 * k)
    return Case(_calibrate(root, cap), cap / "scene",
                re.escape("no scene pairs (scene/narrow, scene/wide) and no board view both cameras saw"))


def target_typo_in_rig(root: Path) -> Case:
    cap = _capture(root / "cap", target="target.yaml")
    shutil.copyfile(CORPUS / "target_typo.yaml", cap / "target.yaml")
    return Case(_calibrate(root, cap), cap / "target.yaml", re.escape("unknown key(s) ['sqaure_size_m']"))


def target_typo_make_target(root: Path) -> Case:
    return Case(["make-target", str(CORPUS / "target_typo.yaml"), "--out", str(root / "t.pdf")],
                CORPUS / "target_typo.yaml", re.escape("unknown key(s) ['sqaure_size_m']"))


def target_negative(root: Path) -> Case:
    (root / "t.pdf").write_bytes(b"%PDF previous\n")
    return Case(["make-target", str(CORPUS / "target_negative.yaml"), "--out", str(root / "t.pdf"),
                 "--force"], CORPUS / "target_negative.yaml",
                "square_size_m must be a positive number of metres, got -0.05")


def target_millimetres(root: Path) -> Case:
    return Case(["make-target", str(CORPUS / "target_millimetres.yaml"), "--out", str(root / "t.pdf")],
                CORPUS / "target_millimetres.yaml",
                re.escape("square_size_m must be from 1e-07 to 10000 m, got 50000000.0"))


def target_negative_inline(root: Path) -> Case:
    cap = _capture(root / "cap", target={**TARGET, "marker_size_m": -0.03})
    return Case(_intrinsics(root, cap), cap / "rig.yaml", "marker_size_m must be a positive number")


def rig_not_yaml(root: Path) -> Case:
    cap = _capture(root / "cap")
    shutil.copyfile(CORPUS / "rig_not_yaml.yaml", cap / "rig.yaml")
    return Case(_calibrate(root, cap), cap / "rig.yaml", "not valid YAML at line 3")


def _fuse_with(calib: Path, root: Path) -> list[str]:
    n, w, out = _detections(root, "0 0.5 0.5 0.1 0.1 0.9")
    return ["fuse", str(calib), "--narrow", str(n), "--wide", str(w), "--out", str(out), "--force"]


def calib_missing_key(root: Path) -> Case:
    calib = CORPUS / "calib_missing_key.yaml"
    return Case(_fuse_with(calib, root), calib, re.escape("missing key(s) ['R0']"))


def calib_wrong_schema(root: Path) -> Case:
    calib = CORPUS / "calib_wrong_schema.yaml"
    labels = root / "labels"
    labels.mkdir()
    (labels / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    return Case(["map-labels", str(calib), "--labels", str(labels), "--out", str(root / "mapped")],
                calib, re.escape("unsupported schema 'dualcam-calib/2'"))


def calib_nan(root: Path) -> Case:
    # the values print as they are: "[[nan, " is no markup (it used to lose the row)
    calib = CORPUS / "calib_nan.yaml"
    good = _good_calibration(root / "good.yaml")
    return Case(["diff", str(good), str(calib), "--out", str(root / "diff")], calib,
                re.escape("camera_matrix must be a finite 3x3 matrix, got [[nan, 0.0, "))


def calib_singular_h(root: Path) -> Case:
    calib = CORPUS / "calib_singular_h.yaml"
    return Case(_fuse_with(calib, root), calib, "H_wide_from_narrow is singular")


def calib_nan_validate(root: Path) -> Case:
    calib = CORPUS / "calib_nan.yaml"
    cap = _capture(root / "cap")
    return Case(["validate", str(calib), str(cap), "--out", str(root / "val"), "--cache",
                 str(root / "cache")], calib, "camera_matrix must be a finite 3x3 matrix")


def _fuse_boxes(root: Path, narrow_line: str) -> Case:
    good = _good_calibration(root / "calib.yaml")
    n, w, out = _detections(root, narrow_line)
    return Case(["fuse", str(good), "--narrow", str(n), "--wide", str(w), "--out", str(out),
                 "--force"], n / "p.txt", "")


def box_x1_before_x0(root: Path) -> Case:
    case = _fuse_boxes(root, "0 0.5 0.5 -0.1 0.1 0.9")
    return Case(case.args, case.names, re.escape("line 1: invalid box (negative width or height: x1 < x0"))


def box_nan(root: Path) -> Case:
    case = _fuse_boxes(root, "0 nan 0.5 0.1 0.1 0.9")
    return Case(case.args, case.names, re.escape("line 1: invalid box (not finite)"))


def box_overflowing(root: Path) -> Case:
    # finite as text, infinite in pixels: found by fuzzing (was an error without the file name)
    case = _fuse_boxes(root, "0 1e308 0.5 0.1 0.1 0.9")
    return Case(case.args, case.names, re.escape("line 1: invalid box (outside the image"))


def box_huge_class(root: Path) -> Case:
    # found by fuzzing: was an OverflowError traceback
    case = _fuse_boxes(root, "99999999999999999999999 0.5 0.5 0.1 0.1 0.9")
    return Case(case.args, case.names, "line 1: class must be an integer")


def _map_labels(root: Path, text: str, *options: str) -> tuple[list[str], Path]:
    """``map-labels`` of one label file ``labels/a.txt`` holding ``text``: (args, the file)."""
    good = _good_calibration(root / "calib.yaml")
    labels = root / "labels"
    labels.mkdir()
    (labels / "a.txt").write_text(text)
    return (["map-labels", str(good), "--labels", str(labels), "--out", str(root / "mapped"), *options],
            labels / "a.txt")


def labels_nan_map(root: Path) -> Case:
    args, labels = _map_labels(root, "0 0.5 0.5 0.1 0.1\n1 0.5 0.5 nan 0.1\n")
    return Case(args, labels, re.escape("line 2: invalid box (not finite)"))


def labels_empty_folder(root: Path) -> Case:
    good = _good_calibration(root / "calib.yaml")
    (root / "labels").mkdir()
    return Case(["map-labels", str(good), "--labels", str(root / "labels"), "--out",
                 str(root / "mapped")], root / "labels", re.escape("no label files (.txt)"))


def detections_empty_folder(root: Path) -> Case:
    good = _good_calibration(root / "calib.yaml")
    _, w, out = _detections(root, "0 0.5 0.5 0.1 0.1 0.9")
    (root / "empty").mkdir()
    return Case(["fuse", str(good), "--narrow", str(root / "empty"), "--wide", str(w), "--out",
                 str(out), "--force"], root / "empty", "no detection file has a partner")


# ------------------------------------------------------------------ issue 27: a hostile new user
def _calibration_text(root: Path) -> str:
    return _good_calibration(root / "good.yaml").read_text()


def model_named_as_markup(root: Path) -> Case:
    # text from a file prints literally, never as Rich markup
    calib = root / "calib.yaml"
    calib.write_text(_calibration_text(root).replace('"opencv-radtan"', '"[bold red]boom[/]"'))
    return Case(_fuse_with(calib, root), calib, re.escape("unknown lens model '[bold red]boom[/]'"))


def camera_block_extra_key(root: Path) -> Case:
    calib = root / "calib.yaml"
    text = _calibration_text(root)
    calib.write_text(text.replace('  wide:\n    model:', '  wide:\n    focal_mm: 1.8\n    model:', 1))
    return Case(_fuse_with(calib, root), calib, re.escape("cameras.wide has unknown key(s) ['focal_mm']"))


def calib_huge_image(root: Path) -> Case:
    calib = root / "calib.yaml"
    text = _calibration_text(root)
    calib.write_text(text.replace('{"width": 1920, "height": 1080}',
                                  '{"width": 100000000, "height": 1080}', 1))
    return Case(_fuse_with(calib, root), calib,
                re.escape("cameras.narrow.image_size 100000000x1080 is larger than 65536 px a side"))


def calib_alias_bomb(root: Path) -> Case:
    calib = root / "calib.yaml"
    lines = ["a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    lines += [f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]" for k in range(1, 10)]
    calib.write_text("\n".join(lines) + "\n")
    return Case(_fuse_with(calib, root), calib, re.escape("line 1: YAML anchors and aliases are not allowed"))


def calib_long_integer(root: Path) -> Case:
    calib = root / "calib.yaml"
    calib.write_text(_calibration_text(root).replace("H_wide_from_narrow: [[",
                                                     "H_wide_from_narrow: [[" + "7" * 5000 + ", "))
    # never converted (Python's int() refuses 5000 digits with a traceback): out of range
    return Case(_fuse_with(calib, root), calib, re.escape("H_wide_from_narrow[0][0] is out of range"))


def calib_deep_list(root: Path) -> Case:
    calib = root / "calib.yaml"
    deep = "[" * 100_000 + "]" * 100_000
    calib.write_text(_calibration_text(root).replace("quality:\n", f"quality:\n  deep: {deep}\n"))
    return Case(_fuse_with(calib, root), calib, re.escape("value of 'deep' is nested deeper than 16 levels"))


def calib_is_a_fifo(root: Path) -> Case:
    calib = root / "calib.yaml"
    os.mkfifo(calib)
    return Case(_fuse_with(calib, root), calib, re.escape("cannot read file (not a regular file: a FIFO)"))


def calib_is_dev_zero(root: Path) -> Case:
    return Case(_fuse_with(Path("/dev/zero"), root), Path("/dev/zero"),
                re.escape("cannot read file (not a regular file: a character device)"))


def fuse_too_many_boxes(root: Path) -> Case:
    good = _good_calibration(root / "calib.yaml")
    n, w, out = _detections(root, "\n".join(["0 0.5 0.5 0.01 0.01 0.9"] * 10_001))
    return Case(["fuse", str(good), "--narrow", str(n), "--wide", str(w), "--out", str(out), "--force"],
                n / "p.txt", re.escape("has 10001 boxes; one frame holds at most 10000"))


def label_zero_size(root: Path) -> Case:
    args, labels = _map_labels(root, "0 0.5 0.5 0.1 0.1\n0 0.5 0.5 0 0\n")
    return Case(args, labels, re.escape("line 2: invalid box (zero width or height: it covers no pixel)"))


def detection_zero_size(root: Path) -> Case:
    case = _fuse_boxes(root, "0 0.5 0.5 0.1 0 0.9")
    return Case(case.args, case.names, re.escape("line 1: invalid box (zero width or height"))


def fuse_one_folder_for_both(root: Path) -> Case:
    good = _good_calibration(root / "calib.yaml")
    n, _, out = _detections(root, "0 0.5 0.5 0.1 0.1 0.9")
    return Case(["fuse", str(good), "--narrow", str(n), "--wide", str(n), "--out", str(out), "--force"],
                n, re.escape("--narrow and --wide are the same folder"))


def class_heights_duplicate(root: Path) -> Case:
    heights = root / "heights.yaml"
    heights.write_text("0: 0.3\n1: 1.0\n0: 0.5\n")
    args, _ = _map_labels(root, "0 0.5 0.5 0.1 0.1\n", "--class-heights", str(heights))
    return Case(args, heights, re.escape("not valid YAML at line 3: key 0 appears twice"))


def class_heights_same_class_twice(root: Path) -> Case:
    case = class_heights_duplicate(root)
    case.names.write_text("0: 0.3\n'0': 0.5\n")
    return Case(case.args, case.names, re.escape("class 0 is given twice"))


def dangling_board_symlink(root: Path) -> Case:
    # a link to nothing among the board images: skipped and counted like any unreadable image
    cap = _capture(root / "cap")
    (cap / "boards" / "narrow" / "003.png").symlink_to(root / "gone.png")
    return Case(_intrinsics(root, cap), cap / "boards" / "narrow",
                r"only 0 of 4 images usable .*1 unreadable image \(e\.g\. 003\.png\)")


def _video(path: Path, size: tuple[int, int], frames: int = 6) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size, isColor=False)
    assert writer.isOpened()
    rng = np.random.default_rng(len(path.name))
    for _ in range(frames):
        writer.write(rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8))
    writer.release()
    return path


def extract_scene_of_another_size(root: Path) -> Case:
    # the capture's boards are 64 x 48: scenes of 32 x 24 would make it unreadable
    cap = _capture(root / "cap", scene=())
    n, w = _video(root / "n.avi", (32, 24)), _video(root / "w.avi", (32, 24))
    return Case(["extract", str(n), str(w), "--out", str(cap), "--kind", "scene"], n,
                re.escape(f"frames are 32x24, but boards/narrow of {cap} holds 64x48 images (e.g. 000.jpg)"))


def extract_one_video_for_both(root: Path) -> Case:
    cap = _capture(root / "cap", scene=())
    v = _video(root / "v.avi", SIZE)
    return Case(["extract", str(v), str(v), "--out", str(cap), "--kind", "scene"], v,
                re.escape(f"is also the narrow video ({v})"))


def _rig_outputs(root: Path) -> Path:
    """``outputs/corpus/`` under the case's CWD (the default output of the corpus rig)."""
    rig = root / "outputs" / "corpus"
    rig.mkdir(parents=True)
    (rig / "20240101T000000Z").mkdir()
    (rig / "20240101T000000Z" / "calib.yaml").write_text("an earlier run\n")
    return rig


def latest_is_a_folder(root: Path) -> Case:
    # checked before the work: nothing computed, nothing replaced
    cap = _capture(root / "cap")
    latest = _rig_outputs(root) / "latest"
    latest.mkdir()
    (latest / "notes.txt").write_text("someone's\n")
    return Case(["calibrate", str(cap), "--cache", str(root / "cache")],
                Path("outputs/corpus/latest"), re.escape("is a folder, not the link this tool writes there"))


def latest_is_a_file(root: Path) -> Case:
    cap = _capture(root / "cap")
    (_rig_outputs(root) / "latest").write_text("someone's notes\n")
    return Case(["calibrate", str(cap), "--cache", str(root / "cache")],
                Path("outputs/corpus/latest"), re.escape("is a file, not the link this tool writes there"))


def report_without_capture(root: Path) -> Case:
    out = _previous_result(root / "out")
    (out / "metrics.json").write_text(json.dumps(
        {"schema": "dualcam-calib-metrics/1", "rig": "corpus", "created_utc": "2024-05-01T12:00:00+00:00",
         "generator": "dualcam-calib 0.1.0", "cameras": {}, "homography": {}, "checks": [],
         "calibration": {}}))
    return Case(["report", str(out), "--force"], out / "metrics.json", re.escape("missing keys ['capture']"))


def report_incomplete_metrics(root: Path) -> Case:
    out = _previous_result(root / "out")
    (out / "metrics.json").write_text(json.dumps(
        {"schema": "dualcam-calib-metrics/1", "rig": "corpus", "created_utc": "2024-05-01T12:00:00+00:00",
         "generator": "dualcam-calib 0.1.0", "capture": "cap", "cameras": {}, "homography": {},
         "checks": [], "calibration": {}}))
    return Case(["report", str(out), "--force"], out / "metrics.json",
                re.escape("not a complete metrics file: missing key"))


def simulate_negative_seed(root: Path) -> Case:
    return Case(["simulate", str(root / "sim"), "--seed", "-1"], Path("simulate"),
                re.escape("seed must be a non-negative integer, not -1"))


def validate_a_failed_calibration(root: Path) -> Case:
    # its own verdict was FAIL: refused before any work, exit 1 (a failed verdict), the reason said
    calib = root / "calib.yaml"
    calib.write_text(_calibration_text(root).replace(
        "quality:\n", 'quality:\n  verdict: "fail"\n  failed_checks: ["target: board size", '
        '"extrinsics: baseline"]\n'))
    cap = _capture(root / "cap")
    return Case(["validate", str(calib), str(cap), "--out", str(root / "val"), "--cache",
                 str(root / "cache")], calib,
                re.escape("the calibration's own verdict is FAIL (its quality.verdict: target: board "
                          "size, extrinsics: baseline failed); it is not validated") + ".*--allow-failed",
                code=1)


def validate_a_failed_calibration_by_its_metrics(root: Path) -> Case:
    # a file written before calib.yaml carried its verdict: the metrics.json of its run says it
    run = root / "run"
    run.mkdir()
    calib = _good_calibration(run / "calib.yaml")
    (run / "metrics.json").write_text(json.dumps(
        {"calibration": {"created_utc": "2024-05-01T12:00:00+00:00"},
         "checks": [{"name": "extrinsics: baseline", "status": "fail"},
                    {"name": "narrow: reprojection RMS", "status": "pass"}]}))
    cap = _capture(root / "cap")
    return Case(["validate", str(calib), str(cap), "--out", str(root / "val"), "--cache",
                 str(root / "cache")], calib,
                re.escape("own verdict is FAIL (the checks of metrics.json beside it: extrinsics: "
                          "baseline failed)"), code=1)


CASES: list[Callable[[Path], Case]] = [
    empty_capture, empty_boards_folder, empty_scene_folders, zero_byte_jpg,
    zero_byte_jpg_default_layout, truncated_jpg,
    truncated_jpg_intrinsics, text_named_png, two_image_sizes, grey_board_image, lens_cap,
    blank_scene_pairs, zeta_above_one, zeta_zero, out_under_a_file, rig_name_escapes,
    rig_name_nested, calib_rig_escapes, map_labels_onto_itself,
    scene_stem_in_one_camera, target_typo_in_rig, target_typo_make_target, target_negative,
    target_millimetres, target_negative_inline, rig_not_yaml, calib_missing_key, calib_wrong_schema,
    calib_nan, calib_singular_h, calib_nan_validate, box_x1_before_x0, box_nan, box_overflowing,
    box_huge_class, labels_nan_map, labels_empty_folder, detections_empty_folder,
    # issue 27
    model_named_as_markup, camera_block_extra_key, calib_huge_image, calib_alias_bomb,
    calib_long_integer, calib_deep_list, calib_is_a_fifo, calib_is_dev_zero, fuse_too_many_boxes,
    label_zero_size, detection_zero_size, fuse_one_folder_for_both, class_heights_duplicate,
    class_heights_same_class_twice, dangling_board_symlink, extract_scene_of_another_size,
    extract_one_video_for_both, latest_is_a_folder, latest_is_a_file, report_without_capture,
    report_incomplete_metrics, simulate_negative_seed, validate_a_failed_calibration,
    validate_a_failed_calibration_by_its_metrics,
    # issue 28
    no_scene_and_no_shared_board,
]

# the renderer's lens options (issue 26)
def simulate_distortion_count(root: Path) -> Case:
    return Case(["simulate", str(root / "sim"), "--narrow-distortion=-0.1,0.05,0"],
                Path("--narrow-distortion"), re.escape("expected 4 or 5 or 8 or 12 or 14 comma-separated"))


def simulate_folding_lens(root: Path) -> Case:
    return Case(["simulate", str(root / "sim"), "--n-boards", "0", "--n-scenes", "0",
                 "--narrow-distortion=-0.9,0,0,0,0"], Path("simulate"),
                re.escape("the narrow lens given folds inside the image"))


# the sagging board (issue 26): two finite numbers of at most 50 mm
def _sag_case(root: Path, value: str, message: str) -> Case:
    """``simulate --board-sag-mm=VALUE`` (nothing rendered) refused with ``message``."""
    return Case(["simulate", str(root / "sim"), "--n-boards", "0", "--n-scenes", "0",
                 f"--board-sag-mm={value}"], Path("--board-sag-mm"), re.escape(message))


def simulate_sag_count(root: Path) -> Case:
    return _sag_case(root, "1.5", "expected 2 comma-separated finite numbers, got '1.5'")


def simulate_sag_nan(root: Path) -> Case:
    return _sag_case(root, "1.5,nan", "expected 2 comma-separated finite numbers, got '1.5,nan'")


def simulate_sag_huge(root: Path) -> Case:
    return _sag_case(root, "0,-80", "the sag must be at most 50 mm on each axis, got '0,-80'")


CASES += [simulate_distortion_count, simulate_folding_lens, simulate_sag_count, simulate_sag_nan,
          simulate_sag_huge]


# ------------------------------------------------------------------ the three properties
def snapshot(root: Path) -> dict[str, bytes]:
    """Every path under ``root`` (folders, links, file bytes), the detection cache aside."""
    out: dict[str, bytes] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.split("/")[0] == "cache":
            continue
        if p.is_symlink():
            out[rel] = b"-> " + os.fsencode(os.readlink(p))
        elif p.is_dir():
            out[rel + "/"] = b""
        elif not p.is_file():  # a FIFO (a case's input): reading it would block
            out[rel] = b"<not a regular file>"
        else:
            out[rel] = p.read_bytes()
    return out


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "DUALCAM_CACHE": str(cwd / "cache"), "PYTHONPATH": str(Path(__file__).parents[1])}
    return subprocess.run([sys.executable, "-m", "dualcam_calib", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("make", CASES, ids=[c.__name__ for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing(make: Callable[[Path], Case], tmp_path: Path) -> None:
    case = make(tmp_path)
    before = snapshot(tmp_path)
    proc = run_cli(case.args, tmp_path)
    output = proc.stdout + proc.stderr
    lines = [line for line in output.splitlines() if line.strip()]
    assert proc.returncode == case.code, (proc.returncode, output)
    assert "Traceback" not in output, output
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"error: {case.names}: "), (lines[0], str(case.names))
    assert re.search(case.problem, lines[0]), (case.problem, lines[0])
    after = snapshot(tmp_path)
    assert sorted(after) == sorted(before), sorted(set(after) ^ set(before))
    assert after == before, [k for k in before if after[k] != before[k]]


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    case = rig_not_yaml(tmp_path)
    proc = run_cli(["--debug", *case.args], tmp_path)
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr and "CaptureError" in proc.stderr, proc.stderr


def test_corpus_readme_lists_every_file() -> None:
    listed = set(re.findall(r"^- `([^`]+)`", (CORPUS / "README.md").read_text(), re.MULTILINE))
    assert listed == {p.name for p in CORPUS.iterdir() if p.name != "README.md"}
