"""Export a calibration to the formats other tools read: OpenCV FileStorage, ROS, Kalibr.

:func:`export_files` turns a :class:`~dualcam_calib.runtime.calibfile.CalibrationFile` into a mapping
``file name -> text`` (the caller writes each one atomically beside ``calib.yaml``) and a list of
warnings about what could not be represented. Nothing here is needed by the runtime.

Files:
    * ``calib.opencv.yaml``: OpenCV FileStorage YAML, written by ``cv2.FileStorage`` itself (in
      memory), so it is exactly what ``cv::FileStorage`` reads, e.g. in a C++ ROS node. Nodes:
      ``narrow_model`` (string), ``narrow_image_width``, ``narrow_image_height`` (int),
      ``narrow_camera_matrix`` (3x3), ``narrow_distortion`` (1xN, OpenCV order), the same for
      ``wide_*``, ``H_wide_from_narrow`` (3x3), ``R0_polygon_px`` (Kx2), ``R0_bbox_px`` (1x4, ``x0
      y0 x1 y1``), ``fusion_zeta`` (real) and, when extrinsics exist, ``R_wide_from_narrow`` (3x3)
      and ``t_wide_from_narrow_m`` (3x1), with ``X_wide = R X_narrow + t``. ``opencv-thinprism``
      (12) and ``opencv-tilted`` (14 coefficients) are written as they are, with a comment naming
      the calibration flags (``cv::projectPoints`` and ``cv::undistortPoints`` take the model from
      the vector's length); ``fisheye-radtan-thinprism`` is written as its closest
      ``opencv-fisheye`` (``cv::fisheye`` has no tangential terms), see below. Matrices are ``dt:
      d``; OpenCV writes doubles with 17 significant digits (``%.17g``), so every value reads back
      bit for bit. OpenCV 5 writes the header ``%YAML 1.2``, OpenCV 3/4 wrote ``%YAML:1.0``; the
      readers of OpenCV >= 2.4 accept both (``%YAML:1.`` or ``%YAML 1.``), and the file is
      whatever the installed OpenCV writes.
    * ``camera_info_narrow.yaml``, ``camera_info_wide.yaml``: ROS ``sensor_msgs/CameraInfo`` in
      the ``camera_calibration_parsers`` YAML form. ``distortion_model`` is ``plumb_bob``
      (radtan, ``k1 k2 p1 p2 k3``), ``rational_polynomial`` (``k1 k2 p1 p2 k3 k4 k5 k6``) or
      ``equidistant`` (fisheye, ``k1 k2 k3 k4``, the same Kannala-Brandt coefficients as
      ``cv2.fisheye``); ``rectification_matrix`` is the identity and ``projection_matrix`` is
      ``[K | 0]`` (no rectification is implied). ``K`` is written in full, skew included; the
      consumers of ``equidistant`` go through ``cv::fisheye``, which ignores ``K[0, 1]``, so a
      fisheye camera with skew gets a warning (the file is still written). ROS has no thin-prism,
      tilt or decentred-fisheye model: ``opencv-thinprism`` and ``opencv-tilted`` are written as
      their closest ``rational_polynomial``, ``fisheye-radtan-thinprism`` as its closest
      ``equidistant`` (below).
    * ``camchain.yaml`` (Kalibr), only when the extrinsics exist and both cameras are
      representable: ``cam0`` is the narrow camera, ``cam1`` the wide one, both
      ``camera_model: pinhole`` with ``intrinsics: [fu, fv, pu, pv]``; ``distortion_model`` is
      ``radtan`` (``k1 k2 r1 r2`` = OpenCV ``k1 k2 p1 p2``) or ``equidistant`` (``k1 k2 k3
      k4``). ``cam1.T_cn_cnm1`` is Kalibr's ``T_cam1_cam0``, the 4x4 ``[R t; 0 0 0 1]`` mapping
      cam0 (narrow) coordinates to cam1 (wide) coordinates, i.e. exactly ``wide_from_narrow``.
      Kalibr has no ``k3`` (nor rational, prism or tilt terms) in its radtan, no tangential
      terms in its equidistant model and no skew in its pinhole projection: a perspective camera
      other than a radtan with ``|k3| < 1e-12`` (written with ``k3`` dropped) is refitted to the
      4-coefficient radtan, a ``fisheye-radtan-thinprism`` to ``equidistant``, and written when
      the refit stays within ``KALIBR_REFIT_MAX_PX`` of the calibrated model (with a warning
      giving the deviation); a refit that deviates more, or a camera with ``|skew| >= 1e-12`` px,
      is a warning and **no** ``camchain.yaml`` at all (a chain with one camera, or with
      approximated intrinsics, would silently mislead the extrinsics that are its point).
      ``rostopic`` entries are placeholders (``/narrow/image_raw``, ``/wide/image_raw``) to edit.

A camera a format cannot hold is written as the closest model it can hold: one path for every
format (:func:`refit_for_format`), a least-squares refit of the projection over a 20 px pixel
grid of the image (the coefficients the format has no room for held at zero), whose largest
pixel deviation from the calibrated model is stated in a warning and in the file's own comment.

Pixel convention: all three formats use OpenCV's, the one of this package: ``(x, y) =
(column, row)`` with the centre of the top-left pixel at ``(0, 0)``. ROS ``CameraInfo`` is
defined to match OpenCV's calibration (``image_geometry`` calls OpenCV directly) and Kalibr
works on OpenCV corner detections with no half-pixel shift, so ``K`` is copied unchanged.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import cv2
import numpy as np
import yaml

from ..calib.analysis import refit_model
from ..geometry.camera import DISTORTION_NAMES, CameraModel
from ..runtime.calibfile import CalibrationFile

OPENCV_FILE = "calib.opencv.yaml"
CAMERA_INFO_FILES = {"narrow": "camera_info_narrow.yaml", "wide": "camera_info_wide.yaml"}
KALIBR_FILE = "camchain.yaml"

#: Our lens model -> ROS CameraInfo distortion_model.
ROS_DISTORTION_MODEL = {
    "opencv-radtan": "plumb_bob",
    "opencv-rational": "rational_polynomial",
    "opencv-fisheye": "equidistant",
}
#: What each format writes a camera of a model it cannot hold as: (format name, model).
CLOSEST_MODEL = {
    OPENCV_FILE: {"fisheye-radtan-thinprism": "opencv-fisheye"},
    "camera_info": {"opencv-thinprism": "opencv-rational", "opencv-tilted": "opencv-rational",
                    "fisheye-radtan-thinprism": "opencv-fisheye"},
}
#: OpenCV's calibration flags for the distortion vectors longer than radtan's, for the comment
#: beside them (cv::projectPoints itself takes the model from the vector's length)
_OPENCV_FLAG_NAMES = {
    "opencv-rational": "CALIB_RATIONAL_MODEL",
    "opencv-thinprism": "CALIB_RATIONAL_MODEL | CALIB_THIN_PRISM_MODEL",
    "opencv-tilted": "CALIB_RATIONAL_MODEL | CALIB_THIN_PRISM_MODEL | CALIB_TILTED_MODEL",
}

#: Below this, a coefficient Kalibr cannot hold (radtan k3, pinhole skew) counts as zero.
KALIBR_ZERO_TOL = 1e-12


class Exports(NamedTuple):
    """What :func:`export_files` returns: ``files`` (name -> text) and ``warnings``."""

    files: dict[str, str]
    warnings: list[str]


def _f64(a: Any, shape: tuple[int, ...]) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(shape))


def opencv_text(cal: CalibrationFile) -> tuple[str, list[str]]:
    """``calib.opencv.yaml``: the text ``cv2.FileStorage`` writes (see the module docstring),
    and the notes on the cameras it had to refit."""
    flags = cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_FORMAT_YAML
    cams, notes = {}, []
    for name, cam in (("narrow", cal.narrow), ("wide", cal.wide)):
        cams[name], cam_notes = _as_format(cam, name, OPENCV_FILE)
        notes += cam_notes
    fs = cv2.FileStorage(OPENCV_FILE, flags)
    try:
        note = f"dualcam-calib export of calib.yaml, rig {cal.rig!r}, created {cal.created_utc}"
        fs.writeComment(" ".join(note.split()))
        for line in notes:
            fs.writeComment(line)
        for name, cam in cams.items():
            if cam.model in ("opencv-thinprism", "opencv-tilted"):
                fs.writeComment(f"{name}_distortion: {' '.join(DISTORTION_NAMES[cam.model])}; "
                                f"calibrateCamera flags {_OPENCV_FLAG_NAMES[cam.model]}")
            fs.write(f"{name}_model", str(cam.model))
            fs.write(f"{name}_image_width", int(cam.width))
            fs.write(f"{name}_image_height", int(cam.height))
            fs.write(f"{name}_camera_matrix", _f64(cam.camera_matrix, (3, 3)))
            fs.write(f"{name}_distortion", _f64(cam.distortion, (1, -1)))
        fs.write("H_wide_from_narrow", _f64(cal.H_wide_from_narrow, (3, 3)))
        fs.write("R0_polygon_px", _f64(cal.region.polygon_px, (-1, 2)))
        fs.write("R0_bbox_px", _f64(cal.region.bbox_px, (1, 4)))
        fs.write("fusion_zeta", float(cal.zeta))
        if cal.R_wide_from_narrow is not None and cal.t_wide_from_narrow_m is not None:
            fs.write("R_wide_from_narrow", _f64(cal.R_wide_from_narrow, (3, 3)))
            fs.write("t_wide_from_narrow_m", _f64(cal.t_wide_from_narrow_m, (3, 1)))
    except BaseException:
        fs.release()
        raise
    return fs.releaseAndGetString(), notes


def _floats(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def _dump(data: dict[str, Any]) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)


def camera_info_data(cam: CameraModel, camera_name: str) -> dict[str, Any]:
    """The ROS camera_info mapping of one camera (camera_calibration_parsers layout)."""
    K = np.asarray(cam.camera_matrix, dtype=np.float64)
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    D = _floats(cam.distortion)
    return {
        "image_width": int(cam.width),
        "image_height": int(cam.height),
        "camera_name": camera_name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": _floats(K)},
        "distortion_model": ROS_DISTORTION_MODEL[cam.model],
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": _floats(np.eye(3))},
        "projection_matrix": {"rows": 3, "cols": 4, "data": _floats(P)},
    }


#: A Kalibr refit is written only if it stays this close to the calibrated model everywhere in
#: the image (px): about the calibration's own uncertainty.
KALIBR_REFIT_MAX_PX = 0.05
REFIT_STEP_PX = 20.0


class Refit(NamedTuple):
    """What :func:`refit_for_format` returns: the camera a file holds instead of the calibrated
    one, its largest deviation from it over the image (px) and the coefficients left out."""

    camera: CameraModel
    deviation_px: float
    dropped: tuple[str, ...]

    def note(self, name: str, source: CameraModel, written_as: str) -> str:
        """One sentence for the warning and the file's comment."""
        return (f"the {name} camera ({source.model}) is written as {written_as} refitted without "
                f"{' '.join(self.dropped)}, within {self.deviation_px:.4f} px of the calibrated "
                "model over the image")


