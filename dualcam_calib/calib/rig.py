"""The rig ``wide_from_narrow`` from synchronised board views, and the joint refinement.

Boards with the same stem in ``boards/narrow`` and ``boards/wide`` were seen at the same
instant, so ``wide_from_board = wide_from_narrow . narrow_from_board``. Two solvers, one result
type (:class:`Extrinsics`):

* :func:`solve_extrinsics`: intrinsics fixed, each view's board pose by PnP, the rig started
  from the chordal mean of the per-instant estimates, and one bundle adjustment of the rig and
  every instant's pose (:func:`.rig_bundle.rig_bundle_adjust`), mixed lens models included;
* :func:`refine_jointly`: both cameras' intrinsics, the rig and the instants' poses together;
  kept only when it fits about as well as the separate calibrations (:class:`JointOutcome`
  says which, and why).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.monotonic import check_monotonic
from ..geometry.poses import Pose, mean_rotation, rotation_from_rotvec, rotvec_from_rotation
from .analysis import observed_pixels, projection_diff, uncertainty_summary
from .board_shape import BoardShape
from .bundle import Observations, bundle_adjust, free_intrinsics, project_views
from .covariance import embed_covariance
from .detect import Detection, view_problem
from .intrinsics import IntrinsicsResult
from .lens_fit import pnp_poses, residual_rms
from .rig_bundle import RigBundleResult, rig_bundle_adjust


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
        rv[i] = rotvec_from_rotation(R)
        tv[i] = t
    return rv, tv


@dataclass(frozen=True, eq=False)
class Extrinsics:
    """The rig: ``X_wide = R_wide_from_narrow @ X_narrow + t_wide_from_narrow_m``.

    ``covariance`` (6, 6) over (rotation vector rad, translation m); ``rms_px`` the board
    residual per camera. From :func:`solve_extrinsics` (intrinsics fixed) or from
    :func:`refine_jointly` (``joint``: cameras and rig solved together; ``separate_rms_px`` the
    cameras' residuals before; ``joint_covariance`` the covariance over the narrow camera's
    parameters, the wide camera's and the rig's 6, cross terms included: what a quantity that
    depends on all three, like the plane-induced mapping, needs).
    """

    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray
    covariance: np.ndarray
    shared_instants: int
    rms_px: dict[str, float]
    joint: bool = False
    separate_rms_px: dict[str, float] | None = None
    joint_covariance: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        std = np.sqrt(np.diag(self.covariance))
        return {"R": [[float(v) for v in row] for row in self.R_wide_from_narrow],
                "t_m": [float(v) for v in self.t_wide_from_narrow_m],
                "baseline_m": float(np.linalg.norm(self.t_wide_from_narrow_m)),
                "std_rotation_deg": float(np.degrees(np.linalg.norm(std[:3]))),
                "std_translation_mm": float(1000 * np.linalg.norm(std[3:])),
                "shared_instants": self.shared_instants,
                "rms_px": {k: float(v) for k, v in self.rms_px.items()}}


@dataclass(frozen=True, eq=False)
class BoardBend:
    """A bent board's physical size (W, H) and sag coefficients (2,), m
    (:mod:`..geometry.board`)."""

    size_m: tuple[float, float]
    sag_m: np.ndarray

    @classmethod
    def of(cls, results: Sequence[IntrinsicsResult], size_m: tuple[float, float] | None
           ) -> BoardBend | None:
        """The bend the cameras' own fits found (their mean: one physical board), or None."""
        bent = [np.array(r.board_shape.sag_mm) * 1e-3 for r in results if r.board_shape.kept]
        return cls(size_m, np.mean(bent, axis=0)) if bent and size_m is not None else None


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
    problem = view_problem(detection)
    if problem:
        raise CalibrationError(problem, detection.path)
    obs = Observations.from_views([detection.object_points], [detection.image_points],
                                  [detection.ids])
    try:
        rv, tv = pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, fix_intrinsics=True, max_nfev=max_nfev)
    except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
        reason = exc.detail if isinstance(exc, CalibrationError) else exc.__class__.__name__
        raise CalibrationError(f"no board pose fits the corners ({reason})", detection.path) from None
    lost = int((~np.all(np.isfinite(res.residuals), axis=1)).sum())
    if lost:
        raise CalibrationError(f"no board pose fits the corners ({lost} of them cannot project)",
                               detection.path)
    return FixedViewFit(rotation_from_rotvec(res.rvecs[0])[0], res.tvecs[0].copy(), res.residuals)


