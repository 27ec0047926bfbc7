"""Corner accuracy against ground truth: OpenCV, cornerSubPix windows, the symmetry refiner.

    python bench/corners.py [--quick] [--cells NAME ...] [--images N] [--ablation]

Boards rendered with known true corners by two independent renderers: the project's own
(``dualcam_calib.simulate``: exact ray tracing, mip-mapped texture, 3x3 supersamples) and
rigsim (``shared/tools/rigsim``: its own rays and texture lookup, no mip-map, so fine squares
alias). Conditions vary one factor at a time from a base cell (ChArUco 14 x 10, 40 px squares,
35 deg tilt, blur 0.5 px, noise 1 DN, PNG, image centre) -- blur, noise, JPEG, tilt, square
size, the edge of a 125 deg fisheye, a plain chessboard -- plus a few harsh combinations.

Only the board's part of the 1920 x 1080 image is rendered: a crop is the same camera with its
principal point moved, so the truth and the pixels are those of the full frame.

Methods, all on the same detected corners, matched to the truth by ChArUco id (chessboard: by
index, order checked):
    opencv   the detector's own corners (CharucoDetector.detectBoard; chessboard:
             findChessboardCornersSB with the accuracy flags, as ``detect.py`` runs them)
    csp.08.. corners.subpix_baseline (cornerSubPix, half-window = factor x square) per
             SUBPIX_FACTORS, the refinement this package used before the symmetry refiner
    classic  chessboard only: findChessboardCorners + cornerSubPix 11 x 11 (the textbook pipeline;
             findChessboardCornersSB's corners are the ``opencv`` column; neither runs on ChArUco)
    model    dualcam_calib.corners.refine_corners_model started from ``opencv``

Per cell and method: RMS and bias (length of the mean error vector) in px; for ``model`` the
sigma calibration ``sqrt(mean(|e|^2 / (2 sigma^2)))`` (1 when the predicted sigmas are right).
Then, per method, in how many cells it is the best or within 5% (or 0.002 px) of the best.
``--ablation`` adds the refiner's design variants (shading term, bending pass, smoothing, window,
guard band, residual correlation) on a few cells, on the same views. The timing line is
``refine_corners_model`` on a full 1920 x 1080 frame, one thread; CPU time is reported beside
wall time because the machine is shared (its load average is printed with it).

Full run about 7 min on 2 shared cores (``--quick``: 10 cells, 2 images, under 2 min).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace

import baselines as bl
import cv2
import numpy as np
import results
import sweep_lib as sl

from dualcam_calib.calib import detect
from dualcam_calib.calib.corners import (
    DEFAULT_OPTIONS,
    SUBPIX_FACTORS,
    ModelRefineOptions,
    _nearest_spacing,
    refine_corners_model,
    subpix_baseline,
)
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.io.targets import CharucoSpec, ChessboardSpec
from dualcam_calib.sim.render import MipTexture, RayGrid, SensorOptions, _render_plane, _sensor, board_texture

rigsim, _ = sl.load_rigsim()  # the independent renderer (shared/tools/rigsim), called, never copied

CHARUCO = CharucoSpec(14, 10, 0.05, 0.037, "DICT_5X5_250")
CHESS = ChessboardSpec(9, 7, 0.05)
WIDTH, HEIGHT = 1920, 1080
# the rig of rigsim's render.py defaults: 48 deg radtan narrow, 125 deg KB4 wide
F_NARROW = bl.focal_from_hfov(WIDTH, 48.0, "pinhole")
F_WIDE = bl.focal_from_hfov(WIDTH, 125.0, "equidistant")
NARROW = CameraModel("opencv-radtan", WIDTH, HEIGHT,
                     np.array([[F_NARROW, 0, 963.0], [0, F_NARROW, 537.0], [0, 0, 1]]),
                     np.array([-0.12, 0.09, 0.0005, -0.0003, 0.0]))
WIDE = CameraModel("opencv-fisheye", WIDTH, HEIGHT,
                   np.array([[F_WIDE, 0, 957.0], [0, F_WIDE, 544.0], [0, 0, 1]]),
                   np.array([0.02, -0.013, 0.004, -0.0011]))


@dataclass(frozen=True)
class Cell:
    """One condition of the grid."""

    name: str
    target: str = "charuco"  # or "chessboard"
    blur_px: float = 0.5
    noise_dn: float = 1.0
    jpeg: int = 0  # 0: PNG
    tilt_deg: float = 35.0
    square_px: float = 40.0
    position: str = "centre"  # or "edge" (125 deg fisheye, near the long image edge)


BASE = Cell("base")
CHESS_BASE = Cell("chess", target="chessboard")
CELLS = [
    BASE,
    *(replace(BASE, name=f"blur {b}", blur_px=b) for b in (0.0, 1.0, 1.5)),
    *(replace(BASE, name=f"noise {n:g}", noise_dn=n) for n in (0.0, 2.0, 4.0)),
    *(replace(BASE, name=f"jpeg {q}", jpeg=q) for q in (80, 90, 100)),
    *(replace(BASE, name=f"tilt {t:g}", tilt_deg=t) for t in (0.0, 55.0, 70.0)),
    *(replace(BASE, name=f"square {s:g}", square_px=s) for s in (8.0, 12.0, 20.0, 80.0)),
    replace(BASE, name="edge", position="edge"),
    CHESS_BASE,
    *(replace(CHESS_BASE, name=f"chess square {s:g}", square_px=s) for s in (8.0, 12.0, 20.0, 80.0)),
    replace(CHESS_BASE, name="chess blur 1.5", blur_px=1.5),
    replace(CHESS_BASE, name="chess noise 4", noise_dn=4.0),
    replace(CHESS_BASE, name="chess tilt 70", tilt_deg=70.0),
    replace(CHESS_BASE, name="chess edge", position="edge"),
    replace(BASE, name="harsh: blur 1.5 noise 4 jpeg 80", blur_px=1.5, noise_dn=4.0, jpeg=80),
    replace(BASE, name="harsh: edge tilt 55 blur 1", position="edge", tilt_deg=55.0, blur_px=1.0),
    replace(CHESS_BASE, name="harsh: chess edge tilt 55 square 12", position="edge", tilt_deg=55.0,
            square_px=12.0),
    replace(CHESS_BASE, name="harsh: chess tilt 70 square 12 noise 4", tilt_deg=70.0, square_px=12.0,
            noise_dn=4.0),
    replace(CHESS_BASE, name="harsh: chess edge blur 1 jpeg 90 square 20", position="edge", blur_px=1.0,
            jpeg=90, square_px=20.0),
]
QUICK = ["base", "blur 1.5", "noise 4", "jpeg 80", "tilt 70", "square 20", "edge", "chess",
         "chess square 8", "harsh: blur 1.5 noise 4 jpeg 80"]


# ------------------------------------------------------------------------------------ views
def _rotation(rotvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64).reshape(3, 1))[0]


def _pose(cell: Cell, rng: np.random.Generator, size_m: tuple[float, float]
          ) -> tuple[CameraModel, np.ndarray, np.ndarray]:
    """(camera, R, t) with X_cam = R X_board + t: the board centre on a ray near the image centre
    (narrow camera) or the fisheye's left/right edge, facing the camera, then tilted."""
    if cell.position == "edge":
        cam = WIDE
        side = rng.choice([-1.0, 1.0])
        px = np.array([[960 + side * rng.uniform(700, 820), rng.uniform(300, 780)]])
        focal = F_WIDE
    else:
        cam = NARROW
        px = np.array([[960 + rng.uniform(-120, 120), 540 + rng.uniform(-80, 80)]])
        focal = F_NARROW
    ray = cam.unproject(px)[0]
    ray /= np.linalg.norm(ray)
    z = ray
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R_face = np.stack([x, np.cross(z, x), z], axis=1)
    roll = _rotation([0.0, 0.0, np.radians(rng.uniform(-30, 30))])
    phi = rng.uniform(0, 2 * np.pi)
    tilt = _rotation(np.radians(cell.tilt_deg) * np.array([np.cos(phi), np.sin(phi), 0.0]))
    R = R_face @ roll @ tilt
    square_m = CHARUCO.square_size_m
    dist = focal * square_m / cell.square_px
    centre = np.array([size_m[0] / 2, size_m[1] / 2, 0.0])
    t = dist * ray - R @ centre
    return cam, R, t


