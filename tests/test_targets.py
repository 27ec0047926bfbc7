"""Target specs: every ArUco dictionary, and fuzzing of the reader (its own error type only).

The reader is fed random mappings built around the real keys (typos, wrong types, NaN, huge
and negative numbers) and random YAML text; whatever it accepts must build its OpenCV board and
corner table. Anything but a TargetError escaping is a bug.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dualcam_calib.errors import TargetError
from dualcam_calib.io.targets import (
    ARUCO_DICTIONARIES,
    MAX_SQUARES,
    CharucoSpec,
    ChessboardSpec,
    load_target,
    target_from_dict,
    target_to_dict,
)

GOOD = {"type": "charuco", "squares_x": 5, "squares_y": 4, "square_size_m": 0.04,
        "marker_size_m": 0.03, "dictionary": "DICT_4X4_50"}


@pytest.mark.parametrize("dictionary", ARUCO_DICTIONARIES)
def test_every_aruco_dictionary_is_accepted(dictionary: str) -> None:
    # AprilTag names end in a digit that is not the marker count (a ValueError before)
    spec = target_from_dict({**GOOD, "dictionary": dictionary})
    assert isinstance(spec, CharucoSpec) and spec.board() is not None


def test_board_larger_than_its_dictionary_is_refused() -> None:
    with pytest.raises(TargetError, match="60 markers needed but DICT_4X4_50 has only 50"):
        target_from_dict({**GOOD, "squares_x": 12, "squares_y": 10})
    with pytest.raises(TargetError, match="has only 30"):  # DICT_APRILTAG_16h5 has 30 markers
        target_from_dict({**GOOD, "squares_x": 10, "squares_y": 7, "dictionary": "DICT_APRILTAG_16h5"})


def test_absurd_square_counts_are_refused() -> None:
    for n in (MAX_SQUARES + 1, 10**9):
        with pytest.raises(TargetError, match=f"squares_x must be an integer from 2 to {MAX_SQUARES}"):
            target_from_dict({"type": "chessboard", "squares_x": n, "squares_y": 4, "square_size_m": 0.02})


# ------------------------------------------------------------------ fuzzing
_KEYS = ["type", "squares_x", "squares_y", "square_size_m", "marker_size_m", "dictionary",
         "sqaures_x", "square_size", "Type", "", "dictonary"]
_ODD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**30, 10**30), st.sampled_from([0, 1, 2, 3, 4, 5, 14, 200, 201]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 1e300, 0.037, 0.05]),
    st.text(max_size=12),
    st.sampled_from(["charuco", "chessboard", *ARUCO_DICTIONARIES[:4], "DICT_APRILTAG_36h11"]),
    st.lists(st.integers(0, 5), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


@st.composite
def _specs(draw: st.DrawFn) -> object:
    if draw(st.integers(0, 9)) == 0:  # not a mapping at all
        return draw(_ODD_VALUES)
    base = dict(GOOD) if draw(st.booleans()) else {"type": "chessboard", "squares_x": 9,
                                                   "squares_y": 7, "square_size_m": 0.03}
    for _ in range(draw(st.integers(0, 4))):
        key = draw(st.sampled_from(_KEYS))
        if draw(st.integers(0, 4)) == 0:
            base.pop(key, None)
        else:
            base[key] = draw(_ODD_VALUES)
    return base


@settings(max_examples=300, deadline=None, database=None)
@given(_specs())
def test_fuzzed_specs_raise_only_target_errors(data: object) -> None:
    try:
        spec = target_from_dict(data, "fuzz.yaml")
    except TargetError as exc:
        assert str(exc).startswith("fuzz.yaml: ") and "\n" not in str(exc)
        return
    # accepted: a usable target, and a round trip
    assert target_from_dict(target_to_dict(spec)) == spec
    points = spec.corner_points_m()
    assert points.shape == ((spec.squares_x - 1) * (spec.squares_y - 1), 3)
    assert np.all(np.isfinite(points)) and math.isfinite(spec.square_size_m)
    if isinstance(spec, CharucoSpec):
        assert spec.board() is not None
    else:
        assert isinstance(spec, ChessboardSpec)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("target_fuzz")


@settings(max_examples=150, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200),
                 st.sampled_from(["type: charuco\nsquares_x: [\n", "&a [*a]", "!!python/object:os.system x",
                                  "- 1\n- 2\n", "type: chessboard\nsquares_x: 1e3\n", "\ufeffa: 1",
                                  "a: " + "[" * 200])))
def test_fuzzed_files_raise_only_target_errors(fuzz_dir: Path, content: bytes | str) -> None:
    path = fuzz_dir / "target.yaml"
    if isinstance(content, str):
        path.write_text(content, encoding="utf-8")
    else:
        path.write_bytes(content)
    try:
        load_target(path)
    except TargetError as exc:
        assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