def _poses_fixed(camera: CameraModel, detections: Sequence[Detection], outlier_px: float
                 ) -> tuple[dict[str, Pose], dict[str, Detection]]:
    """Board pose per detection with the intrinsics fixed; views that fit badly are left out.

    All views in one bundle adjustment (the poses are independent blocks of it: one solve
    instead of one per view, linear in the views); a view whose pose does not fit (median
    error above ``outlier_px``, or corners that cannot project) is left out.
    """
    usable = [d for d in detections if not view_problem(d)]
    if not usable:
        return {}, {}
    obs = Observations.from_views([d.object_points for d in usable], [d.image_points for d in usable],
                                  [d.ids for d in usable])
    try:
        rv, tv = pnp_poses(camera, obs)
        res = bundle_adjust(camera, rv, tv, obs, fix_intrinsics=True, max_nfev=50)
    except (CalibrationError, np.linalg.LinAlgError, ValueError):
        # one view spoils the batch: each on its own
        return _poses_fixed_each(camera, usable, outlier_px)
    R = rotation_from_rotvec(res.rvecs)
    poses, kept = {}, {}
    for v, d in enumerate(usable):
        r = res.residuals[obs.view == v]
        if not np.all(np.isfinite(r)) or np.median(np.linalg.norm(r, axis=1)) > outlier_px:
            continue
        poses[_stem(d.path)] = (R[v], res.tvecs[v].copy())
        kept[_stem(d.path)] = d
    return poses, kept


def _poses_fixed_each(camera: CameraModel, detections: Sequence[Detection], outlier_px: float
                      ) -> tuple[dict[str, Pose], dict[str, Detection]]:
    poses, kept = {}, {}
    for d in detections:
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
                     outlier_px: float = 2.0, board: BoardBend | None = None) -> Extrinsics:
    """The rig from board views, both cameras' intrinsics fixed (and the board's shape,
    ``board``, when the intrinsics found it bent)."""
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
                                           [dets[s].ids for s in stems],
                                           board_size_m=None if board is None else board.size_m))
        inst.append(np.array([index[s] for s in stems]))
    sol = rig_bundle_adjust((narrow, wide), (obs[0], obs[1]), (inst[0], inst[1]), rv, tv,
                            rotvec_from_rotation(rig[0]), rig[1], (1.0, 1.0),
                            fix_intrinsics=True, sag_m=None if board is None else board.sag_m)
    # from the instants' spread (rig_bundle_adjust): unit weights need no noise level
    cov = sol.covariance[sol.layout["rig"], sol.layout["rig"]]
    rms = {n: float(np.sqrt(np.mean(np.sum(sol.residuals[c] ** 2, axis=1))))
           for c, n in enumerate(("narrow", "wide"))}
    return Extrinsics(rotation_from_rotvec(sol.rig_rvec)[0], sol.rig_t.copy(), cov, len(shared), rms)


# ------------------------------------------------------------------ joint refinement
def _stem_of(name: str) -> str:
    return name.rsplit(".", 1)[0]


