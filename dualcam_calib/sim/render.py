"""Synthetic rig renderer: captures with known intrinsics, extrinsics and planes.

Rendering is by exact inverse mapping: for every sub-pixel sample of the output image the true
lens model gives a ray, the ray hits the textured plane (calibration board or scene), and the
plane's texture is sampled there. Anti-aliasing comes from two things: ``supersample`` x
``supersample`` samples per pixel, averaged; and a mip-map of each texture, from which every
sample reads the level matching its own footprint on the plane (trilinear filtering, as in
Williams, "Pyramidal parametrics", SIGGRAPH 1983). The board texture comes from OpenCV's own
ChArUco generator, so detections can be compared with the true corner projections. The board
may sag (:class:`BoardSag`, mrcal's two parabolas): each ray then meets the curved surface, and
the true corners are :func:`true_board_points`.

After the geometry, a simple sensor: vignetting, exposure gain per camera, optical blur,
signal-dependent noise, 8-bit quantisation and optional JPEG compression.

The scene pair can be made harder, as real scenes are (all off by default, and then the images
are exactly those of the plain scene): a facade's grid of identical windows painted on the scene
plane (repetitive texture), a textured pole standing in front of the plane (parallax: its points
do not follow the plane's homography; rendered with a per-sample depth test), and a lighting
difference (an illumination gradient on the plane, a tone curve and veiling-glare offset in the
wide camera).

Everything is a pure function of the seed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DualcamError, SchemaError
from ..geometry.camera import CameraModel
from ..geometry.monotonic import check_monotonic
from ..geometry.poses import rotation_from_rotvec
from ..io.fileio import atomic_write_bytes, dump_yaml
from ..io.targets import CharucoSpec, TargetSpec, target_to_dict

Pose = tuple[np.ndarray, np.ndarray]  # (R (3, 3), t (3,)): X_dst = R @ X_src + t


# --------------------------------------------------------------------------- rig
@dataclass(frozen=True, eq=False)
class RigTruth:
    """The true rig: both cameras and ``X_wide = R_wide_from_narrow @ X_narrow + t``."""

    narrow: CameraModel
    wide: CameraModel
    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray

    def camera(self, name: str) -> CameraModel:
        return {"narrow": self.narrow, "wide": self.wide}[name]

    def wide_from_narrow(self, pose_narrow: Pose) -> Pose:
        """Compose ``narrow_from_X`` with the rig extrinsics into ``wide_from_X``."""
        R, t = pose_narrow
        return self.R_wide_from_narrow @ R, self.R_wide_from_narrow @ t + self.t_wide_from_narrow_m

    def plane_homography(self, normal_narrow: np.ndarray, distance_m: float) -> np.ndarray:
        """``H_wide_from_narrow`` (ideal px) for the plane ``n . X_narrow = d``.

        ``H = K_w (R + t n^T / d) K_n^-1`` [Hartley & Zisserman, 2nd ed., eq. 13.2].
        """
        n = np.asarray(normal_narrow, dtype=np.float64).reshape(3)
        M = self.R_wide_from_narrow + np.outer(self.t_wide_from_narrow_m, n) / distance_m
        H = self.wide.camera_matrix @ M @ np.linalg.inv(self.narrow.camera_matrix)
        return H / H[2, 2]


def turn_wide(rig: RigTruth, rotvec_deg: Any) -> RigTruth:
    """The rig with the wide camera turned about its own centre by ``rotvec_deg`` (wide frame).

    ``X_wide' = R_d X_wide``: R and t are both premultiplied, the camera centre stays put.
    """
    w = np.radians(np.asarray(rotvec_deg, dtype=np.float64).reshape(3))
    if not np.any(w):
        return rig
    Rd = rotation_from_rotvec(w)[0]
    return replace(rig, R_wide_from_narrow=Rd @ rig.R_wide_from_narrow,
                   t_wide_from_narrow_m=Rd @ rig.t_wide_from_narrow_m)


def _fisheye_focal_for_hfov(k: np.ndarray, half_width_px: float, hfov_deg: float) -> float:
    theta = np.radians(hfov_deg) / 2
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    return half_width_px / theta_d


#: number of narrow_distortion coefficients -> the lens model (OpenCV's vector lengths)
_NARROW_MODELS = {4: "opencv-radtan", 5: "opencv-radtan", 8: "opencv-rational",
                  12: "opencv-thinprism", 14: "opencv-tilted"}


def _checked_lens(camera: CameraModel, name: str) -> CameraModel:
    """``camera`` if its distortion does not fold inside the image (with a margin), else an
    error: a folding lens has no unique ray per pixel to render."""
    mono = check_monotonic(camera, n_dirs=16, n_samples=2000, margin_px=40.0)
    if not mono.ok:
        raise DualcamError(f"simulate: the {name} lens given folds inside the image (near "
                           f"{mono.fold_at_px} px); use smaller coefficients")
    return camera


def _narrow_outside_family(drawn: CameraModel, coefficients: tuple[float, ...], r_edge: float
                           ) -> CameraModel:
    """The drawn narrow camera with ``coefficients`` as its lens, the focal length rescaled so
    that the distorted image edge stays where the drawn lens put it (the field of view)."""
    D = np.array(coefficients, dtype=np.float64)
    if D.size == 4:
        D = np.append(D, 0.0)
    model = _NARROW_MODELS[len(coefficients)]
    probe = CameraModel(model, drawn.width, drawn.height, np.eye(3), D)
    old = CameraModel(drawn.model, drawn.width, drawn.height, np.eye(3), drawn.distortion)
    scale = old.distort_points([[r_edge, 0.0]])[0, 0] / probe.distort_points([[r_edge, 0.0]])[0, 0]
    K = drawn.camera_matrix.copy()
    K[0, 0] *= scale
    K[1, 1] *= scale
    return _checked_lens(CameraModel(model, drawn.width, drawn.height, K, D), "narrow")


def make_rig(
    seed: int = 0,
    width: int = 1920,
    height: int = 1080,
    narrow_hfov_deg: float = 48.0,
    wide_hfov_deg: float = 125.0,
    baseline_m: float = 0.042,
    wide_model: str = "opencv-fisheye",
    strong_distortion: bool = False,
    narrow_distortion: tuple[float, ...] = (),
    wide_tangential: tuple[float, float] = (0.0, 0.0),
    wide_thin_prism: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
) -> RigTruth:
    """A DualCam-like rig with lens parameters drawn around their nominal values.

    The narrow camera is radtan, the wide one fisheye (or rational); the wide camera sits
    ``baseline_m`` below the narrow one (+y in the narrow frame) with a small random rotation.
    Lenses outside those families (the parameters are drawn all the same, so that the rest of
    the rig does not change): ``narrow_distortion`` replaces the narrow lens's coefficients
    (OpenCV's order; 4 or 5: radtan, 8: rational, 12: thin prism, 14: tilted sensor; the focal
    length keeps the field of view), ``wide_tangential`` (p1, p2) and ``wide_thin_prism``
    (s1..s4) decentre the fisheye (``fisheye-radtan-thinprism``).
    """
    rng = np.random.default_rng([seed, 0x5EED])
    half_w = width / 2
    # narrow: radtan, focal from the field of view; mild barrel distortion
    hfov_n = narrow_hfov_deg + rng.uniform(-0.5, 0.5)
    k1 = rng.uniform(-0.30, -0.18) if strong_distortion else rng.uniform(-0.15, -0.05)
    D_n = np.array([
        k1,
        rng.uniform(0.0, 0.12) * (2.0 if strong_distortion else 1.0),
        rng.uniform(-5e-4, 5e-4),
        rng.uniform(-5e-4, 5e-4),
        rng.uniform(-0.03, 0.03),
    ])
    # focal so that the distorted image edge sits at hfov/2
    r_edge = np.tan(np.radians(hfov_n) / 2)
    r2 = r_edge**2
    f_n = half_w / (r_edge * (1 + D_n[0] * r2 + D_n[1] * r2**2 + D_n[4] * r2**3))
    K_n = np.array([
        [f_n * (1 + rng.uniform(-1e-3, 1e-3)), 0.0, half_w - 0.5 + rng.uniform(-12, 12)],
        [0.0, f_n * (1 + rng.uniform(-1e-3, 1e-3)), height / 2 - 0.5 + rng.uniform(-8, 8)],
        [0.0, 0.0, 1.0],
    ])
    narrow = CameraModel("opencv-radtan", width, height, K_n, D_n)
    if narrow_distortion:
        narrow = _narrow_outside_family(narrow, narrow_distortion, r_edge)

    hfov_w = wide_hfov_deg + rng.uniform(-1.0, 1.0)
    if wide_model == "opencv-fisheye":
        scale = 2.5 if strong_distortion else 1.0
        for _ in range(1000):  # a real lens never folds: redraw until monotonic in the image
            D_w = np.array([
                rng.uniform(-0.06, 0.02) * scale,
                rng.uniform(-0.02, 0.02) * scale,
                rng.uniform(-0.005, 0.005) * scale,
                rng.uniform(-0.002, 0.002) * scale,
            ])
            f_w = _fisheye_focal_for_hfov(D_w, half_w, hfov_w)
            probe = CameraModel(wide_model, width, height,
                                np.array([[f_w, 0, half_w - 0.5], [0, f_w, height / 2 - 0.5],
                                          [0, 0, 1.0]]), D_w)
            if check_monotonic(probe, n_dirs=16, n_samples=2000, margin_px=40.0).ok:
                break
    elif wide_model == "opencv-rational":
        # the rational model a careful user would fit to a near-equidistant 125 deg lens:
        # r_d (1 + k4 r^2 + k5 r^4 + k6 r^6) = r (1 + k1 r^2 + k2 r^4 + k3 r^6), linear in k,
        # fitted to r_d = theta (1 + a theta^2) for theta up to 80 deg
        a = rng.uniform(-0.04, 0.01)
        theta = np.radians(np.linspace(0.5, 80.0, 400))
        r, rd = np.tan(theta), theta * (1 + a * theta**2)
        A = np.stack([r**3, r**5, r**7, -rd * r**2, -rd * r**4, -rd * r**6], axis=1)
        k = np.linalg.lstsq(A, rd - r, rcond=None)[0]
        D_w = np.array([k[0], k[1], rng.uniform(-3e-4, 3e-4), rng.uniform(-3e-4, 3e-4), k[2],
                        k[3], k[4], k[5]])
        th = np.radians(hfov_w) / 2
        f_w = half_w / (th * (1 + a * th**2))
    else:
        raise DualcamError(f"unsupported wide model {wide_model!r} for the renderer")
    K_w = np.array([
        [f_w * (1 + rng.uniform(-1e-3, 1e-3)), 0.0, half_w - 0.5 + rng.uniform(-15, 15)],
        [0.0, f_w * (1 + rng.uniform(-1e-3, 1e-3)), height / 2 - 0.5 + rng.uniform(-10, 10)],
        [0.0, 0.0, 1.0],
    ])
    wide = CameraModel(wide_model, width, height, K_w, D_w)
    if any(wide_tangential) or any(wide_thin_prism):
        if wide_model != "opencv-fisheye":
            raise DualcamError("simulate: tangential and thin-prism terms need the opencv-fisheye "
                               f"wide lens, not {wide_model}")
        wide = _checked_lens(CameraModel("fisheye-radtan-thinprism", width, height, K_w,
                                         [*D_w, *wide_tangential, *wide_thin_prism]), "wide")

    R = rotation_from_rotvec(np.radians(rng.uniform(-1.0, 1.0, size=3)))[0]
    centre_wide_in_narrow = np.array([rng.uniform(-2e-3, 2e-3), baseline_m, rng.uniform(-2e-3, 2e-3)])
    t = -R @ centre_wide_in_narrow
    return RigTruth(narrow, wide, R, t)


# ---------------------------------------------------------------------- textures
@dataclass(frozen=True, eq=False)
class MipTexture:
    """A planar texture with a mip pyramid.

    Texel ``(i, j)`` of level 0 has its centre at plane coordinates
    ``origin_m + ((j + 0.5), (i + 0.5)) * texel_m``. Channel 0 holds the intensity (0..1)
    premultiplied by coverage, channel 1 the coverage (1 on the texture, 0 off it).
    """

    levels: tuple[np.ndarray, ...]
    texel_m: float
    origin_m: tuple[float, float]

    @classmethod
    def from_image(cls, image: np.ndarray, texel_m: float, origin_m: tuple[float, float]
                   ) -> MipTexture:
        img = np.asarray(image, dtype=np.float32)
        base = np.dstack([img, np.ones_like(img)])
        levels = [base]
        while min(levels[-1].shape[:2]) > 16:
            levels.append(cv2.pyrDown(levels[-1]))
        return cls(tuple(levels), float(texel_m), (float(origin_m[0]), float(origin_m[1])))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(u0, v0, u1, v1): the plane rectangle the texture covers."""
        h, w = self.levels[0].shape[:2]
        u0, v0 = self.origin_m
        return u0, v0, u0 + w * self.texel_m, v0 + h * self.texel_m

    def sample(self, u: np.ndarray, v: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear sample at plane points (u, v), each with its footprint; -> (..., 2)."""
        # level-0 coordinates in OpenCV's pixel-centre convention
        x0 = ((u - self.origin_m[0]) / self.texel_m - 0.5).astype(np.float32)
        y0 = ((v - self.origin_m[1]) / self.texel_m - 0.5).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            lod = np.log2(np.maximum(footprint_m / self.texel_m, 1e-6))
        lod = np.clip(np.nan_to_num(lod, nan=0.0), 0.0, len(self.levels) - 1).astype(np.float32)
        out = np.zeros((*u.shape, 2), dtype=np.float32)
        h, w = self.levels[0].shape[:2]
        on = (x0 > -1) & (x0 < w) & (y0 > -1) & (y0 < h)
        if not on.any():
            return out
        lo, hi = int(np.floor(lod[on].min())), int(np.ceil(lod[on].max()))
        for level in range(lo, hi + 1):
            w = np.maximum(0.0, 1.0 - np.abs(lod - level))
            if not np.any(w > 0):
                continue
            s = np.float32(2.0**-level)  # pyrDown: level-l pixel i is centred on level-0 pixel 2^l i
            tex = cv2.remap(self.levels[level], x0 * s, y0 * s, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0, 0.0, 0.0, 0.0))
            out += w[..., None] * tex
        return out


def board_texture(spec: TargetSpec, px_per_square: int = 160) -> MipTexture:
    """The printed board from OpenCV's generator, with a white margin of half a square."""
    if not isinstance(spec, CharucoSpec):
        raise DualcamError("the renderer draws ChArUco targets only")
    margin = px_per_square // 2
    size = (spec.squares_x * px_per_square + 2 * margin, spec.squares_y * px_per_square + 2 * margin)
    img = spec.board().generateImage(size, marginSize=margin, borderBits=1)
    texel = spec.square_size_m / px_per_square
    # printed ink does not reach 0 or 1: black 0.06, white 0.92 of full reflectance
    img = 0.06 + (img.astype(np.float32) / 255.0) * 0.86
    return MipTexture.from_image(img, texel, (-margin * texel, -margin * texel))


#: the largest board sag (each axis, mm) the renderer takes: a board bent by centimetres is not
#: a calibration target
MAX_BOARD_SAG_MM = 50.0


@dataclass(frozen=True)
class BoardSag:
    """A board that is not flat: mrcal's two axis-aligned parabolas over the board.

    ``z(x, y) = sag_x (1 - u^2) + sag_y (1 - v^2)``, ``u = 2 x / W - 1``, ``v = 2 y / H - 1``
    (board coordinates as ``io/targets.py`` defines them; ``(W, H)`` = ``size_m``), ``u`` and
    ``v`` clamped to [-1, 1]: each parabola zero on its two edges of the board and flat beyond
    them (the margin), ``sag_x + sag_y`` at the centre. ``+z`` is the board normal away from a
    camera that sees the printed face, so a positive sag bows the centre away from the camera
    (mrcal's board deformation; ``shared/tools/rigsim``'s ``board_sag``, the same surface).
    """

    size_m: tuple[float, float]
    sag_mm: tuple[float, float] = (0.0, 0.0)

    @property
    def flat(self) -> bool:
        return not any(self.sag_mm)

    def height_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``z`` of the surface over board points ``(x, y)`` (metres, any shape and dtype)."""
        W, H = self.size_m
        uc, vc = np.clip(2 / W * x - 1, -1, 1), np.clip(2 / H * y - 1, -1, 1)
        return self.sag_mm[0] * 1e-3 * (1 - uc * uc) + self.sag_mm[1] * 1e-3 * (1 - vc * vc)

    def points(self, xy: np.ndarray) -> np.ndarray:
        """Board points ``xy`` (N, 2) or (N, 3) (z ignored) on the surface: (N, 3) float64."""
        xy = np.asarray(xy, dtype=np.float64)
        out = np.zeros((len(xy), 3))
        out[:, :2] = xy[:, :2]
        if not self.flat:
            out[:, 2] = self.height_m(out[:, 0], out[:, 1])
        return out

    def ray_offset(self, x0: np.ndarray, y0: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                   dz: np.ndarray, max_steps: int = 16) -> np.ndarray:
        """Distance ``mu`` along rays ``d`` (board frame, ``dz > 0``: rays that hit the plane z = 0
        from the camera's side) from their hit ``(x0, y0, 0)`` to the surface:
        ``mu dz = z(x0 + mu dx, y0 + mu dy)``.

        Newton's method from ``mu = 0``, in the inputs' dtype, in the board's normalised
        coordinates ``u, v`` (linear in ``mu``). The sag is millimetres and its slope ~1e-2:
        inside the board the steps shrink quadratically (3e-3, 1e-5, 1e-12 m, ...), across the
        clamp's kink at the edges still by about the slope each. The iteration stops when the
        largest step is below an ulp of the board's size (it no longer moves a board
        coordinate) or no longer halves (the rounding floor, ~1e-9 m in float32). Solving for
        the small offset, not the whole distance along the ray, keeps float32 that precise.
        """
        mu = np.zeros(np.broadcast_shapes(np.shape(x0), np.shape(dz)), dtype=np.result_type(x0, dz))
        if self.flat:
            return mu
        W, H = self.size_m
        sx, sy = self.sag_mm[0] * 1e-3, self.sag_mm[1] * 1e-3
        u0, v0 = 2 / W * x0 - 1, 2 / H * y0 - 1
        du, dv = 2 / W * dx, 2 / H * dy  # d(u, v) / d mu
        tol = float(np.finfo(mu.dtype).eps) * max(W, H)
        last = np.inf
        for _ in range(max_steps):
            u, v = u0 + mu * du, v0 + mu * dv
            uc, vc = np.clip(u, -1, 1), np.clip(v, -1, 1)
            g = mu * dz - (sx + sy) + sx * uc * uc + sy * vc * vc  # mu dz - z
            # dg/dmu = dz - dz/dmu; the clamped parts are flat (no slope)
            slope = dz + (2 * sx) * (uc * (uc == u)) * du + (2 * sy) * (vc * (vc == v)) * dv
            step = g / slope
            mu -= step
            biggest = float(np.abs(step).max(initial=0.0))
            if biggest <= tol or biggest > 0.5 * last:
                break
            last = biggest
        return mu


def true_board_points(target: TargetSpec, sag_mm: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The true 3-D corners (N, 3) of ``target`` as rendered with ``sag_mm`` (board coordinates,
    metres, index = corner id): ``target.corner_points_m()`` lifted onto :class:`BoardSag`.

    Every consumer of true corners (projected truth, scores) takes them from here, with the
    capture's :func:`truth_board_sag_mm`; a flat board gives ``corner_points_m()`` unchanged.
    """
    return BoardSag(target.size_m, sag_mm).points(target.corner_points_m())


def truth_board_sag_mm(data: dict[str, Any]) -> tuple[float, float]:
    """The board sag ``(x, y)`` mm of parsed ``ground_truth.yaml`` (files from before the
    option have none: a flat board)."""
    value = data.get("board_sag_mm", [0.0, 0.0])
    if not (isinstance(value, list) and len(value) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in value)):
        raise SchemaError(f"ground_truth.yaml: board_sag_mm must be 2 finite numbers, not {value!r}")
    return float(value[0]), float(value[1])


