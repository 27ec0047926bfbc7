"""Tests for the capture-layout loader (dualcam_calib.io.capture)."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from dualcam_calib.errors import CaptureError, TargetError
from dualcam_calib.io.capture import (
    CAMERAS,
    CameraHint,
    Capture,
    ImagePair,
    RigConfig,
    describe,
    load_capture,
    load_rig,
    rig_to_text,
)
from dualcam_calib.io.targets import CharucoSpec, ChessboardSpec

TARGET = {
    "type": "charuco",
    "squares_x": 14,
    "squares_y": 10,
    "square_size_m": 0.05,
    "marker_size_m": 0.037,
    "dictionary": "DICT_5X5_250",
}


def write_rig(root: Path, **overrides: object) -> Path:
    """Write rig.yaml in ``root``; a value of None in ``overrides`` drops that key."""
    data: dict[str, object] = {"name": "dualcam-sim", "target": dict(TARGET)}
    data.update(overrides)
    data = {k: v for k, v in data.items() if v is not None}
    root.mkdir(parents=True, exist_ok=True)
    path = root / "rig.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def write_image(path: Path, size: tuple[int, int] = (64, 48)) -> Path:
    """A grey image of (width, height) ``size``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    width, height = size
    if not cv2.imwrite(str(path), np.full((height, width), 128, np.uint8)):
        raise RuntimeError(f"cv2.imwrite failed for {path}")
    return path


def make_capture(
    root: Path,
    narrow: tuple[str, ...] = ("000", "001", "002"),
    wide: tuple[str, ...] = ("000", "002", "003"),
    scene: tuple[str, ...] = (),
    **rig: object,
) -> Path:
    write_rig(root, **rig)
    for stem in narrow:
        write_image(root / "boards" / "narrow" / f"{stem}.png")
    for stem in wide:
        write_image(root / "boards" / "wide" / f"{stem}.jpg", (80, 60))
    for stem in scene:
        write_image(root / "scene" / "narrow" / f"{stem}.png")
        write_image(root / "scene" / "wide" / f"{stem}.png", (80, 60))
    return root


@contextlib.contextmanager
def raises_at(exc_type: type[Exception], match: str, path: Path) -> Iterator[None]:
    """Expect ``exc_type`` with a one-line message matching ``match`` that names ``path``."""
    with pytest.raises(exc_type, match=match) as info:
        yield
    assert info.value.path == path
    assert "\n" not in str(info.value)
    assert str(info.value).startswith(f"{path}: ")


# ---------------------------------------------------------------- good layouts


def test_good_layout_loads(tmp_path: Path) -> None:
    root = make_capture(tmp_path / "cap", scene=("s1", "s0"))
    (root / "ground_truth.yaml").write_text("x: 1\n")
    (root / "README.md").write_text("notes\n")
    (root / "boards" / "narrow" / "notes.txt").write_text("ignored\n")
    (root / "boards" / "narrow" / ".hidden.png").write_text("ignored\n")
    (root / "boards" / "wide" / "sub.png").mkdir()
    write_image(root / "boards" / "wide" / "sub.png" / "999.png")

    cap = load_capture(root, require_scene=True)
    assert isinstance(cap, Capture)
    assert cap.root == root
    assert cap.rig.name == "dualcam-sim"
    assert cap.rig.target == CharucoSpec(14, 10, 0.05, 0.037, "DICT_5X5_250")
    assert dict(cap.rig.cameras) == {"narrow": CameraHint("auto"), "wide": CameraHint("auto")}
    assert cap.board_stems("narrow") == ("000", "001", "002")
    assert cap.board_stems("wide") == ("000", "002", "003")
    assert cap.boards["wide"][0] == root / "boards" / "wide" / "000.jpg"
    assert [p.stem for p in cap.board_pairs()] == ["000", "002"]
    assert cap.board_pairs()[1] == ImagePair(
        "002", root / "boards" / "narrow" / "002.png", root / "boards" / "wide" / "002.jpg"
    )
    assert cap.scene == (
        ImagePair("s0", root / "scene" / "narrow" / "s0.png", root / "scene" / "wide" / "s0.png"),
        ImagePair("s1", root / "scene" / "narrow" / "s1.png", root / "scene" / "wide" / "s1.png"),
    )
    assert cap.image_size("narrow") == (64, 48)
    assert cap.image_size("wide") == (80, 60)
    assert describe(cap) == {
        "name": "dualcam-sim",
        "target": TARGET,
        "cameras": {
            "narrow": {"model_hint": "auto", "image_size": [64, 48], "board_images": 3},
            "wide": {"model_hint": "auto", "image_size": [80, 60], "board_images": 3},
        },
        "board_pairs": 2,
        "scene_pairs": 2,
    }


