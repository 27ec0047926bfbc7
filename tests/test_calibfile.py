"""calib.yaml (schema dualcam-calib/1): round trip, strict reading, fuzzing, the runtime loader.

Fast: no rendering. The calibration is built from a ``make_rig`` rig's true cameras, its plane
homography at 25 m, region R0 and extrinsics.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from conftest import checkout_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dualcam_calib.calib.region import region_r0
from dualcam_calib.errors import SchemaError
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import (
    REQUIRED_KEYS,
    SCHEMA,
    CalibrationFile,
    dump_text,
    from_data,
    parse_text,
    read_calibration,
)
from dualcam_calib.runtime.mapping import MappingLUT, map_narrow_to_wide
from dualcam_calib.sim.render import make_rig

ROOT = Path(__file__).resolve().parents[1]
SEED = 5


def _calibration(seed: int = SEED, extrinsics: bool = True, quality: bool = True) -> CalibrationFile:
    rig = make_rig(seed)
    H = rig.plane_homography([0.0, 0.0, 1.0], 25.0)
    region = region_r0(rig.narrow, rig.wide, H)
    extra = {"narrow": {"rms_px": 0.1183, "heldout_rms_px": 0.1342, "views_used": 14},
             "wide": {"rms_px": 0.2071, "heldout_rms_px": 0.2311, "views_used": 15}}
    q = {"narrow_rms_px": 0.1183, "wide_rms_px": 0.2071, "homography_inliers": 412,
         "homography_inlier_rms_px": 0.2874, "mapping_uncertainty_rms_px": 0.0123} if quality else {}
    return CalibrationFile(
        "dualcam-test", "2024-05-01T12:00:00+00:00", "dualcam-calib 0.1.0", rig.narrow, rig.wide,
        H, region, 0.5,
        rig.R_wide_from_narrow if extrinsics else None,
        rig.t_wide_from_narrow_m if extrinsics else None, extra, q)


@pytest.fixture(scope="module")
def calib() -> CalibrationFile:
    return _calibration()


@pytest.fixture(scope="module")
def text(calib: CalibrationFile) -> str:
    return calib.dumps()


@pytest.fixture(scope="module")
def data(text: str) -> dict[str, Any]:
    return parse_text(text)


@pytest.fixture(scope="module")
def calib_path(tmp_path_factory: pytest.TempPathFactory, text: str) -> Path:
    path = tmp_path_factory.mktemp("calib") / "calib.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def _write(tmp_path: Path, content: str | dict[str, Any], name: str = "calib.yaml") -> Path:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else dump_text(content), encoding="utf-8")
    return path


def _raises(path: Path, match: str) -> SchemaError:
    with pytest.raises(SchemaError, match=match) as info:
        read_calibration(path)
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    assert "\n" not in str(info.value)
    return info.value


def _walk_numbers(value: Any) -> list[Any]:
    if isinstance(value, dict):
        return [n for v in value.values() for n in _walk_numbers(v)]
    if isinstance(value, list):
        return [n for v in value for n in _walk_numbers(v)]
    return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


# ------------------------------------------------------------------ round trip
@pytest.mark.parametrize("seed", [SEED, 11])
@pytest.mark.parametrize("optional", [True, False])
def test_write_read_write_is_byte_identical(tmp_path: Path, seed: int, optional: bool) -> None:
    cal = _calibration(seed, extrinsics=optional, quality=optional)
    first = cal.dumps()
    path = _write(tmp_path, first)
    back = read_calibration(path)
    assert back.dumps() == first
    assert path.read_text(encoding="utf-8") == first
    assert back.narrow == cal.narrow and back.wide == cal.wide
    np.testing.assert_array_equal(back.H_wide_from_narrow, cal.H_wide_from_narrow)
    np.testing.assert_array_equal(back.region.polygon_px, cal.region.polygon_px)
    np.testing.assert_array_equal(back.region.bbox_px, cal.region.bbox_px)
    assert back.zeta == 0.5
    if optional:
        np.testing.assert_array_equal(back.R_wide_from_narrow, cal.R_wide_from_narrow)
        np.testing.assert_array_equal(back.t_wide_from_narrow_m, cal.t_wide_from_narrow_m)
        assert back.quality == cal.quality
    else:
        assert back.R_wide_from_narrow is None and back.t_wide_from_narrow_m is None
        assert list(parse_text(first)) == list(REQUIRED_KEYS)
    assert back.camera_extra == cal.camera_extra


def test_stdlib_parser_agrees_with_pyyaml(text: str, data: dict[str, Any]) -> None:
    assert data == yaml.safe_load(text)
    assert from_data(yaml.safe_load(text)).dumps() == text


def test_values_are_plain_floats(calib: CalibrationFile, data: dict[str, Any]) -> None:
    for source in (calib.to_data(), data):
        arrays = [source["H_wide_from_narrow"], source["R0"], source["wide_from_narrow"],
                  source["fusion"]]
        for cam in ("narrow", "wide"):
            arrays += [source["cameras"][cam]["camera_matrix"], source["cameras"][cam]["distortion"]]
        numbers = _walk_numbers(arrays)
        assert len(numbers) > 100
        assert all(type(v) is float for v in numbers), {type(v) for v in numbers}
        assert all(math.isfinite(v) for v in numbers)
        sizes = [source["cameras"][c]["image_size"] for c in ("narrow", "wide")]
        assert all(type(v) is int for s in sizes for v in s.values())
    back = from_data(data)
    for arr in (back.H_wide_from_narrow, back.R_wide_from_narrow, back.t_wide_from_narrow_m,
                back.region.polygon_px, back.narrow.camera_matrix, back.wide.distortion):
        assert isinstance(arr, np.ndarray) and arr.dtype == np.float64


def test_keys_are_the_public_contract(data: dict[str, Any], text: str) -> None:
    assert list(data) == ["schema", "rig", "created_utc", "generator", "cameras", "H_wide_from_narrow",
                          "R0", "fusion", "wide_from_narrow", "quality"]
    assert data["schema"] == SCHEMA == "dualcam-calib/1"
    assert text.startswith('schema: "dualcam-calib/1"\n')
    assert list(data["cameras"]) == ["narrow", "wide"]
    for cam, model in (("narrow", "opencv-radtan"), ("wide", "opencv-fisheye")):
        block = data["cameras"][cam]
        assert list(block)[:5] == ["model", "image_size", "camera_matrix", "distortion", "rms_px"]
        assert block["model"] == model
        assert block["image_size"] == {"width": 1920, "height": 1080}
        assert np.shape(block["camera_matrix"]) == (3, 3)
        assert len(block["distortion"]) == {"opencv-radtan": 5, "opencv-fisheye": 4}[model]
    assert np.shape(data["H_wide_from_narrow"]) == (3, 3)
    assert list(data["R0"]) == ["polygon_px", "bbox_px"]
    assert np.shape(data["R0"]["polygon_px"])[1] == 2 and len(data["R0"]["bbox_px"]) == 4
    assert data["fusion"] == {"zeta": 0.5}
    assert list(data["wide_from_narrow"]) == ["R", "t_m"]
    assert np.shape(data["wide_from_narrow"]["R"]) == (3, 3)
    assert len(data["wide_from_narrow"]["t_m"]) == 3
    assert isinstance(data["quality"], dict)


def test_file_holds_the_true_geometry(calib: CalibrationFile) -> None:
    rig = make_rig(SEED)
    H = rig.plane_homography([0.0, 0.0, 1.0], 25.0)
    np.testing.assert_array_equal(calib.H_wide_from_narrow, H)
    assert abs(H[2, 2] - 1.0) < 1e-15


def test_hand_edited_block_yaml_reads_through_the_fallback(tmp_path: Path, data: dict[str, Any],
                                                           text: str) -> None:
    block = yaml.safe_dump(data, sort_keys=False)
    with pytest.raises(SchemaError):
        parse_text(block)  # not the regular form: the strict parser refuses it
    commented = "# edited by hand\n" + block.replace("fusion:\n", "fusion:  # tuned on the test set\n")
    for variant in (block, commented):
        back = read_calibration(_write(tmp_path, variant))
        assert back.dumps() == text


# ------------------------------------------------------------------ strict reading
def test_unknown_schema_version(tmp_path: Path, data: dict[str, Any]) -> None:
    bad = {**data, "schema": "dualcam-calib/2"}
    _raises(_write(tmp_path, bad), r"unsupported schema 'dualcam-calib/2'")


def _drop(data: dict[str, Any], dotted: str) -> dict[str, Any]:
    out = copy.deepcopy(data)
    *parents, leaf = dotted.split(".")
    node = out
    for p in parents:
        node = node[p]
    del node[leaf]
    return out


@pytest.mark.parametrize("key", REQUIRED_KEYS)
def test_missing_top_level_key(tmp_path: Path, data: dict[str, Any], key: str) -> None:
    path = _write(tmp_path, _drop(data, key))
    if key == "schema":
        _raises(path, r"schema None")  # no schema: reported as an unsupported schema
    else:
        _raises(path, rf"missing key\(s\) \['{key}'\]")


@pytest.mark.parametrize("key", [
    "cameras.narrow", "cameras.wide",
    *[f"cameras.{cam}.{k}" for cam in ("narrow", "wide")
      for k in ("model", "image_size", "camera_matrix", "distortion", "rms_px")],
    "cameras.wide.image_size.height", "R0.polygon_px", "R0.bbox_px", "fusion.zeta",
    "wide_from_narrow.R", "wide_from_narrow.t_m",
])
def test_missing_nested_key(tmp_path: Path, data: dict[str, Any], key: str) -> None:
    leaf = key.split(".")[-1]
    pattern = {"cameras.narrow": "narrow", "cameras.wide": "wide", "fusion.zeta": "zeta",
               "cameras.wide.image_size.height": "image_size"}.get(key, re.escape(leaf))
    _raises(_write(tmp_path, _drop(data, key)), pattern)


def test_unknown_top_level_key(tmp_path: Path, data: dict[str, Any]) -> None:
    _raises(_write(tmp_path, {**data, "notes": "hello"}), r"unknown key\(s\) \['notes'\]")


def _with(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(data)
    *parents, leaf = dotted.split(".")
    node = out
    for p in parents:
        node = node[p]
    node[leaf] = value
    return out


_H_SHAPE = r"H_wide_from_narrow must have shape \(3, 3\)"


@pytest.mark.parametrize(("key", "value", "pattern"), [
    ("H_wide_from_narrow", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], _H_SHAPE),
    ("H_wide_from_narrow", [1.0, 0.0, 0.0], _H_SHAPE),
    ("H_wide_from_narrow", [[1.0, 0.0, 0.0], [0.0, 1.0], [0.0, 0.0, 1.0]], r"H_wide_from_narrow"),
    ("cameras.narrow.camera_matrix", [[2000.0, 0.0], [0.0, 2000.0]], r"cameras\.narrow: camera_matrix"),
    ("cameras.wide.camera_matrix", [[900.0, 0.0, 960.0], [0.0, 900.0, 540.0]],
     r"cameras\.wide: camera_matrix"),
    ("cameras.narrow.distortion", [-0.1, 0.02, 0.0, 0.0],
     r"cameras\.narrow: opencv-radtan needs 5 distortion coefficients, got 4"),
    ("cameras.wide.distortion", [-0.03, 0.0, 0.0, 0.0, 0.0],
     r"cameras\.wide: opencv-fisheye needs 4 distortion coefficients, got 5"),
    ("cameras.wide.model", "opencv-rational", r"opencv-rational needs 8 distortion coefficients, got 4"),
    ("cameras.narrow.model", "pinhole", r"unknown lens model 'pinhole'"),
    ("cameras.narrow.image_size", [1920, 1080], r"image_size"),
    ("cameras.narrow.rms_px", -0.1, r"cameras\.narrow\.rms_px"),
    ("R0.polygon_px", [[0.0, 0.0], [10.0, 0.0]], r"R0: .*at least 3 vertices"),
    ("R0.bbox_px", [0.0, 0.0, 10.0], r"R0: .*bbox_px must have shape"),
    ("wide_from_narrow.t_m", [0.0, 0.04], r"wide_from_narrow\.t_m must have shape \(3,\)"),
    ("wide_from_narrow.R", [[1.0, 0.0], [0.0, 1.0]], r"wide_from_narrow\.R must have shape \(3, 3\)"),
    ("rig", "", r"rig must be a non-empty string"),
    ("created_utc", 20240501, r"created_utc must be a non-empty string"),
])
def test_wrong_shapes_and_types(tmp_path: Path, data: dict[str, Any], key: str, value: Any,
                                pattern: str) -> None:
    _raises(_write(tmp_path, _with(data, key, value)), pattern)


_NAN_CASES = [
    ("H_wide_from_narrow", lambda d: d["H_wide_from_narrow"][1], 1, r"H_wide_from_narrow"),
    ("distortion", lambda d: d["cameras"]["narrow"]["distortion"], 0, r"cameras\.narrow.*distortion"),
    ("distortion", lambda d: d["cameras"]["wide"]["distortion"], 3, r"cameras\.wide.*distortion"),
    ("polygon_px", lambda d: d["R0"]["polygon_px"][2], 0, r"R0(: |\.).*polygon_px"),
]


def _nan_text(data: dict[str, Any], get: Any, index: int) -> str:
    bad = copy.deepcopy(data)
    get(bad)[index] = "__NAN__"
    return dump_text(bad).replace('"__NAN__"', "NaN")


@pytest.mark.parametrize(("key", "get", "index", "where"), _NAN_CASES)
def test_nan_text_is_rejected_by_both_readers(tmp_path: Path, data: dict[str, Any], key: str, get: Any,
                                              index: int, where: str) -> None:
    text = _nan_text(data, get, index)
    assert "NaN" in text and "__NAN__" not in text
    path = _write(tmp_path, text)
    # the strict standard-library parser: JSON has no NaN literal
    with pytest.raises(SchemaError, match=rf"line \d+: value of '{key}' is not valid \(NaN is not allowed\)"):
        parse_text(text, path)
    # read_calibration falls back to PyYAML, which reads `NaN` as a string: still rejected
    _raises(path, rf"{where}.*(NaN|non-finite|finite)")


_NO_YAML_BUG = (
    "calibfile.read_calibration: without PyYAML the fallback's bare `raise` inside `except ImportError` "
    "re-raises the ImportError (ModuleNotFoundError: import of yaml halted), not the strict parser's "
    "SchemaError, so the runtime gets an ImportError for any file not in the regular form")


@pytest.mark.parametrize("case", ["nan-H", "nan-distortion", "nan-R0", "block-style"])
def test_without_pyyaml_the_strict_error_stands(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                data: dict[str, Any], case: str) -> None:
    if case == "block-style":
        text, pattern = yaml.safe_dump(data, sort_keys=False), r"line 1: value of 'schema' is not valid"
    else:
        key, get, index, _ = _NAN_CASES[{"nan-H": 0, "nan-distortion": 1, "nan-R0": 3}[case]]
        text, pattern = _nan_text(data, get, index), rf"value of '{key}' is not valid \(NaN is not allowed\)"
    path = _write(tmp_path, text)
    monkeypatch.setitem(sys.modules, "yaml", None)  # the runtime's environment: no PyYAML
    _raises(path, pattern)


@pytest.mark.parametrize(("key", "get", "index", "where"), _NAN_CASES)
def test_yaml_native_nan_is_rejected(tmp_path: Path, data: dict[str, Any], key: str, get: Any,
                                     index: int, where: str) -> None:
    bad = copy.deepcopy(data)
    get(bad)[index] = float("nan")
    text = yaml.safe_dump(bad, sort_keys=False)
    assert ".nan" in text
    _raises(_write(tmp_path, text), rf"{where}.*(NaN|non-finite|finite)")


def test_infinity_is_rejected(tmp_path: Path, data: dict[str, Any]) -> None:
    text = dump_text(data).replace(json.dumps(data["H_wide_from_narrow"][0][0]), "1e400", 1)
    _raises(_write(tmp_path, text), r"H_wide_from_narrow(\[\d+\]\[\d+\])? contains NaN or infinity")


def test_writer_refuses_non_finite(calib: CalibrationFile) -> None:
    H = calib.H_wide_from_narrow.copy()
    H[0, 1] = np.nan
    bad = CalibrationFile(calib.rig, calib.created_utc, calib.generator, calib.narrow, calib.wide, H,
                          calib.region)
    with pytest.raises(SchemaError, match="non-finite"):
        bad.dumps()


@pytest.mark.parametrize("H", [
    np.zeros((3, 3)),
    np.array([[0.4, 0.0, 557.0], [0.0, 0.4, 328.0], [0.4, 0.4, 885.0]]),  # row 3 = row 1 + row 2
    np.outer([1.0, 2.0, 1e-3], [0.5, 0.1, 300.0]),  # rank 1
], ids=["zeros", "rank2", "rank1"])
def test_singular_homography(tmp_path: Path, data: dict[str, Any], H: np.ndarray) -> None:
    assert np.linalg.matrix_rank(H) < 3
    path = _write(tmp_path, _with(data, "H_wide_from_narrow", H.tolist()))
    _raises(path, r"H_wide_from_narrow is singular")


@pytest.mark.parametrize("zeta", [0.0, -0.1, 1.5, 1.0000001, True, "0.5", None])
def test_zeta_out_of_range(tmp_path: Path, data: dict[str, Any], zeta: Any) -> None:
    _raises(_write(tmp_path, _with(data, "fusion.zeta", zeta)), r"fusion\.zeta must be a number in \(0, 1\]")


@pytest.mark.parametrize("zeta", [1e-3, 0.5, 1.0, 1])
def test_zeta_in_range(tmp_path: Path, data: dict[str, Any], zeta: float) -> None:
    assert read_calibration(_write(tmp_path, _with(data, "fusion.zeta", zeta))).zeta == zeta


def test_extra_fusion_key_is_rejected(tmp_path: Path, data: dict[str, Any]) -> None:
    _raises(_write(tmp_path, _with(data, "fusion", {"zeta": 0.5, "iou": "region"})), r"fusion must be")


@pytest.mark.parametrize("R", [
    2.0 * np.eye(3),
    np.diag([1.0, 1.0, -1.0]),  # a reflection: orthogonal, det -1
    np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    np.zeros((3, 3)),
], ids=["scaled", "reflection", "sheared", "zeros"])
def test_rotation_must_be_a_rotation(tmp_path: Path, data: dict[str, Any], R: np.ndarray) -> None:
    path = _write(tmp_path, _with(data, "wide_from_narrow.R", R.tolist()))
    _raises(path, r"wide_from_narrow\.R is not a rotation")


@pytest.mark.parametrize(("content", "pattern"), [
    ("cameras: [unclosed\n  : ]]\n", r"not valid YAML"),
    ("schema: 'dualcam-calib/1\nrig: x\n", r"not valid YAML"),
    ("- just\n- a list\n", r"not a calibration file \(expected a mapping, got list\)"),
    ("just a sentence, not YAML mapping data\n", r"not a calibration file \(expected a mapping, got str\)"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", r"cannot read file \(UnicodeDecodeError\)"),
], ids=["yaml-syntax", "unterminated-quote", "list", "scalar", "binary"])
def test_not_a_yaml_file(tmp_path: Path, content: str | bytes, pattern: str) -> None:
    path = tmp_path / "calib.yaml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    _raises(path, pattern)


@pytest.mark.parametrize("content", ["", "\n\n", "# only a comment\n"], ids=["empty", "blank", "comment"])
def test_empty_file(tmp_path: Path, content: str) -> None:
    _raises(_write(tmp_path, content), r"unsupported schema None")


def test_missing_file_and_directory(tmp_path: Path) -> None:
    _raises(tmp_path / "nope" / "calib.yaml", r"file not found")
    _raises(tmp_path, r"cannot read file")


def test_duplicate_key_is_rejected_by_the_strict_parser(text: str) -> None:
    line = next(x for x in text.splitlines() if x.startswith("rig:"))
    with pytest.raises(SchemaError, match=r"key 'rig' appears twice"):
        parse_text(text.replace(line, line + "\n" + line))


# ------------------------------------------------------------------ known bugs (package code)
def test_exponent_floats_read_the_same_with_pyyaml(calib: CalibrationFile) -> None:
    extra = copy.deepcopy(calib.camera_extra)
    extra["wide"]["outlier_share"] = 1 / 20000  # 1 outlier in 20000 corners: repr '5e-05'
    cal = CalibrationFile(calib.rig, calib.created_utc, calib.generator, calib.narrow, calib.wide,
                          calib.H_wide_from_narrow, calib.region, calib.zeta, calib.R_wide_from_narrow,
                          calib.t_wide_from_narrow_m, extra, calib.quality)
    text = cal.dumps()
    assert parse_text(text) == yaml.safe_load(text)


@pytest.mark.parametrize("where", ["H", "camera_matrix", "polygon_px"])
def test_huge_integer_is_a_schema_error(tmp_path: Path, data: dict[str, Any], where: str) -> None:
    huge = 10**400
    bad = copy.deepcopy(data)
    if where == "H":
        bad["H_wide_from_narrow"][0][0] = huge
    elif where == "camera_matrix":
        bad["cameras"]["narrow"]["camera_matrix"][0][0] = huge
    else:
        bad["R0"]["polygon_px"][0][0] = huge
    with pytest.raises(SchemaError):
        read_calibration(_write(tmp_path, dump_text(bad)))


def test_nan_in_quality_is_rejected(tmp_path: Path, data: dict[str, Any]) -> None:
    bad = _with(data, "quality.narrow_rms_px", float("nan"))
    path = _write(tmp_path, yaml.safe_dump(bad, sort_keys=False))
    try:
        cal = read_calibration(path)
    except SchemaError:
        return
    cal.dumps()  # raises SchemaError("refusing to write a non-finite number (nan)")
    pytest.fail("NaN in quality accepted")


@pytest.mark.parametrize("where", ["top-level", "cameras"])
def test_non_string_keys_are_a_schema_error(tmp_path: Path, data: dict[str, Any], where: str) -> None:
    block = yaml.safe_dump(data, sort_keys=False)
    block = block + "1: x\nnotes: y\n" if where == "top-level" else block.replace(
        "cameras:\n", "cameras:\n  1: x\n")
    _raises(_write(tmp_path, block), r"key")


# ------------------------------------------------------------------ fuzz
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_TEXTS = ["abc", "NaN", "nan", ".nan", "inf", "-Infinity", ".inf", "null", "true", "'x'", '"x"', "[",
          "]", "{", "}", ":", "- 1", "#", "", " ", "x: 1", "\t", "&a", "*a", "!!str", "0x1F", "1_000",
          "\u00e9", "\\", "'", '"', "?", "|", ">", "%", "@"]


@st.composite
def _mutations(draw: st.DrawFn) -> list[tuple[str, int, int]]:
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["delete", "duplicate", "replace", "truncate"]))
        ops.append((kind, draw(st.integers(0, 10**6)), draw(st.integers(0, len(_TEXTS) - 1))))
    return ops


def _mutate(text: str, ops: list[tuple[str, int, int]]) -> str:
    for kind, pos, which in ops:
        lines = text.splitlines(keepends=True)
        if kind in ("delete", "duplicate") and lines:
            i = pos % len(lines)
            lines[i:i + 1] = [] if kind == "delete" else [lines[i], lines[i]]
            text = "".join(lines)
        elif kind == "replace":
            numbers = list(_NUMBER.finditer(text))
            if numbers:
                m = numbers[pos % len(numbers)]
                text = text[:m.start()] + _TEXTS[which] + text[m.end():]
        elif kind == "truncate":
            text = text[:pos % (len(text) + 1)]
    return text


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@settings(max_examples=200, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=_mutations(), block=st.booleans())
def test_fuzzed_files_raise_only_schema_errors(fuzz_dir: Path, text: str, data: dict[str, Any],
                                               ops: list[tuple[str, int, int]], block: bool) -> None:
    base = yaml.safe_dump(data, sort_keys=False) if block else text
    mutated = _mutate(base, ops)
    path = fuzz_dir / "calib.yaml"
    path.write_text(mutated, encoding="utf-8")
    try:
        cal = read_calibration(path)
    except SchemaError as exc:
        assert str(exc).startswith(f"{path}: ")
        return
    assert isinstance(cal, CalibrationFile)


def _leaves(value: Any, path: tuple = ()) -> list[tuple]:
    """Paths (key/index tuples) to every value of parsed calib.yaml, containers included."""
    out = [path]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _leaves(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _leaves(v, (*path, i))
    return out


_ADVERSARIAL = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**40), 10**40), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-320, 1e308, -1e308, 0.5, 1.0, 1920, 1080, "opencv-fisheye",
                     "dualcam-calib/1", [], {}, [[]], [0.0] * 3, [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0]],
                     [[0.0, 0.0]] * 3, [[0.0, 0.0], [1.0, 1.0]], {"width": 0, "height": 1080}]),
    st.text(max_size=8), st.lists(st.floats(allow_nan=True), max_size=4),
)


@st.composite
def _value_edits(draw: st.DrawFn) -> list[tuple[int, str, Any]]:
    return [(draw(st.integers(0, 10**6)), draw(st.sampled_from(["set", "set", "delete"])),
             draw(_ADVERSARIAL)) for _ in range(draw(st.integers(1, 3)))]


def _apply(data: dict[str, Any], edits: list[tuple[int, str, Any]]) -> dict[str, Any]:
    data = copy.deepcopy(data)
    for pick, kind, value in edits:
        paths = [p for p in _leaves(data) if p]
        path = paths[pick % len(paths)]
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        if kind == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = copy.deepcopy(value)  # the strategy's objects are shared
    return data


@settings(max_examples=250, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=_value_edits(), regular=st.booleans())
def test_fuzzed_values_raise_only_schema_errors(fuzz_dir: Path, data: dict[str, Any],
                                               edits: list[tuple[int, str, Any]], regular: bool) -> None:
    """Any value anywhere replaced (wrong types, NaN, huge numbers, broken shapes) or removed:
    a SchemaError naming the file, or a calibration the runtime can map points with."""
    bad = _apply(data, edits)
    try:
        text = dump_text(bad) if regular else yaml.safe_dump(bad, sort_keys=False)
    except (SchemaError, ValueError, TypeError, OverflowError):
        text = yaml.safe_dump(bad, sort_keys=False)  # the regular writer refuses what it cannot
    path = fuzz_dir / "calib.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        cal = read_calibration(path)
    except SchemaError as exc:
        assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
        return
    rig = RigCalibration(cal)
    with np.errstate(all="ignore"):
        rig.map_points([[0.0, 0.0], [960.0, 540.0], [1919.0, 1079.0]])
        rig.map_boxes([[100.0, 100.0, 200.0, 150.0]])


@settings(max_examples=100, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_schema_errors(fuzz_dir: Path, content: bytes) -> None:
    path = fuzz_dir / "calib.yaml"
    path.write_bytes(content)
    with pytest.raises(SchemaError) as info:
        read_calibration(path)
    assert str(info.value).startswith(f"{path}: ")


# ------------------------------------------------------------------ runtime
_RUNTIME_ONLY = """
import sys
for name in ("yaml", "scipy", "matplotlib", "typer", "pycolmap"):
    sys.modules[name] = None
