"""``dualcam-calib extract``: synchronised, selected frames from a rig's two videos.

The board videos are made from rendered captures of one rig (``sim/videos.py``): 64 poses (the
16 + 16 of the shared ``small_capture`` and ``same_rig_capture`` and 32 rendered here), each held
for 11 frames and then left in 5 frames of fast motion: 1,019 frames per camera, MPEG-4
compressed. Seven poses are held motion-blurred.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from dualcam_calib.calib.analysis import projection_diff
from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from dualcam_calib.calib.selection import (
    BoardSelection,
    SceneSelection,
    edge_width_px,
    select_scene_frames,
    view_params,
)
from dualcam_calib.cli import app
from dualcam_calib.errors import CaptureError
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.io.capture import load_capture
from dualcam_calib.io.video import Pairing, paired_frames, probe_video
from dualcam_calib.sim.render import DEFAULT_TARGET, SimOptions, write_capture
from dualcam_calib.sim.videos import motion_blur, write_board_videos, write_code_video

runner = CliRunner()
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"source"})
BLURRED = (3, 12, 21, 30, 39, 48, 57)
MODELS = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}


@pytest.fixture(scope="module")
def source(small_capture: Path, same_rig_capture: Path, tmp_path_factory: pytest.TempPathFactory
           ) -> Path:
    """64 board poses of the rig of ``small_capture`` (rig seed 21), as one capture."""
    root = tmp_path_factory.mktemp("video_source")
    extra = root / "extra"
    write_capture(extra, SimOptions(seed=24, rig_seed=21, n_boards=32, n_scenes=0, supersample=1,
                                    jpeg_quality=0))
    src = root / "capture"
    for cam in ("narrow", "wide"):
        (src / "boards" / cam).mkdir(parents=True)
        for tag, cap in (("a", small_capture), ("b", same_rig_capture), ("c", extra)):
            for p in sorted((cap / "boards" / cam).iterdir()):
                shutil.copy(p, src / "boards" / cam / f"{tag}{p.stem}{p.suffix}")
    shutil.copy(small_capture / "rig.yaml", src / "rig.yaml")
    shutil.copy(small_capture / "ground_truth.yaml", src / "ground_truth.yaml")
    return src


@pytest.fixture(scope="module")
def videos(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    return write_board_videos(source, tmp_path_factory.mktemp("videos"), dwell=11, transition=5,
                              blurred=BLURRED, seed=5)


@pytest.fixture(scope="module")
def extracted(videos: Any, source: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    out = tmp_path_factory.mktemp("extracted") / "capture"
    r = runner.invoke(app, ["extract", str(videos.narrow), str(videos.wide), "--out", str(out),
                            "--rig", str(source / "rig.yaml")])
    assert r.exit_code == 0, r.output
    return out, r, json.loads((out / "extract_boards.json").read_text())


def _good_poses(source: Path, stems: tuple[str, ...], cam: str) -> set[int]:
    """Poses whose sharp image shows the target (what a perfect selector can keep)."""
    from dualcam_calib.calib.detect import detect_in_image

    good = set()
    for k, s in enumerate(stems):
        img = cv2.imread(str(next((source / "boards" / cam).glob(s + ".*"))), cv2.IMREAD_GRAYSCALE)
        ids, _, _ = detect_in_image(img, DEFAULT_TARGET, refine=False)
        if ids.size >= BoardSelection().min_corners and k not in BLURRED:
            good.add(k)
    return good


def test_selection_keeps_each_new_sharp_view_once(extracted: Any, videos: Any, source: Path) -> None:
    out, result, rep = extracted
    assert len(videos.pose_of_frame) >= 1000
    cap = load_capture(out)
    for cam in ("narrow", "wide"):
        kept = rep["kept"][cam]
        assert len(cap.boards[cam]) == len(kept) == rep["views"][cam]
        poses = [videos.pose_of_frame[i] for i in kept]
        # never a frame of the moving board, never a blurred one, never a pose twice
        assert None not in poses
        assert not set(kept) & videos.blurred_frames
        assert len(set(poses)) == len(poses)
        # every pose the camera sees sharply is kept, or was judged a repeat of a kept view,
        # or lost its marginal detection to the video's compression
        good = _good_poses(source, videos.stems, cam)
        assert set(poses) <= good, (cam, sorted(set(poses) - good))
        for k in good - set(poses):
            why = {f[cam] for f in rep["frames"] if videos.pose_of_frame[f["frame"]] == k}
            assert why <= {"not new", "motion unknown", "no target"}, (k, why)
        assert len(good - set(poses)) <= 0.15 * len(good)
        assert 40 <= len(kept) <= 100, (cam, len(kept))
        assert rep["coverage"][cam]["corners_covered"], rep["coverage"][cam]
        assert rep["reasons"][cam].get("blurred", 0) > 0 or cam == "wide"
    assert "coverage" in result.output and "covered" in result.output
    # both cameras share most instants (the extrinsics need them)
    shared = set(rep["kept"]["narrow"]) & set(rep["kept"]["wide"])
    assert len(shared) >= 0.8 * len(rep["kept"]["narrow"])


def _accuracy(paths: list[Path], cam: str, truth: CameraModel) -> float:
    from dualcam_calib.calib.detect import detect_in_image

    # a rendered instant may have the board outside this camera's view: such an image is not
    # a board view of the capture (the calibration would rightly refuse a blank one)
    paths = [p for p in paths if detect_in_image(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE),
                                                 DEFAULT_TARGET, refine=False)[0].size >= 6]
    dets = detect_images(paths, DEFAULT_TARGET, None)
    res = calibrate_intrinsics(dets, truth.image_size, IntrinsicsOptions(model=MODELS[cam]))
    pix = truth.pixel_grid(40.0)
    # where the board was seen: the region a calibration vouches for
    obs = np.concatenate([d.image_points for d in dets if d.found])
    cells = {(int(x // 120), int(y // 120)) for x, y in obs}
    pix = pix[[(int(x // 120), int(y // 120)) in cells for x, y in pix]]
    d, _ = projection_diff(truth, res.camera, pix)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def test_extracted_capture_calibrates_as_well_as_the_rendered_one(extracted: Any, source: Path
                                                                  ) -> None:
    out, _, _ = extracted
    truth = yaml.safe_load((source / "ground_truth.yaml").read_text())
    for cam in ("narrow", "wide"):
        true_cam = CameraModel.from_dict(truth["cameras"][cam])
        rendered = sorted((source / "boards" / cam).iterdir())
        from_video = sorted((out / "boards" / cam).iterdir())
        e_rendered = _accuracy(rendered, cam, true_cam)
        e_video = _accuracy(from_video, cam, true_cam)
        print(f"{cam}: projection error vs truth, rendered {len(rendered)} images {e_rendered:.4f} px, "
              f"extracted {len(from_video)} frames {e_video:.4f} px")
        # MPEG-4 compression and the dropped near-duplicates cost a little, not a lot
        assert e_video <= 1.5 * e_rendered + 0.01, (cam, e_video, e_rendered)


def test_edge_width_measures_blur(source: Path) -> None:
    img = cv2.imread(str(sorted((source / "boards" / "narrow").iterdir())[3]), cv2.IMREAD_GRAYSCALE)
    from dualcam_calib.calib.detect import detect_in_image

    ids, pts, _ = detect_in_image(img, DEFAULT_TARGET, refine=False)
    assert ids.size >= 30
    sharp = edge_width_px(img, ids, pts, DEFAULT_TARGET)
    widths = [edge_width_px(motion_blur(img.astype(np.float32), L, a).astype(np.uint8), ids, pts,
                            DEFAULT_TARGET) for L, a in ((9, 0), (9, 90), (15, 30))]
    print("edge width sharp", sharp, "blurred", widths)
    assert 1.0 < sharp < 3.5
    # a blur along either board axis widens the blurrier family to about its length
    assert all(w > sharp + 3 for w in widths)
    assert widths[2] > widths[0]


def test_view_params_tell_tilt_directions_apart() -> None:
    spec = DEFAULT_TARGET
    cols, rows = spec.inner_corners
    ids = np.arange(cols * rows)
    obj = np.stack([ids % cols, ids // cols, np.zeros(ids.size)], 1) * spec.square_size_m
    cam = CameraModel("opencv-radtan", 1920, 1080, np.array([[1900.0, 0, 960], [0, 1900.0, 540], [0, 0, 1]]),
                      np.zeros(5))
    params = []
    for tilt in (-40.0, 0.0, 40.0):
        R, _ = cv2.Rodrigues(np.array([0.0, np.radians(tilt), 0.0]))
        centre = obj.mean(axis=0)
        X = (obj - centre) @ R.T + [0, 0, 2.0]
        params.append(view_params(cam.project(X), (1920, 1080), ids, spec))
    p_left, p_flat, p_right = params
    # same place and size, opposite tilts: far apart in the tilt component, ordered
    assert abs(p_left[0] - p_right[0]) < 0.02 and abs(p_left[2] - p_right[2]) < 0.02
    assert p_left[4] < p_flat[4] < p_right[4] or p_left[4] > p_flat[4] > p_right[4]
    assert np.abs(p_left - p_right).sum() > 0.4


# ------------------------------------------------------------------ pairing
def _codes(n: int, lead: int = 0) -> list[int]:
    return [0] * lead + [(20 + 7 * k) % 230 + 10 for k in range(n)]


def _pair_levels(n_path: Path, w_path: Path, pairing: Pairing) -> list[tuple[int, float, float]]:
    return [(i, float(a.mean()), float(b.mean()))
            for i, a, b in paired_frames(probe_video(n_path), probe_video(w_path), pairing)]


def test_pairing_by_index_and_by_timestamp_with_an_offset(tmp_path: Path) -> None:
    write_code_video(tmp_path / "n.mp4", _codes(40))
    write_code_video(tmp_path / "w.mp4", _codes(40, lead=3))  # wide started 3 frames early
    for pairing in (Pairing("index", offset_frames=3), Pairing("timestamp", offset_ms=100.0)):
        pairs = _pair_levels(tmp_path / "n.mp4", tmp_path / "w.mp4", pairing)
        assert len(pairs) == 40, pairing
        assert all(abs(a - b) < 3 for _, a, b in pairs), pairing
    # without the offset the pairs are wrong, and the lengths differ: refused
    with pytest.raises(CaptureError, match=r"lengths differ: n\.mp4 has 40 frames, w\.mp4 43"):
        select_scene_frames(probe_video(tmp_path / "n.mp4"), probe_video(tmp_path / "w.mp4"),
                            lambda *a: None)


def test_frame_rate_mismatch_is_refused_through_the_cli(tmp_path: Path) -> None:
    write_code_video(tmp_path / "n.mp4", _codes(30), fps=30.0)
    write_code_video(tmp_path / "w.mp4", _codes(30), fps=25.0)
    (tmp_path / "cap").mkdir()
    yaml_text = "name: r\ntarget: {type: chessboard, squares_x: 10, squares_y: 7, square_size_m: 0.03}\n"
    (tmp_path / "rig.yaml").write_text(yaml_text)
    r = runner.invoke(app, ["extract", str(tmp_path / "n.mp4"), str(tmp_path / "w.mp4"),
                            "--out", str(tmp_path / "cap"), "--rig", str(tmp_path / "rig.yaml")])
    assert r.exit_code == 2
    line = r.output.strip()
    assert "\n" not in line and "frame rates differ: n.mp4 is 30 fps, w.mp4 is 25 fps" in line, line
    assert list((tmp_path / "cap").iterdir()) == []


def test_unreadable_video_and_missing_rig(tmp_path: Path) -> None:
    (tmp_path / "n.mp4").write_text("not a video")
    write_code_video(tmp_path / "w.mp4", _codes(5))
    r = runner.invoke(app, ["extract", str(tmp_path / "n.mp4"), str(tmp_path / "w.mp4"),
                            "--out", str(tmp_path / "cap")])
    assert r.exit_code == 2 and "n.mp4" in r.output and "cannot open as a video" in r.output
    write_code_video(tmp_path / "n.mp4", _codes(5))
    r = runner.invoke(app, ["extract", str(tmp_path / "n.mp4"), str(tmp_path / "w.mp4"),
                            "--out", str(tmp_path / "cap")])
    assert r.exit_code == 2 and "rig.yaml" in r.output and "--rig" in r.output
    assert not (tmp_path / "cap").exists()


def test_existing_boards_are_not_replaced_without_force(extracted: Any, videos: Any, source: Path
                                                        ) -> None:
    out, _, _ = extracted
    before = sorted(p.name for p in (out / "boards" / "narrow").iterdir())
    r = runner.invoke(app, ["extract", str(videos.narrow), str(videos.wide), "--out", str(out)])
    assert r.exit_code == 2 and "use --force" in r.output
    assert sorted(p.name for p in (out / "boards" / "narrow").iterdir()) == before


# ------------------------------------------------------------------ scene frames
def test_scene_pairs_are_textured_and_spread(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur((rng.random((300, 400)) * 255).astype(np.uint8), (0, 0), 1.2)
    tex = cv2.equalizeHist(tex)
    size = (320, 240)
    frames_n, frames_w, flat = [], [], []
    for k in range(60):
        if 20 <= k < 35:  # the camera looks at the sky for a while
            fn = fw = np.full(size[::-1], 128, np.uint8)
            flat.append(k)
        else:
            fn, fw = tex[k % 40:k % 40 + 240, :320], tex[k % 40 + 5:k % 40 + 245, 10:330]
        frames_n.append(fn)
        frames_w.append(fw)
    for name, frames in (("n.mp4", frames_n), ("w.mp4", frames_w)):
        wr = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size,
                             isColor=False)
        for f in frames:
            wr.write(np.ascontiguousarray(f))
        wr.release()
    written: list[int] = []
    rep = select_scene_frames(probe_video(tmp_path / "n.mp4"), probe_video(tmp_path / "w.mp4"),
                              lambda cam, i, img: written.append(i) if cam == "narrow" else None,
                              sel=SceneSelection(max_pairs=6, min_keypoints=40))
    kept = rep.kept["narrow"]
    assert kept == written == rep.kept["wide"]
    assert not set(kept) & set(flat)  # no textureless pair
    assert 4 <= len(kept) <= 6 and kept == sorted(kept)
    assert np.diff(kept).min() >= 5  # spread over the recording, not bunched
    assert rep.reasons["narrow"]["little texture"] > 0


# ------------------------------------------------------------------ capture (live page)
def _board_files(capture: Path, cam: str) -> int:
    folder = capture / "boards" / cam
    return len([p for p in folder.iterdir() if p.suffix == ".png"]) if folder.is_dir() else 0


def test_capture_page_in_a_browser_keeps_what_extract_keeps_and_calibrates_boards_only(
        extracted: Any, videos: Any, source: Path, tmp_path: Path) -> None:
    """The page in headless Chromium while ``capture`` replays the two videos: screenshots of
    it running, of a view just kept, of the end of the recordings (the page stays up, the
    previews greyed, what is still needed) and of the page's Calibrate finished on this capture
    of boards only; the capture ends with exactly the frames ``extract`` keeps from the same
    videos (one selection for both commands; the calibration from them is
    test_extracted_capture_calibrates_as_well_as_the_rendered_one's)."""
    import html
    import re

    from browser import capture_tour

    ext_out, _, ext_rep = extracted
    tour = capture_tour(videos.narrow, videos.wide, source / "rig.yaml", tmp_path, speed=0.0)
    out, states, shots = tour["capture"], tour["states"], tour["shots"]
    assert tour["code"] == 0, tour["output"]
    assert set(shots) == {"running", "kept", "ended", "calibrated"}, sorted(shots)
    imgs = {k: cv2.imread(str(v)) for k, v in shots.items()}
    assert imgs["running"].shape[:2] == (1080, 1920)
    names = sorted(imgs)
    for a in names:
        for b in names:
            if a < b:
                diff = float(np.abs(imgs[a].astype(int) - imgs[b].astype(int)).mean())
                assert diff > 0.5, (a, b, diff)
    assert states["running"]["running"] and states["running"]["preview_seq"] >= 1
    end = states["ended"]
    assert not end["running"] and end["end"]["reason"] == "a source ended" and end["end"]["camera"] == "both"
    assert end["hint"]["kind"] in ("progress", "done")
    for cam in ("narrow", "wide"):  # the status the page reads is the capture folder
        assert end["views"][cam] == _board_files(out, cam)
    cal = states["calibrated"]["calibration"]
    assert states["calibrate_answer"][0] == 200 and cal["state"] == "done", cal
    assert states["calibrated"]["calibrate_needs"]["mode"] == "boards only"
    assert cal["verdict"] in ("warn", "fail"), cal  # boards only: SIFT had nothing to cross-check
    metrics = json.loads((Path(cal["folder"]) / "metrics.json").read_text())
    assert any(c["name"] == "homography: scene pairs" and c["status"] == "warn" for c in metrics["checks"])
    dom = tour["dom"]
    state = json.loads(html.unescape(re.search(r'data-status="([^"]*)"', dom).group(1)))
    assert state["calibration"] == "done" and state["phase"] == "ended", state
    assert re.search(r'id="badge" class="(warn|fail)"', dom), dom[:3000]
    assert "capture page: http://127.0.0.1" in tour["output"] and "the page stays up" in tour["output"]

    rep = json.loads((out / "capture.json").read_text())
    assert rep["kept"] == ext_rep["kept"] and rep["frames"] == ext_rep["frames"]
    for cam in ("narrow", "wide"):
        assert rep["views"][cam] == _board_files(out, cam) == len(ext_rep["kept"][cam])
        for i in rep["kept"][cam]:  # the very same images
            assert (out / "boards" / cam / f"r01-{i:06d}.png").read_bytes() == \
                (ext_out / "boards" / cam / f"{i:06d}.png").read_bytes()
    assert rep["shared_instants"] == len(set(rep["kept"]["narrow"]) & set(rep["kept"]["wide"]))
    assert load_capture(out).board_pairs()