def _outline(size_m: tuple[float, float], margin_m: float) -> np.ndarray:
    """Points along the board's outer outline (plus a margin), board frame, (K, 3)."""
    w, h = size_m
    s = np.linspace(0, 1, 33)
    u0, v0, u1, v1 = -margin_m, -margin_m, w + margin_m, h + margin_m
    edges = [np.stack([u0 + (u1 - u0) * s, np.full_like(s, v0)], 1),
             np.stack([np.full_like(s, u1), v0 + (v1 - v0) * s], 1),
             np.stack([u1 - (u1 - u0) * s, np.full_like(s, v1)], 1),
             np.stack([np.full_like(s, u0), v1 - (v1 - v0) * s], 1)]
    e = np.concatenate(edges)
    return np.concatenate([e, np.zeros((e.shape[0], 1))], axis=1)


def _crop_camera(cam: CameraModel, x0: int, y0: int, w: int, h: int) -> CameraModel:
    K = cam.camera_matrix.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return CameraModel(cam.model, w, h, K, cam.distortion)


def _chess_image(spec: ChessboardSpec, px_per_square: int, margin_sq: float) -> np.ndarray:
    """A chessboard (top-left square black) with a white margin, float 0..1."""
    m = round(margin_sq * px_per_square)
    h = spec.squares_y * px_per_square + 2 * m
    w = spec.squares_x * px_per_square + 2 * m
    img = np.ones((h, w), np.float32)
    for j in range(spec.squares_y):
        for i in range(spec.squares_x):
            if (i + j) % 2 == 0:
                y, x = m + j * px_per_square, m + i * px_per_square
                img[y:y + px_per_square, x:x + px_per_square] = 0.0
    return img


