"""Pieces of the robustness sweep (``robustness.py``) that do not touch the package.

- :class:`Lens`: a lens model through OpenCV's own projection functions (``cv2.projectPoints``,
  ``cv2.fisheye.projectPoints``); undistortion by OpenCV, polished by Newton steps on the
  projection so that it is exact to ~1e-9 px also in the corners of a 130 deg fisheye.
- :class:`Truth`: the ground truth of a capture from either renderer (the project's
  ``simulate``: ``ground_truth.yaml`` with board poses; rigsim and the chessboard renderer
  below: ``ground_truth.json`` + ``corners_gt.json``), in one form.
- An independent scorer that mirrors rigsim's ``score_lib.py``: projection error after the
  best-fit rotation (mrcal's projection diff) over the hull of the true corners or the whole
  frame, the narrow->wide mapping error on the scene plane, R0's IoU.
- Plain OpenCV (``baselines.py``, shared with every bench), as :class:`Lens`.
- A plain-chessboard renderer built from rigsim's functions (``rigsim.render_plane``,
  ``rigsim.degrade``, its ``Cam``), writing rigsim's layout so that rigsim's ``score.py`` scores
  it: ``python bench/sweep_lib.py chessboard OUT --seed N [options]``.

Units: pixels in OpenCV's convention (centre of the top-left pixel at (0, 0)), metres, degrees
where a name says ``_deg``. Seeds are explicit arguments.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import baselines as bl
import cv2
import numpy as np
import yaml

#: rigsim, the independent renderer (read-only; called, never copied): ``$RIGSIM_DIR`` or
#: ``../shared/tools/rigsim`` beside the repository.
RIGSIM_DIR = Path(os.environ.get("RIGSIM_DIR", Path(__file__).resolve().parents[2] / "shared/tools/rigsim"))
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


# ----------------------------------------------------------------------------- lens models
#: the models OpenCV projects itself (``cv2.projectPoints`` takes 5, 8, 12 and 14 coefficients)
OPENCV_MODELS = ("opencv-radtan", "opencv-rational", "opencv-thinprism", "opencv-tilted", "opencv-fisheye")


class Lens:
    """A camera in OpenCV terms: ``opencv-radtan`` / ``-rational`` / ``-thinprism`` /
    ``-tilted`` (``cv2.projectPoints``, 5, 8, 12 or 14 coefficients) or ``opencv-fisheye``
    (``cv2.fisheye``, Kannala-Brandt k1..k4); ``fisheye-radtan-thinprism``, which OpenCV has
    not, through the package's model (checked against pycolmap in tests/test_lens_models.py)."""

    def __init__(self, model: str, K: Any, D: Any) -> None:
        if model not in (*OPENCV_MODELS, "fisheye-radtan-thinprism"):
            raise ValueError(f"unknown lens model {model!r}")
        self.model = model
        self.K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.D = np.asarray(D, dtype=np.float64).ravel()
        self.fisheye = model in ("opencv-fisheye", "fisheye-radtan-thinprism")
        self._ours = None
        if model not in OPENCV_MODELS:
            from dualcam_calib.geometry.camera import CameraModel  # only for the model OpenCV lacks
            self._ours = CameraModel(model, 1920, 1080, self.K, self.D)

    @classmethod
    def from_block(cls, block: dict[str, Any]) -> Lens:
        """From a calib.yaml camera block (``model``, ``camera_matrix``, ``distortion``)."""
        return cls(block["model"], block["camera_matrix"], block["distortion"])

    def to_block(self) -> dict[str, Any]:
        """A camera block that calib.yaml readers (and rigsim's ``score.py --camera``) take."""
        return {"model": self.model, "camera_matrix": self.K.tolist(), "distortion": self.D.tolist()}

    def project(self, X: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> distorted pixels (N, 2)."""
        if self._ours is not None:
            return self._ours.project(np.asarray(X, dtype=np.float64).reshape(-1, 3))
        X = np.asarray(X, dtype=np.float64).reshape(-1, 1, 3)
        z = np.zeros((3, 1))
        if self.fisheye:
            p, _ = cv2.fisheye.projectPoints(X, z, z, self.K, self.D)
        else:
            p, _ = cv2.projectPoints(X, z, z, self.K, self.D)
        return p.reshape(-1, 2)

    def _project_xy(self, xy: np.ndarray) -> np.ndarray:
        return self.project(np.concatenate([xy, np.ones((len(xy), 1))], axis=1))

    def undistort(self, px: np.ndarray, polish_steps: int = 6) -> np.ndarray:
        """Distorted pixels (N, 2) -> normalized image coordinates (N, 2), z = 1.

        OpenCV's iterative undistortion (30 iterations, eps 1e-10) drifts by up to ~1e-3 px in
        the corners of a wide fisheye image; Newton steps on the projection (2x2 Jacobian by
        central differences) take the round trip to ~1e-9 px.
        """
        p = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        if self.fisheye:
            # the Kannala-Brandt part (a start for the decentred fisheye; the polish below ends it)
            xy = cv2.fisheye.undistortPoints(p, self.K, self.D[:4], criteria=crit).reshape(-1, 2)
        else:
            xy = cv2.undistortPoints(p, self.K, self.D, None, None, None, crit).reshape(-1, 2)
        target = p.reshape(-1, 2)
        f = self._project_xy(xy) - target
        h = 1e-7
        for _ in range(polish_steps):
            err = np.linalg.norm(f, axis=1)
            if not np.any(err > 1e-9):
                break
            J = np.empty((len(xy), 2, 2))
            for k in range(2):
                e = np.zeros(2)
                e[k] = h
                J[:, :, k] = (self._project_xy(xy + e) - self._project_xy(xy - e)) / (2 * h)
            ok = np.abs(np.linalg.det(J)) > 1e-12
            step = np.zeros_like(xy)
            step[ok] = np.linalg.solve(J[ok], -f[ok][:, :, None])[:, :, 0]
            trial = xy + step
            f_trial = self._project_xy(trial) - target
            better = np.linalg.norm(f_trial, axis=1) < err
            xy = np.where(better[:, None], trial, xy)
            f = np.where(better[:, None], f_trial, f)
        return xy

    def ideal_px(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixels -> ideal pixels ``K @ (x, y, 1)`` (the tool's convention)."""
        return self.undistort(px) @ self.K[:2, :2].T + self.K[:2, 2]

    def from_ideal_px(self, ip: np.ndarray) -> np.ndarray:
        n = (np.asarray(ip) - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
        return self._project_xy(n)


# ----------------------------------------------------------------------------- ground truth
@dataclass(frozen=True, eq=False)
class Truth:
    """A capture's ground truth in one form, whichever renderer made it.

    ``corners[camera][stem]``: (N, 2) true pixels of every target corner (index = corner id in
    the tool's numbering: ChArUco id, or chessboard row-major), NaN where the corner is behind
    the camera. ``X_wide = R_wide_from_narrow @ X_narrow + t_wide_from_narrow_m``; the scene
    plane is ``normal . X_narrow = distance_m``.
    """

    kind: str  # "rigsim" (rigsim and the bench's chessboard renderer) or "simulate"
    narrow: Lens
    wide: Lens
    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray
    plane_normal_narrow: np.ndarray
    plane_distance_m: float
    image_size: tuple[int, int]
    corners: dict[str, dict[str, np.ndarray]]
    object_points_m: np.ndarray  # (N, 3) board coordinates of the corners, index = corner id
    target: dict[str, Any]

    def lens(self, camera: str) -> Lens:
        return {"narrow": self.narrow, "wide": self.wide}[camera]

    def inside(self, camera: str, stem: str) -> np.ndarray:
        """(N,) mask: the true corner is in front of the camera and inside the image."""
        p = self.corners[camera][stem]
        W, H = self.image_size
        with np.errstate(invalid="ignore"):
            return np.isfinite(p[:, 0]) & (p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)

    def empty_frames(self, camera: str) -> int:
        """Board images of ``camera`` with no true corner inside the image (no target)."""
        return sum(not self.inside(camera, s).any() for s in self.corners[camera])

    def shared_instants(self, min_corners: int = 8) -> int:
        """Instants whose board shows at least ``min_corners`` corners in both images."""
        stems = set(self.corners["narrow"]) & set(self.corners["wide"])
        return sum(all(self.inside(c, s).sum() >= min_corners for c in ("narrow", "wide")) for s in stems)


def read_target(capture: Path) -> dict[str, Any]:
    """The inline ``target`` of the capture's rig.yaml (both renderers write it inline)."""
    rig = yaml.safe_load((capture / "rig.yaml").read_text())
    target = rig["target"]
    if not isinstance(target, dict):
        target = yaml.safe_load((capture / target).read_text())
    return target


def _lens_from_gt(block: dict[str, Any]) -> Lens:
    if "K" in block:  # rigsim's ground_truth.json
        return Lens(block["model"], block["K"], block["D"])
    return Lens.from_block(block)


def _project_board(lens: Lens, R: np.ndarray, t: np.ndarray, obj: np.ndarray) -> np.ndarray:
    X = obj @ np.asarray(R, float).T + np.asarray(t, float).reshape(3)
    px = np.full((len(obj), 2), np.nan)
    front = X[:, 2] > 1e-6
    if front.any():
        px[front] = lens.project(X[front])
    return px


def _sagging(obj: np.ndarray, target: dict[str, Any], sag_mm: list[float]) -> np.ndarray:
    """The board points ``obj`` (N, 3) on a ``simulate`` board that sags by ``sag_mm`` (x, y):
    rigsim's ``board_sag`` surface (the same two parabolas; called, not copied)."""
    if not any(sag_mm):
        return obj
    rigsim, _ = load_rigsim()
    s = float(target["square_size_m"])
    warp = rigsim.board_sag((target["squares_x"] * s, target["squares_y"] * s),
                            sag_mm[0] * 1e-3, sag_mm[1] * 1e-3)
    out = obj.copy()
    out[:, 2] = warp(obj[:, 0], obj[:, 1])
    return out


def load_truth(capture: Path) -> Truth:
    """Ground truth of a capture rendered by rigsim, the chessboard renderer or ``simulate``."""
    target = read_target(capture)
    obj = bl.object_points(target)
    if (capture / "ground_truth.json").exists():
        gt = json.loads((capture / "ground_truth.json").read_text())
        raw = json.loads((capture / "corners_gt.json").read_text())
        corners: dict[str, dict[str, np.ndarray]] = {"narrow": {}, "wide": {}}
        for key, pts in raw.items():
            cam, stem = key.split("/", 1)
            corners[cam][stem] = np.asarray(pts, np.float64).reshape(-1, 2)
        plane = gt["scene_plane"]
        return Truth("rigsim", _lens_from_gt(gt["narrow"]), _lens_from_gt(gt["wide"]),
                     np.asarray(gt["wide_R_narrow"], float), np.asarray(gt["wide_t_narrow_m"], float),
                     np.asarray(plane["normal_in_narrow"], float), float(plane["distance_m"]),
                     tuple(gt["image_size"]), corners, obj, target)
    gt = yaml.safe_load((capture / "ground_truth.yaml").read_text())
    narrow, wide = _lens_from_gt(gt["cameras"]["narrow"]), _lens_from_gt(gt["cameras"]["wide"])
    size = gt["cameras"]["narrow"]["image_size"]
    corners = {"narrow": {}, "wide": {}}
    on_board = _sagging(obj, target, gt.get("board_sag_mm", [0.0, 0.0]))
    for stem, entry in gt["boards"].items():
        for cam, lens in (("narrow", narrow), ("wide", wide)):
            pose = entry[f"{cam}_from_board"]
            corners[cam][stem] = _project_board(lens, pose["R"], pose["t_m"], on_board)
    plane = gt["scene_plane"]
    ext = gt["wide_from_narrow"]
    return Truth("simulate", narrow, wide, np.asarray(ext["R"], float), np.asarray(ext["t_m"], float),
                 np.asarray(plane["normal_narrow"], float), float(plane["distance_m"]),
                 (int(size["width"]), int(size["height"])), corners, obj, target)


# ----------------------------------------------------------------------------- scoring
def observed_hull(truth: Truth, camera: str) -> np.ndarray:
    """Convex hull (M, 2) of every true corner of every board image inside ``camera``'s image."""
    pts = [truth.corners[camera][s][truth.inside(camera, s)] for s in truth.corners[camera]]
    P = np.concatenate([p for p in pts if len(p)] or [np.zeros((0, 2))])
    if len(P) < 3:
        return np.zeros((0, 2))
    return cv2.convexHull(P.astype(np.float32)).reshape(-1, 2)


def projection_error(est: Lens, true: Lens, size: tuple[int, int], region: np.ndarray | None = None
                     ) -> tuple[float, float]:
    """(RMS, max) px: the estimate against the true lens after the best-fit rotation.

    The same rays (the true lens's, through a 49 x 28 grid of the image, kept inside ``region``
    when given) are projected by the estimate turned by the small rotation that best aligns the
    two (a rotation a calibration trades freely against its extrinsics; mrcal's projection diff,
    rigsim's ``score_lib.projection_error``).
    """
    from scipy.optimize import least_squares

    W, H = size
    g = np.stack(np.meshgrid(np.linspace(0, W - 1, 49), np.linspace(0, H - 1, 28)), -1).reshape(-1, 2)
    if region is not None:
        if len(region) < 3:
            return float("nan"), float("nan")
        poly = region.astype(np.float32)
        g = g[[cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in g]]
    rays = np.concatenate([true.undistort(g), np.ones((len(g), 1))], axis=1)

    def resid(r: np.ndarray) -> np.ndarray:
        R, _ = cv2.Rodrigues(r)
        return (est.project(rays @ R.T) - g).ravel()

    r = least_squares(resid, np.zeros(3)).x
    e = np.linalg.norm(resid(r).reshape(-1, 2), axis=1)
    return float(np.sqrt(np.mean(e**2))), float(e.max())


def narrow_grid(size: tuple[int, int], nx: int = 41, ny: int = 23) -> np.ndarray:
    W, H = size
    return np.stack(np.meshgrid(np.linspace(0, W - 1, nx), np.linspace(0, H - 1, ny)), -1).reshape(-1, 2)


def true_map(truth: Truth, px: np.ndarray) -> np.ndarray:
    """True wide pixels of narrow pixels ``px`` (N, 2) seeing the scene plane."""
    n = truth.narrow.undistort(px)
    rays = np.concatenate([n, np.ones((len(n), 1))], axis=1)
    X = rays * (truth.plane_distance_m / (rays @ truth.plane_normal_narrow))[:, None]
    return truth.wide.project(X @ truth.R_wide_from_narrow.T + truth.t_wide_from_narrow_m)


def calib_map(calib: dict[str, Any], px: np.ndarray) -> np.ndarray:
    """calib.yaml's chain: distorted narrow -> ideal narrow -> H_wide_from_narrow -> distorted wide."""
    n, w = Lens.from_block(calib["cameras"]["narrow"]), Lens.from_block(calib["cameras"]["wide"])
    H = np.asarray(calib["H_wide_from_narrow"], float)
    ip = n.ideal_px(px)
    q = np.concatenate([ip, np.ones((len(ip), 1))], axis=1) @ H.T
    return w.from_ideal_px(q[:, :2] / q[:, 2:])


def mapping_error(calib: dict[str, Any], truth: Truth) -> tuple[float, float]:
    """(RMS, max) px of the narrow->wide mapping on the scene plane over the whole narrow image."""
    g = narrow_grid(truth.image_size)
    e = np.linalg.norm(calib_map(calib, g) - true_map(truth, g), axis=1)
    return float(np.sqrt(np.mean(e**2))), float(e.max())


def r0_true_polygon(truth: Truth, n: int = 400) -> np.ndarray:
    """The narrow image's border (n samples per side) mapped into the wide image by the truth."""
    W, H = truth.image_size
    t = np.linspace(0, 1, n, endpoint=False)
    border = np.concatenate([
        np.stack([t * (W - 1), np.zeros(n)], 1), np.stack([np.full(n, W - 1.0), t * (H - 1)], 1),
        np.stack([(1 - t) * (W - 1), np.full(n, H - 1.0)], 1), np.stack([np.zeros(n), (1 - t) * (H - 1)], 1)])
    return true_map(truth, border)


def polygon_iou(a: Any, b: Any, size: tuple[int, int], scale: int = 2) -> float:
    """IoU of two pixel polygons, rasterised at ``scale`` samples per pixel."""
    W, H = size
    ma = np.zeros((H * scale, W * scale), np.uint8)
    mb = np.zeros_like(ma)
    cv2.fillPoly(ma, [np.round(np.asarray(a) * scale).astype(np.int32)], 1)
    cv2.fillPoly(mb, [np.round(np.asarray(b) * scale).astype(np.int32)], 1)
    return float(np.logical_and(ma, mb).sum() / max(1, np.logical_or(ma, mb).sum()))


# ----------------------------------------------------------------------------- plain OpenCV
def board_images(capture: Path, camera: str) -> list[Path]:
    folder = capture / "boards" / camera
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def calibrate_plain(views: list[tuple[np.ndarray, np.ndarray]], model: str, size: tuple[int, int],
                    hfov_deg: float) -> tuple[Lens | None, str]:
    """The plain-OpenCV baseline (``baselines.plain_calibration``) as a :class:`Lens`; (lens or
    None, what OpenCV refused)."""
    try:
        cam = bl.plain_calibration(views, model, size, hfov_deg)
    except bl.BaselineError as exc:
        return None, str(exc)
    return Lens(cam.model, cam.K, cam.D), cam.note


# ----------------------------------------------------------------------------- chessboard renderer
def load_rigsim() -> tuple[ModuleType, ModuleType]:
    """rigsim's ``rigsim`` and ``render`` modules, imported from RIGSIM_DIR (never copied)."""
    if str(RIGSIM_DIR) not in sys.path:
        sys.path.insert(0, str(RIGSIM_DIR))
    import rigsim

    spec = importlib.util.spec_from_file_location("rigsim_render", RIGSIM_DIR / "render.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {RIGSIM_DIR / 'render.py'}")
    render = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(render)
    return rigsim, render


def chessboard_texture(squares: tuple[int, int], px_per_square: int = 200) -> tuple[np.ndarray, float]:
    """A plain chessboard with a white quiet zone of one square; top-left square white, so that
    ``findChessboardCornersSB`` numbers the inner corners row by row from the board's top-left
    (with a black one it numbers them in reverse).

    Returns (uint8 image, margin in squares); board corner (0, 0) is at one square from the
    texture's top-left.
    """
    sx, sy = squares
    img = np.full(((sy + 2) * px_per_square, (sx + 2) * px_per_square), 255, np.uint8)
    for j in range(sy):
        for i in range(sx):
            if (i + j) % 2 == 1:
                y, x = (j + 1) * px_per_square, (i + 1) * px_per_square
                img[y:y + px_per_square, x:x + px_per_square] = 0
    return img, 1.0


def _board_inside(cam: Any, R: np.ndarray, t: np.ndarray, size_m: tuple[float, float], pad_m: float,
                  border_px: float = 12.0) -> bool:
    """The board (plus ``pad_m`` of its quiet zone) is in front of ``cam`` and wholly in its image."""
    w, h = size_m
    s = np.linspace(0, 1, 12)
    edge = np.concatenate([np.stack([s * (w + 2 * pad_m), np.zeros_like(s)], 1),
                           np.stack([s * (w + 2 * pad_m), np.full_like(s, h + 2 * pad_m)], 1),
                           np.stack([np.zeros_like(s), s * (h + 2 * pad_m)], 1),
                           np.stack([np.full_like(s, w + 2 * pad_m), s * (h + 2 * pad_m)], 1)]) - pad_m
    X = np.concatenate([edge, np.zeros((len(edge), 1))], 1) @ R.T + t
    if X[:, 2].min() < 0.1 or (R[:, 2] @ t) <= 0:
        return False
    p = cam.project(X)
    W, H = cam.size
    return bool(np.all((p[:, 0] > border_px) & (p[:, 0] < W - 1 - border_px)
                       & (p[:, 1] > border_px) & (p[:, 1] < H - 1 - border_px)))


def render_chessboard_capture(out: Path, a: argparse.Namespace) -> None:
    """rigsim's capture layout with a plain chessboard target (see ``chessboard_main``)."""
    rigsim, render = load_rigsim()
    rng = np.random.default_rng(a.seed)
    fn = bl.focal_from_hfov(1920, a.narrow_hfov, "pinhole")
    fw = bl.focal_from_hfov(1920, a.wide_hfov, "equidistant")
    c = rng.uniform(-15, 15, 4)
    narrow = rigsim.Cam("radtan", np.array([[fn * (1 + 1e-3 * c[0] / 15), 0, 960 + c[1]], [0, fn, 540 + c[2]],
                                            [0, 0, 1]]), np.asarray(a.narrow_dist, float))
    wide = rigsim.Cam("fisheye", np.array([[fw, 0, 960 - c[2]], [0, fw * (1 - 5e-4 * c[3] / 15), 540 + c[3]],
                                           [0, 0, 1]]), np.asarray(a.wide_dist, float))
    R, _ = cv2.Rodrigues(rng.uniform(-0.006, 0.006, 3))
    t = np.array([rng.uniform(-1e-3, 1e-3), -0.042, rng.uniform(-1e-3, 1e-3)])  # narrow 42 mm above wide
    cams = {"narrow": narrow, "wide": wide}
    sx, sy = a.squares
    sq = a.square_m
    tex, margin = chessboard_texture((sx, sy))
    tex_size = ((sx + 2 * margin) * sq, (sy + 2 * margin) * sq)
    board_size = (sx * sq, sy * sq)
    offset = np.array([margin * sq, margin * sq, 0.0])  # board origin in texture coordinates
    nx, ny = sx - 1, sy - 1
    jj, ii = np.mgrid[0:ny, 0:nx]
    obj = np.concatenate([np.stack([(ii + 1) * sq, (jj + 1) * sq], -1).reshape(-1, 2),
                          np.zeros((nx * ny, 1))], 1)
    kw = {"mip": not a.no_mip, "ss": a.supersample}
    room = render.texture(rng, 4000, 2400) if a.background == "textured" else None
    for sub in ["boards/narrow", "boards/wide", "scene/narrow", "scene/wide"]:
        (out / sub).mkdir(parents=True, exist_ok=True)

    def background() -> np.ndarray | None:
        if room is None:
            return None
        x, y = int(rng.integers(0, 4000 - 1920)), int(rng.integers(0, 2400 - 1080))
        return room[y:y + 1080, x:x + 1920]

    def save(path: Path, img: np.ndarray, cam: str) -> None:
        img = rigsim.degrade(img, rng, blur=tuple(a.blur), gain=a.wide_gain if cam == "wide" else 1.0,
                             offset=6 if cam == "wide" else 0,
                             vignette=a.vignette if cam == "wide" else 0.05, noise=a.noise)
        if a.jpeg:
            cv2.imwrite(str(path.with_suffix(".jpg")), img, [cv2.IMWRITE_JPEG_QUALITY, a.jpeg])
        else:
            cv2.imwrite(str(path.with_suffix(".png")), img)

    gt_corners: dict[str, list] = {}
    rejected = 0
    plan = ["far"] * a.far + ["near"] * a.near
    for k, kind in enumerate(plan):
        for _attempt in range(300):  # whole board (and half its quiet zone) in the camera that uses it
            if kind == "far":
                dist = rng.uniform(*a.far_m)
                centre = render.direction(rng.uniform(0, a.narrow_hfov * 0.3), rng) * dist
                Rb, tt = render.look_pose(centre, tex_size, rng, a.tilt)
                poses = {"narrow": (Rb, tt), "wide": (R @ Rb, R @ tt + t)}
            else:
                dist = rng.uniform(*a.near_m)
                centre = render.direction(rng.uniform(10, a.wide_hfov * 0.4), rng) * dist
                Rw, tw = render.look_pose(centre, tex_size, rng, a.tilt + 0.1)
                poses = {"narrow": (R.T @ Rw, R.T @ (tw - t)), "wide": (Rw, tw)}
            need = "narrow" if kind == "far" else "wide"
            Rn, tn = poses[need]
            if _board_inside(cams[need], Rn, tn + Rn @ offset, board_size, 0.5 * sq):
                break
            rejected += 1
        stem = f"{k:04d}"
        for name, cam in cams.items():
            Rc, tc = poses[name]
            img = rigsim.render_plane(cam, Rc, tc, tex, tex_size, seed=int(rng.integers(1 << 30)),
                                      background=background(), **kw)
            save(out / "boards" / name / stem, img, name)
            X = obj @ Rc.T + (tc + Rc @ offset)
            gt_corners[f"{name}/{stem}"] = cam.project(X).tolist()
    fsize = (36.0, 24.0)
    ftex = render.texture(rng, 6000, 4000)
    for j in range(a.scenes):
        shift = np.array([rng.uniform(-4, 4), rng.uniform(-2, 2), 0])
        tf = np.array([-fsize[0] / 2, -fsize[1] / 2, a.scene_m]) + shift
        poses = {"narrow": (np.eye(3), tf), "wide": (R, R @ tf + t)}
        for name, cam in cams.items():
            img = rigsim.render_plane(cam, *poses[name], ftex, fsize, seed=int(rng.integers(1 << 30)),
                                      noise=1.5, **kw)
            save(out / "scene" / name / f"{j:04d}", img, name)
    gt = {
        "narrow": {"model": "opencv-radtan", "K": narrow.K.tolist(), "D": narrow.D.tolist()},
        "wide": {"model": "opencv-fisheye", "K": wide.K.tolist(), "D": wide.D.tolist()},
        "wide_R_narrow": R.tolist(), "wide_t_narrow_m": t.tolist(),
        "scene_plane": {"normal_in_narrow": [0, 0, 1], "distance_m": a.scene_m},
        "image_size": [1920, 1080],
        "board": {"type": "chessboard", "squares": [sx, sy], "square_m": sq},
        "options": {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v)
                    for k, v in vars(a).items() if k != "func"},
        "poses_rejected": rejected,
    }
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=1))
    (out / "rig.yaml").write_text(
        f"name: chessboard-{a.seed}\n"
        f"target: {{type: chessboard, squares_x: {sx}, squares_y: {sy}, square_size_m: {sq}}}\n"
        "cameras: {narrow: {model: auto}, wide: {model: auto}}\n")
    (out / "corners_gt.json").write_text(json.dumps(gt_corners))


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def chessboard_main(argv: list[str] | None = None) -> None:
    """``python sweep_lib.py chessboard OUT --seed N [options]``: rigsim's options, plain chessboard.

    Far instants put the whole board in the narrow view (both cameras see it), near instants
    put it whole in the wide view, close to the camera (mostly outside the narrow view).
    """
    ap = argparse.ArgumentParser(prog="sweep_lib.py chessboard", description=chessboard_main.__doc__)
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--narrow-hfov", type=float, default=48.0, help="deg")
    ap.add_argument("--wide-hfov", type=float, default=125.0, help="deg")
    ap.add_argument("--narrow-dist", type=_floats, default=_floats("-0.12,0.09,0.0005,-0.0003,0"))
    ap.add_argument("--wide-dist", type=_floats, default=_floats("0.02,-0.013,0.004,-0.0011"))
    ap.add_argument("--squares", type=lambda s: tuple(int(v) for v in s.split("x")), default=(10, 7),
                    help="squares along x and y, e.g. 10x7")
    ap.add_argument("--square-m", type=float, default=0.08)
    ap.add_argument("--far", type=int, default=16)
    ap.add_argument("--far-m", type=_floats, default=_floats("2.0,4.5"))
    ap.add_argument("--near", type=int, default=12)
    ap.add_argument("--near-m", type=_floats, default=_floats("0.8,1.5"))
    ap.add_argument("--tilt", type=float, default=0.5, help="max board tilt per axis, rad")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--scene-m", type=float, default=25.0)
    ap.add_argument("--blur", type=_floats, default=_floats("0.3,0.8"), help="Gaussian sigma range, px")
    ap.add_argument("--noise", type=float, default=2.0, help="DN")
    ap.add_argument("--jpeg", type=int, default=0, help="JPEG quality (0: PNG)")
    ap.add_argument("--wide-gain", type=float, default=0.9)
    ap.add_argument("--vignette", type=float, default=0.25)
    ap.add_argument("--background", choices=["textured", "flat"], default="textured")
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--no-mip", action="store_true")
    a = ap.parse_args(argv)
    render_chessboard_capture(a.out, a)


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] != "chessboard":
        sys.exit("usage: python sweep_lib.py chessboard OUT --seed N [options]")
    chessboard_main(sys.argv[2:])
