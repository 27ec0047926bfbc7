"""``dualcam-calib capture``: the live capture loop, its hints, resume, bounds and the page's actions.

The sources here are folders of rendered images (the rig of ``small_capture``), each instant
repeated three times in a row so that the selector sees it still: a folder is replayed as a
recording would be. The page in a browser, on two videos, is tested in test_video.py beside
``extract`` (the same selection).
"""

from __future__ import annotations

import json
import shutil
import signal
import time
import urllib.error
from pathlib import Path

import cv2
import numpy as np
import pytest
from browser import Running, fetch, free_port, post, with_token

from dualcam_calib.calib.analysis import COVERAGE_GRID, count_cells
from dualcam_calib.calib.detect import detect_in_image
from dualcam_calib.calib.selection import PARAM_NAMES, BoardSelection, board_extent
from dualcam_calib.errors import CaptureError, OptionError
from dualcam_calib.io.capture import load_capture, load_rig
from dualcam_calib.io.targets import ChessboardSpec
from dualcam_calib.io.video import open_source
from dualcam_calib.pipeline.hints import HintEngine, Look, empty_corners, next_hint
from dualcam_calib.pipeline.live import (
    CaptureOptions,
    LiveStatus,
    run_capture,
    undo_last_view,
    whole_board_distance_m,
)
from dualcam_calib.report.live_page import PageBackend, PageServer
from dualcam_calib.sim.render import DEFAULT_TARGET

REPEAT = 3
RESUMED = 10
ONE_LOOK_EACH = BoardSelection(stride=1)


def _folders(root: Path, frames: list[tuple[np.ndarray, np.ndarray]], repeat: int = REPEAT
             ) -> tuple[Path, Path]:
    """narrow/ and wide/ folders of PNG frames, each pair written ``repeat`` times in a row."""
    dirs = root / "narrow_src", root / "wide_src"
    for d in dirs:
        d.mkdir(parents=True)
    k = 0
    for a, b in frames:
        for _ in range(repeat):
            for d, img in zip(dirs, (a, b), strict=True):
                cv2.imwrite(str(d / f"{k:05d}.png"), img)
            k += 1
    return dirs