def test_image_size_is_cached(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    cap = load_capture(root)
    assert cap.image_size("narrow") == (64, 48)
    (root / "boards" / "narrow" / "001.png").write_bytes(b"")  # broken after the first read
    assert cap.image_size("narrow") == (64, 48)


def test_target_as_relative_path_and_model_hints(tmp_path: Path) -> None:
    targets = tmp_path / "targets"
    targets.mkdir()
    (targets / "board.yaml").write_text(
        yaml.safe_dump({"type": "chessboard", "squares_x": 9, "squares_y": 7,
                        "square_size_m": 0.03})
    )
    root = make_capture(
        tmp_path / "cap",
        target="../targets/board.yaml",
        cameras={"wide": {"model": "opencv-fisheye"}},
    )
    cap = load_capture(root)
    assert cap.rig.target == ChessboardSpec(9, 7, 0.03)
    assert cap.rig.cameras["narrow"] == CameraHint("auto")
    assert cap.rig.cameras["wide"] == CameraHint("opencv-fisheye")
    assert tuple(cap.rig.cameras) == CAMERAS
    assert describe(cap)["cameras"]["wide"]["model_hint"] == "opencv-fisheye"


def test_load_rig_direct(tmp_path: Path) -> None:
    path = write_rig(tmp_path, cameras={"narrow": {"model": "opencv-rational"}, "wide": {}})
    rig = load_rig(path)
    assert isinstance(rig, RigConfig)
    assert rig.cameras["narrow"].model == "opencv-rational"
    assert rig.cameras["wide"].model == "auto"


def test_rig_text_round_trips_every_key(tmp_path: Path) -> None:
    """What extract and capture write as rig.yaml reads back as the rig given (the depth range
    included: extract once dropped it)."""
    for extra in ({}, {"depth_range_m": [60.0, 300.0]}):
        rig = load_rig(write_rig(tmp_path, cameras={"narrow": {"model": "opencv-rational"}, "wide": {}},
                                 **extra))
        (tmp_path / "copy").mkdir(exist_ok=True)
        (tmp_path / "copy" / "rig.yaml").write_text(rig_to_text(rig))
        again = load_rig(tmp_path / "copy" / "rig.yaml")
        assert again == rig
        assert again.depth_range_m == tuple(extra.get("depth_range_m", rig.depth_range_m))
        assert ("depth_range_m" in yaml.safe_load(rig_to_text(rig))) == bool(extra)


def test_boards_optional_and_scene_optional(tmp_path: Path) -> None:
    root = tmp_path / "cap"
    write_rig(root)
    write_image(root / "scene" / "narrow" / "a.png")
    write_image(root / "scene" / "wide" / "a.png")
    cap = load_capture(root, require_boards=False)
    assert cap.boards == {"narrow": (), "wide": ()}
    assert len(cap.scene) == 1
    assert describe(cap)["cameras"]["narrow"]["image_size"] == [64, 48]


# ---------------------------------------------------------------- bad layouts


def test_missing_root(tmp_path: Path) -> None:
    root = tmp_path / "nope"
    with raises_at(CaptureError, "not found", root):
        load_capture(root)


def test_root_is_a_file(tmp_path: Path) -> None:
    root = tmp_path / "file"
    root.write_text("x")
    with raises_at(CaptureError, "not a folder", root):
        load_capture(root)


def test_missing_rig_yaml(tmp_path: Path) -> None:
    write_image(tmp_path / "boards" / "narrow" / "0.png")
    with raises_at(CaptureError, "missing rig.yaml", tmp_path / "rig.yaml"):
        load_capture(tmp_path)


def test_rig_yaml_not_yaml(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    (root / "rig.yaml").write_text("name: [unclosed\n")
    with raises_at(CaptureError, "not valid YAML", root / "rig.yaml"):
        load_capture(root)


def test_rig_yaml_not_a_mapping(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    (root / "rig.yaml").write_text("- a\n- b\n")
    with raises_at(CaptureError, "must be a mapping", root / "rig.yaml"):
        load_capture(root)


def test_rig_yaml_unknown_key(tmp_path: Path) -> None:
    root = make_capture(tmp_path, colour="red")
    with raises_at(CaptureError, re.escape("unknown key(s) ['colour']"), root / "rig.yaml"):
        load_capture(root)


@pytest.mark.parametrize(
    ("rig", "match"),
    [
        ({"name": ""}, "'name' must be one folder name"),
        ({"name": "../../escape"}, "'name' must be one folder name .* got '../../escape'"),
        ({"name": "front/left cam"}, "'name' must be one folder name"),
        ({"name": None}, re.escape("missing key(s) ['name']")),
        ({"cameras": {"middle": {}}}, re.escape("unknown camera(s) ['middle']")),
        ({"cameras": {"narrow": {"modle": "auto"}}}, re.escape("unknown key(s) ['modle']")),
        ({"cameras": {"narrow": "auto"}}, "'cameras.narrow' must be a mapping"),
    ],
)
def test_rig_yaml_bad_values(tmp_path: Path, rig: dict, match: str) -> None:
    root = make_capture(tmp_path, **rig)
    with raises_at(CaptureError, match, root / "rig.yaml"):
        load_capture(root)


def test_bad_model_hint(tmp_path: Path) -> None:
    root = make_capture(tmp_path, cameras={"wide": {"model": "pinhole"}})
    with raises_at(CaptureError, "'cameras.wide.model' must be one of .*'pinhole'",
                   root / "rig.yaml"):
        load_capture(root)


def test_target_typo_key(tmp_path: Path) -> None:
    target = dict(TARGET)
    target["sqaures_x"] = target.pop("squares_x")
    root = make_capture(tmp_path, target=target)
    with raises_at(TargetError, re.escape("unknown key(s) ['sqaures_x']"), root / "rig.yaml"):
        load_capture(root)


def test_target_negative_square_size(tmp_path: Path) -> None:
    root = make_capture(tmp_path, target={**TARGET, "square_size_m": -0.05})
    with raises_at(TargetError, "square_size_m must be a positive", root / "rig.yaml"):
        load_capture(root)


def test_target_file_errors_name_the_target_file(tmp_path: Path) -> None:
    root = make_capture(tmp_path / "cap", target="board.yaml")
    with raises_at(TargetError, "file not found", root / "board.yaml"):
        load_capture(root)
    (root / "board.yaml").write_text(yaml.safe_dump({**TARGET, "marker_size_m": 0}))
    with raises_at(TargetError, "marker_size_m must be a positive", root / "board.yaml"):
        load_capture(root)


def test_missing_boards_wide(tmp_path: Path) -> None:
    root = make_capture(tmp_path, wide=())
    with raises_at(CaptureError, "missing folder", root / "boards" / "wide"):
        load_capture(root)


def test_missing_boards(tmp_path: Path) -> None:
    write_rig(tmp_path)
    with raises_at(CaptureError, "missing folder", tmp_path / "boards"):
        load_capture(tmp_path)


def test_empty_boards_narrow(tmp_path: Path) -> None:
    root = make_capture(tmp_path, narrow=())
    (root / "boards" / "narrow").mkdir(parents=True)
    (root / "boards" / "narrow" / "readme.txt").write_text("no images here")
    with raises_at(CaptureError, re.escape("no images (.png, .jpg)"), root / "boards" / "narrow"):
        load_capture(root)


def test_scene_required_but_missing(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    with raises_at(CaptureError, "missing folder", root / "scene"):
        load_capture(root, require_scene=True)


def test_scene_missing_camera_folder(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    write_image(root / "scene" / "narrow" / "a.png")
    with raises_at(CaptureError, "missing folder", root / "scene" / "wide"):
        load_capture(root)


def test_scene_stem_only_in_narrow(tmp_path: Path) -> None:
    root = make_capture(tmp_path, scene=("001", "002"))
    odd = write_image(root / "scene" / "narrow" / "003.png")
    with raises_at(CaptureError, "scene stem '003' has no partner in scene/wide", odd):
        load_capture(root)


def test_duplicate_stem_two_suffixes(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    dup = write_image(root / "boards" / "narrow" / "001.jpg")
    second = root / "boards" / "narrow" / "001.png"
    with raises_at(CaptureError, "stem '001' appears twice", second):
        load_capture(root)
    assert dup.exists()


def test_two_image_sizes_in_one_camera(tmp_path: Path) -> None:
    root = make_capture(tmp_path, scene=("s0",))
    odd = write_image(root / "scene" / "wide" / "s0.png", (96, 72))
    cap = load_capture(root)
    assert cap.image_size("narrow") == (64, 48)
    with raises_at(CaptureError, "image size 96x72 differs from 80x60 of boards/wide/000.jpg",
                   odd):
        cap.image_size("wide")
    with raises_at(CaptureError, "image size 96x72", odd):
        describe(cap)


def _broken(root: Path, content: bytes) -> Path:
    path = root / "boards" / "narrow" / "001.png"
    path.write_bytes(content)
    return path


@pytest.mark.parametrize("content", [b"", b"this is not an image\n", b"\x89PNG\r\n\x1a\n\x00\x00"])
def test_an_unreadable_image_leaves_the_size_to_the_others(tmp_path: Path, content: bytes) -> None:
    # an unreadable frame is skipped and reported where it is decoded (detection), never a
    # reason to lose the capture; the camera's size comes from the readable images
    root = make_capture(tmp_path)
    good = load_capture(root).image_size("narrow")
    _broken(root, content)
    assert load_capture(root).image_size("narrow") == good
    assert describe(load_capture(root))["cameras"]["narrow"]["image_size"] == list(good)


def test_no_readable_image_is_an_error_naming_one(tmp_path: Path) -> None:
    root = make_capture(tmp_path)
    for p in (root / "boards" / "narrow").iterdir():
        p.write_bytes(b"")
    first = sorted((root / "boards" / "narrow").iterdir())[0]
    with raises_at(CaptureError, r"no readable image for camera 'narrow' \(first: unreadable image "
                   r"\(empty file\)\)", first):
        load_capture(root).image_size("narrow")
