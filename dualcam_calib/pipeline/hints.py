"""What the person holding the board is told: one hint at a time, true for what the cameras see now.

Each look (the newest pair both cameras gave) becomes a :class:`Look` per camera at once, from
that pair alone and the one before it: how many corners, whether the board is whole in view
(:func:`~..calib.selection.board_extent`: the ids seen against the board's layout, so a ChArUco
board cut by the frame is caught although its corners stop a square short of the border),
whether it moved since the previous look and whether its edges are sharp. The selector's verdict
on a pair comes one look later (stillness needs the next look); hints never wait for it.

The situation of the rig, in a fixed order of kinds (:data:`KINDS`): the board is *absent*
(neither camera found a corner for :attr:`HintTiming.absent_s`), *unusable* (no camera had a
still, sharp view of it for :attr:`HintTiming.unusable_s`: its detections moved or were
blurred, or it was lost right after detections, which is a board moving or blurred, not a
missing one; a board on its way to the next pose is not nagged), *partial* (the narrow camera
sees part of the board, or none of it while the wide camera sees it, two looks running), or
*progress*: what the calibration still lacks, in order (instants both cameras share, each
camera's image corners, the spread of its views, their number), then done.

:class:`HintEngine` keeps the shown hint steady: it changes at once when the situation changes
kind, otherwise only after :attr:`HintTiming.hold_s`; while held, its text follows the numbers
and, once its request is met, says so ("all four corners covered") instead of asking on. With
``mirror`` the directions are the holder's, who faces the cameras (the page mirrors the
previews to match): the image's left is the holder's right.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..calib.selection import (
    PARAM_NAMES,
    BoardSelection,
    board_extent,
    corner_motion_px,
    edge_width_px,
)
from ..io.capture import CAMERAS
from ..io.targets import TargetSpec

#: the situation kinds, most urgent first
KINDS = ("absent", "unusable", "partial", "progress")


@dataclass(frozen=True)
class HintTiming:
    """How long situations must last before they are named, and how long a hint holds (s)."""

    hold_s: float = 2.0  # a shown hint holds this long unless the situation changes kind
    absent_s: float = 3.0  # no corner in either camera this long: the board is put away
    unusable_s: float = 1.0  # seen but never still and sharp this long: hold still
    partial_looks: int = 2  # consecutive looks that show the narrow camera part of the board


@dataclass(frozen=True)
class Look:
    """One camera's newest look: ``corners`` found of ``total``; ``partial`` / ``cut`` /
    ``larger_than_image`` as :class:`~..calib.selection.BoardExtent`; ``motion_px`` per frame
    since the previous look (None: not comparable); ``blur_px``: edge width (None: not
    measured); ``usable``: enough corners, still and sharp (what the selector can keep)."""

    t_s: float
    corners: int
    total: int
    partial: bool = False
    cut: tuple[str, ...] = ()
    larger_than_image: bool = False
    motion_px: float | None = None
    blur_px: float | None = None
    usable: bool = False

    @property
    def seen(self) -> bool:
        return self.corners > 0

    @property
    def state(self) -> str:
        """A word for the page: none, partial, new (not comparable yet), moving, blurred, still."""
        if not self.corners:
            return "none"
        if self.partial:
            return "partial"
        if self.motion_px is None:
            return "new"
        if self.usable:
            return "still"
        return "blurred" if self.blur_px is not None else "moving"

    def data(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "corners": self.corners, "total": self.total, "partial": self.partial,
                "cut": list(self.cut), "larger_than_image": self.larger_than_image,
                "motion_px": self.motion_px, "blur_px": self.blur_px, "usable": self.usable,
                "state": self.state}


def look_at(t_s: float, det: tuple[np.ndarray, np.ndarray], grey: np.ndarray | None,
            previous: tuple[tuple[np.ndarray, np.ndarray], int] | None, spec: TargetSpec,
            sel: BoardSelection) -> Look:
    """The :class:`Look` of one camera's detection ``det`` (ids, pixels) in ``grey``;
    ``previous``: the previous look's detection and how many frames ago it was."""
    ids, pts = det
    total = len(spec.corner_points_m())
    if grey is None or ids.size == 0:
        return Look(t_s, 0, total)
    size = (grey.shape[1], grey.shape[0])
    ext = board_extent(ids, pts, spec, size)
    motion = None
    if previous is not None and previous[0][0].size:
        motion = corner_motion_px(previous[0], det, previous[1], sel.min_corners // 2)
    blur = None
    if ids.size >= sel.min_corners and motion is not None and motion <= sel.max_motion_px:
        width = edge_width_px(grey, ids, pts, spec)
        blur = float(width) if np.isfinite(width) else float("inf")
    usable = bool(ids.size >= sel.min_corners and motion is not None and motion <= sel.max_motion_px
                  and blur is not None and blur <= sel.max_blur_px)
    return Look(t_s, int(ids.size), total, ext.partial, ext.cut, ext.larger_than_image, motion, blur,
                usable)


# ------------------------------------------------------------------ words
_FLIP = {"left": "right", "right": "left"}
_CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")  # the coverage blocks' order


def _side(word: str, mirror: bool) -> str:
    """An image direction in the reader's frame: the holder's own with ``mirror``."""
    return "-".join(_FLIP.get(w, w) if mirror else w for w in word.split("-"))


def _listing(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def empty_corners(grid: list[list[int]]) -> list[str]:
    """The image corners (each its 2 x 2 block of cells, as the calibration's coverage check
    reads them) without observations, in reading order (image directions)."""
    g = np.asarray(grid)
    blocks = (g[:2, :2], g[:2, -2:], g[-2:, :2], g[-2:, -2:])
    return [name for name, b in zip(_CORNERS, blocks, strict=True) if b.sum() == 0]


def _range_m(cam: Mapping[str, Any]) -> str:
    d = cam.get("distance_m")
    if not d:
        return ""
    lo, hi = d
    digits = 0 if lo >= 3 else 1
    return f" to {lo:.{digits}f}-{hi:.{digits}f} m"


_BAR_HINTS = {
    "x": "move the board across the view, from the left edge to the right",
    "y": "move the board up and down, from the top edge to the bottom",
    "size": "vary the distance: some views close, some farther away",
    "skew": "turn the board about its centre, like a diamond",
    "tilt_x": "turn the board to face left, then right",
    "tilt_y": "tilt the board forward, then back",
}
_BAR_WORDS = {"x": "across", "y": "up and down", "size": "in distance", "skew": "in turn",
              "tilt_x": "in left-right tilt", "tilt_y": "in forward-back tilt"}


@dataclass(frozen=True)
class Hint:
    """One hint: ``key`` names it (its identity: a hint keeps its key while its text follows
    the numbers), ``kind`` its situation (:data:`KINDS` or "done"), ``subject`` what it claims
    (plain data, for the page's drawing and for tests), ``met``: its request is met (it is
    held, saying so)."""

    key: str
    kind: str
    camera: str
    text: str
    subject: Mapping[str, Any] = field(default_factory=dict)
    met: bool = False

    def data(self) -> dict[str, Any]:
        return {"key": self.key, "kind": self.kind, "camera": self.camera, "text": self.text,
                "subject": dict(self.subject), "met": self.met}


def _progress_hints(status: Mapping[str, Any], mirror: bool) -> list[tuple[str, Hint | None]]:
    """Every progress rule in order: (key, its hint, or None when its request is met)."""
    cams, goals = status["cameras"], status["goals"]
    views = {c: cams[c]["views"] for c in CAMERAS}
    shared = status["shared_instants"]
    out: list[tuple[str, Hint | None]] = []
    need_shared = shared < goals["shared"] and max(views.values()) >= 5 and shared < 0.5 * max(views.values())
    out.append(("shared", Hint(
        "shared", "progress", "both",
        f"both cameras: hold the board where both see it, in the middle of the narrow view"
        f"{_range_m(cams['narrow'])} ({shared} of {goals['shared']} shared instants)",
        {"shared": shared, "goal": goals["shared"]}) if need_shared else None))
    for c, how in (("wide", "bring the board closer, into the {} corner"),
                   ("narrow", "move the board into the {} corner of the narrow view")):
        empty = empty_corners(cams[c]["coverage"]["grid"]) if views[c] >= 3 else []
        hint = None
        if empty:
            words = [_side(e, mirror) for e in empty]
            text = f"{c} camera: {how.format(_listing(words))}" + ("s" if len(words) > 1 else "")
            hint = Hint(f"{c}_corner", "progress", c, text, {"corners": empty})
        out.append((f"{c}_corner", hint))
    for c in CAMERAS:
        bars = cams[c]["bars"]
        low = min(PARAM_NAMES, key=lambda k: bars[k])
        for name in PARAM_NAMES:
            hint = None
            if name == low and bars[name] < goals["bars"] and views[c] >= 3:
                text = _BAR_HINTS[name]
                if c == "narrow" and name == "size" and _range_m(cams[c]):
                    text = f"vary the distance{_range_m(cams[c])}"
                hint = Hint(f"{c}_{name}", "progress", c, f"{c} camera: {text}",
                            {"bar": name, "value": bars[name]})
            out.append((f"{c}_{name}", hint))
    for c in CAMERAS:
        out.append((f"{c}_views", Hint(
            f"{c}_views", "progress", c, f"{c} camera: keep moving the board to new places "
            f"({views[c]} of {goals['views']} views)", {"views": views[c], "goal": goals["views"]})
            if views[c] < goals["views"] else None))
    return out


def progress_needs(status: Mapping[str, Any], mirror: bool = False) -> list[str]:
    """Every progress request not yet met, in order (what a capture that ended still lacks)."""
    return [h.text for _, h in _progress_hints(status, mirror) if h is not None]


def _met_text(key: str, status: Mapping[str, Any]) -> str:
    """What a held hint says once its request is met."""
    cams = status["cameras"]
    if key == "shared":
        return f"both cameras: {status['shared_instants']} shared instants, enough"
    cam, _, what = key.partition("_")
    if what == "corner":
        return f"{cam} camera: all four image corners covered"
    if what == "views":
        return f"{cam} camera: {cams[cam]['views']} views, enough"
    return f"{cam} camera: spread {_BAR_WORDS.get(what, what)} reached"


def _done(status: Mapping[str, Any]) -> Hint:
    return Hint("done", "done", "both",
                "enough views in both cameras: press Calibrate (or keep adding views)")


def _narrow_needs(status: Mapping[str, Any]) -> bool:
    """The narrow camera still lacks something (else its framing is no longer worth a hint)."""
    n, goals = status["cameras"]["narrow"], status["goals"]
    return (n["views"] < goals["views"] or status["shared_instants"] < goals["shared"]
            or bool(empty_corners(n["coverage"]["grid"])) or min(n["bars"].values()) < goals["bars"])


def next_hint(status: Mapping[str, Any], mirror: bool = False) -> dict[str, Any]:
    """The hint for ``status`` (:meth:`.live.LiveStatus.data`'s shape) without the engine's
    memory: its ``situation`` (from :class:`HintEngine`, default progress) first, then the
    first progress rule not met, then done."""
    return _candidate(status, status.get("situation") or {"kind": "progress"}, mirror).data()


def _candidate(status: Mapping[str, Any], situation: Mapping[str, Any], mirror: bool) -> Hint:
    kind = situation["kind"]
    cams, goals = status["cameras"], status["goals"]
    enough = all(cams[c]["views"] >= goals["views"] for c in CAMERAS)
    if kind == "absent" and not enough:  # a finished capture may rest with the board put away
        return Hint("no_board", "absent", "both",
                    "hold the board up in front of the rig, facing both cameras")
    if kind == "unusable":
        cam = situation.get("camera", "both")
        if situation.get("why") == "blurred":
            return Hint("hold_still", "unusable", cam, f"{cam} camera: the board is blurred: hold it "
                        "still (more light helps)", {"why": "blurred"})
        if situation.get("why") == "lost":  # moving, blurred past finding, or put away: all true
            return Hint("hold_still", "unusable", "both",
                        "the board is not found: hold it still, facing both cameras", {"why": "lost"})
        return Hint("hold_still", "unusable", "both", "hold the board still for a moment",
                    {"why": "moving"})
    if kind == "partial" and _narrow_needs(status):
        n = cams["narrow"]
        cut = list(situation.get("cut", ()))
        if situation.get("larger_than_image") or len(cut) >= 3:
            text = (f"narrow camera: step back{_range_m(n) or ' (about 1.5x farther)'} so the whole "
                    "board is in view")
        elif cut:
            away = {"top": "down", "bottom": "up", "left": "right", "right": "left"}
            moves = [_side(away[s], mirror) if s in ("left", "right") else away[s] for s in cut]
            text = f"narrow camera: move the board {_listing(moves)} so all of it is in view"
        else:
            text = (f"narrow camera: bring the whole board into the middle of the narrow view"
                    f"{_range_m(n)}")
        return Hint("narrow_partial", "partial", "narrow", text,
                    {"cut": cut, "larger_than_image": bool(situation.get("larger_than_image"))})
    for _, hint in _progress_hints(status, mirror):
        if hint is not None:
            return hint
    return _done(status)


# ------------------------------------------------------------------ the steady hint
@dataclass
class _Shown:
    hint: Hint
    since_s: float


class HintEngine:
    """The situation from the looks so far, and the hint shown (see the module docstring).

    Feed every look with :meth:`look`; :meth:`hint` gives the hint for a status at the time of
    the newest look. Times are the sources' own (a recording's frame times; a camera's clock),
    so a recording replayed at any speed gets the hints it would get live.
    """

    def __init__(self, timing: HintTiming | None = None, mirror: bool = False) -> None:
        self.timing, self.mirror = timing or HintTiming(), mirror
        self.now = 0.0
        self.last_seen: float | None = None  # a corner in either camera
        self.unusable_since: float | None = None  # seen, no still and sharp view since
        self.blurred: dict[str, float | None] = dict.fromkeys(CAMERAS)  # sharp-less since
        self.partial_run = 0
        self.partial_look = Look(0.0, 0, 0)  # the narrow camera's newest look of part of the board
        self.newest: dict[str, Look] = {}
        self.shown: _Shown | None = None

    def look(self, looks: Mapping[str, Look]) -> None:
        t = max(lk.t_s for lk in looks.values())
        self.now = t
        self.newest = dict(looks)
        seen = any(lk.seen for lk in looks.values())
        usable = any(lk.usable for lk in looks.values())
        if seen:
            if self.last_seen is None or t - self.last_seen >= self.timing.absent_s:
                self.unusable_since = t  # the board is back: its first looks may be moving
            self.last_seen = t
        if usable:
            self.unusable_since = None
        elif self.unusable_since is None and self.last_seen is not None:
            self.unusable_since = t
        for c, lk in looks.items():
            # still, enough corners, edges too wide: blurred (not moving)
            sharpless = lk.blur_px is not None and not lk.usable
            self.blurred[c] = (self.blurred[c] if self.blurred[c] is not None else t) if sharpless else None
        n, w = looks.get("narrow"), looks.get("wide")
        if seen:  # a look without the board (on its way to the next pose) changes nothing here
            partial = n is not None and (n.partial or (not n.seen and w is not None and w.corners >= 12))
            # the looks running guard a shown hint against one odd frame; the first look has
            # nothing shown to guard
            first = self.shown is None or self.shown.hint.kind == "absent"
            self.partial_run = (max(self.partial_run + 1, self.timing.partial_looks if first else 0)
                                if partial else 0)
            if partial:
                self.partial_look = n

    def situation(self) -> dict[str, Any]:
        """The situation kind now (and what it is about), as plain data."""
        tm, t = self.timing, self.now
        if self.last_seen is None or t - self.last_seen >= tm.absent_s:
            return {"kind": "absent"}
        if t - self.last_seen >= tm.unusable_s:
            return {"kind": "unusable", "why": "lost"}
        if self.unusable_since is not None and t - self.unusable_since >= tm.unusable_s:
            blurred = [c for c in CAMERAS if self.blurred[c] is not None
                       and t - self.blurred[c] >= 0.5 * tm.unusable_s]
            if blurred:
                return {"kind": "unusable", "why": "blurred", "camera": blurred[0] if len(blurred) == 1
                        else "both"}
            return {"kind": "unusable", "why": "moving"}
        if self.partial_run >= tm.partial_looks:
            n = self.partial_look
            return {"kind": "partial", "cut": list(n.cut), "larger_than_image": n.larger_than_image,
                    "corners": n.corners}
        return {"kind": "progress"}

    def hint(self, status: Mapping[str, Any]) -> dict[str, Any]:
        """The hint to show for ``status`` at the newest look's time (held as described)."""
        t = self.now
        cand = _candidate(status, self.situation(), self.mirror)
        shown = self.shown
        if shown is None or cand.key == shown.hint.key:
            since = t if shown is None else shown.since_s
            self.shown = _Shown(cand, since)
        elif cand.kind != shown.hint.kind or t - shown.since_s >= self.timing.hold_s:
            self.shown = _Shown(cand, t)
        else:
            # held: its text follows the numbers, and says so once its request is met
            self.shown = _Shown(self._held(shown.hint, status), shown.since_s)
        return {**self.shown.hint.data(), "since_s": self.shown.since_s,
                "shown_s": round(t - self.shown.since_s, 3)}

    def _held(self, hint: Hint, status: Mapping[str, Any]) -> Hint:
        if hint.kind != "progress":
            return hint
        rules = dict(_progress_hints(status, self.mirror))
        fresh = rules.get(hint.key)
        if fresh is not None:
            return fresh
        return replace(hint, text=_met_text(hint.key, status), met=True)