_TEXTURES: dict[str, object] = {}


def _textures(target: str) -> dict[str, object]:
    """Per renderer: the board texture and the board origin's offset inside it (metres)."""
    if target in _TEXTURES:
        return _TEXTURES[target]  # type: ignore[return-value]
    if target == "charuco":
        ours = board_texture(CHARUCO, 160)
        img, size = rigsim.board_texture(CHARUCO.board(), 3000)
        out = {"ours": ours, "rigsim": (img, size, 0.0), "size_m": CHARUCO.size_m}
    else:
        sq = CHESS.square_size_m
        margin = 0.5
        ours_img = 0.06 + 0.86 * _chess_image(CHESS, 160, margin)
        ours = MipTexture.from_image(ours_img, sq / 160, (-margin * sq, -margin * sq))
        rs = (_chess_image(CHESS, 150, margin) * 255).astype(np.uint8)
        size = (rs.shape[1] * sq / 150, rs.shape[0] * sq / 150)
        out = {"ours": ours, "rigsim": (rs, size, margin * sq), "size_m": CHESS.size_m}
    _TEXTURES[target] = out
    return out


class _SubGrid:
    """The rays of a crop of a full-frame RayGrid (the crop camera's own, computed once)."""

    def __init__(self, full: RayGrid, crop: CameraModel, x0: int, y0: int) -> None:
        s = full.s
        self.camera, self.s = crop, s
        self.rays = full.rays[y0 * s:(y0 + crop.height) * s, x0 * s:(x0 + crop.width) * s]


_GRIDS: dict[str, RayGrid] = {}
SUPERSAMPLE = 3


def _our_grid(cam: CameraModel, crop: CameraModel, x0: int, y0: int) -> _SubGrid:
    if cam.model not in _GRIDS:
        _GRIDS[cam.model] = RayGrid(cam, SUPERSAMPLE)
    return _SubGrid(_GRIDS[cam.model], crop, x0, y0)


def _rigsim_cam(cam: CameraModel) -> rigsim.Cam:
    return rigsim.Cam("fisheye" if cam.model == "opencv-fisheye" else "radtan", cam.camera_matrix.copy(),
                      cam.distortion.copy(), (cam.width, cam.height))


