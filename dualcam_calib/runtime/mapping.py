"""The narrow-to-wide pixel mapping the runtime applies, for points and boxes (numpy only).

distorted narrow pixel -> undistort with the narrow model -> ideal narrow pixel
-> ``H_wide_from_narrow`` -> ideal wide pixel -> distort with the wide model -> distorted wide
pixel. Pixel convention: see :mod:`dualcam_calib.geometry.camera`.

Boxes (:func:`map_boxes`): a narrow box's outline is sampled (corners included), every sample
is mapped, and the wide box is the bounding box of the mapped samples. Two corners are not
enough: both lenses bend straight edges, so the middle of an edge can stick out beyond its
mapped corners. :class:`MappingLUT` tabulates the mapping for speed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.boxes import _outline_matrices, bbox_of_outlines, check_samples, outline_xy, validated_boxes
from ..geometry.camera import CameraModel, as_points
from ..geometry.homography import apply_homography, check_homography, depth_range_problem, plane_homography


def map_narrow_to_wide(narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: np.ndarray,
                       points_narrow: Any) -> np.ndarray:
    """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2).

    Empty input (shape (0,) or (0, 2)) gives (0, 2). A point that is not finite (NaN, inf), or
    that the chain cannot map, comes back as a NaN row; no floating-point warning is raised.
    """
    H = np.asarray(H_wide_from_narrow, dtype=np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):  # the cheap part of check_homography
        check_homography(H)
    pts = as_points(points_narrow, 2)
    finite = np.all(np.isfinite(pts), axis=1)
    out = np.full(pts.shape, np.nan)
    if finite.any():
        with np.errstate(all="ignore"):
            sel = pts if finite.all() else pts[finite]
            out[finite] = wide.distort_points(apply_homography(H, narrow.undistort_points(sel)))
    return out


def image_border(camera: CameraModel, step_px: float = 1.0) -> np.ndarray:
    """Points along the image's outer edge (pixel centres -0.5 .. size - 0.5), clockwise, (N, 2).

    The first point is the top-left corner; the polygon is closed implicitly.
    """
    w, h = camera.width - 0.5, camera.height - 0.5
    nx = max(int(np.ceil(camera.width / step_px)), 1)
    ny = max(int(np.ceil(camera.height / step_px)), 1)
    xs = np.linspace(-0.5, w, nx + 1)
    ys = np.linspace(-0.5, h, ny + 1)
    top = np.stack([xs[:-1], np.full(nx, -0.5)], 1)
    right = np.stack([np.full(ny, w), ys[:-1]], 1)
    bottom = np.stack([xs[::-1][:-1], np.full(nx, h)], 1)
    left = np.stack([np.full(ny, -0.5), ys[::-1][:-1]], 1)
    return np.concatenate([top, right, bottom, left])


def map_boxes(narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any, narrow_boxes: Any,
              samples_per_edge: int = 8, *, lut: MappingLUT | None = None) -> np.ndarray:
    """Narrow boxes (N, 4), distorted narrow pixels -> boxes (N, 4) in distorted wide pixels.

    Each box's outline (:func:`..geometry.boxes.box_outline`, ``4 * samples_per_edge`` points) is
    mapped in one vectorised call and the result is the bounding box of the mapped points. An edge bends
    between samples by far less than a pixel at 8 samples per edge. A box any of whose outline
    points maps to NaN (no wide pixel: e.g. a ray beyond 90 deg of the fisheye, or a point H
    sends to infinity) comes back as a row of NaN; :func:`.fusion.fuse` reports such rows in
    ``dropped_unmappable``. ``lut``: a :class:`MappingLUT` built for these cameras and H, used
    instead of the exact chain (error at most its ``max_error_px``).
    """
    b = validated_boxes(narrow_boxes, "boxes", False)[0]
    s = check_samples(samples_per_edge)
    if b.shape[0] == 0:
        return np.empty((0, 4))
    if lut is not None:
        lut.check_built_for(narrow, wide, H_wide_from_narrow)
        out = lut._map_boxes(b, s)
        if out is not None:
            return out
    xs, ys = outline_xy(b, s)
    if lut is None:
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
        mapped = map_narrow_to_wide(narrow, wide, H_wide_from_narrow, pts)
        x, y = mapped[:, 0], mapped[:, 1]
    else:
        x, y = lut._map_xy(xs.ravel(), ys.ravel())
    return bbox_of_outlines(x, y, b.shape[0])


#: about the most nodes :meth:`MappingLUT.build_within` tabulates: a 1920 x 1080 image at an 8 px
#: step (the sample's table is 107 px apart); a finer table would cost a second or more to build
#: (and a lens folding inside the image would ask for one at any step)
MAX_LUT_NODES = 2**15


#: Lagrange's cubic through the nodes -1, 0, 1, 2, in the power basis of t in [0, 1]: row k holds
#: the coefficients of t^0 .. t^3 of node (k - 1)'s weight. On a cell whose 4 x 4 stencil holds
#: the node values F (rows v, columns u) the interpolant is ``sum C[b, a] v^b u^a`` with
#: ``C = _CUBIC.T @ F @ _CUBIC``; per axis it errs by ``h^4 f'''' w(t) / 24``, ``w = (t + 1) t
#: (t - 1) (t - 2)``, largest (9/16) at the cell's middle [Atkinson, An Introduction to Numerical
#: Analysis, 2nd ed., eq. 3.2.11].
_CUBIC = np.array([[0.0, -1.0 / 3.0, 0.5, -1.0 / 6.0],
                   [1.0, -0.5, -1.0, 0.5],
                   [0.0, 1.0, 0.5, -0.5],
                   [0.0, -1.0 / 6.0, 0.0, 1.0 / 6.0]])
_CUBIC.flags.writeable = False


def _cell_coefficients(table: np.ndarray) -> np.ndarray:
    """(32, cells) bicubic coefficients of every cell of ``table`` (ny, nx, 2) that has a full
    stencil: cell ``(i, j)`` for ``1 <= i <= ny - 3``, ``1 <= j <= nx - 3``, flat index
    ``(i - 1) (nx - 3) + j - 1``; rows ``(power of u, power of v, component)``."""
    ny, nx = table.shape[:2]
    win = np.lib.stride_tricks.sliding_window_view(table, (4, 4), axis=(0, 1))  # (ny-3, nx-3, 2, 4, 4)
    coef = np.einsum("lb,ijclk,ka->abcij", _CUBIC, win, _CUBIC)
    return np.ascontiguousarray(coef.reshape(32, (ny - 3) * (nx - 3)))


def _bicubic(c: np.ndarray, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Gathered cell coefficients ``c`` (4, 4, K, *P) (powers of u, of v; K components) at the
    cell fractions ``fu, fv`` (*P): Horner in u, then in v; (K, *P)."""
    r = c[3] * fu
    r += c[2]
    r *= fu
    r += c[1]
    r *= fu
    r += c[0]  # (4, K, *P): per power of v
    out = r[3] * fv
    out += r[2]
    out *= fv
    out += r[1]
    out *= fv
    out += r[0]
    return out


