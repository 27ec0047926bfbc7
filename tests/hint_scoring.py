"""Scoring the capture's hints against recordings whose every pose is known (test and bench helper).

A board video (``dualcam_calib.sim.videos``) holds each pose of a rendered capture for a while,
moves to the next in a blur, holds some poses blurred and some without the board. The truth of each pose
comes from the renderer's ground truth alone: the board's corners projected through the true
cameras (how many fall inside each image, whether the board's outer edge does, which image-corner
blocks they touch, the view's x / y / size / skew / tilt). Each hint the capture showed makes a
claim (:func:`claim_holds`); it is correct at a moment when the claim held for the truth at
some time in the preceding ``grace`` seconds (what a look needs to see: stillness takes two
looks, the situation two more). A hint's correct share is over its display time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np
import yaml

from dualcam_calib.calib.analysis import COVERAGE_GRID, count_cells
from dualcam_calib.calib.selection import PARAM_NAMES, PARAM_RANGES, view_params
from dualcam_calib.io.capture import CAMERAS
from dualcam_calib.io.targets import TargetSpec
from dualcam_calib.sim.render import load_ground_truth
from dualcam_calib.sim.videos import BoardVideo

GRACE_S = 0.5
UNUSABLE_S = 1.0  # HintTiming.unusable_s: how long the engine waits before asking to hold still
KIND = {"no_board": "absent", "hold_still": "unusable", "narrow_partial": "partial", "done": "done"}


@dataclass(frozen=True)
class PoseTruth:
    """One pose, by the ground truth: per camera the board corners inside the image (ids and
    pixels), whether the board's outer edge is wholly inside; blurred / absent as recorded."""

    ids: Mapping[str, np.ndarray]
    pixels: Mapping[str, np.ndarray]
    whole: Mapping[str, bool]
    distance_m: float
    blurred: bool
    absent: bool

    def visible(self, cam: str) -> int:
        return 0 if self.absent else int(self.ids[cam].size)


def pose_truths(capture: Path, video: BoardVideo, spec: TargetSpec) -> list[PoseTruth]:
    rig, data = load_ground_truth(yaml.safe_load((capture / "ground_truth.yaml").read_text()))
    obj = spec.corner_points_m()
    bw, bh = spec.size_m
    s = np.linspace(0.0, 1.0, 21)
    edge = np.concatenate([np.c_[s * bw, 0 * s], np.c_[bw + 0 * s, s * bh], np.c_[s * bw, bh + 0 * s],
                           np.c_[0 * s, s * bh]])
    edge = np.c_[edge, np.zeros(len(edge))]
    blurred = {video.pose_of_frame[f] for f in video.blurred_frames}
    absent = {video.pose_of_frame[f] for f in video.absent_frames}
    out = []
    for k, stem in enumerate(video.stems):
        ids, pixels, whole = {}, {}, {}
        for cam in CAMERAS:
            camera = rig.camera(cam)
            pose = data["boards"][stem][f"{cam}_from_board"]
            R, t = np.asarray(pose["R"]), np.asarray(pose["t_m"])
            w, h = camera.image_size
            uv = camera.project(obj @ R.T + t)
            inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) \
                & (uv[:, 1] <= h - 1)
            ids[cam], pixels[cam] = np.nonzero(inside)[0], uv[inside]
            e = camera.project(edge @ R.T + t)
            whole[cam] = bool(np.isfinite(e).all() and np.all((e[:, 0] >= -0.5) & (e[:, 0] <= w - 0.5)
                                                              & (e[:, 1] >= -0.5) & (e[:, 1] <= h - 0.5)))
        narrow = data["boards"][stem]["narrow_from_board"]
        centre = np.asarray(narrow["R"]) @ np.array([bw / 2, bh / 2, 0.0]) + np.asarray(narrow["t_m"])
        out.append(PoseTruth(ids, pixels, whole, float(centre[2]), k in blurred, k in absent))
    return out


