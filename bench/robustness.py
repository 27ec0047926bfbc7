"""Robustness sweep: the tool's intrinsics and mapping against ground truth on many rendered
captures, beside plain OpenCV and the statistical floor; is the reported uncertainty honest?

    nice -n 10 python bench/robustness.py [--only NAME[,NAME]] [--render-only] [--list] [--record FILE]

Captures come from two renderers that share no code: the project's ``simulate`` (CLI) and the
independent rigsim (``../shared/tools/rigsim/render.py``, plus ``sweep_lib.py chessboard``, a
plain-chessboard renderer made of rigsim's functions). Each is rendered once and cached under
``${DUALCAM_SWEEP_DIR:-~/.cache/dualcam-calib/sweep}/<name>-<hash of its spec>/``.

Per capture:

- ours: ``python -m dualcam_calib calibrate CAPTURE --out OUT --force --cache CACHE`` (the public
  CLI; the package is taken from this checkout through PYTHONPATH), numbers read from
  ``calib.yaml``, ``metrics.json``, ``intrinsics_*.json``. Per camera: projection error against
  the true lens after the best-fit rotation, RMS and max over the hull of the true corners inside
  the image (rigsim's ``score.py`` for rigsim captures, ``sweep_lib``'s mirror of it for
  ``simulate`` captures), and RMS over the whole frame (extrapolation). Per rig: the mapping
  error on the scene plane over the whole narrow image (RMS, max) and R0's IoU.
- reported: ``projection_uncertainty_rms_px`` per camera, ``quality.mapping_uncertainty_max_px``
  per rig, a ``cross_validation`` entry when the tool writes one; measured / reported.
- OpenCV: ``CharucoDetector.detectBoard`` / ``findChessboardCornersSB`` corners, then
  ``calibrateCamera`` (narrow, radtan) / ``fisheye.calibrate`` (wide, started from the nominal
  field of view), the same images, scored the same way.
- floor: the tool's intrinsic solver, model fixed to the true one, on the true projections of
  the corners the tool detected plus Gaussian noise of the tool's own ``sigma_px``; RMS of the
  error over ``--floor-trials`` draws. It is a separate (one-camera) solve, so the tool's joint
  two-camera solve can beat it.

All errors are in pixels. The benchmark renices itself to 10; renders and calibrations inherit it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import baselines as bl
import cv2
import numpy as np
import results as rt
import sweep_lib as sl
import yaml

REPO = Path(__file__).resolve().parents[1]
SWEEP_DIR = Path(os.environ.get("DUALCAM_SWEEP_DIR", Path.home() / ".cache" / "dualcam-calib" / "sweep"))
SPEC_VERSION = 1  # part of every capture's hash: bump to re-render all
NICE = 10
CAMERAS = ("narrow", "wide")
TRUE_MODEL = {"narrow": "opencv-radtan", "wide": "opencv-fisheye"}


# ----------------------------------------------------------------------------- the captures
@dataclass(frozen=True)
class CaptureSpec:
    """One rendered capture: renderer, seed and options (the renderer's own CLI arguments)."""

    name: str
    renderer: str  # "rigsim", "chessboard" (sweep_lib, rigsim's functions) or "simulate" (ours)
    seed: int
    args: tuple[str, ...]
    summary: str  # the key parameters, in words
    narrow_hfov_deg: float = 48.0  # nominal fields of view (the plain OpenCV fisheye start)
    wide_hfov_deg: float = 125.0

    @property
    def key(self) -> str:
        """Hash of what is rendered (not of the name): a changed spec is a new capture."""
        data = json.dumps([SPEC_VERSION, self.renderer, self.seed, list(self.args)])
        return hashlib.sha256(data.encode()).hexdigest()[:10]

    @property
    def capture_dir(self) -> Path:
        return SWEEP_DIR / f"{self.name}-{self.key}"

    @property
    def work_dir(self) -> Path:
        return SWEEP_DIR / "runs" / f"{self.name}-{self.key}"

    def render_command(self, out: Path) -> list[str]:
        seed = ["--seed", str(self.seed)]
        if self.renderer == "rigsim":
            return [sys.executable, str(sl.RIGSIM_DIR / "render.py"), str(out), *seed, *self.args]
        if self.renderer == "chessboard":
            lib = str(Path(sl.__file__).resolve())
            return [sys.executable, lib, "chessboard", str(out), *seed, *self.args]
        return [sys.executable, "-m", "dualcam_calib", "simulate", str(out), *seed, *self.args]


SS2 = ("--supersample", "2")
CAPTURES: tuple[CaptureSpec, ...] = (
    # the five the brief names first: they are measured first
    CaptureSpec("r-default", "rigsim", 11, SS2,
                "rigsim defaults: 48/125 deg, far 22 (2-4.5 m), near 16 (0.6-1.3 m), blur 0.3-0.8, noise 2, "
                "PNG, textured"),
    CaptureSpec("r-strong-j85", "rigsim", 12, (
        *SS2, "--narrow-dist=-0.30,0.16,0.0008,-0.0006,-0.05", "--wide-dist=0.06,-0.03,0.008,-0.002",
        "--blur", "1.0,1.5", "--jpeg", "85", "--far", "20", "--near", "12"),
        "strong distortion (k1 -0.30, k2 0.16, k3 -0.05; KB4 k1 0.06), blur 1.0-1.5, JPEG 85, far 20, "
        "near 12"),
    CaptureSpec("r-40-120-j92", "rigsim", 13, (
        *SS2, "--narrow-hfov", "40", "--wide-hfov", "120", "--narrow-dist=-0.26,0.31,-0.0006,0.0009,-0.12",
        "--blur", "0.5,1.2", "--jpeg", "92", "--background", "textured", "--far", "20", "--near", "14"),
        "40/120 deg, k1 -0.26 k2 0.31 k3 -0.12, blur 0.5-1.2, JPEG 92, textured, far 20, near 14",
        narrow_hfov_deg=40.0, wide_hfov_deg=120.0),
    CaptureSpec("c-52-130-j90", "chessboard", 31, (
        "--narrow-hfov", "52", "--wide-hfov", "130", "--squares", "10x7", "--square-m", "0.08", "--far", "12",
        "--near", "10", "--near-m", "0.8,1.5", "--jpeg", "90", "--scenes", "2", "--supersample", "2"),
        "plain chessboard 10x7 (80 mm), 52/130 deg, far 12, near 10 at 0.8-1.5 m, JPEG 90, textured",
        narrow_hfov_deg=52.0, wide_hfov_deg=130.0),
    CaptureSpec("s-strong", "simulate", 21, (*SS2, "--strong-distortion"),
                "ours, defaults + strong distortion: 30 boards, 3 scenes, noise 1.5, blur 0.6, JPEG 92"),
    CaptureSpec("r-35-110-far", "rigsim", 14, (
        *SS2, "--narrow-hfov", "35", "--wide-hfov", "110", "--narrow-dist=0,0.02,0.0003,-0.0002,0",
        "--far", "16", "--far-m", "3.5,6", "--near", "6", "--near-m", "1.0,1.5", "--blur", "0,0",
        "--noise", "0", "--jpeg", "100"),
        "35/110 deg, k1 0, far 16 at 3.5-6 m, near 6 at 1.0-1.5 m, no blur, noise 0 (+ rigsim's 2 DN), "
        "JPEG 100",
        narrow_hfov_deg=35.0, wide_hfov_deg=110.0),
    CaptureSpec("r-55-130-near-flat", "rigsim", 15, (
        *SS2, "--narrow-hfov", "55", "--wide-hfov", "130", "--narrow-dist=-0.20,0.05,0,0,0.01", "--far", "4",
        "--near", "16", "--near-m", "0.5,1.0", "--background", "flat", "--noise", "4", "--jpeg", "80",
        "--blur", "0.2,0.6", "--scenes", "2"),
        "55/130 deg, far 4, near 16 at 0.5-1.0 m, flat wall (narrow frames without a target), noise 4, "
        "JPEG 80",
        narrow_hfov_deg=55.0, wide_hfov_deg=130.0),
    CaptureSpec("r-nomip", "rigsim", 16, (*SS2, "--no-mip", "--far", "12", "--near", "6", "--blur", "0,0.3",
                                          "--noise", "1", "--scenes", "2"),
                "--no-mip (aliased texture), blur 0-0.3, noise 1, PNG, far 12, near 6"),
    CaptureSpec("r-flat-far", "rigsim", 17, (
        *SS2, "--narrow-hfov", "45", "--background", "flat", "--far", "14", "--near", "0", "--noise", "4",
        "--jpeg", "80", "--blur", "0.2,0.5", "--scenes", "2"),
        "45/125 deg, flat background, far 14 only (no near boards), noise 4, JPEG 80", narrow_hfov_deg=45.0),
    CaptureSpec("r-few", "rigsim", 19, (*SS2, "--far", "10", "--near", "4", "--scenes", "2", "--jpeg", "90"),
                "48/125 deg, far 10, near 4 (~12 views per camera), JPEG 90, 2 scene pairs"),
    CaptureSpec("c-45-115-png", "chessboard", 32, (
        "--narrow-hfov", "45", "--wide-hfov", "115", "--narrow-dist=-0.22,0.12,0.0004,0.0002,-0.02",
        "--squares", "10x7", "--square-m", "0.06", "--far", "10", "--near", "8", "--near-m", "0.6,1.1",
        "--blur", "0.2,0.5", "--noise", "1", "--scenes", "2", "--supersample", "2"),
        "plain chessboard 10x7 (60 mm), 45/115 deg, k1 -0.22, far 10, near 8 at 0.6-1.1 m, PNG, noise 1",
        narrow_hfov_deg=45.0, wide_hfov_deg=115.0),
    CaptureSpec("s-hard", "simulate", 22, (
        *SS2, "--n-boards", "20", "--n-scenes", "2", "--noise-dn", "4", "--blur-px", "1.5",
        "--jpeg-quality", "80", "--scene-facade"),
        "ours, 20 boards, noise 4, blur 1.5, JPEG 80, window-grid facade, 2 scenes"),
    CaptureSpec("s-clean", "simulate", 23, (
        *SS2, "--n-boards", "14", "--n-scenes", "2", "--noise-dn", "0", "--blur-px", "0",
        "--jpeg-quality", "0"),
        "ours, 14 boards, no noise, no blur, PNG, 2 scenes"),
    CaptureSpec("s-many", "simulate", 24, ("--supersample", "1", "--n-boards", "60", "--n-scenes", "2"),
                "ours, 60 boards (~60 wide views), supersample 1, defaults otherwise (noise 1.5, blur 0.6, "
                "JPEG 92)"),
    # far boards at 2-4.5 m are too small for the wide camera's ChArUco detection (r-default: 0 of 22
    # found; r-flat-far and r-few then have fewer than 4 wide views): these put them at 1.5-2.2 m
    CaptureSpec("r-many", "rigsim", 18, (
        *SS2, "--narrow-hfov", "50", "--wide-hfov", "128", "--far", "20", "--far-m", "1.5,2.2",
        "--near", "40", "--scenes", "2", "--jpeg", "95"),
        "50/128 deg, far 20 at 1.5-2.2 m, near 40 (~60 wide views), JPEG 95, 2 scene pairs",
        narrow_hfov_deg=50.0, wide_hfov_deg=128.0),
    CaptureSpec("r-flat-2m", "rigsim", 20, (
        *SS2, "--narrow-hfov", "45", "--background", "flat", "--far", "14", "--far-m", "1.5,2.2",
        "--near", "0", "--noise", "4", "--jpeg", "80", "--blur", "0.2,0.5", "--scenes", "2"),
        "45/125 deg, flat background, far 14 at 1.5-2.2 m only, noise 4, JPEG 80", narrow_hfov_deg=45.0),
    CaptureSpec("r-few-2m", "rigsim", 25, (
        *SS2, "--far", "12", "--far-m", "1.5,2.2", "--near", "2", "--scenes", "2", "--jpeg", "90"),
        "48/125 deg, far 12 at 1.5-2.2 m, near 2 (~12-14 views per camera), JPEG 90"),
)


def child_env() -> dict[str, str]:
    """The environment of renders and calibrations: this checkout's package first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env


def renice() -> None:
    """Run at nice 10 (renders and calibrations started from here inherit it)."""
    os.nice(max(0, NICE - os.nice(0)))


def run_child(cmd: list[str], log_file: Path) -> tuple[int, float, float]:
    """Run ``cmd`` (this checkout's package first), stdout + stderr to ``log_file``.

    Returns (exit code, wall s, CPU s of the child and what it waited for): the CPU time says
    what a capture costs when other work shares the cores, the wall time does not.
    """
    t0 = time.perf_counter()
    with open(log_file, "w") as out:
        proc = subprocess.Popen(cmd, env=child_env(), stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, time.perf_counter() - t0, usage.ru_utime + usage.ru_stime


def log(msg: str) -> None:
    print(f"[{datetime.now().strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- rendering
def _being_written(folder: Path, quiet_s: float = 600.0) -> bool:
    """Another process is rendering into ``folder``: something in it changed within ``quiet_s``."""
    if not folder.exists():
        return False
    newest = max((p.stat().st_mtime for p in [folder, *folder.rglob("*")]), default=0.0)
    return time.time() - newest < quiet_s


def render(spec: CaptureSpec) -> float:
    """Render ``spec`` unless cached; returns its render wall time, s (recorded at render time).

    A half-written capture that another sweep is still rendering is waited for; one left by an
    interrupted run (nothing written for 10 min) is rendered again.
    """
    done = spec.capture_dir / "sweep_capture.json"
    partial = spec.capture_dir.with_name(spec.capture_dir.name + ".partial")
    if not done.exists() and _being_written(partial):
        log(f"{spec.name}: another process is rendering it; waiting")
        while _being_written(partial) and not done.exists():
            time.sleep(10)
    if done.exists():
        return float(json.loads(done.read_text())["render_s"])
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    log(f"render {spec.name} ({spec.renderer}) ...")
    code, seconds, cpu = run_child(spec.render_command(partial), partial.parent / f"{partial.name}.log")
    if code != 0:
        raise RuntimeError(f"render of {spec.name} failed (exit {code}); see {partial}.log")
    (partial / "sweep_capture.json").write_text(json.dumps({
        "name": spec.name, "renderer": spec.renderer, "seed": spec.seed, "args": list(spec.args),
        "render_s": round(seconds, 1), "cpu_s": round(cpu, 1), "load_average": os.getloadavg(),
        "rendered_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}, indent=1))
    (partial.parent / f"{partial.name}.log").unlink(missing_ok=True)
    partial.rename(spec.capture_dir)
    log(f"rendered {spec.name} in {seconds:.0f} s (CPU {cpu:.0f} s)")
    return seconds


# ----------------------------------------------------------------------------- ours (CLI)
def run_calibrate(capture: Path, out: Path, cache: Path) -> dict[str, Any]:
    """``calibrate`` through the public CLI; exit code, verdict, wall and CPU s, the error line."""
    shutil.rmtree(out, ignore_errors=True)  # never read an earlier run's files
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "dualcam_calib", "calibrate", str(capture), "--out", str(out), "--force",
           "--cache", str(cache)]
    log_file = out.parent / "calibrate.log"
    code, seconds, cpu = run_child(cmd, log_file)
    text = log_file.read_text(errors="replace")
    m = re.search(r"verdict:\s*(\w+)", text)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "━" not in ln]
    return {"exit": code, "verdict": m.group(1).upper() if m else None, "seconds": round(seconds, 1),
            "cpu_s": round(cpu, 1), "error": lines[-1][:300] if code == 2 and lines else None}


def _find_key(obj: Any, key: str) -> list[Any]:
    found = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == key:
                found.append(v)
            found.extend(_find_key(v, key))
    elif isinstance(obj, list):
        for v in obj:
            found.extend(_find_key(v, key))
    return found


def _number(value: Any, camera: str) -> float | None:
    """A number from a ``cross_validation`` entry: itself, its camera's entry, or its first
    ``*rms*_px`` value (then any ``*_px`` value)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, dict):
        if camera in value:
            return _number(value[camera], camera)
        if isinstance(value.get("uncertainty_rms_px"), (int, float)):  # the tool's own estimate
            return float(value["uncertainty_rms_px"])
        for want in (lambda k: "rms" in k and k.endswith("_px"), lambda k: k.endswith("_px")):
            for k, v in value.items():
                if want(k) and isinstance(v, (int, float)) and not isinstance(v, bool):
                    return float(v)
    return None


def cross_validation(camera: str, block: dict[str, Any], intr: dict[str, Any] | None,
                     metrics: dict[str, Any] | None) -> float | None:
    """The tool's cross-validation difference for ``camera``, px, if it reports one (a key the
    team adds later: ``cross_validation`` in the camera block, the intrinsics JSON or metrics)."""
    places = [block, intr or {}, ((metrics or {}).get("cameras") or {}).get(camera, {})]
    for place in places:
        for v in _find_key(place, "cross_validation"):
            if (x := _number(v, camera)) is not None:
                return x
    for v in _find_key({k: v for k, v in (metrics or {}).items() if k != "cameras"}, "cross_validation"):
        if (x := _number(v, camera)) is not None:
            return x
    return None


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


# ----------------------------------------------------------------------------- scoring
#: CPU s spent in score.py processes so far (part of the bench's own cost, beside calibrate's)
SCORE_CPU_S = [0.0]


def score_py(calib_file: Path, capture: Path, camera: str | None = None) -> dict[str, float]:
    """rigsim's ``score.py`` (one JSON line)."""
    cmd = [sys.executable, str(sl.RIGSIM_DIR / "score.py"), str(calib_file), str(capture)]
    if camera:
        cmd += ["--camera", camera]
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        SCORE_CPU_S[0] += usage.ru_utime + usage.ru_stime
        out.seek(0)
        text = out.read()
    if proc.returncode != 0:
        raise RuntimeError(f"score.py failed on {calib_file}: {text.strip()[-300:]}")
    return json.loads([ln for ln in text.splitlines() if ln.startswith("{")][-1])


def score_lens(lens: sl.Lens, camera: str, truth: sl.Truth, capture: Path, work: Path, tag: str
               ) -> dict[str, float]:
    """Hull RMS / max (score.py for rigsim captures, the bench's mirror otherwise) and whole-frame
    RMS / max, px."""
    true = truth.lens(camera)
    out: dict[str, float] = {}
    if truth.kind == "rigsim":
        f = work / f"{tag}_{camera}.yaml"
        f.write_text(yaml.safe_dump(lens.to_block()))
        s = score_py(f, capture, camera)
        out["rms"], out["max"] = s[f"{camera}_px_rms"], s[f"{camera}_px_max"]
    else:
        hull = sl.observed_hull(truth, camera)
        out["rms"], out["max"] = sl.projection_error(lens, true, truth.image_size, hull)
    out["whole_rms"], out["whole_max"] = sl.projection_error(lens, true, truth.image_size)
    return out


# ----------------------------------------------------------------------------- plain OpenCV
def opencv_corners(spec: CaptureSpec, capture: Path, target: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Plain OpenCV corners of every board image, cached in the work folder (they depend on the
    images and OpenCV only): ``{camera: {file name: {"ids": [...], "px": [[x, y], ...]}}}``."""
    cache = spec.work_dir / "opencv_corners.json"
    if cache.exists():
        data = json.loads(cache.read_text())
        if data.get("cv2") == cv2.__version__ and data.get("key") == spec.key:
            return data["corners"]

    def one(path: Path) -> tuple[str, dict[str, Any]]:
        ids, px = bl.plain_corners(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), target)
        return path.name, {"ids": ids.tolist(), "px": px.tolist()}

    corners = {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for cam in CAMERAS:
            corners[cam] = dict(pool.map(one, sl.board_images(capture, cam)))
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps({"cv2": cv2.__version__, "key": spec.key, "corners": corners}))
    return corners


def plain_opencv(spec: CaptureSpec, capture: Path, truth: sl.Truth) -> dict[str, dict[str, Any]]:
    """Per camera: (lens, views used, note) of plain OpenCV on the same images."""
    corners = opencv_corners(spec, capture, truth.target)
    out = {}
    for cam in CAMERAS:
        views = bl.plain_views(((np.asarray(c["ids"], np.int64), np.asarray(c["px"], float).reshape(-1, 2))
                                for c in corners[cam].values()), truth.target)
        hfov = spec.narrow_hfov_deg if cam == "narrow" else spec.wide_hfov_deg
        lens, note = sl.calibrate_plain(views, TRUE_MODEL[cam], truth.image_size, hfov)
        out[cam] = {"lens": lens, "views": len(views), "note": note}
    return out


# ----------------------------------------------------------------------------- the floor
def floor_solve(views: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], image_size: tuple[int, int],
                model: str, seed: int) -> sl.Lens:
    """PACKAGE INTERNALS - the only place this benchmark imports ``dualcam_calib`` modules;
    update it when they move. The tool's intrinsic solver on given corners, model fixed.

    ``views``: (image name, corner ids (N,), pixels (N, 2), board points (N, 3) m). Two folds:
    the held-out error is evaluative only and does not change the solution of a fixed model.
    """
    if sys.path[0] != str(REPO):  # the same package as the CLI runs (PYTHONPATH=REPO), not the installed one
        sys.path.insert(0, str(REPO))
    from dualcam_calib.calib.detect import Detection
    from dualcam_calib.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics

    dets = [Detection(Path(name), image_size, ids, px, obj) for name, ids, px, obj in views]
    res = calibrate_intrinsics(dets, image_size, IntrinsicsOptions(model=model, seed=seed, folds=2,
                                                                   cv_splits=1))
    return sl.Lens(res.camera.model, res.camera.camera_matrix, res.camera.distortion)


def floor_views(intr: dict[str, Any], truth: sl.Truth, camera: str, max_px: float = 2.0
                ) -> tuple[list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], int]:
    """The true projections of the corners the tool detected (matched to the nearest true corner
    of the same image, within ``max_px``); (views, corners left unmatched)."""
    names = [v["name"] for v in intr["views"]]
    c = intr["corners"]
    view = np.asarray(c["view"], int)
    obs = np.asarray(c["observed_px"], float).reshape(-1, 2)
    views, unmatched = [], 0
    for v, name in enumerate(names):
        stem = Path(name).stem
        true = truth.corners[camera].get(stem)
        p = obs[view == v]
        if true is None or not len(p):
            unmatched += len(p)
            continue
        idx, _ = _match(p, true, max_px)
        unmatched += len(p) - len(idx)
        ids = np.unique(idx)
        views.append((name, ids, true[ids], truth.object_points_m[ids]))
    return views, unmatched


def statistical_floor(spec: CaptureSpec, intr: dict[str, Any], truth: sl.Truth, camera: str, capture: Path,
                      trials: int) -> dict[str, Any]:
    """Solve on true corners + Gaussian noise of the tool's sigma_px, ``trials`` draws (seeds
    ``[capture seed, camera, trial]``); RMS over the draws of each error."""
    sigma = intr["camera"].get("sigma_px")
    if sigma is None:  # per-axis noise from the 2-D RMS
        sigma = float(intr["camera"]["rms_px"]) / math.sqrt(2)
    views, unmatched = floor_views(intr, truth, camera)
    scores = []
    for k in range(trials):
        rng = np.random.default_rng([spec.seed, CAMERAS.index(camera), k])
        noisy = [(n, ids, px + rng.normal(0.0, sigma, px.shape), obj) for n, ids, px, obj in views]
        lens = floor_solve(noisy, truth.image_size, TRUE_MODEL[camera], seed=k)
        scores.append(score_lens(lens, camera, truth, capture, spec.work_dir, f"floor{k}"))
    rms = {key: float(np.sqrt(np.mean([s[key] ** 2 for s in scores]))) for key in scores[0]}
    return {"sigma_px": float(sigma), "corners": int(sum(len(v[1]) for v in views)), "unmatched": unmatched,
            "trials": [s["rms"] for s in scores], **rms}


# ----------------------------------------------------------------------------- corner accuracy
def _match(px: np.ndarray, true: np.ndarray, max_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(true corner index, error vector (N, 2) px) of each detected corner within ``max_px``."""
    if not len(px):
        return np.zeros(0, int), np.zeros((0, 2))
    d = np.linalg.norm(px[:, None, :] - np.nan_to_num(true, nan=1e9)[None], axis=2)
    idx, ok = d.argmin(axis=1), d.min(axis=1) <= max_px
    return idx[ok], px[ok] - true[idx[ok]]


def corner_accuracy(spec: CaptureSpec, truth: sl.Truth, camera: str) -> dict[str, Any] | None:
    """Detected corners against their true projections, px: the tool's (intrinsics JSON) and plain
    OpenCV's (the cached corners), on the corners both found (same image, same true corner).

    Where the tool's intrinsics are worse than the floor, this tells whether its corners are.
    """
    intr = _read_json(spec.work_dir / "calib" / f"intrinsics_{camera}.json")
    cv_file = spec.work_dir / "opencv_corners.json"
    if intr is None or "corners" not in intr or not cv_file.exists():
        return None
    cv_all = json.loads(cv_file.read_text())["corners"][camera]
    c = intr["corners"]
    view = np.asarray(c["view"], int)
    obs = np.asarray(c["observed_px"], float).reshape(-1, 2)
    ours, plain = [], []
    for v, entry in enumerate(intr["views"]):
        stem = Path(entry["name"]).stem
        true = truth.corners[camera].get(stem)
        if true is None or entry["name"] not in cv_all:
            continue
        i_o, e_o = _match(obs[view == v], true)
        i_c, e_c = _match(np.asarray(cv_all[entry["name"]]["px"], float).reshape(-1, 2), true)
        _, a_o, a_c = np.intersect1d(i_o, i_c, return_indices=True)
        ours.append(e_o[a_o])
        plain.append(e_c[a_c])
    if not ours or not sum(len(e) for e in ours):
        return None
    eo, ec = np.concatenate(ours), np.concatenate(plain)
    return {"corners": len(eo), "ours_rms": float(np.sqrt(np.mean(np.sum(eo**2, 1)))),
            "opencv_rms": float(np.sqrt(np.mean(np.sum(ec**2, 1)))),
            "ours_mean": [float(x) for x in eo.mean(axis=0)],
            "opencv_mean": [float(x) for x in ec.mean(axis=0)]}


# ----------------------------------------------------------------------------- one capture
def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not np.isfinite(a) or not np.isfinite(b) or b <= 0:
        return None
    return float(a / b)


def measure(spec: CaptureSpec, floor_trials: int) -> dict[str, Any]:
    """Everything the sweep reports about one capture (JSON-ready)."""
    capture = spec.capture_dir
    work = spec.work_dir
    work.mkdir(parents=True, exist_ok=True)
    truth = sl.load_truth(capture)
    info = json.loads((capture / "sweep_capture.json").read_text())
    res: dict[str, Any] = {
        "name": spec.name, "renderer": spec.renderer, "seed": spec.seed, "summary": spec.summary,
        "key": spec.key, "render_s": info["render_s"], "render_cpu_s": info.get("cpu_s"), "notes": [],
        "images": {c: len(sl.board_images(capture, c)) for c in CAMERAS},
        "true_shared_instants": truth.shared_instants(),
        "narrow_frames_without_target": truth.empty_frames("narrow"),
        "cameras": {c: {} for c in CAMERAS}, "rig": {},
    }
    t0, cpu0, score0 = time.perf_counter(), time.process_time(), SCORE_CPU_S[0]
    out = work / "calib"
    res["calibrate"] = run_calibrate(capture, out, SWEEP_DIR / "detection-cache")
    calib = yaml.safe_load((out / "calib.yaml").read_text()) if (out / "calib.yaml").exists() else None
    metrics = _read_json(out / "metrics.json")
    intrs = {c: _read_json(out / f"intrinsics_{c}.json") for c in CAMERAS}
    cal = res["calibrate"]
    if cal["verdict"] is None and metrics is not None:  # the worst check, as the CLI prints it
        statuses = {c.get("status") for c in metrics.get("checks", [])}
        cal["verdict"] = next((v.upper() for v in ("fail", "warn", "pass") if v in statuses), None)
    # the contract: exit 0 on PASS / WARN, 1 on FAIL (files written), 2 on bad input
    expected = {"PASS": 0, "WARN": 0, "FAIL": 1}.get(cal["verdict"] or "", 2)
    cal["exit_as_documented"] = cal["exit"] == expected
    t1 = time.perf_counter()
    if calib is not None:
        q = calib.get("quality", {})
        if truth.kind == "rigsim":
            s = score_py(out / "calib.yaml", capture)
        else:
            s = {}
            for cam in CAMERAS:
                lens = sl.Lens.from_block(calib["cameras"][cam])
                s[f"{cam}_px_rms"], s[f"{cam}_px_max"] = sl.projection_error(
                    lens, truth.lens(cam), truth.image_size, sl.observed_hull(truth, cam))
            s["map_px_rms"], s["map_px_max"] = sl.mapping_error(calib, truth)
            s["r0_iou"] = sl.polygon_iou(calib["R0"]["polygon_px"], sl.r0_true_polygon(truth),
                                         truth.image_size)
        mine_map = sl.mapping_error(calib, truth)
        rep_max, rep_rms = q.get("mapping_uncertainty_max_px"), q.get("mapping_uncertainty_rms_px")
        joint = (metrics or {}).get("joint_refinement") or {}
        res["rig"] = {
            "map_rms": s["map_px_rms"], "map_max": s["map_px_max"], "r0_iou": s["r0_iou"],
            "reported_max": rep_max, "reported_rms": rep_rms,
            "measured_over_reported": _ratio(s["map_px_max"], rep_max),
            "rms_over_reported_rms": _ratio(s["map_px_rms"], rep_rms),
            "shared_instants": joint.get("shared_instants"),
            "bench_scorer_map_rms": mine_map[0], "bench_scorer_map_max": mine_map[1],
        }
        for cam in CAMERAS:
            block = calib["cameras"][cam]
            lens = sl.Lens.from_block(block)
            intr = intrs[cam] or {}
            whole = sl.projection_error(lens, truth.lens(cam), truth.image_size)
            mine = sl.projection_error(lens, truth.lens(cam), truth.image_size, sl.observed_hull(truth, cam))
            reported = block.get("projection_uncertainty_rms_px", (intr.get("camera") or {}).get(
                "projection_uncertainty_rms_px"))
            res["cameras"][cam].update({
                "model": block["model"], "views_used": block.get("views_used"),
                "rms": s[f"{cam}_px_rms"], "max": s[f"{cam}_px_max"],
                "whole_rms": whole[0], "whole_max": whole[1],
                "bench_scorer_rms": mine[0], "reported": reported,
                "measured_over_reported": _ratio(s[f"{cam}_px_rms"], reported),
                "cross_validation": cross_validation(cam, block, intr, metrics),
                "sigma_px": (intr.get("camera") or {}).get("sigma_px"),
                "reprojection_rms_px": block.get("rms_px"),
            })
    t2 = time.perf_counter()
    try:
        plain = plain_opencv(spec, capture, truth)
        for cam in CAMERAS:
            p = plain[cam]
            entry: dict[str, Any] = {"views": p["views"], "note": p["note"]}
            if p["lens"] is not None:
                entry.update(score_lens(p["lens"], cam, truth, capture, work, "opencv"))
            res["cameras"][cam]["opencv"] = entry
    except Exception as exc:  # the sweep goes on; the row says what happened
        res["notes"].append(f"opencv: {type(exc).__name__}: {exc}")
    t3 = time.perf_counter()
    for cam in CAMERAS:
        intr = intrs[cam]
        if intr is None or "corners" not in intr:
            continue
        try:
            res["cameras"][cam]["floor"] = statistical_floor(spec, intr, truth, cam, capture, floor_trials)
        except Exception as exc:
            res["cameras"][cam]["floor"] = {"error": f"{type(exc).__name__}: {str(exc)[:200]}"}
    t4 = time.perf_counter()
    for cam in CAMERAS:
        c = res["cameras"][cam]
        c["ours_over_opencv"] = _ratio(c.get("rms"), (c.get("opencv") or {}).get("rms"))
        c["ours_over_floor"] = _ratio(c.get("rms"), (c.get("floor") or {}).get("rms"))
    for cam in CAMERAS:
        res["cameras"][cam]["corners_vs_truth"] = corner_accuracy(spec, truth, cam)
    res["seconds"] = {"calibrate": round(t1 - t0, 1), "score": round(t2 - t1, 1), "opencv": round(t3 - t2, 1),
                      "floor": round(t4 - t3, 1)}
    # CPU s: calibrate's process; the bench's own work (this process and its score.py processes)
    res["cpu_s"] = {"calibrate": res["calibrate"]["cpu_s"],
                    "bench": round(time.process_time() - cpu0 + SCORE_CPU_S[0] - score0, 1)}
    return res


# ----------------------------------------------------------------------------- the report
def _f(x: Any, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def _r(x: Any) -> str:
    return "-" if x is None else f"{x:.2f}"


SHORT = {"opencv-radtan": "radtan", "opencv-fisheye": "fisheye", "opencv-rational": "rational"}


def table(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One row per camera and one per rig (columns legend in the docstring of main)."""
    head = ["capture", "row", "model / verdict", "views", "ours RMS", "ours max", "whole RMS", "reported",
            "meas/rep", "x-val", "OpenCV", "ours/OpenCV", "floor", "ours/floor"]
    lines = []
    for r in results:
        for cam in CAMERAS:
            c = r["cameras"][cam]
            o, fl = c.get("opencv") or {}, c.get("floor") or {}
            views = f"{c.get('views_used', '-')}/{r['images'][cam]}"
            cells = [r["name"], cam, SHORT.get(c.get("model"), "-"), views, _f(c.get("rms")),
                     _f(c.get("max")), _f(c.get("whole_rms")), _f(c.get("reported")),
                     _r(c.get("measured_over_reported")), _f(c.get("cross_validation")),
                     _f(o.get("rms")) if "rms" in o else ("failed" if o else "-"),
                     _r(c.get("ours_over_opencv")),
                     _f(fl.get("rms")) if "rms" in fl else ("failed" if "error" in fl else "-"),
                     _r(c.get("ours_over_floor"))]
            lines.append(cells)
        g, cal = r["rig"], r["calibrate"]
        verdict = f"{cal['verdict'] or 'no verdict'} (exit {cal['exit']})"
        used = g.get("shared_instants")
        shared = f"shared {'-' if used is None else used}/{r['true_shared_instants']}"
        cells = [r["name"], "rig", verdict, shared]
        if g:
            cells += [_f(g["map_rms"]), _f(g["map_max"]), f"IoU {_f(g['r0_iou'], 5)}", _f(g["reported_max"]),
                      _r(g["measured_over_reported"])]
        lines.append(cells + ["-"] * (14 - len(cells)))
    return rt.table("Per camera and per rig", [(h, "") for h in head], lines)


def capture_table(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The captures: parameters, images, frames without a target, times (wall s, CPU s; rest =
    scoring, plain OpenCV, floor)."""
    head = ["capture", "renderer", "seed", "key parameters", "images n/w", "narrow frames w/o target",
            "render s (CPU)", "calibrate s (CPU)", "rest s (CPU)"]
    lines = []

    def cpu(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f}"

    for r in results:
        cal, sec = r["calibrate"], r["seconds"]
        cells = [r["name"], r["renderer"], str(r["seed"]), r["summary"],
                 f"{r['images']['narrow']}/{r['images']['wide']}", str(r["narrow_frames_without_target"]),
                 f"{r['render_s']:.0f} ({cpu(r.get('render_cpu_s'))})",
                 f"{cal['seconds']:.0f} ({cpu(cal.get('cpu_s'))})",
                 f"{sec['score'] + sec['opencv'] + sec['floor']:.0f} "
                 f"({cpu(r.get('cpu_s', {}).get('bench'))})"]
        lines.append(cells)
    return rt.table("The captures", [(h, "") for h in head], lines)


def corner_table(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Corner error against the true projections on the corners both detectors found, px RMS."""
    lines = []
    for r in results:
        for cam in CAMERAS:
            k = r["cameras"][cam].get("corners_vs_truth")
            if k:
                lines.append([r["name"], cam, k["corners"], k["ours_rms"], k["opencv_rms"],
                              _ratio(k["ours_rms"], k["opencv_rms"])])
    columns = [("capture", ""), ("camera", ""), ("corners", ""), ("ours px", ".4f"), ("OpenCV px", ".4f"),
               ("ours/OpenCV", ".2f")]
    return rt.table("Corners against the truth, on the corners both detectors found (RMS)", columns, lines)


def summary(results: list[dict[str, Any]]) -> list[str]:
    cams = [(r["name"], cam, r["cameras"][cam]) for r in results for cam in CAMERAS
            if "rms" in r["cameras"][cam]]
    vs_cv = [(n, k, c["ours_over_opencv"]) for n, k, c in cams if c.get("ours_over_opencv") is not None]
    worse = [f"{n}/{k} ({x:.2f})" for n, k, x in vs_cv if x > 1]
    floor = [(n, k, c) for n, k, c in cams if c.get("ours_over_floor") is not None]
    near_floor = [1 for _, _, c in floor if c["ours_over_floor"] <= 1.5 or c["rms"] <= 0.03]
    rep = [(n, k, c["measured_over_reported"]) for n, k, c in cams
           if c.get("measured_over_reported") is not None]
    honest = [1 for _, _, x in rep if 0.5 <= x <= 2]
    off = [f"{n}/{k} ({x:.2f})" for n, k, x in rep if not 0.5 <= x <= 2]
    rigs = [r for r in results if r["rig"]]
    good = [r["name"] for r in rigs if r["rig"]["map_rms"] <= 0.03 and r["rig"]["map_max"] <= 0.10]
    bad = [f"{r['name']} ({r['rig']['map_rms']:.4f}/{r['rig']['map_max']:.4f})" for r in rigs
           if r["name"] not in good]
    exits = [f"{r['name']} exit {r['calibrate']['exit']}"
             + (f": {r['calibrate']['error']}" if r["calibrate"]["error"] else "")
             for r in results if r["calibrate"]["exit"]]
    undocumented = [f"{r['name']} ({r['calibrate']['verdict']}, exit {r['calibrate']['exit']})"
                    for r in results if not r["calibrate"].get("exit_as_documented", True)]
    map_rep = [r["rig"]["measured_over_reported"] for r in rigs
               if r["rig"]["measured_over_reported"] is not None]
    share = len(honest) / max(len(rep), 1)
    lines = [
        f"median ours/OpenCV: {statistics.median([x for *_, x in vs_cv]):.2f} over {len(vs_cv)} cameras"
        if vs_cv else "median ours/OpenCV: -",
        f"cameras where ours > OpenCV: {len(worse)} of {len(vs_cv)}"
        + (f": {', '.join(worse)}" if worse else ""),
        f"cameras within 1.5x floor or <= 0.03 px: {len(near_floor)} of {len(floor)}",
        f"cameras with measured/reported in 0.5-2: {len(honest)} of {len(rep)} ({share:.0%})"
        + (f"; outside: {', '.join(off)}" if off else ""),
        f"rigs with mapping RMS <= 0.03 and max <= 0.10 px: {len(good)} of {len(rigs)}"
        + (f"; not: {', '.join(bad)}" if bad else ""),
        f"rig mapping max / reported max: median {statistics.median(map_rep):.2f}, range {min(map_rep):.2f}-"
        f"{max(map_rep):.2f}" if map_rep else "rig mapping max / reported max: -",
        f"calibrate exit != 0: {len(exits)} of {len(results)}" + (f" ({'; '.join(exits)})" if exits else ""),
        f"exit code not as documented (0 PASS/WARN, 1 FAIL, 2 bad input): {len(undocumented)} of "
        f"{len(results)}" + (f": {', '.join(undocumented)}" if undocumented else ""),
    ]
    return lines


def report(results: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """The tables and the summary lines."""
    return [capture_table(results), table(results), corner_table(results)], summary(results)


def write_record(path: Path | None, results: list[dict[str, Any]], measure_s: float, load: float) -> None:
    """Every number of the sweep, and its tables, as its record (``bench/results/robustness.json``
    unless ``path``; written after each capture: an interrupted sweep keeps what it measured)."""
    tables, notes = report(results)
    notes = [f"measuring took {measure_s / 60:.1f} min", *notes]
    rt.write("robustness", "Robustness sweep", rt.about(__doc__), tables, notes,
             data={"measure_s": measure_s, "captures": results}, load_before=load, path=path)


def main() -> None:
    """Columns of the table. Camera rows: the model the tool chose; views used / board images;
    ours RMS / max over the hull of the true corners and RMS over the whole frame, px; reported =
    projection_uncertainty_rms_px; meas/rep = ours RMS / reported; x-val = the tool's
    cross_validation difference (when written); OpenCV and floor: RMS over the hull, px, and
    ours over each. Rig rows: verdict (exit code); shared board instants used by the joint solve
    / true ones (>= 8 corners in both images); mapping RMS / max on the scene plane over the
    narrow image, px; R0 IoU; reported = quality.mapping_uncertainty_max_px; meas/rep = mapping
    max / reported max.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=main.__doc__)
    ap.add_argument("--only", help="comma-separated capture names")
    ap.add_argument("--render-only", action="store_true", help="render the missing captures, measure nothing")
    ap.add_argument("--list", action="store_true", help="list the captures and whether they are rendered")
    ap.add_argument("--record", type=Path, help="write the record here (default: "
                    "bench/results/robustness.json; with --only: none unless given)")
    ap.add_argument("--jobs", type=int, default=2, help="renders run at once (default 2)")
    ap.add_argument("--floor-trials", type=int, default=2, help="noise draws of the floor (default 2)")
    ap.add_argument("--from-json", type=Path, help="print the report of a saved record (or an older "
                    "--json file), measure nothing (corner checks missing from it are computed from the "
                    "run's files)")
    a = ap.parse_args()
    if a.from_json:
        saved = json.loads(a.from_json.read_text())
        saved = saved.get("data", saved)
        specs = {s.name: s for s in CAPTURES}
        for r in saved["captures"]:
            for cam in CAMERAS:
                if "corners_vs_truth" not in r["cameras"][cam] and r["name"] in specs:
                    spec = specs[r["name"]]
                    r["cameras"][cam]["corners_vs_truth"] = corner_accuracy(
                        spec, sl.load_truth(spec.capture_dir), cam)
        print(f"robustness sweep: measuring took {saved['measure_s'] / 60:.1f} min\n")
        rt.show(*report(saved["captures"]))
        return
    specs = list(CAPTURES)
    if a.only:
        names = [n.strip() for n in a.only.split(",") if n.strip()]
        unknown = sorted(set(names) - {s.name for s in specs})
        if unknown:
            sys.exit(f"unknown capture(s) {unknown}; --list shows them")
        specs = [s for s in specs if s.name in names]
    if a.list:
        for s in specs:
            done = s.capture_dir / "sweep_capture.json"
            state = (f"rendered in {json.loads(done.read_text())['render_s']:.0f} s" if done.exists()
                     else "not rendered")
            print(f"{s.name:20s} {s.renderer:10s} seed {s.seed:3d}  {state:20s} {s.summary}")
        return
    record = a.record if a.record or a.only else rt.RESULTS_DIR / "robustness.json"
    load = os.getloadavg()[0]
    renice()
    t0 = time.perf_counter()
    results, failed = [], []
    measure_s = 0.0
    # renders run in the background (--jobs at once); each capture is measured, in the order of
    # the list, as soon as it is there
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = {s.name: pool.submit(render, s) for s in specs}
        for s in specs:
            try:
                futures[s.name].result()
            except RuntimeError as exc:
                failed.append(str(exc))
                log(str(exc))
                continue
            if a.render_only:
                continue
            log(f"measure {s.name} ...")
            t1 = time.perf_counter()
            try:
                results.append(measure(s, a.floor_trials))
            except Exception as exc:  # a harness error on one capture: say so, go on
                failed.append(f"{s.name}: {type(exc).__name__}: {exc}")
                log(traceback.format_exc())
                continue
            measure_s += time.perf_counter() - t1
            if record:  # after every capture: an interrupted sweep keeps what it measured
                write_record(record, results, measure_s, load)
            r = results[-1]
            errs = ", ".join(f"{c} {_f(r['cameras'][c].get('rms'))} px" for c in CAMERAS)
            log(f"{s.name}: exit {r['calibrate']['exit']}, {errs} ({sum(r['seconds'].values()):.0f} s)")
    log(f"done in {(time.perf_counter() - t0) / 60:.1f} min" + (f"; failed: {failed}" if failed else ""))
    if a.render_only:
        return
    print(f"robustness sweep: measuring took {measure_s / 60:.1f} min\n")
    rt.show(*report(results))
    if record:
        write_record(record, results, measure_s, load)


if __name__ == "__main__":
    main()