def _random_shapes(rng: np.random.Generator, shape: tuple[int, int], texel_m: float,
                   size_range_m: tuple[float, float], coverage: float) -> np.ndarray:
    """A grey image of random filled shapes of log-uniform size: texture for SIFT at all scales."""
    h, w = shape
    img = np.full((h, w), 0.5, dtype=np.float32)
    lo, hi = np.log(size_range_m[0] / texel_m), np.log(size_range_m[1] / texel_m)
    # expected shape area (in texel^2) for log-uniform size s: E[s^2]
    mean_area = (np.exp(2 * hi) - np.exp(2 * lo)) / (2 * (hi - lo))
    n = int(coverage * h * w / mean_area) + 1
    sizes = np.exp(rng.uniform(lo, hi, n))
    order = np.argsort(-sizes)  # big shapes first, small ones on top
    sizes = sizes[order]
    xs = rng.uniform(0, w, n)
    ys = rng.uniform(0, h, n)
    vals = rng.uniform(0.05, 0.95, n)
    kinds = rng.integers(0, 4, n)
    angles = rng.uniform(0, 180, n)
    aspect = rng.uniform(0.3, 1.0, n)
    for i in range(n):
        s = float(sizes[i])
        c = (int(xs[i]), int(ys[i]))
        val = float(vals[i])
        kind = int(kinds[i])
        if kind == 0:
            cv2.circle(img, c, max(1, int(s / 2)), val, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (max(1, int(s / 2)), max(1, int(s * aspect[i] / 2)))
            cv2.ellipse(img, c, axes, float(angles[i]), 0, 360, val, -1, cv2.LINE_AA)
        elif kind == 2:
            box = ((float(xs[i]), float(ys[i])), (s, s * float(aspect[i])), float(angles[i]))
            pts = cv2.boxPoints(box).astype(np.int32)
            cv2.fillConvexPoly(img, pts, val, cv2.LINE_AA)
        else:
            k = rng.integers(3, 7)
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = s / 2 * rng.uniform(0.4, 1.0, k)
            pts = np.stack([xs[i] + rad * np.cos(ang), ys[i] + rad * np.sin(ang)], 1)
            cv2.fillPoly(img, [pts.astype(np.int32)], val, cv2.LINE_AA)
    return img


@dataclass(frozen=True, eq=False)
class SceneTexture:
    """A facade texture: a fine layer over the narrow camera's view, a coarse one around it."""

    fine: MipTexture
    coarse: MipTexture
    fine_half_extent_m: tuple[float, float]
    blend_m: float

    def sample(self, u: np.ndarray, v: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        a = self.fine.sample(u, v, footprint_m)
        b = self.coarse.sample(u, v, footprint_m)
        hx, hy = self.fine_half_extent_m
        wx = np.clip((hx - np.abs(u)) / self.blend_m, 0.0, 1.0)
        wy = np.clip((hy - np.abs(v)) / self.blend_m, 0.0, 1.0)
        w = (wx * wy)[..., None]
        return w * a + (1 - w) * b


def _periodic_cover(edges: np.ndarray, centre: float, width: float, pitch: float) -> np.ndarray:
    """Fraction of each cell ``[edges[i], edges[i + 1]]`` covered by the intervals
    ``centre + k * pitch +- width / 2`` (all integers k): an exact box filter."""

    def covered_up_to(x: np.ndarray) -> np.ndarray:  # measure of the covered set below x, + const
        y = x - (centre - width / 2)
        n = np.floor(y / pitch)
        return n * width + np.clip(y - n * pitch, 0.0, width)

    return np.diff(covered_up_to(edges)) / np.diff(edges)


@dataclass(frozen=True)
class FacadeGrid:
    """A regular grid of identical windows on the scene plane (plane metres, +v down).

    Each window: a light frame around dark glass (darker at the top, the same gradient in every
    window), a vertical mullion, a transom and a sill. ``centre_m`` is the centre of one window's
    glass; the others follow at ``pitch_m``. The wall between windows keeps its random texture.
    """

    centre_m: tuple[float, float]
    pitch_m: tuple[float, float] = (3.0, 3.5)
    window_m: tuple[float, float] = (1.2, 1.5)
    frame_m: float = 0.10
    mullion_m: float = 0.07
    frame_value: float = 0.88
    glass_values: tuple[float, float] = (0.07, 0.20)  # top, bottom

    def paint(self, img: np.ndarray, texel_m: float, origin_m: tuple[float, float]) -> None:
        """Paint the windows in place on ``img`` whose texel (0, 0) starts at ``origin_m``."""
        h, w = img.shape
        eu = origin_m[0] + np.arange(w + 1) * texel_m
        ev = origin_m[1] + np.arange(h + 1) * texel_m
        (cu, cv), (pu, pv) = self.centre_m, self.pitch_m
        ww, wh = self.window_m
        f = self.frame_m
        # local v of the texel centres within their window row: 0 at the top of the glass, 1 at its bottom
        vc = 0.5 * (ev[:-1] + ev[1:])
        local = np.mod(vc - cv + pv / 2, pv) - pv / 2
        glass = self.glass_values[0] + (self.glass_values[1] - self.glass_values[0]) * np.clip(
            local / wh + 0.5, 0.0, 1.0)
        transom_v = cv - wh / 2 + 0.3 * wh
        # (centre u, width u, centre v, width v, value): painted in this order
        parts = [
            (cu, ww + 2 * f, cv, wh + 2 * f, self.frame_value),
            (cu, ww, cv, wh, glass[:, None]),
            (cu, self.mullion_m, cv, wh, self.frame_value),
            (cu, ww, transom_v, self.mullion_m, self.frame_value),
            (cu, ww + 0.3, cv + wh / 2 + f + 0.04, 0.08, 0.75),
        ]
        for pcu, pwu, pcv, pwv, value in parts:
            cov = (_periodic_cover(ev, pcv, pwv, pv)[:, None]
                   * _periodic_cover(eu, pcu, pwu, pu)[None, :]).astype(np.float32)
            img *= 1.0 - cov
            img += cov * np.asarray(value, dtype=np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": "scene plane (narrow x, y at z = scene_plane.distance_m), metres",
            "window_centre_m": [float(v) for v in self.centre_m],
            "pitch_m": [float(v) for v in self.pitch_m],
            "window_m": [float(v) for v in self.window_m],
            "frame_m": float(self.frame_m),
        }


def scene_texture(rng: np.random.Generator, rig: RigTruth, depth_m: float,
                  fine_px: int = 4800, facade: FacadeGrid | None = None) -> SceneTexture:
    """Random multi-scale texture on the plane z = depth_m of the narrow camera.

    ``facade`` paints its window grid over both layers (same plane positions, so both cameras
    see the same windows); it draws no random numbers from ``rng``.
    """
    cam = rig.narrow
    corners = np.array([[-0.5, -0.5], [cam.width - 0.5, cam.height - 0.5]])
    xy = cam.normalized_from_ideal(cam.undistort_points(corners))
    half = np.abs(xy).max(axis=0) * depth_m * 1.3 + 0.5
    blend = 0.04 * float(half[0])
    texel = 2 * float(half[0]) / fine_px
    fine_shape = (int(np.ceil(2 * half[1] / texel)), fine_px)
    fine = _random_shapes(rng, fine_shape, texel, (6 * texel, 0.08 * half[0]), coverage=2.5)
    fine_origin = (-fine_px * texel / 2, -fine_shape[0] * texel / 2)
    if facade is not None:
        facade.paint(fine, texel, fine_origin)
    fine = cv2.GaussianBlur(fine, (0, 0), 0.7)
    coarse_half = depth_m * 6.0  # rays out to ~80 deg off the axis
    coarse_px = 4096
    ctexel = 2 * coarse_half / coarse_px
    coarse = _random_shapes(rng, (coarse_px, coarse_px), ctexel, (4 * ctexel, 0.012 * coarse_half),
                            coverage=2.5)
    if facade is not None:
        facade.paint(coarse, ctexel, (-coarse_half, -coarse_half))
    coarse = cv2.GaussianBlur(coarse, (0, 0), 0.7)
    return SceneTexture(
        MipTexture.from_image(fine, texel, fine_origin),
        MipTexture.from_image(coarse, ctexel, (-coarse_half, -coarse_half)),
        (float(half[0]), float(half[1])),
        blend,
    )


@dataclass(frozen=True, eq=False)
class Pole:
    """A textured vertical strip in front of the scene plane, facing the narrow camera.

    In the narrow frame it is the rectangle ``z = depth_m``, ``|x - centre_x_m| <= width_m / 2``,
    ``y_range_m[0] <= y <= y_range_m[1]``. Its texture's plane frame is the narrow frame moved
    to ``(centre_x_m, 0, depth_m)``: texture ``u = x - centre_x_m``, ``v = y``.
    """

    centre_x_m: float
    depth_m: float
    width_m: float
    y_range_m: tuple[float, float]
    texture: MipTexture

    @property
    def narrow_from_plane(self) -> Pose:
        return np.eye(3), np.array([self.centre_x_m, 0.0, self.depth_m])

    def to_dict(self, scene: str) -> dict[str, Any]:
        x0, x1 = self.centre_x_m - self.width_m / 2, self.centre_x_m + self.width_m / 2
        return {
            "type": "pole",
            "scene": scene,
            "frame": "narrow",
            "shape": "rectangle z = depth_m, x_range_m[0] <= x <= x_range_m[1], "
                     "y_range_m[0] <= y <= y_range_m[1] (narrow frame, metres, +y down)",
            "normal_narrow": [0.0, 0.0, 1.0],
            "depth_m": float(self.depth_m),
            "centre_x_m": float(self.centre_x_m),
            "width_m": float(self.width_m),
            "x_range_m": [float(x0), float(x1)],
            "y_range_m": [float(v) for v in self.y_range_m],
        }


def make_pole(rng: np.random.Generator, scene_depth_m: float, width_m: float = 0.4,
              texel_m: float = 0.0025) -> Pole:
    """A 0.4 m pole at 8-10 m depth (capped at 0.6 of the scene depth), 1-2.5 m left or right of
    the narrow axis (inside the narrow image), from 12 m above to 12 m below the axis."""
    depth = min(float(rng.uniform(8.0, 10.0)), 0.6 * scene_depth_m)
    x = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 2.5)) * depth / 9.0
    y0, y1 = -12.0, 12.0
    cols = round(width_m / texel_m)
    rows = round((y1 - y0) / texel_m)
    img = _random_shapes(rng, (rows, cols), texel_m, (4 * texel_m, 0.12), coverage=2.5)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    tex = MipTexture.from_image(img, texel_m, (-width_m / 2, y0))
    return Pole(x, depth, width_m, (y0, y1), tex)


