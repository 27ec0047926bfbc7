"""The same capture and options give a byte-identical calib.yaml, apart from the creation time.

A second ``calibrate`` of ``small_capture`` (fresh cache, other CWD) against the session's run:
detection in threads, SIFT, the robust fits and the solves must not depend on scheduling or on
unseeded randomness.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from conftest import Calibrated, calibrate_capture


def _without_created(text: str) -> str:
    out, n = re.subn(r'(?m)^created_utc: ".*"\n', "", text)
    assert n == 1
    return out


def _metrics(folder: Path) -> dict[str, Any]:
    data = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    drop = {"created_utc"}

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if k not in drop}
        if isinstance(v, list):
            return [clean(x) for x in v]
        if isinstance(v, str) and (("/" in v and Path(v).is_absolute()) or v.startswith("outputs/")):
            return "<path>"
        return v

    return clean(data)


def test_calibrate_twice_gives_the_same_file(small_calibrated: Calibrated, small_capture: Path,
                                             tmp_path_factory: pytest.TempPathFactory) -> None:
    again = calibrate_capture(small_capture, tmp_path_factory.mktemp("calibrate"))
    a, b = small_calibrated.folder, again.folder
    text_a = (a / "calib.yaml").read_text(encoding="utf-8")
    text_b = (b / "calib.yaml").read_text(encoding="utf-8")
    assert _without_created(text_a) == _without_created(text_b)
    assert _metrics(a) == _metrics(b)
    for name in ("intrinsics_narrow.json", "intrinsics_wide.json", "homography.json",
                 "camera_info_narrow.yaml", "camera_info_wide.yaml", "camchain.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    stamp = re.compile(r", created [0-9T:+-]+\n")  # the export's header comment
    opencv = [stamp.subn("\n", (f / "calib.opencv.yaml").read_text()) for f in (a, b)]
    assert opencv[0][1] == opencv[1][1] == 1 and opencv[0][0] == opencv[1][0]