_RIGSIM_FULL: dict[str, np.ndarray] = {}


def _rigsim_rays(cam: CameraModel, crop: CameraModel, x0: int, y0: int) -> rigsim.Cam:
    """rigsim's camera for the crop, its ray cache filled from rigsim's own full-frame rays
    (a crop's rays are the full frame's: the same lens with the principal point moved)."""
    s = SUPERSAMPLE
    if cam.model not in _RIGSIM_FULL:
        _RIGSIM_FULL[cam.model] = rigsim.pixel_rays(_rigsim_cam(cam), s).reshape(
            cam.height * s, cam.width * s, 3)
    sub = _RIGSIM_FULL[cam.model][y0 * s:(y0 + crop.height) * s, x0 * s:(x0 + crop.width) * s]
    rcam = _rigsim_cam(crop)
    rigsim._RAYS.clear()  # one crop at a time
    rigsim._RAYS[(rcam.model, rcam.K.tobytes(), rcam.D.tobytes(), s)] = np.ascontiguousarray(
        sub.reshape(-1, 3))
    return rcam


@dataclass(frozen=True, eq=False)
class View:
    image: np.ndarray  # uint8 grey crop
    truth: np.ndarray  # (n_corners, 2) true corners of every id, crop pixels
    spacing: float  # median true nearest-neighbour distance, px


def render_view(cell: Cell, renderer: str, seed: int) -> View | None:
    """One rendered board view of ``cell`` (None when no pose kept the board in the image)."""
    rng = np.random.default_rng([seed, 0xC0, int(renderer == "rigsim")])
    tex = _textures(cell.target)
    spec = CHARUCO if cell.target == "charuco" else CHESS
    size_m = tex["size_m"]
    for _ in range(40):
        cam, R, t = _pose(cell, rng, size_m)
        outline = _outline(size_m, 0.6 * spec.square_size_m) @ R.T + t
        if outline[:, 2].min() < 0.05:
            continue
        px = cam.project(outline)
        x0, y0 = np.floor(px.min(axis=0)).astype(int)
        x1, y1 = np.ceil(px.max(axis=0)).astype(int)
        inside = x0 >= 2 and y0 >= 2 and x1 <= WIDTH - 3 and y1 <= HEIGHT - 3
        if cell.target == "chessboard" and not inside:
            continue
        x0, y0 = max(x0 - 24, 0), max(y0 - 24, 0)
        x1, y1 = min(x1 + 24, WIDTH), min(y1 + 24, HEIGHT)
        if (x1 - x0) * (y1 - y0) < 400:
            continue
        break
    else:
        return None
    crop = _crop_camera(cam, int(x0), int(y0), int(x1 - x0), int(y1 - y0))
    obj = spec.corner_points_m()
    noise_rng = np.random.default_rng([seed, 0xD1, int(renderer == "rigsim")])
    # vignetting of the full frame (a shading ramp across every window), 0.25 at the corners
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    rho2 = ((xx - cam.cx) ** 2 + (yy - cam.cy) ** 2) / ((WIDTH / 2) ** 2 + (HEIGHT / 2) ** 2)
    vig = 1.0 - 0.25 * rho2
    if renderer == "ours":
        grid = _our_grid(cam, crop, int(x0), int(y0))
        bg = np.full((2, 2), 0.45, np.float32)
        irr = _render_plane(grid, (R.T, -R.T @ t), tex["ours"].sample, bg, tex["ours"].extent_m)
        sensor = SensorOptions(noise_dn=cell.noise_dn, blur_px=cell.blur_px, gain=1.0, vignetting=0.0,
                               jpeg_quality=0)
        img = _sensor(irr * vig, crop, sensor, noise_rng)
        truth = crop.project(obj @ R.T + t)
    else:
        rcam = _rigsim_rays(cam, crop, int(x0), int(y0))
        rimg, rsize, off = tex["rigsim"]
        t_tex = t - R @ np.array([off, off, 0.0])
        raw = rigsim.render_plane(rcam, R, t_tex, rimg, rsize, ss=SUPERSAMPLE, seed=seed, noise=0.0, bg=128,
                                  mip=False)
        raw = np.clip(raw.astype(np.float32) * vig, 0, 255).astype(np.uint8)
        img = rigsim.degrade(raw, noise_rng, blur=(cell.blur_px, cell.blur_px), noise=cell.noise_dn)
        truth = rcam.project(obj @ R.T + t)
    if cell.jpeg:
        _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cell.jpeg])
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    nn = _nearest_spacing(truth)
    return View(img, truth, float(np.median(nn)))