def _grey(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


def _instants(*captures: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for cap in captures:
        for p in sorted((cap / "boards" / "narrow").iterdir()):
            out.append((_grey(p), _grey(next((cap / "boards" / "wide").glob(p.stem + ".*")))))
    return out


def _corner_blocks(img: np.ndarray) -> list[bool]:
    ids, pts, _ = detect_in_image(img, DEFAULT_TARGET, refine=False)
    if ids.size == 0:
        return [False] * 4
    g = count_cells(pts, (img.shape[1], img.shape[0]), COVERAGE_GRID)
    return [g[:2, :2].sum() > 0, g[:2, -2:].sum() > 0, g[-2:, :2].sum() > 0, g[-2:, -2:].sum() > 0]


def _run(narrow: Path, wide: Path, out: Path, rig_yaml: Path, **kw: object):
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(rig_yaml, out / "rig.yaml")
    hints: list[dict] = []
    opt = CaptureOptions(selection=kw.pop("selection", ONE_LOOK_EACH), **kw)
    res = run_capture(open_source(narrow), open_source(wide), out, load_rig(out / "rig.yaml"), opt,
                      on_update=lambda st: hints.append(st.data()))
    return res, hints


# ------------------------------------------------------------------ hints, from a status
def _status(situation: dict | None = None, **cams: dict) -> dict:
    """A status as LiveStatus.data() shapes it: both cameras well covered unless overridden."""
    full = np.ones(COVERAGE_GRID, int).tolist()
    base = {"views": 25, "coverage": {"grid": full, "corners_covered": True, "cells_covered": 1.0},
            "bars": dict.fromkeys(PARAM_NAMES, 1.0), "distance_m": [1.5, 3.0]}
    return {"frames_looked_at": 100, "shared_instants": 20, "situation": situation or {"kind": "progress"},
            "goals": {"views": 20, "shared": 10, "bars": 1.0},
            "cameras": {c: {**base, **cams.get(c, {})} for c in ("narrow", "wide")}}


def test_hints_in_order_from_what_is_missing() -> None:
    assert next_hint(_status())["key"] == "done"
    few = {"views": 5}
    assert next_hint(_status({"kind": "absent"}, narrow=few, wide=few))["key"] == "no_board"
    # a finished capture may rest with the board put away
    assert next_hint(_status({"kind": "absent"}))["key"] == "done"
    h = next_hint(_status({"kind": "unusable", "why": "blurred", "camera": "wide"}))
    assert h["key"] == "hold_still" and "more light" in h["text"] and h["camera"] == "wide"
    h = next_hint(_status({"kind": "unusable", "why": "moving"}))
    assert h == {**h, "key": "hold_still", "text": "hold the board still for a moment"}
    s = _status()
    s["shared_instants"] = 0
    h = next_hint(s)
    assert h["key"] == "shared" and "both see it" in h["text"] and "0 of 10" in h["text"]
    assert "1.5-3.0 m" in h["text"]
    # the narrow camera sees part of the board: which way it is cut says which way to go
    part = {"kind": "partial", "cut": ["right"], "larger_than_image": False}
    needy = {"views": 7}
    h = next_hint(_status(part, narrow=needy))
    assert h["key"] == "narrow_partial"
    assert h["text"] == "narrow camera: move the board left so all of it is in view"
    mirrored = next_hint(_status(part, narrow=needy), mirror=True)
    assert mirrored["text"].startswith("narrow camera: move the board right")
    h = next_hint(_status({**part, "larger_than_image": True}, narrow=needy))
    assert h["text"] == "narrow camera: step back to 1.5-3.0 m so the whole board is in view"
    # ... unless the narrow camera needs nothing more
    assert next_hint(_status(part))["key"] == "done"
    grid = np.ones(COVERAGE_GRID, int)
    grid[:2, :2] = 0
    grid[-2:, -2:] = 0
    h = next_hint(_status(wide={"coverage": {"grid": grid.tolist()}}))
    assert h["text"] == "wide camera: bring the board closer, into the top-left and bottom-right corners"
    h = next_hint(_status(wide={"coverage": {"grid": grid.tolist()}}), mirror=True)
    assert h["text"] == "wide camera: bring the board closer, into the top-right and bottom-left corners"
    assert h["subject"] == {"corners": ["top-left", "bottom-right"]}  # image directions, for the preview
    grid = np.ones(COVERAGE_GRID, int)
    grid[-2:, -2:] = 0
    h = next_hint(_status(narrow={"coverage": {"grid": grid.tolist()}}))
    assert h["key"] == "narrow_corner" and "bottom-right" in h["text"]
    bars = dict.fromkeys(PARAM_NAMES, 1.0) | {"size": 0.4, "tilt_x": 0.6}
    h = next_hint(_status(narrow={"bars": bars}))
    assert (h["key"], h["text"]) == ("narrow_size", "narrow camera: vary the distance to 1.5-3.0 m")
    assert next_hint(_status(wide={"views": 7}))["text"].endswith("(7 of 20 views)")


def test_empty_corners_read_the_calibrations_corner_blocks() -> None:
    g = np.zeros(COVERAGE_GRID, int)
    assert empty_corners(g.tolist()) == ["top-left", "top-right", "bottom-left", "bottom-right"]
    g[1, 1] = g[0, -2] = g[-1, 0] = 1
    assert empty_corners(g.tolist()) == ["bottom-right"]
    g[-2, -1] = 3
    assert empty_corners(g.tolist()) == []


def test_whole_board_distance_is_the_pinhole_size() -> None:
    # a 1 m board at 10 m with f = 1000 px spans 100 px: whole in a 125 px image at 80 %
    class Board:
        size_m = (1.0, 0.5)

    near, far = whole_board_distance_m(1000.0, Board(), (125, 1000))  # type: ignore[arg-type]
    assert near == pytest.approx(10.0) and far == pytest.approx(20.0)


# ------------------------------------------------------------------ the previews
def _colour_share(img: np.ndarray, box: tuple[int, int, int, int], bgr: tuple[int, int, int]) -> float:
    x0, y0, x1, y1 = box
    patch = img[y0:y1, x0:x1].astype(int)
    return float((np.abs(patch - np.array(bgr)).max(axis=2) < 40).mean())


def test_the_previews_draw_the_guidance_on_the_image() -> None:
    from dualcam_calib.report.live_preview import BAND, KEPT, MISSING, PreviewGuide, PreviewPainter

    grey = np.full((1080, 1920), 90, np.uint8)
    painter = PreviewPainter(640)

    def draw(**kw: object) -> np.ndarray:
        jpeg = painter.draw(grey, np.zeros((0, 2)), PreviewGuide(**kw))
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)

    # 640 x 360; a corner block is 2 x 2 cells of 9 x 16: 80 x 80 px
    img = draw(missing=("top-left",))
    left, right = (0, 0, 80, 6), (560, 0, 640, 6)
    assert _colour_share(img, left, MISSING) > 0.1 and _colour_share(img, right, MISSING) == 0
    img = draw(missing=("top-left",), mirror=True)  # the holder's view: that corner is on the right
    assert _colour_share(img, right, MISSING) > 0.1 and _colour_share(img, left, MISSING) == 0
    img = draw(kept=True)
    assert _colour_share(img, (0, 100, 8, 260), KEPT) > 0.8
    assert _colour_share(draw(), (0, 100, 8, 260), KEPT) == 0
    img = draw(band=(1.3, 2.6), board_aspect=1.4)  # outlines at 80 % and 40 % of the height
    assert _colour_share(img, (200, 180 - 144 - 2, 440, 180 - 144 + 2), BAND) > 0.1
    assert _colour_share(img, (250, 180 - 72 - 2, 390, 180 - 72 + 2), BAND) > 0.1
    painter.add_view(np.array([[960.0, 540.0], [963.0, 540.0]]))  # faint, where a view was kept
    img = draw()
    centre = img[178:183, 318:324].astype(int)
    assert (centre[..., 1] - centre[..., 0]).mean() > 15 and centre.mean() > 110  # light green on grey
    painter.set_views([])
    assert np.abs(draw()[178:183, 318:324].astype(int) - 90).max() < 12


# ------------------------------------------------------------------ the steady hint
def _looks(t: float, narrow: int, wide: int, usable: bool = True, partial: bool = False) -> dict[str, Look]:
    return {"narrow": Look(t, narrow, 117, partial=partial, motion_px=0.1 if narrow else None,
                           usable=usable and narrow >= 12 and not partial),
            "wide": Look(t, wide, 117, motion_px=0.1 if wide else None, usable=usable and wide >= 12)}


def _engine_run(engine: HintEngine, status: dict, frames: list[tuple[float, dict[str, Look]]]) -> list[dict]:
    out = []
    for t, looks in frames:
        engine.look(looks)
        out.append({"t": t, **engine.hint(status)})
    return out


def test_a_board_lost_between_poses_is_moving_not_missing() -> None:
    status = _status(narrow={"views": 5}, wide={"views": 5})
    e = HintEngine()
    looks = [(k * 0.1, _looks(k * 0.1, 117, 117)) for k in range(20)]  # still, seen by both
    looks += [(2 + k * 0.1, _looks(2 + k * 0.1, 0, 0)) for k in range(8)]  # 0.8 s without a corner
    looks += [(2.8 + k * 0.1, _looks(2.8 + k * 0.1, 117, 117)) for k in range(10)]
    hints = _engine_run(e, status, looks)
    assert {h["key"] for h in hints} == {"narrow_views"}, [h["key"] for h in hints]
    # seen, but never still for a second: hold still; then not found for a second: still that,
    # as a blurred board gets; gone for 3 s: no board
    e = HintEngine()
    looks = [(k * 0.1, _looks(k * 0.1, 117, 117, usable=False)) for k in range(15)]
    looks += [(1.5 + k * 0.1, _looks(1.5 + k * 0.1, 0, 0)) for k in range(36)]
    hints = _engine_run(e, status, looks)
    keys = [h["key"] for h in hints]
    assert keys[:5] == ["narrow_views"] * 5 and "hold_still" in keys and keys[-1] == "no_board", keys
    first = {k: next(h["t"] for h in hints if h["key"] == k) for k in ("hold_still", "no_board")}
    assert first["hold_still"] == pytest.approx(1.0)
    assert first["no_board"] == pytest.approx(1.4 + 3.0, abs=0.11)
    texts = [h["text"] for h in hints if h["key"] == "hold_still"]
    assert texts[0] == "hold the board still for a moment"
    assert texts[-1] == "the board is not found: hold it still, facing both cameras"


def test_a_hint_holds_two_seconds_unless_the_situation_changes_kind() -> None:
    e = HintEngine()
    grid = np.ones(COVERAGE_GRID, int)
    grid[:2, :2] = 0
    corner = _status(wide={"coverage": {"grid": grid.tolist()}})
    bars = _status(wide={"bars": dict.fromkeys(PARAM_NAMES, 1.0) | {"x": 0.2}})
    frames = [(k * 0.1, _looks(k * 0.1, 117, 117)) for k in range(60)]
    out = []
    for k, (_, looks) in enumerate(frames):
        e.look(looks)
        # the corner gets covered 0.5 s after its hint appeared: the hint says so, and holds
        out.append(e.hint(corner if k < 5 else bars))
    keys = [h["key"] for h in out]
    assert keys[:20] == ["wide_corner"] * 20 and keys[20] == "wide_x", keys
    assert out[4]["text"] == "wide camera: bring the board closer, into the top-left corner"
    assert out[10]["text"] == "wide camera: all four image corners covered" and out[10]["met"]
    # a change of kind (the narrow camera sees part of the board, two looks running) is at once
    e2 = HintEngine()
    needy = _status(narrow={"views": 5}, wide={"coverage": {"grid": grid.tolist()}})
    frames = [(0.0, _looks(0.0, 117, 117)), (0.1, _looks(0.1, 117, 117)),
              (0.2, _looks(0.2, 40, 117, partial=True)), (0.3, _looks(0.3, 40, 117, partial=True))]
    keys = [h["key"] for h in _engine_run(e2, needy, frames)]
    assert keys == ["wide_corner", "wide_corner", "wide_corner", "narrow_partial"], keys


def test_the_board_extent_says_when_part_of_the_board_is_outside() -> None:
    """ChArUco: the corners found stop short of the border; the ids against the board's layout
    place the rest outside. A chessboard found whole but reaching past the border: the same."""
    spec = DEFAULT_TARGET
    cols, rows = spec.inner_corners
    ids = np.arange(cols * rows)
    grid = np.stack([ids % cols, ids // cols], 1).astype(float)
    size = (1920, 1080)
    whole = board_extent(ids, np.c_[600 + 60 * grid[:, 0], 200 + 60 * grid[:, 1]], spec, size)
    assert not whole.partial and whole.cut == () and not whole.larger_than_image
    # the right third of the board is past the right edge; the corners found end 1.5 squares
    # (90 px) before it, as a ChArUco detection does
    pts = np.c_[1200 + 60 * grid[:, 0], 200 + 60 * grid[:, 1]]
    seen = pts[:, 0] < 1920 - 90
    cut = board_extent(ids[seen], pts[seen], spec, size)
    assert cut.partial and cut.cut == ("right",), cut
    assert int(seen.sum()) < cols * rows and pts[seen][:, 0].max() < 1920 - 89
    # far too close: the outline is larger than the image
    near = board_extent(ids[:40], -300 + 400 * grid[:40], spec, size)
    assert near.partial and near.larger_than_image
    # a chessboard found whole, with its outer squares past the top edge
    chess = ChessboardSpec(10, 7, 0.03)
    cid = np.arange(9 * 6)
    cgrid = np.stack([cid % 9, cid // 9], 1).astype(float)
    e = board_extent(cid, np.c_[500 + 50 * cgrid[:, 0], 20 + 50 * cgrid[:, 1]], chess, size)
    assert e.partial and e.cut == ("top",), e
    assert not board_extent(cid, np.c_[500 + 50 * cgrid[:, 0], 200 + 50 * cgrid[:, 1]], chess, size).partial


def test_the_partial_rule_fires_on_rendered_partial_narrow_views(small_capture: Path) -> None:
    """The rendered rig's narrow views that miss part of the board (the truth: the board's
    corners projected through the true camera) are the ones the rule calls partial."""
    import yaml

    from dualcam_calib.sim.render import load_ground_truth

    rig, data = load_ground_truth(yaml.safe_load((small_capture / "ground_truth.yaml").read_text()))
    bw, bh = DEFAULT_TARGET.size_m
    s = np.linspace(0.0, 1.0, 21)
    edge = np.concatenate([np.c_[s * bw, 0 * s], np.c_[bw + 0 * s, s * bh], np.c_[s * bw, bh + 0 * s],
                           np.c_[0 * s, s * bh]])  # the board's outer edge, board frame (m)
    agree = tried = 0
    for p in sorted((small_capture / "boards" / "narrow").iterdir()):
        img = _grey(p)
        ids, pts, _ = detect_in_image(img, DEFAULT_TARGET, refine=False)
        if ids.size == 0:
            continue
        pose = data["boards"][p.stem]["narrow_from_board"]
        X = np.c_[edge, np.zeros(len(edge))] @ np.asarray(pose["R"]).T + np.asarray(pose["t_m"])
        uv = rig.narrow.project(X)
        w, h = rig.narrow.image_size
        truth_partial = not np.all((uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5)
                                   & (uv[:, 1] <= h - 0.5))
        e = board_extent(ids, pts, DEFAULT_TARGET, (img.shape[1], img.shape[0]))
        tried += 1
        agree += e.partial == truth_partial
        if truth_partial:
            assert e.partial, (p.name, ids.size, e)
    print(f"partial-view rule agrees with the truth on {agree} of {tried} narrow views")
    assert tried >= 10 and agree >= tried - 1


# ------------------------------------------------------------------ hints, from real runs
def test_wide_views_never_in_its_corners_show_the_corner_hint(small_capture: Path, same_rig_capture: Path,
                                                              tmp_path: Path) -> None:
    frames = [(a, b) for a, b in _instants(small_capture, same_rig_capture) if not any(_corner_blocks(b))
              and detect_in_image(b, DEFAULT_TARGET, refine=False)[0].size >= 12]
    assert len(frames) >= 6, len(frames)
    n, w = _folders(tmp_path, frames)
    res, seen = _run(n, w, tmp_path / "cap", small_capture / "rig.yaml")
    assert res.report["views"]["wide"] >= 6 and not res.report["coverage"]["wide"]["corners_covered"]
    # what the calibration still lacks, in order: the wide camera's corners come first of all
    # (shown whenever the narrow camera's framing does not need saying first)
    later = [s for s in seen if s["views"]["wide"] >= 3]
    assert all(s["still_needed"][0].startswith("wide camera: bring the board closer, into the ")
               for s in later if s["shared_instants"] >= 0.5 * max(s["views"].values()))
    progress = [s["hint"] for s in later if s["hint"]["kind"] == "progress"]
    corner = [h for h in progress if h["key"] == "wide_corner"]
    assert len(corner) >= 0.5 * len(progress) and corner, [h["key"] for h in progress]
    assert corner[-1]["text"].startswith("wide camera: bring the board closer, into the ")
    assert corner[-1]["text"].endswith((" corner", " corners"))
    # the status the page reads is the folder
    for cam in ("narrow", "wide"):
        assert len(list((tmp_path / "cap" / "boards" / cam).glob("*.png"))) == res.report["views"][cam]


def test_no_shared_instants_show_the_shared_view_hint(small_capture: Path, tmp_path: Path) -> None:
    inst = _instants(small_capture)
    grey = np.full_like(inst[0][0], 128)
    half = len(inst) // 2
    # the narrow camera sees the board while the wide one sees a wall, then the other way round
    frames = [(a, grey) for a, _ in inst[:half]] + [(grey, b) for _, b in inst[half:]]
    n, w = _folders(tmp_path, frames)
    res, seen = _run(n, w, tmp_path / "cap", small_capture / "rig.yaml")
    assert res.report["shared_instants"] == 0
    assert min(res.report["views"].values()) >= 5, res.report["views"]
    assert res.report["hint"]["key"] == "shared", [s["hint"]["key"] for s in seen]
    assert "both cameras: hold the board where both see it" in res.report["hint"]["text"]
    assert "0 of 10 shared instants" in res.report["hint"]["text"]


# ------------------------------------------------------------------ bounds, interruption, resume, undo
def test_max_views_and_ctrl_c_leave_a_valid_capture(small_capture: Path, tmp_path: Path) -> None:
    n, w = _folders(tmp_path, _instants(small_capture))
    res, _ = _run(n, w, tmp_path / "a", small_capture / "rig.yaml", max_views=4,
                  selection=BoardSelection(stride=1, max_views=4))
    assert res.stop_reason == "--max-views 4 reached in both cameras"
    assert res.report["views"] == {"narrow": 4, "wide": 4}
    assert res.report["frames_read"] < len(list(n.iterdir()))

    out = tmp_path / "b"
    out.mkdir()
    shutil.copy(small_capture / "rig.yaml", out / "rig.yaml")
    calls = []

    def interrupt(st: object) -> None:
        calls.append(1)
        if len(calls) == 12:
            raise KeyboardInterrupt

    res = run_capture(open_source(n), open_source(w), out, load_rig(out / "rig.yaml"),
                      CaptureOptions(selection=ONE_LOOK_EACH), on_update=interrupt)
    assert res.stop_reason == "interrupted (Ctrl-C)"
    rep = json.loads((out / "capture.json").read_text())
    cap = load_capture(out)
    for cam in ("narrow", "wide"):
        assert len(cap.boards[cam]) == rep["views"][cam] >= 1
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*"))


def test_undo_moves_the_last_view_aside_and_a_killed_write_is_cleaned_on_resume(
        small_capture: Path, tmp_path: Path) -> None:
    n, w = _folders(tmp_path, _instants(small_capture)[:8])
    out = tmp_path / "cap"
    out.mkdir()
    shutil.copy(small_capture / "rig.yaml", out / "rig.yaml")
    # what a write killed between its temporary and its rename leaves
    (out / "boards" / "narrow").mkdir(parents=True)
    stale = out / "boards" / "narrow" / ".r00-000001.png.a1b2c3d4.tmp"
    stale.write_bytes(b"half a png")
    undone: list[dict] = []

    def undo_once(st: LiveStatus) -> None:
        if not undone and min(st.cams[c].views for c in ("narrow", "wide")) >= 3:
            before = {c: st.cams[c].views for c in ("narrow", "wide")}
            undone.append({**undo_last_view(st)["undone"], "before": before,
                           "after": {c: st.cams[c].views for c in ("narrow", "wide")}})

    res = run_capture(open_source(n), open_source(w), out, load_rig(out / "rig.yaml"),
                      CaptureOptions(selection=ONE_LOOK_EACH), on_update=undo_once)
    assert not stale.exists()
    assert undone, res.report["views"]
    u = undone[0]
    for cam in u["cameras"]:
        assert u["after"][cam] == u["before"][cam] - 1
        assert (out / "undone" / "boards" / cam / f"{u['stem']}.png").is_file()  # moved, not deleted
        assert not (out / "boards" / cam / f"{u['stem']}.png").exists()
    rep = json.loads((out / "capture.json").read_text())
    assert [x["stem"] for x in rep["undone"]] == [u["stem"]]
    cap = load_capture(out)  # undone/ is outside the layout calibrate reads
    for cam in ("narrow", "wide"):
        assert len(cap.boards[cam]) == rep["views"][cam] == len(rep["kept"][cam])
    with pytest.raises(Exception, match="the capture is not running"):
        undo_last_view(LiveStatus(out, DEFAULT_TARGET, CaptureOptions().goals))


def test_camera_devices_are_read_in_lockstep_and_a_dead_camera_stops_the_run(small_capture: Path,
                                                                             tmp_path: Path) -> None:
    """The device path (LivePairs: grab both, retrieve both, newest pair only) on two recordings
    opened as devices: views are kept, and the end of a stream is a camera that stopped."""
    from dualcam_calib.io.video import FrameSource

    frames = _instants(small_capture)[:6]
    paths = []
    for cam, k in (("narrow", 0), ("wide", 1)):
        h, w = frames[0][k].shape
        path = tmp_path / f"{cam}.avi"
        wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h), isColor=False)
        for f in frames:
            for _ in range(20):  # a pose held 2/3 s: a slow consumer still sees it twice
                wr.write(f[k])
        wr.release()
        paths.append(path)
    out = tmp_path / "cap"
    out.mkdir()
    shutil.copy(small_capture / "rig.yaml", out / "rig.yaml")
    srcs = [FrameSource(str(p), "device", device=str(p)) for p in paths]
    status = LiveStatus(out, DEFAULT_TARGET, CaptureOptions().goals)
    res = run_capture(*srcs, out, load_rig(out / "rig.yaml"), CaptureOptions(), status)
    assert res.stop_reason == "a source failed"
    assert res.error.endswith("the camera stopped delivering frames"), res.error
    assert str(paths[0]) in res.error or str(paths[1]) in res.error
    # the page names the camera that failed, and still says what the capture lacks
    end = status.data()["end"]
    assert end["camera"] in ("narrow", "wide")
    assert str(paths[("narrow", "wide").index(end["camera"])]) in end["error"]
    assert status.data()["hint"]["kind"] in ("progress", "done")
    assert res.report["frames_read"] < 6 * 20  # newest pairs only: some were dropped
    assert min(res.report["views"].values()) >= 2, res.report["views"]
    with pytest.raises(CaptureError, match="cannot be paired with a recording"):
        from dualcam_calib.io.video import Pairing, source_pairs

        source_pairs(srcs[0], open_source(paths[1]), Pairing())


def _status_of(url: str) -> dict:
    return json.loads(fetch(with_token(url, "status.json")))


def test_resume_and_calibrate_from_the_page(small_capture: Path, same_rig_capture: Path,
                                            tmp_path: Path) -> None:
    """A capture holding 10 instants gets more from a replay; the page's Calibrate calibrates it
    (one calibration of 20 asked for at once); the page stays up once the replay has ended."""
    out = tmp_path / "cap"
    shutil.copytree(small_capture / "scene", out / "scene")
    for cam in ("narrow", "wide"):
        (out / "boards" / cam).mkdir(parents=True)
        for p in sorted((small_capture / "boards" / cam).iterdir())[:RESUMED]:
            shutil.copy(p, out / "boards" / cam / p.name)
    shutil.copy(small_capture / "rig.yaml", out / "rig.yaml")
    n, w = _folders(tmp_path, _instants(same_rig_capture)[:8])
    run = Running(["capture", "--narrow", str(n), "--wide", str(w), "--out", str(out), "--port",
                   str(free_port()), "--fps", "8", "--stride", "1", "--outputs", str(tmp_path / "outputs"),
                   "--no-cache"])
    try:
        url = run.page()
        first = None
        for _ in range(300):
            first = _status_of(url)
            if first["phase"] not in ("starting", "resuming"):
                break
            time.sleep(0.1)
        assert first is not None
        assert first["cameras"]["narrow"]["resumed_views"] == RESUMED, first["cameras"]["narrow"]
        assert first["views"]["narrow"] >= RESUMED and first["shared_instants"] >= RESUMED
        assert first["calibrate_needs"]["ready"] and first["calibrate_needs"]["mode"] == "1 scene pair"
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(20) as pool:
            answers = list(pool.map(lambda _k: post(url, "calibrate"), range(20)))
        codes = sorted(c for c, _ in answers)
        assert codes == [200] + [409] * 19, codes
        status = first
        for _ in range(3000):
            status = _status_of(url)
            if status["calibration"]["state"] in ("done", "failed"):
                break
            time.sleep(0.1)
        assert status["calibration"]["state"] == "done", status["calibration"]
        page = fetch(with_token(url, "calibration/report.html"))
        assert b"<html" in page[:2000].lower() and len(page) > 10_000
        for _ in range(600):  # the page outlives the replay until its Close
            status = _status_of(url)
            if status["phase"] == "ended":
                break
            time.sleep(0.1)
        assert status["end"]["reason"] == "a source ended" and status["end"]["camera"] == "both"
        assert status["hint"]["kind"] in ("progress", "done") and not status["running"]
        time.sleep(0.5)
        assert run.proc.poll() is None  # still serving
        assert post(url, "stop")[0] == 200  # Close
        code, output = run.finish()
    finally:
        run.kill()
    assert code == 0, output
    assert status["calibration"]["verdict"] in ("pass", "warn", "fail")
    folder = Path(status["calibration"]["folder"])
    assert (folder / "calib.yaml").is_file() and (tmp_path / "outputs" / "dualcam-sim" / "latest").exists()
    assert len([p for p in (tmp_path / "outputs" / "dualcam-sim").iterdir() if p.name != "latest"]) == 1
    rep = json.loads((out / "capture.json").read_text())
    assert rep["resumed_views"] == {"narrow": RESUMED, "wide": RESUMED}
    for cam in ("narrow", "wide"):
        names = {p.name for p in (out / "boards" / cam).iterdir()}
        assert len(names) == rep["views"][cam] > RESUMED
        resumed = {p.name for p in sorted((small_capture / "boards" / cam).iterdir())[:RESUMED]}
        assert resumed <= names
        assert all(s.startswith("r01-") for s in names - resumed)
    assert "calibrate: verdict" in output and "the page stays up" in output


def test_sigterm_ends_the_capture_as_ctrl_c_does(small_capture: Path, tmp_path: Path) -> None:
    n, w = _folders(tmp_path, _instants(small_capture), repeat=6)
    out = tmp_path / "cap"
    run = Running(["capture", "--narrow", str(n), "--wide", str(w), "--out", str(out), "--rig",
                   str(small_capture / "rig.yaml"), "--port", "0", "--fps", "10", "--stride", "1",
                   "--no-cache"])
    try:
        url = run.page()
        for _ in range(600):
            if sum(_status_of(url)["views"].values()) >= 2:
                break
            time.sleep(0.1)
        run.proc.send_signal(signal.SIGTERM)
        code, output = run.finish(120)
    finally:
        run.kill()
    assert code == 143, output
    rep = json.loads((out / "capture.json").read_text())
    assert rep["stop_reason"] == "terminated (SIGTERM)" and "terminated (SIGTERM);" in output
    assert sum(rep["views"].values()) >= 2 and "still needed:" in output
    cap = load_capture(out)
    for cam in ("narrow", "wide"):
        assert len(cap.boards[cam]) == rep["views"][cam]


# ------------------------------------------------------------------ bad input
def test_sources_that_are_not_sources(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="not a camera device, a video file or a folder"):
        open_source(tmp_path / "missing.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="no images"):
        open_source(tmp_path / "empty")
    with pytest.raises(CaptureError, match="no such camera device"):
        open_source("/dev/video-none")
    (tmp_path / "junk.mp4").write_bytes(b"not a video")
    with pytest.raises(CaptureError, match="cannot open as a video"):
        open_source(tmp_path / "junk.mp4")


def test_capture_cli_refuses_bad_input_in_one_line(small_capture: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dualcam_calib.cli import app
    from dualcam_calib.sim.videos import write_code_video

    runner = CliRunner()
    n, w = _folders(tmp_path, _instants(small_capture)[:1])
    r = runner.invoke(app, ["capture", "--narrow", str(n), "--wide", str(w), "--out", str(tmp_path / "c"),
                            "--port", "0"])
    assert r.exit_code == 2 and "no rig.yaml: give --rig" in r.output and len(r.output.splitlines()) == 1
    r = runner.invoke(app, ["capture", "--narrow", "0", "--wide", str(w), "--out", str(tmp_path / "c"),
                            "--rig", str(small_capture / "rig.yaml"), "--port", "0"])
    assert r.exit_code == 2, r.output
    assert "cannot open the camera device" in r.output or "cannot be paired with a recording" in r.output
    other = tmp_path / "other.yaml"
    other.write_text((small_capture / "rig.yaml").read_text().replace("dualcam-sim", "another-rig"))
    (tmp_path / "d").mkdir()
    shutil.copy(small_capture / "rig.yaml", tmp_path / "d" / "rig.yaml")
    r = runner.invoke(app, ["capture", "--narrow", str(n), "--wide", str(w), "--out", str(tmp_path / "d"),
                            "--rig", str(other), "--port", "0"])
    assert r.exit_code == 2 and "a different rig.yaml is already there" in r.output
    assert not (tmp_path / "d" / "boards").exists()
    # recordings that cannot be paired are refused as extract refuses them, before anything is written
    write_code_video(tmp_path / "n.mp4", [40] * 30)
    write_code_video(tmp_path / "w.mp4", [0] * 10 + [40] * 30)  # 10 black frames first
    r = runner.invoke(app, ["capture", "--narrow", str(tmp_path / "n.mp4"), "--wide", str(tmp_path / "w.mp4"),
                            "--out", str(tmp_path / "e"), "--rig", str(small_capture / "rig.yaml"),
                            "--port", "0"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "lengths differ: n.mp4 has 30 frames, w.mp4 40 (offset 0)" in r.output
    assert not (tmp_path / "e").exists()
    # the page's port is taken: refused, and rig.yaml not written (only once port and sources are open)
    backend = PageBackend(lambda: {}, lambda _c: None, {}, lambda _n: None)
    with PageServer(backend, 0, token="t" * 24) as taken:
        r = runner.invoke(app, ["capture", "--narrow", str(n), "--wide", str(w), "--out", str(tmp_path / "f"),
                                "--rig", str(small_capture / "rig.yaml"), "--port", str(taken.port)])
    assert r.exit_code == 2 and f"cannot serve the page on 127.0.0.1:{taken.port}" in r.output, r.output
    assert not (tmp_path / "f" / "rig.yaml").exists()


def test_a_taken_port_is_one_line(tmp_path: Path) -> None:
    backend = PageBackend(lambda: {}, lambda _c: None, {}, lambda _n: None)
    token = "x" * 24
    with PageServer(backend, 0, token=token) as first:
        with pytest.raises(OptionError, match=f"cannot serve the page on 127.0.0.1:{first.port}"):
            PageServer(backend, first.port, token=token)
        assert b"dualcam-calib capture" in fetch(first.url)
        with pytest.raises(urllib.error.HTTPError):
            fetch(with_token(first.url, "preview/narrow.jpg"))
    bad = PageBackend(lambda: {"x": float("nan")}, lambda _c: None, {}, lambda _n: None)
    with PageServer(bad, 0, token=token) as server, pytest.raises(urllib.error.HTTPError, match="500"):
        fetch(with_token(server.url, "status.json"))
