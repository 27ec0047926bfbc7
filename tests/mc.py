"""Monte Carlo of the calibrator's own estimator: a known rig, exact corners plus noise.

No image is rendered: the board's corners are projected through true lenses at known poses
and given Gaussian noise whose per-corner sigma is known (and is, or is not, what the
"detector" reports), then solved by the functions ``calibrate`` runs. Over many draws the RMS
of measured / reported error must be near 1 for the reported uncertainty to be a 1-sigma.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.detect import Detection
from dualcam_calib.geometry.board import sagged_points
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.poses import rotation_from_rotvec
from dualcam_calib.io.targets import ChessboardSpec, TargetSpec, target_from_dict
from dualcam_calib.sim.render import DEFAULT_TARGET, RigTruth, board_poses

Pose = tuple[np.ndarray, np.ndarray]
#: noise models: (true sigma, reported sigma) from the base sigma s and a per-corner factor p
#: (log-normal, a factor ~1.6 either way): "homo" s, s; "hetero" s p, s p (the detector
#: right); "hetero-2x" s p, 2 s p (every sigma 2x too large); "flat-2x" s, s p (the true
#: scatter flat, the detector's sigmas off by up to 2x either way: the weights are wrong)
NOISE = ("homo", "hetero", "hetero-2x", "flat-2x")
CHESSBOARD = ChessboardSpec(squares_x=10, squares_y=7, square_size_m=0.06)
SAMPLE = Path(__file__).resolve().parents[1] / "sample_captures" / "dualcam-sim"
#: the sample capture's target
SAMPLE_SPEC = target_from_dict({"type": "charuco", "squares_x": 14, "squares_y": 10,
                                "square_size_m": 0.05, "marker_size_m": 0.037})


def sample_truth() -> tuple[dict[str, CameraModel], dict]:
    """The sample capture's true cameras and its ground_truth.yaml."""
    gt = yaml.safe_load((SAMPLE / "ground_truth.yaml").read_text())
    cams = {c: CameraModel(gt["cameras"][c]["model"], 1920, 1080, np.array(gt["cameras"][c]["camera_matrix"]),
                           np.array(gt["cameras"][c]["distortion"])) for c in ("narrow", "wide")}
    return cams, gt


def sample_detections(camera: str, sag_mm: tuple[float, float], sigma_px: float, seed: int,
                      lens: CameraModel | None = None) -> tuple[CameraModel, list[Detection]]:
    """The sample capture's board poses for ``camera``: the board bent by ``sag_mm``, seen
    through the true camera (or ``lens``), corners + N(0, sigma_px^2) per axis reported with
    that sigma, cut to the image; the camera returned is the sample's (its model the fit's)."""
    cams, gt = sample_truth()
    truth = lens or cams[camera]
    flat = SAMPLE_SPEC.corner_points_m()
    bent = sagged_points(flat, SAMPLE_SPEC.size_m, np.array(sag_mm) * 1e-3)
    rng = np.random.default_rng(seed)
    dets = []
    for stem, b in gt["boards"].items():
        R, t = np.array(b[f"{camera}_from_board"]["R"]), np.array(b[f"{camera}_from_board"]["t_m"])
        X = bent @ R.T + t
        px = truth.project(X)
        with np.errstate(invalid="ignore"):
            keep = (X[:, 2] > 0) & np.all(np.isfinite(px), 1) & np.all((px >= 0) & (px <= [1919, 1079]), 1)
        if keep.sum() >= 8:
            ids = np.nonzero(keep)[0]
            dets.append(Detection(Path(f"{stem}.png"), (1920, 1080), ids,
                                  px[keep] + rng.normal(0, sigma_px, (ids.size, 2)), flat[ids],
                                  np.full(ids.size, sigma_px)))
    return cams[camera], dets