import numpy, cv2
def third_party():
    return {k.split(".")[0] for k, v in sys.modules.items() if v is not None} - set(sys.stdlib_module_names)
before = third_party()
import dualcam_calib.runtime as r
cal = r.RigCalibration.load(sys.argv[1])
print(repr(cal.map_points([[960.0, 540.0]]).tolist()))
print(sorted(third_party() - before))
"""


def test_runtime_needs_only_numpy_and_opencv(tmp_path: Path, calib_path: Path) -> None:
    # the brief's exact one-liner
    code = ("import sys; sys.modules['yaml'] = None; sys.modules['scipy'] = None; "
            "sys.modules['matplotlib'] = None; sys.modules['typer'] = None; sys.modules['pycolmap'] = None; "
            f"import dualcam_calib.runtime as r; cal = r.RigCalibration.load({str(calib_path)!r}); "
            "print(cal.map_points([[960.0, 540.0]]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env=checkout_env(), timeout=120)
    assert out.returncode == 0, out.stderr
    expected = RigCalibration.load(calib_path).map_points([[960.0, 540.0]])
    got = np.array([float(v) for v in re.findall(r"-?\d+\.\d*(?:e[-+]?\d+)?", out.stdout)])
    np.testing.assert_allclose(got, expected.ravel(), atol=1e-4)

    # exact output, and which third-party modules importing the runtime loads besides numpy and cv2
    out = subprocess.run([sys.executable, "-c", _RUNTIME_ONLY, str(calib_path)],
                         capture_output=True, text=True, cwd=tmp_path, env=checkout_env(), timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert np.array(eval(lines[0])).tolist() == expected.tolist()
    assert lines[1] == "['dualcam_calib']"


def _opencv_chain(cal: CalibrationFile, pts: np.ndarray) -> np.ndarray:
    n, w = cal.narrow, cal.wide
    assert n.model == "opencv-radtan" and w.model == "opencv-fisheye"
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ideal_n = cv2.undistortPoints(pts.reshape(-1, 1, 2), n.camera_matrix, n.distortion[None, :],
                                  P=n.camera_matrix, criteria=criteria)
    ideal_w = cv2.perspectiveTransform(ideal_n, cal.H_wide_from_narrow)
    norm_w = cv2.perspectiveTransform(ideal_w, np.linalg.inv(w.camera_matrix))
    return cv2.fisheye.distortPoints(norm_w, w.camera_matrix, w.distortion).reshape(-1, 2)


def _random_narrow_points(seed: int, n: int = 5000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-0.5, -0.5], [1919.5, 1079.5], size=(n, 2))
    corners = np.array([[-0.5, -0.5], [1919.5, -0.5], [1919.5, 1079.5], [-0.5, 1079.5]])
    return np.concatenate([pts, corners])


@pytest.mark.parametrize("seed", [SEED, 11, 23])
def test_map_points_agrees_with_an_opencv_chain(tmp_path: Path, seed: int) -> None:
    path = _write(tmp_path, _calibration(seed).dumps())
    cal = RigCalibration.load(path, lookup_table=False)  # the exact chain
    assert cal.lut is None
    pts = _random_narrow_points(seed)
    ours = cal.map_points(pts)
    ref = _opencv_chain(cal.calibration, pts)
    err = np.hypot(*(ours - ref).T)
    assert np.all(np.isfinite(ours))
    assert err.max() < 1e-3, err.max()
    c = cal.calibration
    np.testing.assert_array_equal(ours, map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, pts))

    lut = RigCalibration.load(path)  # the default: a bicubic lookup table within 0.0005 px
    assert lut.lut is not None and 0 < lut.lut.max_error_px <= 0.0005
    # the coarsest such table: twice its step would miss the bound (error ~ step^4)
    coarser = MappingLUT.build(c.narrow, c.wide, c.H_wide_from_narrow, 2 * lut.lut.step_px)
    assert coarser.max_error_px > 0.0005, (lut.lut.step_px, coarser.max_error_px)
    lut_err = np.hypot(*(lut.map_points(pts) - ours).T)
    assert lut_err.max() <= lut.lut.max_error_px, (lut_err.max(), lut.lut.max_error_px)
    assert np.hypot(*(lut.map_points(pts) - ref).T).max() <= lut.lut.max_error_px + 1e-3


# ------------------------------------------------------------------ hostile files (the reader's limits)
_HOSTILE_CHILD = """
import json, os, resource, sys, time
from dualcam_calib.errors import SchemaError
from dualcam_calib.runtime import RigCalibration
def vm_bytes():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
limit = vm_bytes() + 200 * 2**20  # 200 MB above what the interpreter and numpy hold already
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
out = {}
for name, path in json.loads(sys.argv[1]).items():
    t0 = time.process_time()
    try:
        rig = RigCalibration.load(path)
        what = "loaded, " + ("exact chain" if rig.lut is None else f"table step {rig.lut.step_px:.1f} px")
    except SchemaError as exc:
        what = str(exc)
    except BaseException as exc:  # MemoryError, RecursionError, ...: the failure this test is for
        what = f"{exc.__class__.__name__}: {str(exc)[:200]}"
    out[name] = [what, time.process_time() - t0]
