"""The rig-mapping stage: the narrow -> wide mapping a calibration writes, computed once.

From both cameras and the scene pairs: the extrinsics (solved from the board views both
cameras saw, unless given), the SIFT homography of the scene pairs (matching guided by the
extrinsics' rotation-only homography when there are extrinsics,
:func:`.homography.fit_rig_homography`), the homography written for the depth range and why
(:func:`.depth.choose_homography`: the plane SIFT saw, the rotation check, both candidates'
depth budgets), R0 of the written homography (:func:`.region.region_r0`) and the written
mapping's uncertainty (:mod:`.mapping_uncertainty`). Every figure over the narrow frame is on
one grid (:func:`.depth.frame_grid`). :class:`RigMapping` holds it all; the metrics only
serialise it (:mod:`dualcam_calib.pipeline.metrics`).

Without scene pairs (a capture of boards only) the written homography is the plane at the best
depth from the extrinsics, as it usually is with them; what is lost is the cross-check: no SIFT
fit, so no rotation check (``fit`` is None).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CalibrationError
from ..geometry.camera import CameraModel
from ..geometry.homography import plane_homography
from ..geometry.polygon import Region
from .depth import PLANE_AT_BEST_DEPTH, SIFT, DepthBudget, HomographyChoice, choose_homography, frame_grid
from .detect import Detection
from .features import Features
from .homography import HomographyOptions, HomographyResult, PairImages, fit_rig_homography
from .mapping_uncertainty import chain_mapping_uncertainty, mapping_uncertainty, plane_mapping_uncertainty
from .region import region_r0
from .rig import BoardBend, Extrinsics, solve_extrinsics

#: the step (px) of the grid over the narrow frame every figure of the stage is taken on
GRID_STEP_PX = 40.0


@dataclass(frozen=True, eq=False)
class RigMapping:
    """The narrow -> wide mapping and all that is known about it.

    ``fit``: the SIFT homography of the scene pairs and its matches (None without scene pairs:
    the written homography is then the extrinsics' plane, unchecked); ``extrinsics``: the rig
    (None without board views both cameras saw); ``H_at_infinity``: its rotation-only
    homography (the matching's prior); ``choice``: the homography written and why, the plane
    SIFT saw, both candidates' depth budgets; ``region``: R0 of the written homography;
    ``grid_px`` (N, 2): the narrow pixels of every figure over the frame; ``uncertainty``: the
    mapping's 1-sigma (wide px) at each of them, ``total`` and its parts by source, for the
    homography ``uncertainty_of`` names (the written one, but for the SIFT homography's when
    the extrinsics have no covariance); ``skipped``: the scene pairs left out, and why.
    """

    fit: HomographyResult | None
    extrinsics: Extrinsics | None
    H_at_infinity: np.ndarray | None
    choice: HomographyChoice
    region: Region
    grid_px: np.ndarray
    uncertainty: Mapping[str, np.ndarray]
    uncertainty_of: str
    skipped: Mapping[str, str]

    @property
    def H_wide_from_narrow(self) -> np.ndarray:
        """The homography written (calib.yaml's)."""
        return self.choice.H_wide_from_narrow

    @property
    def budget(self) -> DepthBudget | None:
        """The written homography's depth budget (None without extrinsics)."""
        return self.choice.budgets.get(self.choice.source)


def solve_rig_mapping(narrow: CameraModel, wide: CameraModel, pairs: Sequence[PairImages],
                      depth_range_m: tuple[float, float], opt: HomographyOptions | None = None,
                      extrinsics: Extrinsics | None = None,
                      boards: tuple[Sequence[Detection], Sequence[Detection]] | None = None,
                      covariances: tuple[np.ndarray, np.ndarray] | None = None,
                      features: Sequence[tuple[Features, Features]] | None = None,
                      cache_dir: Path | None = None, skipped: Mapping[str, str] | None = None,
                      progress: Callable[[str], None] | None = None,
                      board: BoardBend | None = None) -> RigMapping:
    """The stage (see the module docstring) over the usable scene ``pairs``.

    ``boards`` (narrow, wide detections): solve the extrinsics from them when ``extrinsics``
    is None (a capture without shared views is no error: the stage then writes the SIFT
    homography and reports no plane or depth budget). ``covariances``: both cameras' intrinsics
    covariances (headline-scaled), for the uncertainty; without them the matches' part alone.
    ``features``: the pairs' keypoints when already found; ``skipped``: pairs left out, reported.
    ``board``: the board's bend the intrinsics found (the extrinsics' solve holds it).
    No ``pairs``: boards only (see the module docstring); CalibrationError without extrinsics
    then, or without the cameras' ``covariances`` (the mapping's uncertainty is theirs).
    """
    say = progress or (lambda _msg: None)
    if extrinsics is None and boards is not None:
        try:
            extrinsics = solve_extrinsics(narrow, wide, *boards, board=board)
        except CalibrationError as exc:
            say(f"no extrinsics: {exc.detail}")
    R = None if extrinsics is None else extrinsics.R_wide_from_narrow
    t = None if extrinsics is None else extrinsics.t_wide_from_narrow_m
    H_inf = None if extrinsics is None else plane_homography(narrow, wide, R, t, None, np.inf)
    fit = None
    if pairs:
        say(f"SIFT on {len(pairs)} scene pairs")
        fit = fit_rig_homography(narrow, wide, pairs, opt, prior_H=H_inf, cache_dir=cache_dir,
                                 features=features)
    elif covariances is None:
        raise CalibrationError("no scene pairs: the extrinsics' plane needs both cameras' "
                               "covariances for its uncertainty (calibrate the rig as a whole)")
    grid = frame_grid(narrow, GRID_STEP_PX)  # the whole narrow frame: the detector's domain
    choice = choose_homography(narrow, wide, None if fit is None else fit.H_wide_from_narrow,
                               R, t, depth_range_m, grid)
    say(f"homography written: {choice.reason}")
    region = region_r0(narrow, wide, choice.H_wide_from_narrow)
    of, unc = _uncertainty(narrow, wide, fit, choice, extrinsics, covariances, grid)
    return RigMapping(fit, extrinsics, H_inf, choice, region, grid, unc, of, dict(skipped or {}))


def _uncertainty(narrow: CameraModel, wide: CameraModel, fit: HomographyResult | None,
                 choice: HomographyChoice, ext: Extrinsics | None,
                 covariances: tuple[np.ndarray, np.ndarray] | None, grid: np.ndarray
                 ) -> tuple[str, dict[str, np.ndarray]]:
    """(which homography, its mapping's 1-sigma on ``grid``: ``total`` and its parts)."""
    plane_known = ext is not None and np.all(np.isfinite(ext.covariance))
    if fit is None and not plane_known:
        raise CalibrationError("no scene pairs and the extrinsics have no covariance: the "
                               "mapping's uncertainty is unknown")
    if covariances is not None and choice.source == PLANE_AT_BEST_DEPTH and plane_known:
        # the written homography is the extrinsics' plane: its uncertainty is theirs
        return PLANE_AT_BEST_DEPTH, plane_uncertainty(narrow, wide, ext, covariances,
                                                      choice.plane_depth_m, grid)
    if covariances is not None:
        return SIFT, chain_mapping_uncertainty(narrow, covariances[0], wide, covariances[1], fit, grid)
    # cameras without their covariance (a camera block file): the SIFT homography's match noise
    matches = mapping_uncertainty(narrow, wide, fit.refinement, grid)
    return SIFT, {"matches": matches, "total": matches}


def plane_uncertainty(narrow: CameraModel, wide: CameraModel, ext: Extrinsics,
                      covariances: tuple[np.ndarray, np.ndarray], depth_m: float, grid: np.ndarray
                      ) -> dict[str, np.ndarray]:
    """1-sigma (wide px) on ``grid`` of the mapping through the extrinsics' plane at ``depth_m``
    (the homography written when it is the plane at the best depth), ``total`` and its parts,
    from both cameras' (headline) covariances and the rig's, the joint one when there is."""
    return plane_mapping_uncertainty(narrow, covariances[0], wide, covariances[1], ext.R_wide_from_narrow,
                                     ext.t_wide_from_narrow_m, ext.covariance, depth_m, grid,
                                     _scaled_joint(ext, covariances))


def _scaled_joint(ext: Extrinsics, covariances: tuple[np.ndarray, np.ndarray]) -> np.ndarray | None:
    """The joint covariance (cameras and rig) scaled as the cameras' headline covariances are
    (by the mean of their two factors, one scale for the whole matrix: scaling blocks apart
    would break the correlations that make a camera's error and the rig's cancel), or None
    without a joint solve."""
    C = ext.joint_covariance
    if C is None:
        return None
    kn, kw = covariances[0].shape[0], covariances[1].shape[0]
    if C.shape[0] != kn + kw + 6:
        return None
    factors = []
    for sl, cov in ((slice(0, kn), covariances[0]), (slice(kn, kn + kw), covariances[1])):
        base = np.diag(C)[sl]
        ok = base > 0
        factors.append(float(np.median(np.diag(cov)[ok] / base[ok])) if ok.any() else 1.0)
    return C * float(np.mean(factors))