class Truth:
    """What was true at each frame of a replay: the pose (None while the board moves), and the
    capture's views so far by the ground truth of the poses kept (``kept``: capture.json's)."""

    def __init__(self, capture: Path, video: BoardVideo, spec: TargetSpec,
                 kept: Mapping[str, Sequence[int]], goals: Mapping[str, Any]) -> None:
        self.video, self.spec, self.goals = video, spec, goals
        rig, _ = load_ground_truth(yaml.safe_load((capture / "ground_truth.yaml").read_text()))
        self.sizes = {c: rig.camera(c).image_size for c in CAMERAS}
        self.poses = pose_truths(capture, video, spec)
        self.kept = {c: sorted(kept[c]) for c in CAMERAS}
        self._cache: dict[tuple[str, int], Any] = {}

    def pose(self, frame: int) -> PoseTruth | None:
        k = self.video.pose_of_frame[min(frame, len(self.video.pose_of_frame) - 1)]
        return None if k is None else self.poses[k]

    def unusable_for(self, frame: int) -> float:
        """Seconds since the last frame of a sharp pose with the board in view (0 on one)."""
        pof = self.video.pose_of_frame
        f = min(frame, len(pof) - 1)
        k = f
        while k >= 0 and (pof[k] is None or self.poses[pof[k]].blurred or self.poses[pof[k]].absent):
            k -= 1
        return (f - k) / self.video.fps if k >= 0 else (f + 1) / self.video.fps

    def neighbours(self, frame: int) -> list[PoseTruth]:
        """The poses before and after a moving frame (the board is between them)."""
        pof = self.video.pose_of_frame
        before = next((pof[f] for f in range(frame, -1, -1) if pof[f] is not None), None)
        after = next((pof[f] for f in range(frame, len(pof)) if pof[f] is not None), None)
        return [self.poses[k] for k in {before, after} if k is not None]

    def _kept_views(self, cam: str, frame: int) -> list[PoseTruth]:
        return [self.poses[self.video.pose_of_frame[i]] for i in self.kept[cam] if i <= frame]

    def views(self, cam: str, frame: int) -> int:
        return len(self._kept_views(cam, frame))

    def shared(self, frame: int) -> int:
        n, w = ({i for i in self.kept[c] if i <= frame} for c in CAMERAS)
        return len(n & w)

    def empty_blocks(self, cam: str, frame: int) -> set[str]:
        views = self._kept_views(cam, frame)
        pts = np.concatenate([v.pixels[cam] for v in views]) if views else np.zeros((0, 2))
        g = count_cells(pts, self.sizes[cam], COVERAGE_GRID)
        blocks = {"top-left": g[:2, :2], "top-right": g[:2, -2:], "bottom-left": g[-2:, :2],
                  "bottom-right": g[-2:, -2:]}
        return {n for n, b in blocks.items() if b.sum() == 0}

    def bars(self, cam: str, frame: int) -> dict[str, float]:
        views = [v for v in self._kept_views(cam, frame) if v.ids[cam].size >= 6]
        if not views:
            return dict.fromkeys(PARAM_NAMES, 0.0)
        p = np.array([view_params(v.pixels[cam], self.sizes[cam], v.ids[cam], self.spec) for v in views])
        span = p.max(axis=0) - p.min(axis=0)
        return {n: float(min(1.0, s / r)) for n, s, r in zip(PARAM_NAMES, span, PARAM_RANGES, strict=True)}

    def narrow_needs(self, frame: int) -> bool:
        g = self.goals
        return (self.views("narrow", frame) < g["views"] or self.shared(frame) < g["shared"]
                or bool(self.empty_blocks("narrow", frame))
                or min(self.bars("narrow", frame).values()) < g["bars"])


BAR_TOLERANCE = 0.05  # the truth's view parameters and the detections' differ a little


