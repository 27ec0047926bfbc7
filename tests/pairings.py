"""Calibration files of every lens pairing the runtime supports, without rendering a capture.

A calib.yaml needs only the cameras, ``H_wide_from_narrow``, R0 and the extrinsics: each file
here is written from a rig's true cameras (both renderers' rig definitions), the plane
homography at the harmonic midpoint of the depth range, R0 of that homography and the rig's
``wide_from_narrow``. Names are ``<renderer>-<narrow model>-<wide model>``; ``sample`` is the
sample capture's own calibration (tests/corpus/calib_before_depth.yaml, radtan x fisheye, from
before ``depth_range_m``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from dualcam_calib.calib.region import region_r0
from dualcam_calib.geometry.camera import CameraModel
from dualcam_calib.geometry.homography import best_plane_depth
from dualcam_calib.geometry.monotonic import check_monotonic
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.sim.render import RigTruth, make_rig

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tests" / "corpus" / "calib_before_depth.yaml"
RANGE = (20.0, 200.0)

#: a rational narrow lens (k4..k6 beside radtan's terms), monotonic over the image
RATIONAL_NARROW = [-0.12, 0.09, 0.0005, -0.0003, 0.0, 0.02, -0.01, 0.003]
#: the lenses outside the families (issue 26): a narrow lens behind a windshield (thin prism,
#: s1..s4 of 1e-3 to 6e-3), the same on a sensor tilted by 0.34 and 0.23 deg (tauX, tauY), the
#: 125 deg rational wide lens with prism terms of ~1e-4 (1e-3 folds it inside the image) and a
#: tilt, and a decentred fisheye (p1, p2 and s1..s4 of ~1e-4 after Kannala-Brandt)
THINPRISM_NARROW = [*RATIONAL_NARROW, 4e-3, -1e-3, -2.5e-3, 6e-3]
TILTED_NARROW = [*RATIONAL_NARROW, 3e-3, -1.5e-3, -2e-3, 1e-3, 0.006, -0.004]
RIGSIM_TILTED_NARROW = [-0.12, 0.09, 0.0005, -0.0003, 0.0, 0.0, 0.0, 0.0, 2e-3, 0.0, -1e-3, 0.0, 0.01, 0.002]
TILTED_WIDE_EXTRA = [2e-4, -5e-5, -1.5e-4, 3e-5, 0.004, 0.008]  # s1..s4, tauX, tauY after the rational terms
WIDE_TANGENTIAL = (1.5e-4, -1e-4)
WIDE_THIN_PRISM = (1e-4, -5e-5, -1.2e-4, 4e-5)


def rigsim_rig(seed: int, narrow_dist: list[float] | None = None,
               wide_tangential: tuple[float, float] | None = None) -> RigTruth:
    """The rig ``shared/tools/rigsim/render.py --seed SEED`` renders (its defaults: 48/125 deg,
    KB4 wide; ``narrow_dist`` as its ``--narrow-dist``, up to 14 coefficients; ``wide_tangential``
    as its ``--wide-tangential``: KB4 then p1, p2, ``fisheye-radtan-thinprism`` without prism
    terms), as that script draws it."""
    rng = np.random.default_rng(seed)
    fn = 960 / math.tan(math.radians(48.0 / 2))
    fw = 960 / math.radians(125.0 / 2)
    c = rng.uniform(-15, 15, 4)
    Dn = np.array(narrow_dist or [-0.12, 0.09, 0.0005, -0.0003, 0.0])
    Kn = np.array([[fn * (1 + 1e-3 * c[0] / 15), 0, 960 + c[1]], [0, fn, 540 + c[2]], [0, 0, 1]])
    Kw = np.array([[fw, 0, 960 - c[2]], [0, fw * (1 - 5e-4 * c[3] / 15), 540 + c[3]], [0, 0, 1]])
    R, _ = cv2.Rodrigues(rng.uniform(-0.006, 0.006, 3))
    t = np.array([rng.uniform(-1e-3, 1e-3), -0.042, rng.uniform(-1e-3, 1e-3)])
    narrow_model = {5: "opencv-radtan", 8: "opencv-rational", 12: "opencv-thinprism", 14: "opencv-tilted"}
    narrow = CameraModel(narrow_model[Dn.size], 1920, 1080, Kn, Dn)
    Dw = [0.02, -0.013, 0.004, -0.0011]
    wide = (CameraModel("opencv-fisheye", 1920, 1080, Kw, Dw) if wide_tangential is None else
            CameraModel("fisheye-radtan-thinprism", 1920, 1080, Kw, [*Dw, *wide_tangential, 0, 0, 0, 0]))
    return RigTruth(_monotonic(narrow), _monotonic(wide), R, t)


def _monotonic(camera: CameraModel) -> CameraModel:
    mono = check_monotonic(camera, n_dirs=32, n_samples=2000, margin_px=40.0)
    assert mono.ok, (camera.model, mono)
    return camera


def _with(rig: RigTruth, which: str, model: str, distortion: list[float]) -> RigTruth:
    """``rig`` with the ``which`` camera's lens replaced (its K kept)."""
    cam = getattr(rig, which)
    new = _monotonic(CameraModel(model, cam.width, cam.height, cam.camera_matrix, distortion))
    return dataclasses.replace(rig, **{which: new})


