"""The capture's hints on recordings whose every pose is known: true, and steady.

Two 1080p videos of the rig of ``small_capture``: its 16 poses and ``same_rig_capture``'s 16,
each held 1.5 s, 0.3 s of fast motion between poses, two held motion-blurred, two with the board
put away for 3 s (``sim/videos.py``). ``capture`` replays them as fast as they go (its hints
follow the recording's own time), and every hint shown is scored against the renderer's ground
truth (tests/hint_scoring.py): what it said must have been true for >= 95 % of the time it was
shown (within 0.5 s, what the looks need to see a change); none is replaced within 2 s by one of
the same kind; on the poses where the narrow camera sees only part of the ChArUco board (its
corners stop a square short of the border) the partial-view rule fires. The numbers of the same
measurement on another rig are in bench/RESULTS.md (``python bench/capture_hints.py``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from hint_scoring import Truth, merged_capture, replay, score

from dualcam_calib.pipeline.live import CaptureGoals
from dualcam_calib.sim.render import DEFAULT_TARGET
from dualcam_calib.sim.videos import write_board_videos

BLURRED, ABSENT = (5, 20), (11, 26)


@pytest.fixture(scope="module")
def scored(small_capture: Path, same_rig_capture: Path, tmp_path_factory: pytest.TempPathFactory
           ) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("hints")
    source = merged_capture([small_capture, same_rig_capture], work / "source")
    video = write_board_videos(source, work / "videos", dwell=45, transition=9, blurred=BLURRED,
                               absent=ABSENT, dwell_of=dict.fromkeys(ABSENT, 90), seed=3)
    timeline, result, end_s = replay(video, source / "rig.yaml", work / "capture")
    g = CaptureGoals()
    truth = Truth(source, video, DEFAULT_TARGET, result.report["kept"],
                  {"views": g.views, "shared": g.shared, "bars": g.bars})
    s = score(timeline, truth, end_s)
    print(json.dumps(s, indent=1))
    return s


def test_every_hint_is_true_for_what_the_cameras_see(scored: dict[str, Any]) -> None:
    low = {k: h for k, h in scored["hints"].items() if h["correct_share"] < 0.95}
    assert not low, scored["hints"]
    # the situations of the recording were all named: no board, a board not found or blurred,
    # part of the board in the narrow view
    assert {"no_board", "hold_still", "narrow_partial"} <= set(scored["hints"]), scored["hints"]


def test_a_hint_stays_up_unless_the_situation_changes_kind(scored: dict[str, Any]) -> None:
    assert scored["shorter_than_hold_same_kind"] == [], scored["shorter_than_hold_same_kind"]
    # steady: the replay changed hints every 0.46 s (median); a pose here lasts 1.8 s
    assert scored["display_s"]["median"] >= 1.8, scored["display_s"]
    assert scored["changes"] <= scored["duration_s"] / 2.0, (scored["changes"], scored["duration_s"])


def test_the_partial_view_rule_fires_on_partial_charuco_poses(scored: dict[str, Any]) -> None:
    assert scored["partial_poses_scored"] >= 10, scored
    assert scored["partial_rule_fired_on"] >= scored["partial_poses_scored"] - 1, scored
    assert scored["partial_rule_time_share"] >= 0.8, scored