# ---------------------------------------------------------------------------------- methods
def _classic(image: np.ndarray, spec: ChessboardSpec) -> np.ndarray | None:
    ok, corners = cv2.findChessboardCorners(image, spec.inner_corners,
                                            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
    corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(np.float64)


def _order(pts: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Chessboard corners in the truth's order (the detector may return them reversed)."""
    if np.linalg.norm(pts[0] - truth[0]) > np.linalg.norm(pts[-1] - truth[0]):
        pts = pts[::-1]
    return pts


@dataclass(frozen=True, eq=False)
class Detected:
    """A view's detection: the image, ids (n,), the detector's corners (n, 2) and their truth."""

    image: np.ndarray
    ids: np.ndarray
    points: np.ndarray
    truth: np.ndarray
    classic: np.ndarray | None


def detected(cell: Cell, renderer: str, n_images: int, seed0: int) -> tuple[list[Detected], list[float], int]:
    """The cell's rendered views with a detection (mismatches beyond 2 px dropped), their median
    true square sizes (px) and the number of dropped mismatches."""
    spec = CHARUCO if cell.target == "charuco" else CHESS
    out, spacings, gross = [], [], 0
    for k in range(n_images):
        view = render_view(cell, renderer, seed0 + 1000 * k)
        if view is None:
            continue
        ids, pts = detect._detect_raw(view.image, spec)
        if ids.size < detect.MIN_CORNERS:
            continue
        if cell.target == "chessboard":
            pts = _order(pts, view.truth)
        truth = view.truth[ids]
        keep = np.linalg.norm(pts - truth, axis=1) < 2.0  # a corner 2 px off is a mismatch
        gross += int((~keep).sum())
        classic = None
        if cell.target == "chessboard":
            cl = _classic(view.image, spec)
            classic = None if cl is None else _order(cl, view.truth)
        out.append(Detected(view.image, ids, pts, truth, classic))
        spacings.append(view.spacing)
    return out, spacings, gross


METHODS = ["opencv", "csp.08", "csp.12", "csp.16", "csp.20", "classic", "model"]


def _stats(errors: list[np.ndarray]) -> tuple[float, float]:
    e = np.concatenate(errors)
    return bl.rms(e), float(np.linalg.norm(e.mean(axis=0)))


def evaluate(cell: Cell, views: list[Detected], options: ModelRefineOptions = DEFAULT_OPTIONS,
             baselines: bool = True) -> dict[str, object]:
    """Per method RMS and bias over the cell's corners; for the refiner also the sigma ratio."""
    spec = CHARUCO if cell.target == "charuco" else CHESS
    errs: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    z, oks = [], []
    for v in views:
        keep = np.linalg.norm(v.points - v.truth, axis=1) < 2.0
        if baselines:
            errs["opencv"].append((v.points - v.truth)[keep])
            for f in SUBPIX_FACTORS[1:]:
                name = f"csp{f:.2f}".replace("0.", ".")
                errs[name].append((subpix_baseline(v.image, v.points, f) - v.truth)[keep])
            if v.classic is not None and v.classic.shape[0] == spec.corner_points_m().shape[0]:
                errs["classic"].append((v.classic[v.ids] - v.truth)[keep])
        res = refine_corners_model(v.image, v.points, ids=v.ids, target=spec, options=options)
        e = (res.points_px - v.truth)[keep]
        errs["model"].append(e)
        ok = res.ok[keep]
        oks.append(ok)
        z.append(np.linalg.norm(e[ok], axis=1) / res.sigma_px[keep][ok])
    row: dict[str, object] = {"n": int(sum(len(e) for e in errs["model"]))}
    for m in METHODS:
        if errs[m]:
            row[f"{m}_rms"], row[f"{m}_bias"] = _stats(errs[m])
    if oks:
        zz = np.concatenate(z)
        row["model_sigma_ratio"] = float(np.sqrt(np.mean(zz**2) / 2)) if zz.size else float("nan")
        row["model_ok"] = float(np.concatenate(oks).mean())
    return row


def run_cell(cell: Cell, renderer: str, n_images: int, seed0: int,
             ablations: dict[str, ModelRefineOptions] | None = None) -> dict[str, object]:
    views, spacings, gross = detected(cell, renderer, n_images, seed0)
    row: dict[str, object] = {"cell": cell.name, "renderer": renderer, "images": len(views),
                              "spacing_px": float(np.median(spacings)) if spacings else float("nan"),
                              "mismatched": gross, "n": 0}
    if views:
        row.update(evaluate(cell, views))
        if ablations:
            row["ablations"] = {name: evaluate(cell, views, opt, baselines=False)
                                for name, opt in ablations.items()}
    return row


ABLATIONS = {
    "shading on": replace(DEFAULT_OPTIONS, shading=True),
    "no bending pass": replace(DEFAULT_OPTIONS, bending=False),
    "smoothing 0.5": replace(DEFAULT_OPTIONS, smooth_px=0.5),
    "smoothing 0.8": replace(DEFAULT_OPTIONS, smooth_px=0.8),
    "window 6 px": replace(DEFAULT_OPTIONS, window_max_px=6.0),
    "window 14 px": replace(DEFAULT_OPTIONS, window_max_px=14.0, grid_max=28),
    "guard 1 px": replace(DEFAULT_OPTIONS, guard_px=1.0),
    "no residual correlation": replace(DEFAULT_OPTIONS, hac_lag_px=0.0),
}
ABLATION_CELLS = ["base", "blur 1.5", "tilt 70", "square 20", "edge", "chess square 8", "chess edge"]


def timing(repeats: int = 15) -> dict[str, float]:
    """refine_corners_model on one full 1920 x 1080 frame of a ChArUco board, one thread: median
    wall time and process CPU time (the CPU time is less disturbed by other work on the machine)."""
    cell = replace(BASE, tilt_deg=20.0)
    view = render_view(cell, "ours", 77)
    canvas = np.full((HEIGHT, WIDTH), 115, np.uint8)
    h, w = view.image.shape
    canvas[:h, :w] = view.image[:HEIGHT, :WIDTH]
    ids, pts = detect._detect_raw(canvas, CHARUCO)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        wall, cpu = [], []
        for _ in range(repeats + 1):
            t0, c0 = time.perf_counter(), time.process_time()
            refine_corners_model(canvas, pts, ids=ids, target=CHARUCO)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        t_csp = []
        for _ in range(3):
            t0 = time.perf_counter()
            subpix_baseline(canvas, pts, 0.12)
            t_csp.append(time.perf_counter() - t0)
    finally:
        cv2.setNumThreads(threads)
    return {"corners": int(ids.size), "model_ms": 1e3 * statistics.median(wall[1:]),
            "model_cpu_ms": 1e3 * statistics.median(cpu[1:]), "model_cpu_min_ms": 1e3 * min(cpu[1:]),
            "cornersubpix_ms": 1e3 * statistics.median(t_csp), "load_average": os.getloadavg()[0]}


def _fmt(v: object) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.4f}"


def table(rows: list[dict[str, object]]) -> tuple[dict[str, object], dict[str, tuple[int, int, int]]]:
    """The results table (``results.table``; cells "rms / bias", bold: the best in the row) and
    per method (cells best, cells within 5% / 0.002 px of the best, cells)."""
    head = ["cell", "renderer", "n", "sq px", *(f"{m} rms / bias" for m in METHODS), "model sigma ratio"]
    lines = []
    score = {m: [0, 0, 0] for m in METHODS}
    for r in rows:
        rms = {m: float(r[f"{m}_rms"]) for m in METHODS if r.get(f"{m}_rms") is not None}
        cells = [str(r["cell"]), str(r["renderer"]), str(r["n"]), f"{r['spacing_px']:.1f}"]
        best = min(rms.values()) if rms else None
        for m, v in rms.items():
            score[m][2] += 1
            score[m][0] += v <= best + 1e-12
            score[m][1] += v <= max(best * 1.05, best + 0.002)
        for m in METHODS:
            v = rms.get(m)
            if v is None:
                cells.append("n/a" if r["n"] else "not detected")
                continue
            text = f"{_fmt(v)} / {_fmt(r.get(f'{m}_bias'))}"
            cells.append(f"**{text}**" if v <= best + 1e-12 else text)
        cells.append(_fmt(r.get("model_sigma_ratio")))
        lines.append(cells)
    counts = {m: (v[0], v[1], v[2]) for m, v in score.items()}
    return results.table("", [(h, "") for h in head], lines), counts


def ablation_table(rows: list[dict[str, object]]) -> dict[str, object]:
    names = list(ABLATIONS)
    head = ["cell", "renderer", "default", *names]
    lines = []
    for r in rows:
        if "ablations" not in r:
            continue
        ab = r["ablations"]
        cells = [str(r["cell"]), str(r["renderer"]),
                 f"{_fmt(r.get('model_rms'))} ({_fmt(r.get('model_sigma_ratio'))})"]
        cells += [f"{_fmt(ab[k].get('model_rms'))} ({_fmt(ab[k].get('model_sigma_ratio'))})" for k in names]
        lines.append(cells)
    return results.table("Refiner variants, RMS px (sigma ratio), same views", [(h, "") for h in head], lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cells and images (< 2 min)")
    ap.add_argument("--images", type=int, default=None, help="images per cell and renderer")
    ap.add_argument("--cells", nargs="*", default=None, help="only these cells (by name)")
    ap.add_argument("--renderers", nargs="*", default=["ours", "rigsim"])
    ap.add_argument("--ablation", action="store_true",
                    help="also the refiner's design variants on a few cells (same views)")
    ap.add_argument("--seed", type=int, default=5100)
    ap.add_argument("--no-timing", action="store_true")
    a = ap.parse_args()
    load = os.getloadavg()[0]
    names = a.cells if a.cells else (QUICK if a.quick else [c.name for c in CELLS])
    cells = [c for c in CELLS if c.name in names]
    n_images = a.images or (2 if a.quick else 5)
    t0 = time.perf_counter()
    rows = []
    for cell in cells:
        for renderer in a.renderers:
            ab = ABLATIONS if a.ablation and cell.name in ABLATION_CELLS else None
            rows.append(run_cell(cell, renderer, n_images, a.seed + 17 * CELLS.index(cell), ab))
            print(f"[{time.perf_counter() - t0:6.0f} s] {cell.name} / {renderer}", file=sys.stderr)
    main_table, score = table(rows)
    tables = [main_table] + ([ablation_table(rows)] if a.ablation else [])
    notes = [f"{n_images} images per cell and renderer; RMS / bias in px; bold: the best in the row"]
    for m in METHODS:
        best, near, total = score[m]
        notes.append(f"- {m}: best in {best} of {total} cells, within 5% (or 0.002 px) of the best in {near}")
    data: dict[str, object] = {"rows": rows, "cells": [asdict(c) for c in cells], "images_per_cell": n_images,
                               "score": {m: list(v) for m, v in score.items()}}
    if not a.no_timing:
        tm = timing()
        data["timing"] = tm
        notes.append(f"timing (1920 x 1080, {tm['corners']} corners, one thread, load average "
                     f"{tm['load_average']:.1f} on 2 cores): refine_corners_model {tm['model_ms']:.1f} ms "
                     f"wall, {tm['model_cpu_ms']:.1f} ms CPU (fastest {tm['model_cpu_min_ms']:.1f}); "
                     f"subpix_baseline (one cornerSubPix factor) {tm['cornersubpix_ms']:.1f} ms")
    notes.append(f"{time.perf_counter() - t0:.0f} s")
    results.show(tables, notes)
    results.write("corners", "Corner localisation against the truth", results.about(__doc__), tables, notes,
                  data=data, load_before=load)


if __name__ == "__main__":
    main()
