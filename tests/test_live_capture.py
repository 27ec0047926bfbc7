"""``dualcam-calib capture``: the live capture loop, its hints, resume, bounds and the page's actions.

The sources here are folders of rendered images (the rig of ``small_capture``), each instant
repeated three times in a row so that the selector sees it still: a folder is replayed as a
recording would be. The page in a browser, on two videos, is tested in test_video.py beside
``extract`` (the same selection).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from browser import fetch, free_port
from conftest import checkout_env

from dualcam_calib.calib.analysis import COVERAGE_GRID, count_cells
from dualcam_calib.calib.detect import detect_in_image
from dualcam_calib.calib.selection import PARAM_NAMES, BoardSelection
from dualcam_calib.errors import CaptureError, OptionError
from dualcam_calib.io.capture import load_capture, load_rig
from dualcam_calib.io.video import open_source
from dualcam_calib.pipeline.live import (
    CaptureOptions,
    emptiest_corner,
    next_hint,
    run_capture,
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
def _status(**cams: dict) -> dict:
    """A status as LiveStatus.data() shapes it: both cameras well covered unless overridden."""
    full = np.ones(COVERAGE_GRID, int).tolist()
    base = {"views": 25, "coverage": {"grid": full, "corners_covered": True, "cells_covered": 1.0},
            "bars": dict.fromkeys(PARAM_NAMES, 1.0), "recent": ["not new"] * 4, "cut_by_frame": False,
            "distance_m": [1.5, 3.0]}
    return {"frames_looked_at": 100, "shared_instants": 20,
            "goals": {"views": 20, "shared": 10, "bars": 1.0},
            "cameras": {c: {**base, **cams.get(c, {})} for c in ("narrow", "wide")}}


def test_hints_in_order_from_what_is_missing() -> None:
    assert next_hint(_status())["key"] == "done"
    nothing = {"recent": ["no target"] * 4, "views": 5}
    assert next_hint(_status(narrow=nothing, wide=nothing))["key"] == "no_board"
    # a finished capture may rest with the board put away
    rest = {"recent": ["no target"] * 4}
    assert next_hint(_status(narrow=rest, wide=rest))["key"] == "done"
    # one moving look is a board on its way to the next pose; three are a shaky hand
    assert next_hint(_status(wide={"recent": ["kept", "not new", "not new", "moving"]}))["key"] == "done"
    h = next_hint(_status(wide={"recent": ["moving", "blurred", "kept", "blurred"]}))
    assert h["key"] == "hold_still" and "more light" in h["text"] and h["camera"] == "wide"
    s = _status()
    s["shared_instants"] = 0
    h = next_hint(s)
    assert h["key"] == "shared" and "both see it" in h["text"] and "0 of 10" in h["text"]
    assert "1.5-3.0 m" in h["text"]
    h = next_hint(_status(narrow={"cut_by_frame": True}))
    assert h == {"key": "narrow_step_back", "camera": "narrow",
                 "text": "narrow camera: step back to 1.5-3.0 m so the whole board is in view"}
    grid = np.ones(COVERAGE_GRID, int)
    grid[:2, :2] = 0
    h = next_hint(_status(wide={"coverage": {"grid": grid.tolist()}}))
    assert h["text"] == "wide camera: bring the board closer, into the top-left corner"
    grid = np.ones(COVERAGE_GRID, int)
    grid[-2:, -2:] = 0
    h = next_hint(_status(narrow={"coverage": {"grid": grid.tolist()}}))
    assert h["key"] == "narrow_corner" and "bottom-right" in h["text"]
    bars = dict.fromkeys(PARAM_NAMES, 1.0) | {"size": 0.4, "tilt_x": 0.6}
    h = next_hint(_status(narrow={"bars": bars}))
    assert h == {"key": "narrow_size", "camera": "narrow",
                 "text": "narrow camera: vary the distance to 1.5-3.0 m"}
    assert next_hint(_status(wide={"views": 7}))["text"].endswith("(7 of 20 views)")


def test_emptiest_corner_reads_the_calibrations_corner_blocks() -> None:
    g = np.zeros(COVERAGE_GRID, int)
    assert emptiest_corner(g.tolist()) == "top-left"
    g[1, 1] = g[0, -2] = g[-1, 0] = 1
    assert emptiest_corner(g.tolist()) == "bottom-right"
    g[-2, -1] = 3
    assert emptiest_corner(g.tolist()) is None


def test_whole_board_distance_is_the_pinhole_size() -> None:
    # a 1 m board at 10 m with f = 1000 px spans 100 px: whole in a 125 px image at 80 %
    class Board:
        size_m = (1.0, 0.5)

    near, far = whole_board_distance_m(1000.0, Board(), (125, 1000))  # type: ignore[arg-type]
    assert near == pytest.approx(10.0) and far == pytest.approx(20.0)


# ------------------------------------------------------------------ hints, from real runs
def test_wide_views_never_in_its_corners_show_the_corner_hint(small_capture: Path, same_rig_capture: Path,
                                                              tmp_path: Path) -> None:
    frames = [(a, b) for a, b in _instants(small_capture, same_rig_capture) if not any(_corner_blocks(b))
              and detect_in_image(b, DEFAULT_TARGET, refine=False)[0].size >= 12]
    assert len(frames) >= 6, len(frames)
    n, w = _folders(tmp_path, frames)
    res, seen = _run(n, w, tmp_path / "cap", small_capture / "rig.yaml")
    assert res.report["views"]["wide"] >= 6 and not res.report["coverage"]["wide"]["corners_covered"]
    later = [s["hint"] for s in seen if s["views"]["wide"] >= 3]
    corner = [h for h in later if h["key"] == "wide_corner"]
    # the coverage hint is the one shown once the wide camera has views (stillness and the
    # narrow camera's framing may interrupt it)
    assert len(corner) >= 0.5 * len(later), [h["key"] for h in later]
    assert corner[-1]["text"].startswith("wide camera: bring the board closer, into the ")
    assert corner[-1]["text"].endswith(" corner")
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
    last = seen[-1]["hint"]
    assert last["key"] == "shared", [s["hint"]["key"] for s in seen]
    assert "both cameras: hold the board where both see it" in last["text"]
    assert "0 of 10 shared instants" in last["text"]


# ------------------------------------------------------------------ bounds, interruption, resume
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
    res = run_capture(*srcs, out, load_rig(out / "rig.yaml"), CaptureOptions())
    assert res.stop_reason == "a source failed"
    assert res.error.endswith("the camera stopped delivering frames"), res.error
    assert str(paths[0]) in res.error or str(paths[1]) in res.error
    assert res.report["frames_read"] < 6 * 20  # newest pairs only: some were dropped
    assert min(res.report["views"].values()) >= 2, res.report["views"]
    with pytest.raises(CaptureError, match="cannot be paired with a recording"):
        from dualcam_calib.io.video import Pairing, source_pairs

        source_pairs(srcs[0], open_source(paths[1]), Pairing())


def test_resume_and_calibrate_from_the_page(small_capture: Path, same_rig_capture: Path,
                                            tmp_path: Path) -> None:
    """A capture holding 10 instants gets more from a replay; the page's Calibrate calibrates it."""
    out = tmp_path / "cap"
    shutil.copytree(small_capture / "scene", out / "scene")
    for cam in ("narrow", "wide"):
        (out / "boards" / cam).mkdir(parents=True)
        for p in sorted((small_capture / "boards" / cam).iterdir())[:RESUMED]:
            shutil.copy(p, out / "boards" / cam / p.name)
    shutil.copy(small_capture / "rig.yaml", out / "rig.yaml")
    n, w = _folders(tmp_path, _instants(same_rig_capture)[:8])
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    proc = subprocess.Popen([sys.executable, "-m", "dualcam_calib", "capture", "--narrow", str(n), "--wide",
                             str(w), "--out", str(out), "--port", str(port), "--fps", "8", "--stride", "1",
                             "--outputs", str(tmp_path / "outputs"), "--no-cache", "--stay"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=checkout_env())
    try:
        first = None
        for _ in range(300):
            try:
                first = json.loads(fetch(url + "status.json"))
                if first["phase"] != "starting" and first["phase"] != "resuming":
                    break
            except OSError:
                pass
            time.sleep(0.1)
        assert first is not None
        assert first["cameras"]["narrow"]["resumed_views"] == RESUMED, first["cameras"]["narrow"]
        assert first["views"]["narrow"] >= RESUMED and first["shared_instants"] >= RESUMED
        assert json.loads(fetch(url + "calibrate", b""))["started"] is True
        status = first
        for _ in range(3000):
            status = json.loads(fetch(url + "status.json"))
            if status["calibration"]["state"] in ("done", "failed"):
                break
            time.sleep(0.1)
        assert status["calibration"]["state"] == "done", status["calibration"]
        page = fetch(url + "calibration/report.html")
        assert b"<html" in page[:2000].lower() and len(page) > 10_000
        for _ in range(600):  # --stay: the page outlives the replay until Stop
            if json.loads(fetch(url + "status.json"))["phase"] == "ended":
                break
            time.sleep(0.1)
        fetch(url + "stop", b"")
    finally:
        output, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, output
    assert status["calibration"]["verdict"] in ("pass", "warn", "fail")
    folder = Path(status["calibration"]["folder"])
    assert (folder / "calib.yaml").is_file() and (tmp_path / "outputs" / "dualcam-sim" / "latest").exists()
    rep = json.loads((out / "capture.json").read_text())
    assert rep["resumed_views"] == {"narrow": RESUMED, "wide": RESUMED}
    for cam in ("narrow", "wide"):
        names = {p.name for p in (out / "boards" / cam).iterdir()}
        assert len(names) == rep["views"][cam] > RESUMED
        resumed = {p.name for p in sorted((small_capture / "boards" / cam).iterdir())[:RESUMED]}
        assert resumed <= names
        assert all(s.startswith("r01-") for s in names - resumed)
    assert "calibrate: verdict" in output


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


def test_a_taken_port_is_one_line(tmp_path: Path) -> None:
    backend = PageBackend(lambda: {}, lambda _c: None, {}, lambda _n: None)
    with PageServer(backend, 0) as first:
        port = int(first.url.rsplit(":", 1)[1].strip("/"))
        with pytest.raises(OptionError, match=f"cannot serve the page on 127.0.0.1:{port}"):
            PageServer(backend, port)
        assert b"dualcam-calib capture" in fetch(first.url)
        with pytest.raises(urllib.error.HTTPError):
            fetch(first.url + "preview/narrow.jpg")
    bad = PageBackend(lambda: {"x": float("nan")}, lambda _c: None, {}, lambda _n: None)
    with PageServer(bad, 0) as server, pytest.raises(urllib.error.HTTPError, match="500"):
        fetch(server.url + "status.json")