def claim_holds(hint: Mapping[str, Any], frame: int, truth: Truth) -> bool:
    """Whether what ``hint`` says is true at ``frame`` (see the module docstring)."""
    key, subject, met = hint["key"], hint.get("subject") or {}, hint.get("met", False)
    pose = truth.pose(frame)
    around = [pose] if pose is not None else truth.neighbours(frame)
    if key == "no_board":
        return pose is not None and pose.absent
    if key == "hold_still":
        if subject.get("why") == "lost":  # "not found": moving, blurred past finding, or put away
            return pose is None or pose.blurred or pose.absent
        return pose is None or pose.blurred  # moving or blurred
    if key == "narrow_partial":
        return any(not p.absent and not p.whole["narrow"] and (p.visible("narrow") or p.visible("wide"))
                   for p in around)
    # progress: a request about the capture so far, wrong while a situation hint was due: the
    # board unusable (moving, blurred or gone) for longer than the hint engine waits (1 s), or
    # the narrow camera seeing part of a sharp board while it still needs views
    if truth.unusable_for(frame) > UNUSABLE_S:
        return False
    if pose is not None and not (pose.absent or pose.blurred) and not pose.whole["narrow"] \
            and (pose.visible("narrow") or pose.visible("wide")) and truth.narrow_needs(frame):
        return False
    if key == "done":
        return all(_request_met(k, truth, frame) for k in _all_requests())
    if met:  # held after its request was met, saying so
        return _request_met(key, truth, frame)
    if key.endswith("_corner"):  # the corners it names are all empty
        return set(subject.get("corners", ())) <= truth.empty_blocks(key.split("_")[0], frame)
    return not _request_met(key, truth, frame)


def _all_requests() -> list[str]:
    return ["shared", *(f"{c}_corner" for c in CAMERAS), *(f"{c}_{n}" for c in CAMERAS for n in PARAM_NAMES),
            *(f"{c}_views" for c in CAMERAS)]


def _request_met(key: str, truth: Truth, frame: int) -> bool:
    g = truth.goals
    if key == "shared":
        return truth.shared(frame) >= g["shared"]
    cam, _, what = key.partition("_")
    if what == "corner":
        return not truth.empty_blocks(cam, frame)
    if what == "views":
        return truth.views(cam, frame) >= g["views"]
    return truth.bars(cam, frame)[what] >= g["bars"] - BAR_TOLERANCE


def kind_of(hint: Mapping[str, Any]) -> str:
    return hint.get("kind") or KIND.get(hint["key"], "progress")


