"""``wide_from_narrow`` from synchronised board views: the rig's rotation and translation.

Boards with the same stem in ``boards/narrow`` and ``boards/wide`` were seen at the same
instant, so ``wide_from_board = wide_from_narrow . narrow_from_board``. With the intrinsics
fixed, each view's board pose is found by PnP, the rig is started from the chordal mean of the
per-instant estimates, and one bundle adjustment refines the rig and every instant's pose
(:func:`.bundle.rig_bundle_adjust`), mixed lens models included.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .bundle import Observations, bundle_adjust, rig_bundle_adjust, rotation_matrices
from .camera import CameraModel
from .detect import Detection, view_problem
from .errors import CalibrationError

Pose = tuple[np.ndarray, np.ndarray]


def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (the rotation nearest to their sum; Hartley et al. 2013)."""
    U, _, Vt = np.linalg.svd(np.asarray(Rs).sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def initial_rig(poses_ref: dict[str, Pose], poses_other: dict[str, Pose]) -> tuple[Pose, list[str]]:
    """``other_from_ref`` from the instants both cameras saw; (pose, shared stems)."""
    shared = sorted(poses_ref.keys() & poses_other.keys())
    if not shared:
        raise CalibrationError("no board instant was seen by both cameras")
    R = mean_rotation(np.stack([poses_other[s][0] @ poses_ref[s][0].T for s in shared]))
    t = np.median(np.stack([poses_other[s][1] - R @ poses_ref[s][1] for s in shared]), axis=0)
    return (R, t), shared


def instant_poses(poses_ref: dict[str, Pose], poses_other: dict[str, Pose], rig: Pose,
                  instants: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``ref_from_board`` rotation vectors and translations per instant, (I, 3) each."""
    R_rig, t_rig = rig
    rv = np.zeros((len(instants), 3))
    tv = np.zeros((len(instants), 3))
    for i, s in enumerate(instants):
        if s in poses_ref:
            R, t = poses_ref[s]
        else:
            Rw, tw = poses_other[s]
            R, t = R_rig.T @ Rw, R_rig.T @ (tw - t_rig)
        rv[i] = cv2.Rodrigues(R)[0].ravel()
        tv[i] = t
    return rv, tv


@dataclass(frozen=True, eq=False)
class Extrinsics:
    """``X_wide = R_wide_from_narrow @ X_narrow + t_wide_from_narrow_m``, with its covariance
    (6, 6) over (rotation vector rad, translation m)."""

    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray
    covariance: np.ndarray
    shared_instants: int
    rms_px: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        std = np.sqrt(np.diag(self.covariance))
        return {"R": [[float(v) for v in row] for row in self.R_wide_from_narrow],
                "t_m": [float(v) for v in self.t_wide_from_narrow_m],
                "baseline_m": float(np.linalg.norm(self.t_wide_from_narrow_m)),
                "std_rotation_deg": float(np.degrees(np.linalg.norm(std[:3]))),
                "std_translation_mm": float(1000 * np.linalg.norm(std[3:])),
                "shared_instants": self.shared_instants,
                "rms_px": {k: float(v) for k, v in self.rms_px.items()}}


def _stem(path: Any) -> str:
    return str(getattr(path, "stem", path))


@dataclass(frozen=True, eq=False)
class FixedViewFit:
    """One board view fitted with the camera's intrinsics fixed.

    ``R_cam_from_board`` (3, 3) and ``t_cam_from_board_m`` (3,) the board pose; ``residuals_px``
    (N, 2) projected minus detected pixel of each corner, in the order of the detection's ``ids``.
    """

    R_cam_from_board: np.ndarray
    t_cam_from_board_m: np.ndarray
    residuals_px: np.ndarray


def fit_view_fixed(camera: CameraModel, detection: Detection, max_nfev: int = 50) -> FixedViewFit:
    """Board pose and reprojection residuals of one view, intrinsics fixed (planar PnP + LM).

    Raises CalibrationError naming the image when the target was not found or no pose fits.
    """
    from .intrinsics import _pnp_poses  # the same planar PnP start as the intrinsics stage

    problem = view_problem(detection)
    if problem:
        raise CalibrationError(problem, detection.path)
    obs = Observations.from_views([detection.object_points], [detection.image_points],
                                  [detection.ids])
    try:
        rv, tv = _pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, fix_intrinsics=True, max_nfev=max_nfev)
    except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
        reason = exc.detail if isinstance(exc, CalibrationError) else exc.__class__.__name__
        raise CalibrationError(f"no board pose fits the corners ({reason})", detection.path) from None
    lost = int((~np.all(np.isfinite(res.residuals), axis=1)).sum())
    if lost:
        raise CalibrationError(f"no board pose fits the corners ({lost} of them cannot project)",
                               detection.path)
    return FixedViewFit(rotation_matrices(res.rvecs[0])[0], res.tvecs[0].copy(), res.residuals)


def _poses_fixed(camera: CameraModel, detections: Sequence[Detection], outlier_px: float
                 ) -> tuple[dict[str, Pose], dict[str, Detection]]:
    """Board pose per detection with the intrinsics fixed; views that fit badly are left out."""
    poses, kept = {}, {}
    for d in detections:
        if view_problem(d):
            continue
        try:
            fit = fit_view_fixed(camera, d)
        except CalibrationError:
            continue
        if np.median(np.linalg.norm(fit.residuals_px, axis=1)) > outlier_px:
            continue
        poses[_stem(d.path)] = (fit.R_cam_from_board, fit.t_cam_from_board_m)
        kept[_stem(d.path)] = d
    return poses, kept


def solve_extrinsics(narrow: CameraModel, wide: CameraModel, narrow_dets: Sequence[Detection],
                     wide_dets: Sequence[Detection], min_shared: int = 3,
                     outlier_px: float = 2.0) -> Extrinsics:
    """The rig from board views, both cameras' intrinsics fixed."""
    pn, dn = _poses_fixed(narrow, narrow_dets, outlier_px)
    pw, dw = _poses_fixed(wide, wide_dets, outlier_px)
    rig, shared = initial_rig(pn, pw)
    if len(shared) < min_shared:
        raise CalibrationError(f"only {len(shared)} board instants were seen by both cameras "
                               f"(need {min_shared}); capture the board where both cameras see it")
    instants = sorted(pn.keys() | pw.keys())
    index = {s: i for i, s in enumerate(instants)}
    rv, tv = instant_poses(pn, pw, rig, instants)
    obs, inst = [], []
    for dets in (dn, dw):
        stems = sorted(dets)
        obs.append(Observations.from_views([dets[s].object_points for s in stems],
                                           [dets[s].image_points for s in stems],
                                           [dets[s].ids for s in stems]))
        inst.append(np.array([index[s] for s in stems]))
    sol = rig_bundle_adjust((narrow, wide), (obs[0], obs[1]), (inst[0], inst[1]), rv, tv,
                            cv2.Rodrigues(rig[0])[0].ravel(), rig[1], (1.0, 1.0),
                            fix_intrinsics=True)
    # the solve used unit weights: scale the covariance by the residual variance
    r = np.concatenate([sol.residuals[0].ravel(), sol.residuals[1].ravel()])
    dof = max(r.size - sol.n_params, 1)
    cov = sol.covariance[sol.layout["rig"], sol.layout["rig"]] * float(r @ r) / dof
    rms = {n: float(np.sqrt(np.mean(np.sum(sol.residuals[c] ** 2, axis=1))))
           for c, n in enumerate(("narrow", "wide"))}
    return Extrinsics(rotation_matrices(sol.rig_rvec)[0], sol.rig_t.copy(), cov, len(shared), rms)