def _look(forward: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A rotation whose z axis is ``forward``, rolled at random by up to 25 deg."""
    z = forward / np.linalg.norm(forward)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return R @ rotation_from_rotvec(np.array([0.0, 0.0, np.radians(rng.uniform(-25, 25))]))[0]


def far_near_poses(rig: RigTruth, spec: TargetSpec, n_far: int, n_near: int, rng: np.random.Generator
                   ) -> list[Pose]:
    """``narrow_from_board`` poses like the DualCam capture's: boards far in the narrow view
    (2.5-6 m, both cameras see them, small in the wide one) and near the wide camera
    (0.6-1.4 m, over its whole image, mostly outside the narrow view); tilted 10-45 deg."""
    w, h = spec.size_m
    centre = np.array([w / 2, h / 2, 0.0])
    poses = []
    for k in range(n_far + n_near):
        far = k < n_far
        cam = rig.narrow if far else rig.wide
        lo = 0.15 if far else 0.02
        px = rng.uniform([lo * cam.width, lo * cam.height], [(1 - lo) * cam.width, (1 - lo) * cam.height])
        ray = cam.unproject(px[None])[0]
        dist = rng.uniform(2.5, 6.0) if far else rng.uniform(0.6, 1.4)
        tilt = np.radians(rng.uniform(10, 45))
        phi = rng.uniform(0, 2 * np.pi)
        R = _look(ray, rng) @ rotation_from_rotvec(tilt * np.array([np.cos(phi), np.sin(phi), 0.0]))[0]
        t = dist * ray / np.linalg.norm(ray) - R @ centre
        if not far:  # aimed in the wide frame: into the narrow frame
            R, t = rig.R_wide_from_narrow.T @ R, rig.R_wide_from_narrow.T @ (t - rig.t_wide_from_narrow_m)
        poses.append((R, t))
    return poses


def sample_poses(rig: RigTruth, spec: TargetSpec, n: int, rng: np.random.Generator) -> list[Pose]:
    """The sample capture's plan (``simulate``'s: boards aimed alternately at each camera)."""
    return [pose for _aim, pose in board_poses(rig, spec, n, rng)]


@dataclass(frozen=True)
class Views:
    """One camera's exact observations: per view its stem, corner ids and true pixels."""

    camera: CameraModel
    spec: TargetSpec
    views: tuple[tuple[str, np.ndarray, np.ndarray], ...]


def exact_views(rig: RigTruth, camera: str, spec: TargetSpec, poses: list[Pose],
                max_views: int | None = None, min_corners: int = 8) -> Views:
    """The corners of ``spec`` at ``poses`` (narrow frame) projected by the true ``camera``,
    cut to the image; views with fewer than ``min_corners`` are left out."""
    cam = rig.camera(camera)
    obj = spec.corner_points_m()
    out = []
    for k, (R, t) in enumerate(poses):
        if camera == "wide":
            R, t = rig.R_wide_from_narrow @ R, rig.R_wide_from_narrow @ t + rig.t_wide_from_narrow_m
        X = obj @ R.T + t
        px = cam.project(X)
        with np.errstate(invalid="ignore"):
            keep = (X[:, 2] > 0) & np.all(np.isfinite(px), 1) & np.all(
                (px >= 0) & (px <= [cam.width - 1, cam.height - 1]), 1)
        if keep.sum() >= min_corners:
            out.append((f"{k:04d}", np.nonzero(keep)[0], px[keep]))
    return Views(cam, spec, tuple(out[:max_views]))


def noisy_detections(views: Views, noise: str, sigma_px: float, rng: np.random.Generator,
                     pattern_seed: int = 0) -> list[Detection]:
    """One draw: every corner moved by N(0, true sigma^2) per axis, reported with its sigma as
    ``noise`` says (:data:`NOISE`). The per-corner factors are the same in every draw (a
    detector's sigmas follow the image, not the draw)."""
    if noise not in NOISE:
        raise ValueError(noise)
    obj = views.spec.corner_points_m()
    factors = np.random.default_rng(pattern_seed)
    dets = []
    for stem, ids, px in views.views:
        p = np.exp(factors.normal(0.0, 0.45, ids.size))
        true = sigma_px * (np.ones(ids.size) if noise in ("homo", "flat-2x") else p)
        told = {"homo": true, "hetero": true, "hetero-2x": 2 * true, "flat-2x": sigma_px * p}[noise]
        dets.append(Detection(Path(f"{stem}.png"), views.camera.image_size, ids,
                              px + rng.normal(0.0, 1.0, px.shape) * true[:, None], obj[ids], told))
    return dets


def projection_error(result: object, truth: CameraModel) -> float:
    """RMS (px) of the calibrated camera's projection against the truth over the image cells
    its corners observed, after the best-fit rotation (what the reported uncertainty covers)."""
    pix = observed_pixels(truth, result.coverage)
    d, _ = projection_diff(result.camera, truth, pix)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def rms_ratio(measured: list[float], reported: list[float]) -> tuple[float, float]:
    """(RMS of measured / reported, share of draws above 2)."""
    r = np.asarray(measured) / np.asarray(reported)
    return float(np.sqrt(np.mean(r**2))), float(np.mean(r > 2))


__all__ = ["CHESSBOARD", "DEFAULT_TARGET", "NOISE", "SAMPLE_SPEC", "Views", "exact_views",
           "far_near_poses", "noisy_detections", "projection_error", "rms_ratio", "sample_detections",
           "sample_poses", "sample_truth"]