def _with_camera(result: IntrinsicsResult, camera: CameraModel, rvecs: np.ndarray,
                 tvecs: np.ndarray, covariance: np.ndarray, extra_warnings: Sequence[str],
                 shape: BoardShape | None = None, sag_m: np.ndarray | None = None) -> IntrinsicsResult:
    """``result`` with a new camera, poses and covariance (and board shape, ``sag_m`` its
    coefficients, m); residuals and maps recomputed."""
    fit, obs = result.fit, result.observations
    sag_m = fit.sag_m if shape is None else sag_m
    resid = (project_views(camera, np.nan_to_num(rvecs), np.nan_to_num(tvecs), obs, sag_m)
             - obs.image_points)
    resid[~fit.view_used[obs.view]] = np.nan
    new_fit = replace(fit, camera=camera, rvecs=rvecs, tvecs=tvecs, residuals=resid, sag_m=sag_m)
    unc = uncertainty_summary(camera, covariance, result.coverage)
    mono = check_monotonic(camera)
    cv = result.cross_validation
    if cv is not None and cv.ratio is not None:
        # the halves' ratio checks the covariance model, whichever solution it belongs to
        cv = replace(cv, uncertainty_rms_px=float(cv.ratio) * float(unc.rms_px))
    return replace(result, camera=camera, fit=new_fit, covariance=covariance, monotonic=mono,
                   uncertainty=unc, cross_validation=cv, board_shape=shape or result.board_shape,
                   warnings=tuple(result.warnings) + tuple(extra_warnings))


def joint_consistency(separate: IntrinsicsResult, joint: IntrinsicsResult, factor: float = 2.0
                      ) -> dict[str, float | bool]:
    """How far the joint solution moves a camera's projection, against what both solutions'
    uncertainties allow.

    The projection difference (after the best-fit rotation, mrcal's projection diff) over the
    pixels the camera observed, RMS, against ``factor`` times the combined RMS uncertainty
    ``sqrt(u_separate^2 + u_joint^2)`` (headline uncertainties: the cross-validated ones where the
    halves showed more spread than the covariance). A residual cannot tell: a joint solution can fit as
    well as the separate ones and still carry the other camera's error into this one.
    """
    pixels = observed_pixels(separate.camera, separate.coverage)
    diff, _ = projection_diff(separate.camera, joint.camera, pixels)
    moved = float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))
    allowed = factor * float(np.hypot(separate.headline_uncertainty_px, joint.headline_uncertainty_px))
    return {"moved_rms_px": moved, "allowed_rms_px": allowed, "consistent": moved <= allowed}


@dataclass(frozen=True, eq=False)
class JointOutcome:
    """What :func:`refine_jointly` decided: the two cameras' results (joint or separate), the
    rig when the joint solution is kept (else None), and why it was or was not kept."""

    narrow: IntrinsicsResult
    wide: IntrinsicsResult
    rig: Extrinsics | None
    reason: str

    @property
    def joint(self) -> bool:
        return self.rig is not None