def score(timeline: Sequence[tuple[float, Mapping[str, Any]]], truth: Truth, end_s: float,
          grace_s: float = GRACE_S, hold_s: float = 2.0) -> dict[str, Any]:
    """The hints shown (``timeline``: (source time s, hint) at every look, in order), scored."""
    fps = truth.video.fps
    n_frames = len(truth.video.pose_of_frame)
    per_key: dict[str, dict[str, float]] = {}
    for k, (t, hint) in enumerate(timeline):
        t_next = timeline[k + 1][0] if k + 1 < len(timeline) else end_s
        dt = max(0.0, t_next - t)
        f_now = min(round(t * fps), n_frames - 1)
        f_from = max(0, round((t - grace_s) * fps))
        ok = any(claim_holds(hint, f, truth) for f in range(f_from, f_now + 1))
        s = per_key.setdefault(hint["key"], {"shown_s": 0.0, "correct_s": 0.0})
        s["shown_s"] += dt
        s["correct_s"] += dt * ok
    for s in per_key.values():
        s["correct_share"] = s["correct_s"] / s["shown_s"] if s["shown_s"] else 1.0
    # displays: runs of one key
    runs: list[dict[str, Any]] = []
    for k, (t, hint) in enumerate(timeline):
        if not runs or runs[-1]["key"] != hint["key"]:
            runs.append({"key": hint["key"], "kind": kind_of(hint), "from_s": t})
        runs[-1]["to_s"] = timeline[k + 1][0] if k + 1 < len(timeline) else end_s
    lengths = [r["to_s"] - r["from_s"] for r in runs]
    short = [(r, nxt) for r, nxt in pairwise(runs) if r["to_s"] - r["from_s"] < hold_s]
    same_kind_short = [(r["key"], nxt["key"], round(r["to_s"] - r["from_s"], 2)) for r, nxt in short
                       if r["kind"] == nxt["kind"]]
    # the partial-view rule on the poses where the narrow camera sees part of a sharp board (a
    # blurred one is to be held still first)
    partial_poses = [k for k, p in enumerate(truth.poses) if not p.absent and not p.blurred
                     and not p.whole["narrow"] and (p.visible("narrow") or p.visible("wide"))]
    fired, shown_share = [], []
    for k in partial_poses:
        frames = [f for f, pk in enumerate(truth.video.pose_of_frame) if pk == k]
        needed = [h for t, h in timeline if frames[0] / fps + grace_s <= t <= frames[-1] / fps
                  and truth.narrow_needs(round(t * fps))]
        if not needed:
            continue
        n_partial = sum(h["key"] == "narrow_partial" for h in needed)
        fired.append(n_partial > 0)
        shown_share.append(n_partial / len(needed))
    return {
        "hints": {k: {"shown_s": round(v["shown_s"], 2), "correct_share": round(v["correct_share"], 4)}
                  for k, v in sorted(per_key.items())},
        "worst_correct_share": round(min(v["correct_share"] for v in per_key.values()), 4),
        "changes": len(runs) - 1, "duration_s": round(end_s, 2),
        "display_s": {"median": round(median(lengths), 2), "shortest": round(min(lengths), 2)},
        "shorter_than_hold": len(short), "shorter_than_hold_same_kind": same_kind_short,
        "partial_poses": len(partial_poses), "partial_poses_scored": len(fired),
        "partial_rule_fired_on": int(sum(fired)),
        "partial_rule_time_share": round(float(np.mean(shown_share)), 4) if shown_share else None,
        "grace_s": grace_s,
    }


def merged_capture(captures: Sequence[Path], out: Path) -> Path:
    """One capture of the board views of ``captures`` (one rig), stems tagged a, b, ..., with
    their ground truth merged: the poses of a board video and their truth."""
    import shutil

    out.mkdir(parents=True)
    merged: dict[str, Any] | None = None
    for tag, cap in zip("abcdefgh", captures, strict=False):
        data = yaml.safe_load((cap / "ground_truth.yaml").read_text())
        merged = merged or {**data, "boards": {}}
        merged["boards"].update({f"{tag}{stem}": b for stem, b in data["boards"].items()})
        for cam in CAMERAS:
            (out / "boards" / cam).mkdir(parents=True, exist_ok=True)
            for p in sorted((cap / "boards" / cam).iterdir()):
                shutil.copy(p, out / "boards" / cam / f"{tag}{p.name}")
    shutil.copy(captures[0] / "rig.yaml", out / "rig.yaml")
    (out / "ground_truth.yaml").write_text(yaml.safe_dump(merged, sort_keys=False))
    return out


def replay(video: BoardVideo, rig_yaml: Path, out: Path) -> tuple[list[tuple[float, dict]], Any, float]:
    """``capture`` on the two recordings as fast as they go (hints follow the recording's own
    time, :mod:`dualcam_calib.pipeline.live`): the hint after every look, the result, the
    recording's length (s)."""
    from dualcam_calib.io.capture import load_rig
    from dualcam_calib.io.video import open_source
    from dualcam_calib.pipeline.live import CaptureOptions, run_capture

    out.mkdir(parents=True)
    (out / "rig.yaml").write_text(rig_yaml.read_text())
    timeline: list[tuple[float, dict]] = []

    def seen(st: Any) -> None:
        if st.running and st.hint is not None:
            timeline.append((st.source_time_s, dict(st.hint)))

    result = run_capture(open_source(video.narrow), open_source(video.wide), out, load_rig(out / "rig.yaml"),
                         CaptureOptions(replay_speed=0.0), on_update=seen)
    return timeline, result, len(video.pose_of_frame) / video.fps