def rigs() -> dict[str, RigTruth]:
    """Every pairing (narrow radtan, rational, thin prism or tilted; wide fisheye, decentred
    fisheye, rational or tilted), from both renderers."""
    fisheye, rational = make_rig(0), make_rig(3, wide_model="opencv-rational")
    prism_rational = make_rig(19, wide_model="opencv-rational", narrow_distortion=tuple(THINPRISM_NARROW))
    return {
        "project-radtan-fisheye": fisheye,
        "project-radtan-rational": rational,
        "project-rational-fisheye": _with(make_rig(7), "narrow", "opencv-rational", RATIONAL_NARROW),
        "project-rational-rational": _with(make_rig(11, wide_model="opencv-rational"), "narrow",
                                           "opencv-rational", RATIONAL_NARROW),
        "project-thinprism-fisheye": make_rig(23, narrow_distortion=tuple(THINPRISM_NARROW)),
        "project-tilted-fisheye-radtan-thinprism": make_rig(
            29, narrow_distortion=tuple(TILTED_NARROW), wide_tangential=WIDE_TANGENTIAL,
            wide_thin_prism=WIDE_THIN_PRISM),
        "project-thinprism-tilted": _with(prism_rational, "wide", "opencv-tilted",
                                          [*prism_rational.wide.distortion, *TILTED_WIDE_EXTRA]),
        "rigsim-radtan-fisheye": rigsim_rig(31),
        "rigsim-rational-fisheye": rigsim_rig(12, RATIONAL_NARROW),
        "rigsim-tilted-fisheye-radtan-thinprism": rigsim_rig(37, RIGSIM_TILTED_NARROW, WIDE_TANGENTIAL),
    }


#: the calibration's own verdict (``quality.verdict``, ``quality.failed_checks``, as calibrate
#: writes them) in some pairings' files; the others have none, as files from before it
VERDICTS = {
    "project-radtan-rational": {"verdict": "warn", "failed_checks": []},
    "project-tilted-fisheye-radtan-thinprism": {
        "verdict": "fail", "failed_checks": ["extrinsics: baseline", "homography: inlier transfer RMS"]},
}


def calibration(rig: RigTruth, extrinsics: bool = True, zeta: float = 0.5,
                quality: dict | None = None) -> CalibrationFile:
    """calib.yaml's content for a rig: H of the plane at the best single depth over RANGE."""
    H = rig.plane_homography(np.array([0.0, 0.0, 1.0]), best_plane_depth(*RANGE))
    return CalibrationFile("pairing", "2026-01-01T00:00:00+00:00", "test", rig.narrow, rig.wide, H,
                           region_r0(rig.narrow, rig.wide, H), zeta,
                           rig.R_wide_from_narrow if extrinsics else None,
                           rig.t_wide_from_narrow_m if extrinsics else None, quality=dict(quality or {}),
                           depth_range_m=RANGE)


def write_calibrations(folder: Path) -> dict[str, Path]:
    """Write every pairing's calib.yaml into ``folder``; with the sample's own file, by name."""
    out = {"sample": SAMPLE}
    for name, rig in rigs().items():
        path = folder / f"{name}.yaml"
        path.write_text(calibration(rig, quality=VERDICTS.get(name)).dumps(), encoding="utf-8")
        out[name] = path
    return out