def refine_jointly(narrow: IntrinsicsResult, wide: IntrinsicsResult, min_shared: int = 3
                   ) -> JointOutcome:
    """Refine both cameras together: a board seen at one instant has one pose through the rig.

    Views with the same file stem in ``boards/narrow`` and ``boards/wide`` are one instant.
    A board pose that one camera sees well (the wide camera often sees the whole board where
    the narrow one sees a corner of it) then constrains the other camera's intrinsics. The
    separate calibrations stand, with the reason, when fewer than ``min_shared`` instants are
    used by both cameras, when the joint solution fits clearly worse than the separate ones
    (unsynchronised images or a non-rigid mount), or when it moves either camera's projection
    by more than both solutions' uncertainties allow (:func:`joint_consistency`): then one
    camera's error would be imported into the other.
    """
    results = (narrow, wide)
    stems = [[_stem_of(n) for n in r.view_names] for r in results]
    used = [{stems[c][v] for v in np.nonzero(r.fit.view_used)[0]} for c, r in enumerate(results)]
    shared = sorted(used[0] & used[1])
    if len(shared) < min_shared:
        return JointOutcome(narrow, wide, None, f"only {len(shared)} board instants used by both "
                            f"cameras (need {min_shared}): separate calibrations")
    instants = sorted(used[0] | used[1])
    index = {s: i for i, s in enumerate(instants)}
    sol, fit_sag = _solve_jointly(results, stems, instants, index)
    shape = _joint_shape(sol, results) if fit_sag else None
    joint_rms = {n: residual_rms(sol.residuals[c]) for c, n in enumerate(("narrow", "wide"))}
    indiv_rms = {n: r.rms_px for n, r in zip(("narrow", "wide"), results, strict=True)}
    worse = [n for n in joint_rms if joint_rms[n] > 1.25 * indiv_rms[n] + 0.01]
    if worse:
        return JointOutcome(narrow, wide, None, "the joint solution fits worse (" + ", ".join(
            f"{n} {joint_rms[n]:.3f} px against {indiv_rms[n]:.3f} px alone" for n in worse)
            + "): unsynchronised images or a loose mount? separate calibrations")
    out = [_with_joint_solution(r, c, sol, stems[c], index, shape)
           for c, r in enumerate(results)]
    checks = {n: joint_consistency(sep, jnt) for n, sep, jnt in zip(("narrow", "wide"), results, out,
                                                                      strict=True)}
    for c, (r, n) in enumerate(zip(results, ("narrow", "wide"), strict=True)):
        out[c] = replace(out[c], joint={
            "with": ("wide", "narrow")[c], "shared_instants": len(shared),
            "separate_rms_px": float(r.rms_px),
            "separate_projection_uncertainty_rms_px": float(r.uncertainty.rms_px),
            **checks[n]})
    moved = [n for n in checks if not checks[n]["consistent"]]
    if moved:
        return JointOutcome(narrow, wide, None, "the joint solution moves the " + ", ".join(
            f"{n} projection by {checks[n]['moved_rms_px']:.3f} px (allowed "
            f"{checks[n]['allowed_rms_px']:.3f} px)" for n in moved)
            + ": it would carry one camera's error into the other; separate calibrations")
    rig = _joint_extrinsics(results, sol, len(shared), joint_rms, indiv_rms)
    return JointOutcome(out[0], out[1], rig, f"joint: {len(shared)} shared board instants; each "
                        "camera's projection within 2x its uncertainty of its own solution ("
                        + ", ".join(f"{n} {checks[n]['moved_rms_px']:.3f} <= "
                                    f"{checks[n]['allowed_rms_px']:.3f} px" for n in checks) + ")")


def _solve_jointly(results: tuple[IntrinsicsResult, IntrinsicsResult], stems: list[list[str]],
                   instants: list[str], index: dict[str, int]) -> tuple[RigBundleResult, bool]:
    """The joint problem built from the two separate solutions (the rig and each instant's pose
    started from them, each camera's inliers of its used views) and solved; with whether the
    board's shape was fitted."""
    poses = [{stems[c][v]: (rotation_from_rotvec(r.fit.rvecs[v])[0], r.fit.tvecs[v])
              for v in np.nonzero(r.fit.view_used)[0]} for c, r in enumerate(results)]
    (R_rig, t_rig), _ = initial_rig(poses[0], poses[1])
    pose_r, pose_t = instant_poses(poses[0], poses[1], (R_rig, t_rig), instants)
    subs, inst_of_view = [], []
    for c, r in enumerate(results):
        keep = r.fit.inlier & r.fit.view_used[r.observations.view]
        subs.append(r.observations.subset(keep))
        kept_views = np.unique(r.observations.view[keep])
        inst_of_view.append(np.array([index[stems[c][v]] for v in kept_views]))
    # one physical board: bent for both when either camera's own fit found it bent
    bent = [np.array(r.board_shape.sag_mm) * 1e-3 for r in results if r.board_shape.kept]
    fit_sag = bool(bent) and all(sub.sag_basis is not None for sub in subs)
    sol = rig_bundle_adjust((results[0].camera, results[1].camera), (subs[0], subs[1]),
                            (inst_of_view[0], inst_of_view[1]), pose_r, pose_t,
                            rotvec_from_rotation(R_rig), t_rig,
                            tuple(_corner_sigmas(r) for r in results),
                            sag_m=np.mean(bent, axis=0) if fit_sag else None, fit_sag=fit_sag)
    return sol, fit_sag