@dataclass(frozen=True, eq=False)
class MappingLUT:
    """The narrow-to-wide mapping tabulated on a regular grid of narrow pixels.

    Node ``(i, j)`` sits at narrow pixel ``origin_px + (j, i) * step_px`` and holds the exact
    distorted wide pixel of that point; in between, the table is interpolated bicubically: per
    cell, the tensor product of Lagrange's cubics through its 4 x 4 surrounding nodes (error
    ``O(h^4)``, where bilinear interpolation errs by ``O(h^2)``: the same accuracy from a far
    coarser grid). The outermost ring of nodes only completes the stencils of the cells next
    to it: the interpolated grid is nodes 1 .. n - 2 along each axis. Points outside it, or in
    a cell whose stencil has a NaN node, fall back to the exact chain, so the table is never
    less defined than :func:`map_narrow_to_wide`.

    ``max_error_px`` is measured by :meth:`build` against the exact chain at every mid-point
    of the interpolated grid (cell centres and edge midpoints, where the cubic's error weight
    peaks).

    Attributes:
        narrow, wide, H_wide_from_narrow: what the table was built for.
        step_px: grid spacing in narrow pixels.
        origin_px: ``(x, y)`` narrow pixel of node ``(0, 0)``.
        table: ``(ny, nx, 2)`` float64, read-only.
        max_error_px: largest measured interpolation error, wide pixels.
    """

    narrow: CameraModel
    wide: CameraModel
    H_wide_from_narrow: np.ndarray
    step_px: float
    origin_px: tuple[float, float]
    table: np.ndarray
    max_error_px: float

    def __post_init__(self) -> None:
        if self.table.ndim != 3 or min(self.table.shape[:2]) < 4 or self.table.shape[2] != 2:
            raise InputError(f"a lookup table needs (ny, nx, 2) nodes, ny, nx >= 4, got {self.table.shape}")
        coef = _cell_coefficients(self.table)
        object.__setattr__(self, "_coef", coef)  # (32, cells): gathered per point
        object.__setattr__(self, "_finite", bool(np.isfinite(coef).all()))
        object.__setattr__(self, "_outlines", {})

    @classmethod
    def build(cls, narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any,
              step_px: float = 32.0, margin_px: float | None = None) -> MappingLUT:
        """Tabulate the mapping over the narrow image grown by ``margin_px`` (default: one step).

        The interpolated grid spans ``-0.5 - margin_px .. size - 0.5 + margin_px`` (the image's
        outer edge, see :mod:`dualcam_calib.geometry.camera`), plus one ring of nodes for the
        stencils. Costs one exact mapping of the ``(size / step_px)^2`` nodes and one of three
        times as many mid-points. Build tables with this, not with the constructor.
        """
        if not (isinstance(step_px, (int, float, np.floating)) and np.isfinite(step_px) and step_px > 0):
            raise InputError(f"step_px must be a positive number, got {step_px!r}")
        margin = float(step_px) if margin_px is None else margin_px
        if not (isinstance(margin, (int, float, np.floating)) and np.isfinite(margin) and margin >= 0):
            raise InputError(f"margin_px must be a number >= 0, got {margin_px!r}")
        H = np.array(H_wide_from_narrow, dtype=np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):  # the cheap part of check_homography
            check_homography(H)
        H.flags.writeable = False
        step = float(step_px)
        ox = oy = -0.5 - float(margin) - step
        nx = int(np.ceil((narrow.width + 2 * margin) / step)) + 3
        ny = int(np.ceil((narrow.height + 2 * margin) / step)) + 3
        gx, gy = np.meshgrid(ox + step * np.arange(nx), oy + step * np.arange(ny))
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
        table = map_narrow_to_wide(narrow, wide, H, nodes).reshape(ny, nx, 2)
        table.flags.writeable = False
        lut = cls(narrow, wide, H, step, (ox, oy), table, np.inf)
        # mid-points: the half-step grid of the interpolated nodes (1 .. n - 2) without the nodes
        kx, ky = np.arange(2 * nx - 5), np.arange(2 * ny - 5)
        hx, hy = np.meshgrid(ox + step * (1 + 0.5 * kx), oy + step * (1 + 0.5 * ky))
        is_node = (ky[:, None] % 2 == 0) & (kx[None, :] % 2 == 0)
        mid = np.stack([hx[~is_node], hy[~is_node]], axis=1)
        exact = map_narrow_to_wide(narrow, wide, H, mid)
        err = np.hypot(*(lut.map_points(mid) - exact).T)
        err = err[np.isfinite(err)]
        object.__setattr__(lut, "max_error_px", float(err.max()) if err.size else 0.0)
        return lut

    @classmethod
    def build_within(cls, narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any,
                     max_error_px: float = 0.0005, coarse_step_px: float = 64.0,
                     max_nodes: int = MAX_LUT_NODES) -> MappingLUT:
        """The coarsest table whose measured error is at most ``max_error_px``.

        Bicubic interpolation of a smooth map errs by ``h^4`` times its fourth derivative, so
        one table's measured error predicts the step that meets the bound: that step (less 10%;
        at most twice ``coarse_step_px``) is built, kept if it meets the bound, and halved
        again in the rare case that it still misses. Tens of milliseconds on a 1920 x 1080
        narrow image. No table has more than about ``max_nodes`` nodes: one that would need
        more to meet the bound (a huge image, a lens that folds) is not built, and the coarser
        one comes back with the error it measured, above ``max_error_px`` (the caller keeps the
        exact chain then).
        """
        if not (isinstance(max_error_px, (int, float, np.floating)) and max_error_px > 0):
            raise InputError(f"max_error_px must be a positive number, got {max_error_px!r}")
        finest = max(0.5, float(np.sqrt(narrow.width * narrow.height / max_nodes)))
        step = max(float(coarse_step_px), finest)
        lut = cls.build(narrow, wide, H_wide_from_narrow, step)
        if 0.0 < lut.max_error_px < max_error_px:
            grow = min(0.9 * (max_error_px / lut.max_error_px) ** 0.25, 2.0)
            if grow > 1.0:
                coarser = cls.build(narrow, wide, H_wide_from_narrow, step * grow)
                if coarser.max_error_px <= max_error_px:
                    lut, step = coarser, step * grow
        while lut.max_error_px > max_error_px:
            ratio = (max_error_px / lut.max_error_px) ** 0.25 if np.isfinite(lut.max_error_px) else 0.5
            step = step * min(0.9 * ratio, 0.5)
            if step < finest:
                break
            lut = cls.build(narrow, wide, H_wide_from_narrow, step)
        return lut

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) nodes."""
        return self.table.shape[0], self.table.shape[1]

    def check_built_for(self, narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any) -> None:
        """Raise InputError unless this table was built for these cameras and H."""
        same = (narrow is self.narrow or narrow == self.narrow) and (wide is self.wide or wide == self.wide)
        H = H_wide_from_narrow
        if not (same and (H is self.H_wide_from_narrow or np.array_equal(np.asarray(H, dtype=np.float64),
                                                                          self.H_wide_from_narrow))):
            raise InputError("lut was built for other cameras or another H_wide_from_narrow")

    def map_points(self, points: Any) -> np.ndarray:
        """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2), interpolated."""
        p = as_points(points, 2, "points")
        return np.stack(self._map_xy(p[:, 0], p[:, 1]), axis=1)

    def _outline(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For ``s`` samples per edge: the outline matrix ``[Mx | My]`` (4, 8s), and per column
        the grid origin, 1 / step, the last interpolated node's float and the last cell's
        integer index."""
        got = self._outlines.get(s)  # type: ignore[attr-defined]
        if got is None:
            Mx, My = _outline_matrices(s)
            m = Mx.shape[1]
            ny, nx = self.shape
            per = [np.repeat(v, m) for v in ((self.origin_px[0], self.origin_px[1]), (nx - 2, ny - 2),
                                            (nx - 3, ny - 3))]
            got = (np.concatenate([Mx, My], axis=1), per[0], np.full(2 * m, 1.0 / self.step_px),
                   per[1].astype(np.float64), per[2].astype(np.intp))
            self._outlines[s] = got  # type: ignore[attr-defined]
        return got

    def _cells(self, b: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The outline points of valid boxes (N, 4) on the grid: each point's flat cell index
        and its fractions ``fu, fv`` in the cell, (N, 4s) each; None when a point leaves it."""
        M, origin, inv, last, last_i = self._outline(s)
        uv = (b @ M - origin) * inv  # (N, 8s): u of the outline points, then v
        if not (uv.min() >= 1.0 and (uv <= last).all()):
            return None
        ij = np.minimum(uv.astype(np.intp), last_i)  # uv >= 1: truncation is floor
        f = uv - ij
        m = 4 * s
        return (ij[:, m:] - 1) * (self.shape[1] - 3) + ij[:, :m] - 1, f[:, :m], f[:, m:]

    def _map_boxes(self, b: np.ndarray, s: int) -> np.ndarray | None:
        """:func:`map_boxes` of valid boxes (N, 4), N > 0, through the table, in one pass over
        x and y together (the arithmetic of :meth:`_map_xy`); None when an outline point leaves
        the grid or the table has NaN nodes (then :meth:`_map_xy` with its exact fallback)."""
        if not self._finite:  # type: ignore[attr-defined]
            return None
        got = self._cells(b, s)
        if got is None:
            return None
        cell, fu, fv = got
        c = self._coef.take(cell, axis=1).reshape(4, 4, 2, *cell.shape)  # type: ignore[attr-defined]
        xy = _bicubic(c, fu, fv)  # (2, N, 4s)
        return np.concatenate([xy.min(axis=2), xy.max(axis=2)]).T.copy()

    def _map_xy(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.shape
        inv = 1.0 / self.step_px
        u = (px - self.origin_px[0]) * inv
        v = (py - self.origin_px[1]) * inv
        # NaN fails every comparison, so it takes the slow path too
        fast = u.size > 0 and bool(u.min() >= 1 and u.max() <= nx - 2 and v.min() >= 1 and v.max() <= ny - 2)
        if not fast:
            inside = (u >= 1) & (u <= nx - 2) & (v >= 1) & (v <= ny - 2)
            u[~inside] = 1.0
            v[~inside] = 1.0
        j = np.minimum(u.astype(np.intp), nx - 3)  # u >= 1: truncation is floor
        i = np.minimum(v.astype(np.intp), ny - 3)
        c = np.take(self._coef, (i - 1) * (nx - 3) + j - 1, axis=1).reshape(4, 4, 2, -1)  # type: ignore[attr-defined]
        x, y = _bicubic(c, u - j, v - i)
        if fast and self._finite:  # type: ignore[attr-defined]
            return x, y
        fallback = np.isnan(x) | np.isnan(y)
        if not fast:
            fallback |= ~inside
        if fallback.any():
            exact = map_narrow_to_wide(self.narrow, self.wide, self.H_wide_from_narrow,
                                       np.stack([px[fallback], py[fallback]], axis=1))
            x[fallback], y[fallback] = exact[:, 0], exact[:, 1]
        return x, y


# ------------------------------------------------------------------ at a depth
#: the depth range of traffic lights when a calibration does not give one (metres)
DEFAULT_DEPTH_RANGE_M = (20.0, 200.0)


def _depths(depth_m: Any, n: int, name: str = "depth_m") -> np.ndarray:
    """``depth_m`` (a number or one per point) as (n,) float64; each positive, or NaN (no
    depth: the caller's fallback)."""
    try:
        d = np.asarray(depth_m, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number or one number per box/point, got {depth_m!r}") from None
    if d.ndim == 0:
        d = np.full(n, float(d))
    if d.shape != (n,):
        raise InputError(f"{name} must be a number or have shape ({n},), got {d.shape}")
    bad = (d <= 0) | np.isinf(d)
    if bad.any():
        raise InputError(f"{name} must be positive and finite (metres), got {d[bad][:3].tolist()}")
    return d


def map_at_depth(narrow: CameraModel, wide: CameraModel, R_wide_from_narrow: Any, t_wide_from_narrow_m: Any,
                 points_narrow: Any, depth_m: Any) -> np.ndarray:
    """Distorted narrow pixels (N, 2) of points at depth ``depth_m`` (metres along the narrow
    optical axis; a number or one per point) -> distorted wide pixels (N, 2), exactly.

    The point is ``X = Z (x, y, 1)`` with ``(x, y)`` its undistorted normalised coordinates;
    the wide camera projects ``R X + t``. For a point in front of both cameras this is the
    plane-induced homography ``K_w (R + t n^T / Z) K_n^-1`` with ``n = (0, 0, 1)`` [Hartley &
    Zisserman, 2nd ed., eq. 13.2] followed by the wide distortion. A NaN depth or point, or a
    point the chain cannot map, gives a NaN row.
    """
    pts = as_points(points_narrow, 2)
    d = _depths(depth_m, pts.shape[0])
    R = np.asarray(R_wide_from_narrow, dtype=np.float64)
    t = np.asarray(t_wide_from_narrow_m, dtype=np.float64)
    out = np.full(pts.shape, np.nan)
    ok = np.all(np.isfinite(pts), axis=1) & np.isfinite(d)
    if ok.any():
        with np.errstate(all="ignore"):
            xy = narrow._normalized_from_pixels(pts[ok])
            ray = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
            # R X + t over Z: the same direction, and no overflow for far points
            out[ok] = wide.project(ray @ R.T + t[None, :] / d[ok, None])
    return out


def depth_from_height(narrow: CameraModel, boxes: Any, height_m: Any,
                      undistort: Any = None) -> np.ndarray:
    """(N,) depth (metres) of objects ``height_m`` tall (a number or one per box) from their
    narrow boxes (N, 4), distorted narrow pixels: ``Z = f_y * height_m / h``, with ``h`` the
    box's height in ideal pixels along its centre column (an upright object at depth Z spans
    ``f_y * height / Z`` ideal pixels). NaN where the height or the box gives none.
    ``undistort``: distorted -> ideal narrow pixels (N, 2) if not the camera's own (e.g.
    :meth:`DepthLUT.ideal_narrow`)."""
    b = validated_boxes(boxes, "boxes", False)[0]
    h = _depths(height_m, b.shape[0], "object_height_m")
    xc = 0.5 * (b[:, 0] + b[:, 2])
    fn = narrow.undistort_points if undistort is None else undistort
    with np.errstate(all="ignore"):
        ends = fn(np.concatenate([np.stack([xc, b[:, 1]], axis=1), np.stack([xc, b[:, 3]], axis=1)]))
        span = ends[b.shape[0]:, 1] - ends[:b.shape[0], 1]
        z = narrow.fy * h / span
    z[~(span > 0) | ~np.isfinite(z)] = np.nan
    return z


def map_boxes_at_depth(narrow: CameraModel, wide: CameraModel, R_wide_from_narrow: Any,
                       t_wide_from_narrow_m: Any, boxes: Any, depth_m: Any,
                       samples_per_edge: int = 8, *, lut: DepthLUT | None = None) -> np.ndarray:
    """:func:`map_boxes` for boxes whose objects lie at ``depth_m`` (a number or one per box):
    each outline point maps through :func:`map_at_depth` (or ``lut``). A NaN depth gives a NaN
    row: callers without a depth for a box map it with the homography instead."""
    b = validated_boxes(boxes, "boxes", False)[0]
    s = check_samples(samples_per_edge)
    d = _depths(depth_m, b.shape[0])
    if b.shape[0] == 0:
        return np.empty((0, 4))
    if lut is not None:
        fast = lut._map_boxes(b, s, d)
        if fast is not None:
            return fast
    xs, ys = outline_xy(b, s)
    dd = np.repeat(d, 4 * s)
    if lut is None:
        mapped = map_at_depth(narrow, wide, R_wide_from_narrow, t_wide_from_narrow_m,
                              np.stack([xs.ravel(), ys.ravel()], axis=1), dd)
        x, y = mapped[:, 0], mapped[:, 1]
    else:
        x, y = lut._map_xy(xs.ravel(), ys.ravel(), dd)
    return bbox_of_outlines(x, y, b.shape[0])


@dataclass(frozen=True, eq=False)
class DepthLUT:
    """:func:`map_at_depth` tabulated for depths in a range: three :class:`MappingLUT` of the
    plane-induced homographies at the Chebyshev nodes of the inverse depth ``s = 1 / Z`` over
    the range, interpolated quadratically in ``s`` (Lagrange) and bicubically in the pixel.

    The depth term moves an ideal wide pixel by ``K_w t s`` (about ``f_wide * baseline / Z``,
    a few pixels at most), over which the wide distortion is nearly linear: the mapped pixel
    is smooth in ``s`` and a quadratic is far within the tables' own error. ``max_error_px``
    is measured by :meth:`build` against the exact chain at the tables' cell centres, at the
    range's ends and midway between the nodes. Depths outside the range (and points outside
    the grid) map through the exact chain.
    """

    narrow: CameraModel
    wide: CameraModel
    R_wide_from_narrow: np.ndarray
    t_wide_from_narrow_m: np.ndarray
    depth_range_m: tuple[float, float]
    s_nodes: np.ndarray
    tables: tuple[MappingLUT, ...]
    max_error_px: float

    def __post_init__(self) -> None:
        # the narrow undistortion on the tables' grid (for depths from box heights), and the
        # three tables' cell coefficients side by side (one gather for all three)
        first = self.tables[0]
        ny, nx = first.shape
        gx, gy = np.meshgrid(first.origin_px[0] + first.step_px * np.arange(nx),
                             first.origin_px[1] + first.step_px * np.arange(ny))
        ideal = self.narrow.undistort_points(np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(ny, nx, 2)
        object.__setattr__(self, "_ideal", MappingLUT(self.narrow, self.narrow, np.eye(3), first.step_px,
                                                      first.origin_px, ideal, np.nan))
        coef = np.concatenate([t._coef.reshape(4, 4, 2, -1) for t in self.tables], axis=2)  # type: ignore[attr-defined]
        object.__setattr__(self, "_coef12", coef.reshape(96, -1))

    def ideal_narrow(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted narrow pixels (N, 2) -> ideal narrow pixels, interpolated on the grid
        (exact chain off it): ~0.01 px at most, which moves a depth from a box's height by
        ~0.3% on a 3 px box."""
        x, y = self._ideal._map_xy(pixels[:, 0], pixels[:, 1])  # type: ignore[attr-defined]
        inside = np.isfinite(x) & np.isfinite(y)
        if not inside.all():
            exact = self.narrow.undistort_points(pixels[~inside])
            x[~inside], y[~inside] = exact[:, 0], exact[:, 1]
        return np.stack([x, y], axis=1)

    def _map_boxes(self, b: np.ndarray, s: int, depth_m: np.ndarray) -> np.ndarray | None:
        """:func:`map_boxes_at_depth` of valid boxes with one finite depth each inside the
        range, all three tables in one pass (their grids are the same); None when an outline
        point leaves the grid or a table has NaN nodes (then :meth:`_map_xy`)."""
        first = self.tables[0]
        if not all(t._finite for t in self.tables):  # type: ignore[attr-defined]
            return None
        z0, z1 = self.depth_range_m
        if not bool(np.all((depth_m >= z0) & (depth_m <= z1))):
            return None
        got = first._cells(b, s)
        if got is None:
            return None
        cell, fu, fv = got
        c = self._coef12.take(cell, axis=1).reshape(4, 4, 6, *cell.shape)  # type: ignore[attr-defined]
        xy = _bicubic(c, fu, fv).reshape(3, 2, *cell.shape)  # (3, 2, N, 4s)
        ss = 1.0 / depth_m
        n0, n1, n2 = self.s_nodes
        w = np.stack([(ss - n1) * (ss - n2) / ((n0 - n1) * (n0 - n2)),
                      (ss - n0) * (ss - n2) / ((n1 - n0) * (n1 - n2)),
                      (ss - n0) * (ss - n1) / ((n2 - n0) * (n2 - n1))])  # (3, N)
        xy = np.einsum("kn,kcnp->cnp", w, xy)
        return np.concatenate([xy.min(axis=2), xy.max(axis=2)]).T.copy()

    @classmethod
    def build(cls, narrow: CameraModel, wide: CameraModel, R_wide_from_narrow: Any,
              t_wide_from_narrow_m: Any, depth_range_m: tuple[float, float], step_px: float) -> DepthLUT:
        z0, z1 = depth_range_m
        if problem := depth_range_problem(z0, z1):
            raise InputError(problem)
        R = np.array(R_wide_from_narrow, dtype=np.float64)
        t = np.array(t_wide_from_narrow_m, dtype=np.float64)
        R.flags.writeable = t.flags.writeable = False
        s_lo, s_hi = 1.0 / z1, 1.0 / z0
        mid, half = 0.5 * (s_lo + s_hi), 0.5 * (s_hi - s_lo)
        nodes = mid + half * np.cos(np.array([5.0, 3.0, 1.0]) * np.pi / 6)  # increasing
        e3 = np.array([0.0, 0.0, 1.0])
        tables = tuple(MappingLUT.build(narrow, wide, plane_homography(narrow, wide, R, t, e3, 1.0 / s),
                                        step_px) for s in nodes)
        lut = cls(narrow, wide, R, t, (float(z0), float(z1)), nodes, tables, np.inf)
        first = tables[0]
        ny, nx = first.shape
        # the centres of the interpolated cells (1 .. n - 3)
        cx, cy = np.meshgrid(first.origin_px[0] + first.step_px * (np.arange(1, nx - 2) + 0.5),
                             first.origin_px[1] + first.step_px * (np.arange(1, ny - 2) + 0.5))
        px, py = cx.ravel(), cy.ravel()
        err = []
        for s in (s_lo, 0.5 * (nodes[0] + nodes[1]), 0.5 * (nodes[1] + nodes[2]), s_hi):
            d = np.full(px.size, 1.0 / s)
            x, y = lut._map_xy(px, py, d)
            exact = map_at_depth(narrow, wide, R, t, np.stack([px, py], axis=1), d)
            e = np.hypot(x - exact[:, 0], y - exact[:, 1])
            err.append(e[np.isfinite(e)])
        e = np.concatenate(err)
        object.__setattr__(lut, "max_error_px", float(e.max()) if e.size else 0.0)
        return lut

    def _map_xy(self, px: np.ndarray, py: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = 1.0 / depth_m
        z0, z1 = self.depth_range_m
        inside = (depth_m >= z0) & (depth_m <= z1)
        x = np.full(px.shape, np.nan)
        y = np.full(px.shape, np.nan)
        if inside.any():
            sel = inside.nonzero()[0]
            ss = s[sel]
            n0, n1, n2 = self.s_nodes
            w = ((ss - n1) * (ss - n2) / ((n0 - n1) * (n0 - n2)),
                 (ss - n0) * (ss - n2) / ((n1 - n0) * (n1 - n2)),
                 (ss - n0) * (ss - n1) / ((n2 - n0) * (n2 - n1)))
            qx, qy = px[sel], py[sel]
            accx, accy = np.zeros(sel.size), np.zeros(sel.size)
            for wk, table in zip(w, self.tables, strict=True):
                tx, ty = table._map_xy(qx, qy)
                accx += wk * tx
                accy += wk * ty
            x[sel], y[sel] = accx, accy
        rest = ~inside & np.isfinite(depth_m)
        if rest.any():
            exact = map_at_depth(self.narrow, self.wide, self.R_wide_from_narrow, self.t_wide_from_narrow_m,
                                 np.stack([px[rest], py[rest]], axis=1), depth_m[rest])
            x[rest], y[rest] = exact[:, 0], exact[:, 1]
        return x, y