@dataclass(frozen=True)
class SceneLighting:
    """Lighting of one scene pair, from ``SimOptions.scene_lighting`` (``strength``).

    Illumination on the plane (and the pole), at narrow-frame ``(x, y)``:
    ``L = 1 - amplitude * (1 + tanh((direction . (x, y) - offset_m) / width_m))``, a smooth
    falloff from 1 to ``1 - 2 amplitude``. The wide camera adds ``wide_offset_dn`` (veiling glare,
    after the gain) and applies the tone curve ``255 (x / 255) ** wide_gamma`` (after the noise,
    before the quantisation).
    """

    strength: float
    amplitude: float
    direction: tuple[float, float]
    offset_m: float
    width_m: float
    wide_gamma: float
    wide_offset_dn: float

    @classmethod
    def draw(cls, rng: np.random.Generator, strength: float, scene_depth_m: float) -> SceneLighting:
        phi = float(rng.uniform(0.0, 2 * np.pi))
        width = 0.6 * scene_depth_m
        return cls(
            strength=float(strength),
            amplitude=0.2 * strength,
            direction=(float(np.cos(phi)), float(np.sin(phi))),
            offset_m=float(rng.uniform(-0.3, 0.3)) * width,
            width_m=width,
            wide_gamma=1.0 - strength * float(rng.uniform(0.15, 0.3)),
            wide_offset_dn=strength * float(rng.uniform(8.0, 16.0)),
        )

    def illumination(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = (self.direction[0] * x + self.direction[1] * y - self.offset_m) / self.width_m
        return (1.0 - self.amplitude * (1.0 + np.tanh(s))).astype(np.float32)

    def lit(self, sampler: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
            x_offset_m: float = 0.0) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """``sampler`` with its intensity (channel 0) scaled by the illumination; the sampler's
        plane coordinates are narrow ``(x - x_offset_m, y)``."""

        def sample(u: np.ndarray, v: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
            out = sampler(u, v, footprint_m)
            out[..., 0] *= self.illumination(u + np.float32(x_offset_m), v)
            return out

        return sample

    def to_dict(self) -> dict[str, Any]:
        return {
            "strength": self.strength,
            "illumination": "1 - amplitude * (1 + tanh((direction . (x, y) - offset_m) / width_m)), "
                            "narrow-frame x, y in metres",
            "amplitude": self.amplitude,
            "direction": list(self.direction),
            "offset_m": self.offset_m,
            "width_m": self.width_m,
            "wide_gamma": self.wide_gamma,
            "wide_offset_dn": self.wide_offset_dn,
        }


# --------------------------------------------------------------------- rendering
@dataclass(frozen=True)
class SensorOptions:
    """What a real sensor adds. Noise in 8-bit digital numbers at mid-grey."""

    noise_dn: float = 1.5
    blur_px: float = 0.6
    gain: float = 1.0
    vignetting: float = 0.25
    jpeg_quality: int = 92  # 0 writes PNG
    offset_dn: float = 0.0  # veiling glare added after the gain
    gamma: float = 1.0  # tone curve 255 (x / 255) ** gamma after the noise


class RayGrid:
    """Unit rays of every sub-pixel sample of one camera, computed once and reused per view."""

    def __init__(self, camera: CameraModel, supersample: int) -> None:
        s = supersample
        self.camera = camera
        self.s = s
        offsets = (np.arange(s) + 0.5) / s - 0.5
        xs = (np.arange(camera.width)[:, None] + offsets[None, :]).ravel()
        ys = (np.arange(camera.height)[:, None] + offsets[None, :]).ravel()
        self.rays = np.empty((ys.size, xs.size, 3), dtype=np.float32)  # (H*s, W*s, 3)
        block = max(1, 400_000 // xs.size)  # blocks of rows keep the float64 temporaries small
        for r0 in range(0, ys.size, block):
            gx, gy = np.meshgrid(xs, ys[r0:r0 + block])
            pix = np.stack([gx.ravel(), gy.ravel()], axis=1)
            self.rays[r0:r0 + block] = camera.unproject(pix).reshape((*gy.shape, 3))
        self.rays.flags.writeable = False  # shared by every view and capture of this camera


_GRIDS: dict[tuple[Any, ...], RayGrid] = {}  # the last rig's two grids (100 MB each at 1080p, s = 2)


def ray_grid(camera: CameraModel, supersample: int) -> RayGrid:
    """The :class:`RayGrid` of ``camera``, reused across captures of one rig (the same rig is
    rendered again and again by the tests and benchmarks; a grid is ~14 s of Newton steps at
    1080p and s = 2)."""
    key = (camera.model, camera.width, camera.height, camera.camera_matrix.tobytes(),
           camera.distortion.tobytes(), supersample)
    grid = _GRIDS.get(key)
    if grid is None:
        if len(_GRIDS) >= 2:
            _GRIDS.pop(next(iter(_GRIDS)))
        grid = _GRIDS[key] = RayGrid(camera, supersample)
    return grid


Sampler = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
PlaneLayer = tuple[Pose, Sampler, "tuple[float, float, float, float] | None"]  # plane_from_cam, ...


def _render_plane(grid: RayGrid, plane_from_cam: Pose, sampler: Sampler, background: np.ndarray,
                  extent_m: tuple[float, float, float, float] | None = None,
                  sag: BoardSag | None = None) -> np.ndarray:
    """Average irradiance per pixel (H, W) float32 of the textured plane z = 0 of the plane frame.

    ``extent_m = (u0, v0, u1, v1)`` bounds the texture on the plane, when it has bounds; rays
    outside it see ``background``. With ``sag`` the surface is the sagging board instead.
    """
    tex, _ = _sample_plane(grid, plane_from_cam, sampler, extent_m, sag=sag)
    return _composite_background(grid, tex, background)


def _render_planes(grid: RayGrid, layers: list[PlaneLayer], background: np.ndarray) -> np.ndarray:
    """Like ``_render_plane`` for several textured planes ``(plane_from_cam, sampler, extent_m)``.

    Per sample, the planes are composited front to back in the order of their hit distance along
    the ray (a z-buffer that keeps the texture coverage as alpha, so bounded planes keep their
    anti-aliased edges), then over the background. One layer is exactly ``_render_plane``.
    """
    if len(layers) == 1:
        return _render_plane(grid, layers[0][0], layers[0][1], background, layers[0][2])
    texs, lams = [], []
    for plane_from_cam, sampler, extent_m in layers:
        # bounded planes (objects) may be narrow in the image: a finer coarse pass
        tex, lam = _sample_plane(grid, plane_from_cam, sampler, extent_m, coarse_step=2,
                                 with_depth=True)
        texs.append(tex)
        lams.append(lam)
    # rank of each layer per sample (a stable sort by distance; int8 keeps memory small)
    ranks = []
    for i, lam_i in enumerate(lams):
        rank = np.zeros(lam_i.shape, dtype=np.int8)
        for j, lam_j in enumerate(lams):
            if j != i:
                rank += (lam_j < lam_i) | ((lam_j == lam_i) & (j < i))
        ranks.append(rank)
    del lams
    acc = np.zeros_like(texs[0])
    for r in range(len(layers)):
        layer = np.zeros_like(acc)
        for rank, tex in zip(ranks, texs, strict=True):
            sel = rank == r
            layer[sel] = tex[sel]
        # premultiplied "over": C = C_front + (1 - alpha_front) C_back, alpha likewise
        acc = acc + (1.0 - np.clip(acc[..., 1:2], 0.0, 1.0)) * layer
    return _composite_background(grid, acc, background)


def _composite_background(grid: RayGrid, tex: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Premultiplied (value, coverage) per sample over the background, averaged per pixel."""
    bg = cv2.resize(background, (tex.shape[1], tex.shape[0]), interpolation=cv2.INTER_LINEAR)
    value = tex[..., 0] + bg * (1.0 - np.clip(tex[..., 1], 0.0, 1.0))
    s = grid.s
    h, w = grid.camera.height, grid.camera.width
    return value.reshape(h, s, w, s).mean(axis=(1, 3))


def _sample_plane(grid: RayGrid, plane_from_cam: Pose, sampler: Sampler,
                  extent_m: tuple[float, float, float, float] | None = None, coarse_step: int = 8,
                  with_depth: bool = False, sag: BoardSag | None = None
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """Premultiplied texture (value, coverage) per sample (H*s, W*s, 2) of the plane z = 0 of
    the plane frame, and with ``with_depth`` the distance along each ray to the plane (inf where
    the ray misses it or its extent). ``coarse_step``: sampling of the extent pre-pass; a
    bounded texture must be at least this many samples wide in the image to be found.

    ``sag``: the surface is that sagging board, not the plane. Each ray's plane hit moves along
    the ray onto it (:meth:`BoardSag.ray_offset`) and the texture is read at the surface point's
    (x, y); the extent test and the mip footprint stay the plane's (millimetres off it).
    """
    R, t = plane_from_cam
    o = t.astype(np.float32)  # camera centre in the plane frame
    # hit test on the ray z components first, then work only inside the hit bounding box
    dz = grid.rays @ R[2].astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -o[2] / dz
    hit = np.isfinite(lam) & (lam > 0)
    if extent_m is not None:
        # coarse pass (every 8th sample by default) to find where the texture itself is hit
        step = coarse_step
        dc = grid.rays[::step, ::step] @ R[:2].T.astype(np.float32)
        lc = np.where(hit[::step, ::step], lam[::step, ::step], np.nan)
        uc, vc = o[0] + lc * dc[..., 0], o[1] + lc * dc[..., 1]
        with np.errstate(invalid="ignore"):
            inside = (uc > extent_m[0]) & (uc < extent_m[2]) & (vc > extent_m[1]) & (
                vc < extent_m[3])
        grown = cv2.dilate(inside.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        mask = np.repeat(np.repeat(grown, step, axis=0), step, axis=1)
        hit &= mask[: hit.shape[0], : hit.shape[1]]
    tex = np.zeros((*hit.shape, 2), dtype=np.float32)
    rows, cols = np.nonzero(hit.any(axis=1))[0], np.nonzero(hit.any(axis=0))[0]
    if rows.size:
        # one sample of margin so that the footprint gradients see the edge
        r0, r1 = max(rows[0] - 1, 0), min(rows[-1] + 2, hit.shape[0])
        c0, c1 = max(cols[0] - 1, 0), min(cols[-1] + 2, hit.shape[1])
        d = grid.rays[r0:r1, c0:c1] @ R[:2].T.astype(np.float32)
        h = hit[r0:r1, c0:c1]
        lam_c = np.where(h, lam[r0:r1, c0:c1], 0.0).astype(np.float32)
        u = o[0] + lam_c * d[..., 0]
        v = o[1] + lam_c * d[..., 1]
        # footprint of one sample on the plane: sqrt of the area spanned by neighbouring samples
        du_y, du_x = np.gradient(u)
        dv_y, dv_x = np.gradient(v)
        footprint = np.sqrt(np.abs(du_x * dv_y - du_y * dv_x))
        footprint = np.where(h, footprint, np.median(footprint[h]))
        u = np.where(h, u, np.float32(1e9))
        v = np.where(h, v, np.float32(1e9))
        if sag is not None:  # on the hit samples only (contiguous copies: 2x faster)
            dx, dy = d[..., 0][h], d[..., 1][h]
            mu = sag.ray_offset(u[h], v[h], dx, dy, dz[r0:r1, c0:c1][h])
            u[h] += mu * dx
            v[h] += mu * dy
            lam[r0:r1, c0:c1][h] += mu
        tex[r0:r1, c0:c1] = sampler(u, v, footprint)
    if not with_depth:
        return tex, None
    return tex, np.where(hit, lam, np.float32(np.inf)).astype(np.float32)


def _sensor(irradiance: np.ndarray, camera: CameraModel, opt: SensorOptions,
            rng: np.random.Generator) -> np.ndarray:
    """Vignetting, gain, (glare offset), blur, noise, (tone curve), quantisation -> uint8 image."""
    h, w = irradiance.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rho2 = ((xx - camera.cx) ** 2 + (yy - camera.cy) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    img = irradiance * (1.0 - opt.vignetting * rho2) * opt.gain * 255.0
    if opt.offset_dn != 0:
        img = img + np.float32(opt.offset_dn)
    if opt.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), opt.blur_px)
    if opt.noise_dn > 0:
        # shot noise grows with signal (variance ~ signal), read noise is constant
        sigma = opt.noise_dn * np.sqrt(0.3 + 0.7 * np.clip(img, 0, 255) / 128.0)
        img = img + sigma * rng.standard_normal(img.shape).astype(np.float32)
    if opt.gamma != 1:
        img = 255.0 * (np.clip(img, 0, 255) / np.float32(255.0)) ** np.float32(opt.gamma)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _background(rng: np.random.Generator, mean: float) -> np.ndarray:
    """A smooth, low-contrast wall behind the board (coarse noise, upsampled per image)."""
    small = rng.uniform(-1, 1, (9, 16)).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), 1.0)
    return (mean + 0.12 * small).astype(np.float32)


# ------------------------------------------------------------------- board poses
def _look_rotation(forward: np.ndarray, rng: np.random.Generator, roll_deg: float) -> np.ndarray:
    """cam_from_board rotation whose board z axis points along ``forward`` (away from camera)."""
    z = forward / np.linalg.norm(forward)
    up = np.array([0.0, 1.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    roll = rotation_from_rotvec(np.array([0.0, 0.0, np.radians(rng.uniform(-roll_deg, roll_deg))]))[0]
    return R @ roll


def board_poses(rig: RigTruth, spec: TargetSpec, n: int, rng: np.random.Generator,
                max_tilt_deg: float = 45.0, facing: str = "camera") -> list[tuple[str, Pose]]:
    """Board poses (narrow_from_board) that cover both images, corners included.

    Views alternate between the cameras they are aimed at; each aims the board centre at a
    stratified position of that camera's image (a 4 x 3 grid plus the four corners, jittered),
    at a distance giving 35-95% image-width fill, facing the camera (``facing="camera"``) or
    parallel to its image plane (``"axis"``), then tilted 10 (or ``max_tilt_deg`` if less) to
    ``max_tilt_deg`` degrees about a random in-plane axis (tilt makes the focal length
    observable; Zhang 2000, sec. 3.3). ``facing="axis"`` with ``max_tilt_deg=0`` gives head-on
    views, the degenerate capture.
    """
    w_m, h_m = spec.size_m
    centre_b = np.array([w_m / 2, h_m / 2, 0.0])
    cells = [((i + 0.5) / 4, (j + 0.5) / 3) for j in range(3) for i in range(4)]
    cells += [(0.06, 0.08), (0.94, 0.08), (0.06, 0.92), (0.94, 0.92)]
    poses: list[tuple[str, Pose]] = []
    per_cam = {"narrow": 0, "wide": 0}
    R_wn, t_wn = rig.R_wide_from_narrow, rig.t_wide_from_narrow_m
    for k in range(n):
        aim = "wide" if k % 2 == 0 else "narrow"
        cam = rig.camera(aim)
        for _attempt in range(50):
            fx, fy = cells[(per_cam[aim] * 5 + _attempt) % len(cells)]
            px = np.array([[
                np.clip(fx + rng.uniform(-0.06, 0.06), 0.02, 0.98) * cam.width,
                np.clip(fy + rng.uniform(-0.08, 0.08), 0.03, 0.97) * cam.height,
            ]])
            ray = cam.unproject(px)[0]
            fill = rng.uniform(0.35, 0.95)
            # distance from the local focal length along the ray: width fill in pixels
            dist = w_m * cam.fx / (fill * cam.width)
            if aim == "wide":
                dist *= np.clip(ray[2], 0.45, 1.0) ** 0.5
            forward = ray if facing == "camera" else np.array([0.0, 0.0, 1.0])
            R_face = _look_rotation(forward, rng, roll_deg=25.0)
            tilt = np.radians(rng.uniform(min(10.0, max_tilt_deg), max_tilt_deg))
            phi = rng.uniform(0, 2 * np.pi)
            R_tilt = rotation_from_rotvec(tilt * np.array([np.cos(phi), np.sin(phi), 0.0]))[0]
            R_cb = R_face @ R_tilt
            t_cb = dist * ray - R_cb @ centre_b
            # the pose in the narrow frame
            if aim == "wide":
                R_nb, t_nb = R_wn.T @ R_cb, R_wn.T @ (t_cb - t_wn)
            else:
                R_nb, t_nb = R_cb, t_cb
            corners_b = np.array([[0, 0, 0], [w_m, 0, 0], [0, h_m, 0], [w_m, h_m, 0.0]])
            z_aim = (corners_b @ R_cb.T + t_cb)[:, 2]
            normal_cam = R_cb[:, 2]
            # the printed side must face the camera and the whole board be in front of it
            if z_aim.min() > 0.12 and normal_cam @ (R_cb @ centre_b + t_cb) > 0:
                break
        per_cam[aim] += 1
        poses.append((aim, (R_nb, t_nb)))
    return poses


# ------------------------------------------------------------------------- driver
@dataclass(frozen=True)
class SimOptions:
    """What ``simulate`` renders."""

    seed: int = 0
    n_boards: int = 30
    n_scenes: int = 3
    scene_depth_m: float = 25.0
    supersample: int = 3
    noise_dn: float = 1.5
    blur_px: float = 0.6
    exposure_ratio: float = 0.8  # wide gain relative to narrow
    vignetting: float = 0.25
    jpeg_quality: int = 92  # 0 writes PNG
    wide_model: str = "opencv-fisheye"
    strong_distortion: bool = False
    # lenses outside the calibrator's families (see make_rig): the narrow lens's coefficients
    # (4, 5, 8, 12 or 14, OpenCV's order; empty: drawn), the wide fisheye's decentring
    narrow_distortion: tuple[float, ...] = ()
    wide_tangential: tuple[float, float] = (0.0, 0.0)
    wide_thin_prism: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # a board that is not flat: BoardSag's two parabolas (x, y), mm; (0, 0) renders the plane
    board_sag_mm: tuple[float, float] = (0.0, 0.0)
    max_tilt_deg: float = 45.0
    board_facing: str = "camera"  # or "axis": boards parallel to the image plane before the tilt
    # harder scene pairs (all off by default; off, the images are exactly the plain scene's)
    scene_facade: bool = False  # a grid of identical windows painted on the scene plane
    scene_pole: bool = False  # a textured vertical pole at 8-10 m, in front of the scene plane
    scene_lighting: float = 0.0  # illumination gradient + wide tone curve/offset; 1 = strong
    # the rig: drawn from ``rig_seed`` (default: ``seed``), so that captures of one rig can
    # differ in poses and noise; the wide camera can be turned about its own centre by a
    # rotation vector in degrees (a knocked camera, for validation tests)
    rig_seed: int | None = None
    wide_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        checks = [
            # numpy's generators take non-negative seeds only
            (_seed_ok(self.seed), f"seed must be a non-negative integer, not {self.seed!r}"),
            (self.rig_seed is None or _seed_ok(self.rig_seed),
             f"rig_seed must be a non-negative integer, not {self.rig_seed!r}"),
            (self.n_boards >= 0, "n_boards must be >= 0"),
            (self.n_scenes >= 0, "n_scenes must be >= 0"),
            (self.scene_depth_m > 0, "scene_depth_m must be positive"),
            (1 <= self.supersample <= 8, "supersample must be in 1..8"),
            (self.noise_dn >= 0 and self.blur_px >= 0, "noise and blur must be >= 0"),
            (self.exposure_ratio > 0, "exposure_ratio must be positive"),
            (0 <= self.vignetting < 1, "vignetting must be in [0, 1)"),
            (self.jpeg_quality == 0 or 1 <= self.jpeg_quality <= 100,
             "jpeg_quality must be 0 (PNG) or 1..100"),
            (_finite(self.narrow_distortion) and len(self.narrow_distortion) in (0, *_NARROW_MODELS),
             "narrow_distortion must be 4, 5, 8, 12 or 14 finite coefficients (OpenCV's order), "
             f"not {self.narrow_distortion!r}"),
            (_finite(self.wide_tangential) and len(self.wide_tangential) == 2,
             f"wide_tangential must be 2 finite numbers (p1, p2), not {self.wide_tangential!r}"),
            (_finite(self.wide_thin_prism) and len(self.wide_thin_prism) == 4,
             f"wide_thin_prism must be 4 finite numbers (s1..s4), not {self.wide_thin_prism!r}"),
            (_finite(self.board_sag_mm) and len(self.board_sag_mm) == 2
             and all(abs(v) <= MAX_BOARD_SAG_MM for v in self.board_sag_mm),
             f"board_sag_mm must be 2 finite numbers (x, y) of at most {MAX_BOARD_SAG_MM:g} mm, "
             f"not {self.board_sag_mm!r}"),
            (0 <= self.max_tilt_deg <= 70, "max_tilt_deg must be in [0, 70]"),
            (self.board_facing in ("camera", "axis"),
             f"board_facing must be 'camera' or 'axis', not {self.board_facing!r}"),
            (len(self.wide_rotation_deg) == 3 and all(
                isinstance(v, (int, float)) and np.isfinite(v) for v in self.wide_rotation_deg),
             f"wide_rotation_deg must be 3 finite numbers, not {self.wide_rotation_deg!r}"),
            (isinstance(self.scene_facade, (bool, np.bool_)),
             f"scene_facade must be true or false, not {self.scene_facade!r}"),
            (isinstance(self.scene_pole, (bool, np.bool_)),
             f"scene_pole must be true or false, not {self.scene_pole!r}"),
            (isinstance(self.scene_lighting, (int, float)) and not isinstance(self.scene_lighting, bool)
             and 0 <= self.scene_lighting <= 2,
             f"scene_lighting must be a number in [0, 2] (0 = off, 1 = strong), not {self.scene_lighting!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise DualcamError(f"simulate: {message}")


def _seed_ok(seed: Any) -> bool:
    return isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0


def _finite(values: Any) -> bool:
    """A tuple of finite real numbers (no bools)."""
    return isinstance(values, tuple) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in values)


DEFAULT_TARGET = CharucoSpec(14, 10, 0.05, 0.037, "DICT_5X5_250")
# seeds of the optional scene effects' generators: default_rng([seed, stream, scene index])
_FACADE_STREAM, _POLE_STREAM, _LIGHTING_STREAM = 0xFACADE, 0x901E, 0x11647


def _pose_dict(pose: Pose) -> dict[str, Any]:
    R, t = pose
    return {"R": [[float(v) for v in row] for row in R], "t_m": [float(v) for v in t]}


def render_capture(
    opt: SimOptions,
    target: TargetSpec = DEFAULT_TARGET,
    rig: RigTruth | None = None,
    name: str = "dualcam-sim",
) -> Iterator[tuple[str, Any]]:
    """Render a capture, yielding ``(relative_path, content)`` items one by one.

    ``content`` is a uint8 image for image paths and plain data for ``rig.yaml`` and
    ``ground_truth.yaml`` (yielded last). The caller writes them; yielding keeps memory flat and
    lets it show progress. ``len`` of the work is ``2 * (n_boards + n_scenes)`` images.
    """
    if rig is None:
        rig = make_rig(opt.seed if opt.rig_seed is None else opt.rig_seed,
                       wide_model=opt.wide_model, strong_distortion=opt.strong_distortion,
                       narrow_distortion=opt.narrow_distortion, wide_tangential=opt.wide_tangential,
                       wide_thin_prism=opt.wide_thin_prism)
        rig = turn_wide(rig, opt.wide_rotation_deg)
    rng = np.random.default_rng([opt.seed, 0xB0A2D])
    ext = ".png" if opt.jpeg_quality == 0 else ".jpg"
    grids = {cam: ray_grid(rig.camera(cam), opt.supersample) for cam in ("narrow", "wide")
             if opt.n_boards or opt.n_scenes}  # no images: no rays (seconds at 1080p)
    sensors = {
        "narrow": SensorOptions(opt.noise_dn, opt.blur_px, 1.0, opt.vignetting, opt.jpeg_quality),
        "wide": SensorOptions(opt.noise_dn, opt.blur_px, opt.exposure_ratio, opt.vignetting,
                              opt.jpeg_quality),
    }
    truth_boards: dict[str, Any] = {}
    if opt.n_boards:
        tex = board_texture(target)
        sag = BoardSag(target.size_m, opt.board_sag_mm)
        surface = None if sag.flat else sag  # the flat board takes the plane's path, unchanged
        poses = board_poses(rig, target, opt.n_boards, rng, opt.max_tilt_deg, opt.board_facing)
        for k, (aim, pose_n) in enumerate(poses):
            stem = f"{k:04d}"
            entry: dict[str, Any] = {"aimed_at": aim}
            bg_mean = float(rng.uniform(0.3, 0.6))
            for cam in ("narrow", "wide"):
                pose = pose_n if cam == "narrow" else rig.wide_from_narrow(pose_n)
                entry[f"{cam}_from_board"] = _pose_dict(pose)
                R, t = pose
                plane_from_cam = (R.T, -R.T @ t)
                irr = _render_plane(grids[cam], plane_from_cam, tex.sample,
                                    _background(rng, bg_mean), tex.extent_m, surface)
                yield f"boards/{cam}/{stem}{ext}", _sensor(irr, rig.camera(cam), sensors[cam], rng)
            truth_boards[stem] = entry
    normal = np.array([0.0, 0.0, 1.0])
    scene_objects: list[dict[str, Any]] = []
    scene_appearance: dict[str, Any] = {}
    for k in range(opt.n_scenes):
        stem = f"{k:04d}"
        # the optional effects draw from their own generators: the plain scene's are untouched
        facade = None
        if opt.scene_facade:
            frng = np.random.default_rng([opt.seed, _FACADE_STREAM, k])
            facade = FacadeGrid((float(frng.uniform(0, 3.0)), float(frng.uniform(0, 3.5))))
        scene = scene_texture(np.random.default_rng([opt.seed, 0x5CE7E, k]), rig,
                              opt.scene_depth_m, facade=facade)
        lighting = (SceneLighting.draw(np.random.default_rng([opt.seed, _LIGHTING_STREAM, k]),
                                       opt.scene_lighting, opt.scene_depth_m)
                    if opt.scene_lighting > 0 else None)
        pose_n = (np.eye(3), np.array([0.0, 0.0, opt.scene_depth_m]))  # narrow_from_plane
        layers_n: list[tuple[Pose, Sampler, Any]] = [
            (pose_n, scene.sample if lighting is None else lighting.lit(scene.sample), None)]
        if opt.scene_pole:
            pole = make_pole(np.random.default_rng([opt.seed, _POLE_STREAM, k]), opt.scene_depth_m)
            sampler = pole.texture.sample if lighting is None else lighting.lit(
                pole.texture.sample, pole.centre_x_m)
            layers_n.append((pole.narrow_from_plane, sampler, pole.texture.extent_m))
            scene_objects.append(pole.to_dict(stem))
        appearance: dict[str, Any] = {}
        if facade is not None:
            appearance["facade"] = facade.to_dict()
        if lighting is not None:
            appearance["lighting"] = lighting.to_dict()
        if appearance:
            scene_appearance[stem] = appearance
        for cam in ("narrow", "wide"):
            layers = []
            for pose, sampler, extent in layers_n:
                R, t = pose if cam == "narrow" else rig.wide_from_narrow(pose)
                layers.append(((R.T, -R.T @ t), sampler, extent))
            irr = _render_planes(grids[cam], layers, np.full((2, 2), 0.5, np.float32))
            sensor = sensors[cam]
            if lighting is not None and cam == "wide":
                sensor = replace(sensor, gamma=lighting.wide_gamma, offset_dn=lighting.wide_offset_dn)
            yield f"scene/{cam}/{stem}{ext}", _sensor(irr, rig.camera(cam), sensor, rng)
    rig_yaml = {
        "name": name,
        "target": target_to_dict(target),
        "cameras": {"narrow": {"model": "auto"}, "wide": {"model": "auto"}},
    }
    H = rig.plane_homography(normal, opt.scene_depth_m)
    truth = {
        "schema": "dualcam-calib-ground-truth/1",
        "seed": opt.seed,
        "options": {k: (float(v) if isinstance(v, float) else
                        [float(x) for x in v] if isinstance(v, tuple) else v)
                    for k, v in vars(opt).items()},
        "cameras": {"narrow": rig.narrow.to_dict(), "wide": rig.wide.to_dict()},
        "wide_from_narrow": _pose_dict((rig.R_wide_from_narrow, rig.t_wide_from_narrow_m)),
        "scene_plane": {"normal_narrow": [0.0, 0.0, 1.0], "distance_m": opt.scene_depth_m},
        "H_wide_from_narrow": [[float(v) for v in row] for row in H],
        # the boards' shape (BoardSag, board coordinates): true corners are true_board_points
        "board_sag_mm": [float(v) for v in opt.board_sag_mm],
        "boards": truth_boards,
        # off-plane objects of the scene pairs (pixels seeing them break the plane homography)
        "scene_objects": scene_objects,
        # per scene pair: facade window grid and lighting parameters, when enabled
        "scene_appearance": scene_appearance,
    }
    yield "rig.yaml", rig_yaml
    yield "ground_truth.yaml", truth


def encode_image(path: str, image: np.ndarray, jpeg_quality: int) -> bytes:
    """PNG or JPEG bytes for ``image`` according to the suffix of ``path``."""
    if path.endswith(".png"):
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise DualcamError(f"could not encode {path}")
    return buf.tobytes()


def load_ground_truth(data: dict[str, Any]) -> tuple[RigTruth, dict[str, Any]]:
    """RigTruth from parsed ``ground_truth.yaml`` (and the raw data for the rest)."""
    cams = data["cameras"]
    ext = data["wide_from_narrow"]
    rig = RigTruth(CameraModel.from_dict(cams["narrow"]), CameraModel.from_dict(cams["wide"]),
                   np.array(ext["R"], dtype=np.float64), np.array(ext["t_m"], dtype=np.float64))
    return rig, data


def write_capture(out_dir: Path, opt: SimOptions, progress: Callable[[str], None] | None = None,
                  target: TargetSpec = DEFAULT_TARGET, name: str = "dualcam-sim") -> None:
    """Render and write a capture into ``out_dir`` (an empty or new folder)."""
    for rel, content in render_capture(opt, target, name=name):
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if rel.endswith(".yaml"):
            atomic_write_bytes(path, dump_yaml(content).encode("utf-8"))
        else:
            atomic_write_bytes(path, encode_image(rel, content, opt.jpeg_quality))
        if progress is not None:
            progress(rel)