@functools.lru_cache(maxsize=16)
def refit_for_format(cam: CameraModel, model: str, zero: tuple[str, ...] = ()) -> Refit:
    """The ``model`` camera closest to ``cam`` in projection over its image, ``zero``'s
    coefficients held at 0: the one refit of every export format.

    Least squares (:func:`~dualcam_calib.calib.analysis.refit_model`) of ``fx, fy, cx, cy`` and
    the distortion on the rays of a pixel grid (step ``REFIT_STEP_PX``, the image border
    included), started from ``cam``'s own values of the coefficients both models name alike;
    the deviation is the largest pixel distance between the refit's projection of those rays
    and the pixels they came from.
    """
    grid = cam.pixel_grid(REFIT_STEP_PX, margin_px=0.5)
    rays = cam.unproject(grid)
    own = dict(zip(DISTORTION_NAMES[cam.model], cam.distortion, strict=True))
    names = DISTORTION_NAMES[model]
    theta0 = np.array([cam.fx, cam.fy, cam.cx, cam.cy,
                       *(0.0 if n in zero else float(own.get(n, 0.0)) for n in names)])
    fixed = {4 + i: 0.0 for i, n in enumerate(names) if n in zero}
    refit = refit_model(cam, model, rays, theta0, fixed=fixed, target_px=grid)
    dev = float(np.max(np.linalg.norm(refit.project(rays) - grid, axis=1)))
    dropped = tuple(n for n in DISTORTION_NAMES[cam.model] if n not in names or n in zero)
    return Refit(refit, dev, dropped)


