"""The capture's hints scored against a replay whose every pose is known.

    python bench/capture_hints.py

Two 1080p MPEG-4 videos (30 fps) are made from a rendered capture (rig seed 0, 30 board poses,
no test uses it) by the test suite's writer (``dualcam_calib.sim.videos``): each pose held 2 s,
0.4 s of fast motion between poses, three poses held motion-blurred, two with the board put
away for 3 s.
``capture`` replays them as fast as they go (its hints follow the recording's own time) and
every hint it showed is scored against the ground truth of the poses (tests/hint_scoring.py):
each hint's share of its display time during which what it said was true (within 0.5 s: what
the looks need to see a change), the number of hint changes, how long hints stayed up, those
shorter than 2 s whose successor was of the same kind (none wanted), and the partial-view rule
on the poses where the narrow camera sees part of the board.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import results
from common import rendered_capture

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from hint_scoring import Truth, replay, score

from dualcam_calib.io.capture import load_rig
from dualcam_calib.pipeline.live import CaptureGoals
from dualcam_calib.sim.videos import write_board_videos

BLURRED, ABSENT = (4, 13, 22), (9, 25)


def main() -> None:
    load = os.getloadavg()[0]
    cap = rendered_capture(0)
    spec = load_rig(cap / "rig.yaml").target
    with tempfile.TemporaryDirectory(prefix="dualcam-hints-bench-") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        video = write_board_videos(cap, work / "videos", dwell=60, transition=12, blurred=BLURRED,
                                   absent=ABSENT, dwell_of=dict.fromkeys(ABSENT, 90), seed=7)
        t1 = time.perf_counter()
        timeline, result, end_s = replay(video, cap / "rig.yaml", work / "capture")
        t2 = time.perf_counter()
    g = CaptureGoals()
    goals = {"views": g.views, "shared": g.shared, "bars": g.bars}
    truth = Truth(cap, video, spec, result.report["kept"], goals)
    s = score(timeline, truth, end_s)
    s.update({"poses": len(video.stems), "frames": len(video.pose_of_frame), "looks": len(timeline),
              "views": result.report["views"], "replay_s": round(t2 - t1, 1), "video_s": round(t1 - t0, 1)})
    tables, notes = record_of(s)
    results.show(tables, notes)
    results.write("capture_hints", "Live capture guidance: the hints scored against the truth",
                  results.about(__doc__), tables, notes, data=s, load_before=load)


def record_of(s: dict) -> tuple[list[dict], list[str]]:
    """The record's table (each hint's display time and correct share) and notes from a score."""
    rows = [[key, h["shown_s"], 100 * h["correct_share"]] for key, h in s["hints"].items()]
    tables = [results.table("", [("hint", ""), ("shown s", ".1f"), ("correct %", ".1f")], rows)]
    notes = [f"{s['poses']} poses, {s['frames']} frames ({s['duration_s']} s of recording), {s['looks']} "
             "looks; views kept "
             + ", ".join(f"{cam} {n}" for cam, n in s["views"].items()),
             f"hint changes: {s['changes']} in {s['duration_s']} s; display median "
             f"{s['display_s']['median']} s, shortest {s['display_s']['shortest']} s; shorter than 2 s: "
             f"{s['shorter_than_hold']} (of the same kind as the next: "
             f"{len(s['shorter_than_hold_same_kind'])})",
             f"partial narrow poses: {s['partial_poses']} ({s['partial_poses_scored']} while the narrow "
             f"camera needed views); the rule fired on {s['partial_rule_fired_on']}, shown "
             f"{100 * (s['partial_rule_time_share'] or 0):.0f}% of their time"]
    return tables, notes


if __name__ == "__main__":
    main()