def _with_joint_solution(r: IntrinsicsResult, c: int, sol: RigBundleResult, stems: list[str],
                         index: dict[str, int], shape: BoardShape | None) -> IntrinsicsResult:
    """Camera ``c``'s result from the joint solution: its intrinsics and their covariance, each
    used view's pose through its instant (``index`` of the view's stem) and the rig."""
    R_rig = rotation_from_rotvec(sol.rig_rvec)[0]
    rv = np.full_like(r.fit.rvecs, np.nan)
    tv = np.full_like(r.fit.tvecs, np.nan)
    for v in np.nonzero(r.fit.view_used)[0]:
        i = index[stems[v]]
        R = rotation_from_rotvec(sol.pose_rvecs[i])[0]
        t = sol.pose_tvecs[i]
        if c == 1:
            R, t = R_rig @ R, R_rig @ t + sol.rig_t
        rv[v] = rotvec_from_rotation(R)
        tv[v] = t
    cov = sol.covariance[sol.layout[f"cam{c}"], sol.layout[f"cam{c}"]]
    cov = embed_covariance(cov, free_intrinsics(r.camera.model), r.covariance.shape[0])
    return _with_camera(r, sol.cameras[c], rv, tv, cov, (), shape, sol.sag_m)


def _joint_extrinsics(results: tuple[IntrinsicsResult, IntrinsicsResult], sol: RigBundleResult,
                      n_shared: int, joint_rms: dict[str, float], indiv_rms: dict[str, float]
                      ) -> Extrinsics:
    """The rig of the joint solution, with its covariance and the joint one of both cameras'
    intrinsics and the rig."""
    narrow, wide = results
    R_rig = rotation_from_rotvec(sol.rig_rvec)[0]
    idx = np.concatenate([np.arange(sol.covariance.shape[0])[sol.layout[k]] for k in ("cam0", "cam1", "rig")])
    # over every intrinsic parameter of both cameras and the rig's 6 (held ones: zeros)
    kn, kw = (r.covariance.shape[0] for r in results)
    into = np.concatenate([free_intrinsics(narrow.camera.model), kn + free_intrinsics(wide.camera.model),
                           kn + kw + np.arange(6)])
    return Extrinsics(R_rig, sol.rig_t.copy(), sol.covariance[sol.layout["rig"], sol.layout["rig"]],
                      n_shared, joint_rms, joint=True, separate_rms_px=indiv_rms,
                      joint_covariance=embed_covariance(sol.covariance[np.ix_(idx, idx)], into, kn + kw + 6))


def _joint_shape(sol: RigBundleResult, results: Sequence[IntrinsicsResult]) -> BoardShape:
    """The board's shape the joint solve found (one for both cameras), with its 1-sigma."""
    std = 1e3 * np.sqrt(np.maximum(np.diag(sol.covariance[sol.layout["sag"], sol.layout["sag"]]), 0.0))
    sag = 1e3 * sol.sag_m
    why = "; ".join(f"{n}: {r.board_shape.reason}" for n, r in zip(("narrow", "wide"), results, strict=True))
    return BoardShape(True, f"bent, solved with both cameras ({why})", (float(sag[0]), float(sag[1])),
                      (float(std[0]), float(std[1])), (float(sag[0]), float(sag[1])))


def _corner_sigmas(result: IntrinsicsResult) -> np.ndarray:
    """Each inlier corner's effective standard deviation (px) in the camera's own solve: the
    rig's solve weights the two cameras' corners as each was weighted alone."""
    fit = result.fit
    keep = fit.inlier & fit.view_used[result.observations.view]
    return fit.scale / fit.weights[keep]