def _as_format(cam: CameraModel, name: str, fmt: str) -> tuple[CameraModel, list[str]]:
    """``cam`` as the format ``fmt`` (a key of CLOSEST_MODEL) holds it, and the notes."""
    model = CLOSEST_MODEL[fmt].get(cam.model)
    if model is None:
        return cam, []
    refit = refit_for_format(cam, model)
    held = ROS_DISTORTION_MODEL[model] if fmt == "camera_info" else model
    return refit.camera, [refit.note(name, cam, f"{held} ({model})" if held != model else model)]


def _kalibr_camera(cam: CameraModel, name: str) -> tuple[dict[str, Any] | None, list[str]]:
    """Kalibr's block for one camera, or None and the reasons it cannot be represented.

    A camera Kalibr cannot hold as it is is refitted (:func:`refit_for_format`: to the
    4-coefficient radtan, or to equidistant); the block is written when the refit stays within
    KALIBR_REFIT_MAX_PX, with a note among the returned messages.
    """
    notes: list[str] = []
    K = cam.camera_matrix
    if abs(K[0, 1]) >= KALIBR_ZERO_TOL:
        return None, [f"the {name} camera has skew {K[0, 1]:.6g} px; Kalibr's pinhole model has none"]
    exact = (cam.model == "opencv-fisheye"
             or (cam.model == "opencv-radtan" and abs(cam.distortion[4]) < KALIBR_ZERO_TOL))
    if not exact:
        if cam.is_fisheye:
            refit, what = refit_for_format(cam, "opencv-fisheye"), "Kalibr's equidistant"
        else:
            refit, what = refit_for_format(cam, "opencv-radtan", ("k3",)), "Kalibr's 4-coefficient radtan"
        if refit.deviation_px > KALIBR_REFIT_MAX_PX:
            return None, [f"the {name} camera ({cam.model}) has no Kalibr model: {what} refitted "
                          f"without {' '.join(refit.dropped)} deviates {refit.deviation_px:.4f} px "
                          f"from it over the image (more than {KALIBR_REFIT_MAX_PX} px)"]
        notes.append(refit.note(name, cam, what))
        cam = refit.camera
    K, D = cam.camera_matrix, cam.distortion
    if cam.is_fisheye:
        dist_model, coeffs = "equidistant", _floats(D)
    else:
        dist_model, coeffs = "radtan", _floats(D[:4])
    block: dict[str, Any] = {
        "camera_model": "pinhole",
        "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
        "distortion_model": dist_model,
        "distortion_coeffs": coeffs,
        "resolution": [int(cam.width), int(cam.height)],
        "rostopic": f"/{name}/image_raw",
    }
    return block, notes