print(json.dumps(out))
"""


def _alias_bomb(levels: int) -> str:
    lines = ['schema: "dualcam-calib/1"', "quality:", "  a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for k in range(1, levels + 1):
        lines.append(f"  a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_hostile_files_are_refused_at_once_within_200_mb(tmp_path: Path, text: str,
                                                          data: dict[str, Any]) -> None:
    """Each file that used to exhaust the reader (issue 27: minutes, gigabytes, tracebacks, a
    FIFO blocking forever) is refused with one line, in a child limited to 200 MB more address
    space than it started with; the CPU time of each refusal is printed and bounded far above
    what it takes (milliseconds), so that a reader growing with the input cannot pass."""
    assert text.count('image_size: {"width": 1920, "height": 1080}') == 2
    deep = 100_000
    files: dict[str, tuple[Path | str, str]] = {
        "huge_width": (_write(tmp_path, text.replace('{"width": 1920, "height": 1080}',
                                                     '{"width": 100000000, "height": 1080}', 1),
                              "huge_width.yaml"),
                       r"cameras\.narrow\.image_size 100000000x1080 is larger than 65536 px a side"),
        "too_many_pixels": (_write(tmp_path, text.replace('{"width": 1920, "height": 1080}',
                                                          '{"width": 65536, "height": 65536}', 1),
                                   "many_pixels.yaml"),
                            r"65536x65536 has more than 268435456 pixels"),
        "alias_bomb": (_write(tmp_path, _alias_bomb(9), "alias_bomb.yaml"),
                       r"line 3: YAML anchors and aliases are not allowed"),
        "long_integer": (_write(tmp_path, text.replace("H_wide_from_narrow: [[",
                                                       "H_wide_from_narrow: [[" + "7" * 5000 + ", ", 1),
                                "long_integer.yaml"),
                         r"H_wide_from_narrow\[0\]\[0\] is out of range"),
        "deep_list": (_write(tmp_path, text.replace("quality:\n", "quality:\n  deep: " + "[" * deep
                                                    + "]" * deep + "\n", 1), "deep_list.yaml"),
                      r"nested deeper than 16 levels"),
        "deep_indent": (_write(tmp_path, text + "".join(f"{' ' * k}a{k}:\n" for k in range(1, 1500))
                               + " " * 1500 + "z: 1\n", "deep_indent.yaml"),
                        r"nested deeper than 16 levels"),
        "deep_yaml": (_write(tmp_path, yaml.safe_dump(data, sort_keys=False) + "deep: " + "[" * deep
                             + "]" * deep + "\n", "deep_yaml.yaml"), r"nested deeper than 16 levels"),
        "big_file": (_write(tmp_path, text + "#" * (3 * 2**20) + "\n", "big.yaml"),
                     r"is \d+ bytes, larger than this file can be \(2097152 bytes at most\)"),
        "dev_zero": ("/dev/zero", r"cannot read file \(not a regular file: a character device\)"),
        "folder": (tmp_path, r"cannot read file \(IsADirectoryError: Is a directory\)"),
    }
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    files["fifo"] = (fifo, r"cannot read file \(not a regular file: a FIFO\)")
    # within the limits but costly to tabulate: loaded at once (a table of at most 2^15 nodes)
    big = copy.deepcopy(data)
    cam = big["cameras"]["narrow"]
    cam["image_size"] = {"width": 16384, "height": 16384}
    cam["camera_matrix"] = (np.array(cam["camera_matrix"]) * [[8.0], [8.0], [1.0]]).tolist()
    folding = _with(data, "cameras.narrow.distortion", [-5.0, 0.0, 0.0, 0.0, 0.0])
    loaded = {"huge_image": _write(tmp_path, big, "huge_image.yaml"),
              "folding_lens": _write(tmp_path, folding, "folding.yaml"),
              "sample_like": _write(tmp_path, text, "fine.yaml")}
    files.update({k: (p, "") for k, p in loaded.items()})
    proc = subprocess.run([sys.executable, "-c", _HOSTILE_CHILD,
                           json.dumps({k: str(p) for k, (p, _) in files.items()})],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout)
    for name, (path, pattern) in files.items():
        message, cpu_s = got[name]
        print(f"{name}: {cpu_s * 1000:.1f} ms CPU: {message[:120]}")
        if name in loaded:  # a folding lens has no table within the bound
            assert message.startswith("loaded, "), message
            assert ("table" in message) != (name == "folding_lens"), message
        else:
            assert message.startswith(f"{path}: ") and re.search(pattern, message), (name, message)
        assert cpu_s < 1.0, (name, cpu_s)


def test_an_unknown_key_in_a_camera_block_is_refused(tmp_path: Path, data: dict[str, Any]) -> None:
    _raises(_write(tmp_path, _with(data, "cameras.wide.focal_mm", 1.8)),
            r"cameras\.wide has unknown key\(s\) \['focal_mm'\]")
    # what calibrate writes there loads (test_write_read_write_is_byte_identical: the rest)
    ok = _with(data, "cameras.wide.projection_uncertainty_rms_px", 0.01)
    assert read_calibration(_write(tmp_path, _with(ok, "cameras.wide.outlier_share", 0.0))).wide.fx > 0


def test_quality_verdict_is_read_when_there(tmp_path: Path, data: dict[str, Any]) -> None:
    cal = read_calibration(_write(tmp_path, _with(data, "quality.verdict", "fail")))
    assert cal.quality["verdict"] == "fail"
    assert "verdict" not in read_calibration(_write(tmp_path, data)).quality  # files before it
    _raises(_write(tmp_path, _with(data, "quality.verdict", "FAILED")),
            r"quality\.verdict must be one of \['pass', 'warn', 'fail'\], got 'FAILED'")
    _raises(_write(tmp_path, _with(data, "quality.failed_checks", "baseline")),
            r"quality\.failed_checks must be a list of check names")