def _commented(text: str, notes: list[str]) -> str:
    """YAML text with ``notes`` as comment lines at its top."""
    return "".join(f"# {n}\n" for n in notes) + text


def kalibr_text(cal: CalibrationFile) -> tuple[str | None, list[str]]:
    """``camchain.yaml`` text (None when it cannot be written) and the warnings: why not, or
    what had to be approximated."""
    if cal.R_wide_from_narrow is None or cal.t_wide_from_narrow_m is None:
        return None, [f"{KALIBR_FILE} not written: the calibration has no extrinsics (wide_from_narrow)"]
    cam0, w0 = _kalibr_camera(cal.narrow, "narrow")
    cam1, w1 = _kalibr_camera(cal.wide, "wide")
    if cam0 is None or cam1 is None:
        return None, [f"{KALIBR_FILE} not written: {w}" for w in w0 + w1]
    notes = [f"{KALIBR_FILE}: {w}" for w in w0 + w1]
    T = np.eye(4)
    T[:3, :3] = cal.R_wide_from_narrow
    T[:3, 3] = np.asarray(cal.t_wide_from_narrow_m, dtype=np.float64).reshape(3)
    cam0["cam_overlaps"] = [1]
    cam1 = {"T_cn_cnm1": [_floats(row) for row in T], **cam1, "cam_overlaps": [0]}
    return _commented(_dump({"cam0": cam0, "cam1": cam1}), w0 + w1), notes


def export_files(cal: CalibrationFile) -> Exports:
    """All exports of ``cal``: ``(files, warnings)``, files as ``{file name: text}``.

    ``calib.opencv.yaml`` and both ``camera_info_*.yaml`` are always produced; ``camchain.yaml``
    only when Kalibr can represent the rig (see the module docstring), otherwise a warning says
    why. A warning is also given for a skewed fisheye camera_info (``cv::fisheye`` ignores skew).
    """
    text, notes = opencv_text(cal)
    files: dict[str, str] = {OPENCV_FILE: text}
    warnings = [f"{OPENCV_FILE}: {n}" for n in notes]
    for name, cam in (("narrow", cal.narrow), ("wide", cal.wide)):
        held, notes = _as_format(cam, name, "camera_info")
        files[CAMERA_INFO_FILES[name]] = _commented(_dump(camera_info_data(held, name)), notes)
        warnings += [f"{CAMERA_INFO_FILES[name]}: {n}" for n in notes]
        if held.is_fisheye and abs(held.camera_matrix[0, 1]) >= KALIBR_ZERO_TOL:
            warnings.append(f"{CAMERA_INFO_FILES[name]}: the {name} camera has skew "
                            f"{held.camera_matrix[0, 1]:.6g} px, which ROS's equidistant model "
                            "(cv::fisheye) ignores")
    text, kalibr_warnings = kalibr_text(cal)
    if text is not None:
        files[KALIBR_FILE] = text
    warnings.extend(kalibr_warnings)
    return Exports(files, warnings)
