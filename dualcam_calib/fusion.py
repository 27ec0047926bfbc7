"""Narrow boxes into the wide frame, and fusion of the two detectors' boxes (numpy only).

Part of the runtime a detector loads: numpy (and the package's numpy-only camera model) and
nothing else. Pixel convention and box layout: see :mod:`dualcam_calib.camera` (boxes are
``(N, 4)`` float64 ``x0, y0, x1, y1``).

Mapping (:func:`map_boxes`): a narrow box's outline is sampled (corners included), every sample
goes through :func:`~dualcam_calib.mapping.map_narrow_to_wide` (or a :class:`MappingLUT`), and
the wide box is the bounding box of the mapped samples. Two corners are not enough: both lenses
bend straight edges, so the middle of an edge can stick out beyond its mapped corners.

Fusion (:func:`fuse`), with R0 the narrow frame's outline in the wide image
(:func:`~dualcam_calib.region.region_r0`):
    1. every wide box lying wholly inside R0 (box subset of the closed polygon) is dropped: the
       narrow camera sees that part of the scene with about 2.5 times the resolution;
    2. for every remaining wide box B, its part inside R0, ``G = B & R0``, is what the narrow
       camera saw of that object; every mapped narrow box b with ``IoU(b, G) =
       area(b & G) / area(b | G) >= zeta`` is dropped (the wide box is the complete view of an
       object the narrow frame cuts off);
    3. the result is the union of the kept narrow and kept wide boxes.

Geometry is exact up to float64 rounding and does not assume R0 convex (R0 is nearly convex,
but any simple polygon works):
    * containment ``B subset R0`` of a box with positive area holds iff no edge of R0 meets the
      open box and the box is not wholly outside: an open box that misses the boundary is
      connected, so it lies wholly inside or wholly outside, and ``area(B & R0)`` (below) is
      then either ``area(B)`` or 0, which float rounding cannot confuse (for boxes so small that
      it could, the centre's even-odd test decides). A polygon edge meets the open box iff no
      separating axis exists among x, y and the edge's normal. The tests use the sign of 2-D
      orientation determinants, evaluated exactly (a float filter with Shewchuk's error bound
      [Shewchuk, "Adaptive precision floating-point arithmetic", DCG 18(3), 1997], exact
      rationals for the few undecided cases), so boxes touching R0's boundary, with corners on
      its vertices or edges along its edges, are decided exactly. A zero-area box (a segment
      or a point) is cut where R0's boundary meets it and each piece is tested.
    * ``area(rect & R0)`` for any axis-aligned rectangle is the Green's-theorem integral
      ``-contour(g(x) H(y) dx)`` over R0's boundary, with g the rectangle's x indicator and
      ``H(y) = clamp(y, y0, y1) - y0``: per polygon edge a piecewise-linear integral, exact, and
      vectorised over rectangles x edges. ``area(b & G) = area((b & B) & R0)`` since b & B is a
      rectangle, so no polygon clipping is needed at run time; this equals clipping R0 by B
      (Sutherland-Hodgman) and then by b, and taking the shoelace area.
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from .camera import CameraModel, as_points
from .errors import CameraModelError
from .mapping import map_narrow_to_wide
from .region import Region

#: ``FusionResult.source`` values.
NARROW, WIDE = 0, 1

#: IoU ties: an IoU less than ``zeta * TIE_RTOL`` below ``zeta`` counts as equal to it, so ties
#: that float64 rounding of the areas (~1e-16 relative) would break still drop.
TIE_RTOL = 1e-12

_EPS = 2.0**-53
_CCW_ERRBOUND = (3.0 + 16.0 * _EPS) * _EPS  # Shewchuk's ccwerrboundA for orient2d


# ------------------------------------------------------------------------ validation
def validate_boxes(boxes: Any, name: str = "boxes", *, allow_nan_rows: bool = False) -> np.ndarray:
    """Return ``boxes`` as a float64 ``(N, 4)`` array (N may be 0), or raise CameraModelError.

    Every box must be finite with ``x1 >= x0`` and ``y1 >= y0``; the message names the first
    offending box. ``allow_nan_rows``: rows that are entirely NaN (boxes that failed to map)
    are accepted; a partly NaN row or an infinity is still an error. ``[]`` is an empty array.
    """
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CameraModelError(f"{name} is not a numeric array: {exc}") from None
    if arr.ndim == 1 and arr.shape[0] == 0:
        arr = arr.reshape(0, 4)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise CameraModelError(f"{name} must have shape (N, 4) as x0, y0, x1, y1, got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = ~finite.all(axis=1)
        if allow_nan_rows:
            bad &= ~np.isnan(arr).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            rule = " (a mapped box is all finite or all NaN)" if allow_nan_rows else ""
            raise CameraModelError(f"{name}[{i}] is not finite{rule}: {arr[i].tolist()}")
    bad_x = arr[:, 2] < arr[:, 0]  # False for NaN rows
    bad_y = arr[:, 3] < arr[:, 1]
    if bad_x.any() or bad_y.any():
        i = int(np.argmax(bad_x | bad_y))
        x0, y0, x1, y1 = arr[i].tolist()
        what = f"x1 < x0 ({x1!r} < {x0!r})" if bad_x[i] else f"y1 < y0 ({y1!r} < {y0!r})"
        raise CameraModelError(f"{name}[{i}] has {what}; boxes are x0, y0, x1, y1")
    return arr


def _boxes_fast(boxes: Any, name: str, allow_nan_rows: bool) -> tuple[np.ndarray, bool]:
    """:func:`validate_boxes`, with a shortcut for a finite float64 (N, 4) array; also whether
    every value is finite (no NaN rows)."""
    if type(boxes) is np.ndarray and boxes.dtype == np.float64 and boxes.ndim == 2 and boxes.shape[1] == 4 \
            and np.isfinite(boxes).all() and not (boxes[:, 2:] < boxes[:, :2]).any():
        return boxes, True
    arr = validate_boxes(boxes, name, allow_nan_rows=allow_nan_rows)
    return arr, bool(np.isfinite(arr).all())


def _check_samples(samples_per_edge: Any) -> int:
    if isinstance(samples_per_edge, bool) or not isinstance(samples_per_edge, (int, np.integer)) \
            or samples_per_edge < 1:
        raise CameraModelError(f"samples_per_edge must be a positive integer, got {samples_per_edge!r}")
    return int(samples_per_edge)


# ------------------------------------------------------------------------ mapping
@functools.lru_cache(maxsize=16)
def _outline_matrices(s: int) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4S) matrices with ``x = boxes @ Mx``, ``y = boxes @ My`` along the outlines.

    ``x = (1 - wx) x0 + wx x1`` (y alike) with weights exactly 0 or 1 at the corners, so corners
    come out exact.
    """
    t = np.arange(s) / s
    zeros, ones = np.zeros(s), np.ones(s)
    wx = np.concatenate([t, ones, 1.0 - t, zeros])
    wy = np.concatenate([zeros, t, ones, 1.0 - t])
    Mx, My = np.zeros((4, 4 * s)), np.zeros((4, 4 * s))
    Mx[0], Mx[2] = 1.0 - wx, wx
    My[1], My[3] = 1.0 - wy, wy
    Mx.flags.writeable = False
    My.flags.writeable = False
    return Mx, My


def _outline_xy(b: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    Mx, My = _outline_matrices(s)
    return b @ Mx, b @ My


def box_outline(boxes: Any, samples_per_edge: int = 8) -> np.ndarray:
    """Points along each box's outline, ``(N, 4 * samples_per_edge, 2)``.

    Each edge contributes ``samples_per_edge`` evenly spaced points starting at its first
    corner: top (left to right from ``(x0, y0)``), right, bottom, left, i.e. clockwise as
    displayed, like :func:`~dualcam_calib.mapping.image_border`. Corners are exact.
    """
    xs, ys = _outline_xy(validate_boxes(boxes), _check_samples(samples_per_edge))
    return np.stack([xs, ys], axis=-1)


def _bbox_of_outlines(x: np.ndarray, y: np.ndarray, n: int) -> np.ndarray:
    x, y = x.reshape(n, -1), y.reshape(n, -1)
    out = np.stack([x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)], axis=1)  # NaN propagates
    out[np.isnan(out).any(axis=1)] = np.nan
    return out


def map_boxes(narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any, boxes: Any,
              samples_per_edge: int = 8, *, lut: MappingLUT | None = None) -> np.ndarray:
    """Narrow boxes (N, 4), distorted narrow pixels -> boxes (N, 4) in distorted wide pixels.

    Each box's outline (:func:`box_outline`, ``4 * samples_per_edge`` points) is mapped in one
    vectorised call and the result is the bounding box of the mapped points. An edge bends
    between samples by far less than a pixel at 8 samples per edge. A box any of whose outline
    points maps to NaN (no wide pixel: e.g. a ray beyond 90 deg of the fisheye, or a point H
    sends to infinity) comes back as a row of NaN; :func:`fuse` reports such rows in
    ``dropped_unmappable``. ``lut``: a :class:`MappingLUT` built for these cameras and H, used
    instead of the exact chain (error at most its ``max_error_px``).
    """
    b = validate_boxes(boxes)
    s = _check_samples(samples_per_edge)
    if b.shape[0] == 0:
        return np.empty((0, 4))
    xs, ys = _outline_xy(b, s)
    if lut is None:
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
        mapped = map_narrow_to_wide(narrow, wide, H_wide_from_narrow, pts)
        x, y = mapped[:, 0], mapped[:, 1]
    else:
        lut.check_built_for(narrow, wide, H_wide_from_narrow)
        x, y = lut._map_xy(xs.ravel(), ys.ravel())
    return _bbox_of_outlines(x, y, b.shape[0])


@dataclass(frozen=True, eq=False)
class MappingLUT:
    """The narrow-to-wide mapping tabulated on a regular grid of narrow pixels.

    Node ``(i, j)`` sits at narrow pixel ``origin_px + (j, i) * step_px`` and holds the exact
    distorted wide pixel of that point; in between, the table is interpolated bilinearly (what
    ``cv2.remap`` with ``INTER_LINEAR`` does, but in float64: OpenCV quantises the weights to
    1/32 of a cell). Points outside the grid, or in a cell with a NaN node, fall back to the
    exact chain, so the table is never less defined than :func:`map_narrow_to_wide`.

    ``max_error_px`` is measured by :meth:`build` against the exact chain at every grid
    mid-point (cell centres and edge midpoints, where the interpolation error of a smooth map,
    ``h^2 / 8`` times its second derivative, peaks).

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
        t = self.table
        # per cell, (8, cells): the top-left node's value, d/du, d/dv and the bilinear cross term (x, y each)
        a, b, c, d = t[:-1, :-1], t[:-1, 1:], t[1:, :-1], t[1:, 1:]
        coef = np.concatenate([a, b - a, c - a, a - b - c + d], axis=-1).reshape(-1, 8)
        coef = np.ascontiguousarray(coef.T)
        object.__setattr__(self, "_coef", coef)
        object.__setattr__(self, "_finite", bool(np.isfinite(coef).all()))

    @classmethod
    def build(cls, narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any,
              step_px: float = 4.0, margin_px: float | None = None) -> MappingLUT:
        """Tabulate the mapping over the narrow image grown by ``margin_px`` (default: one step).

        The grid spans ``-0.5 - margin_px .. size - 0.5 + margin_px`` (the image's outer edge,
        see :mod:`dualcam_calib.camera`). Costs one exact mapping of the ``(size / step_px)^2``
        nodes and one of three times as many mid-points (about a second at 4 px on a
        1920 x 1080 image). Build tables with this, not with the constructor.
        """
        if not (isinstance(step_px, (int, float, np.floating)) and np.isfinite(step_px) and step_px > 0):
            raise CameraModelError(f"step_px must be a positive number, got {step_px!r}")
        margin = float(step_px) if margin_px is None else margin_px
        if not (isinstance(margin, (int, float, np.floating)) and np.isfinite(margin) and margin >= 0):
            raise CameraModelError(f"margin_px must be a number >= 0, got {margin_px!r}")
        H = np.array(H_wide_from_narrow, dtype=np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):
            raise CameraModelError("H_wide_from_narrow must be a finite 3x3 matrix")
        H.flags.writeable = False
        step = float(step_px)
        ox = oy = -0.5 - float(margin)
        nx = int(np.ceil((narrow.width + 2 * margin) / step)) + 1
        ny = int(np.ceil((narrow.height + 2 * margin) / step)) + 1
        gx, gy = np.meshgrid(ox + step * np.arange(nx), oy + step * np.arange(ny))
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
        table = map_narrow_to_wide(narrow, wide, H, nodes).reshape(ny, nx, 2)
        table.flags.writeable = False
        lut = cls(narrow, wide, H, step, (ox, oy), table, np.inf)
        # mid-points: the half-step grid without the nodes
        hx, hy = np.meshgrid(ox + 0.5 * step * np.arange(2 * nx - 1),
                             oy + 0.5 * step * np.arange(2 * ny - 1))
        is_node = (np.arange(2 * ny - 1)[:, None] % 2 == 0) & (np.arange(2 * nx - 1)[None, :] % 2 == 0)
        mid = np.stack([hx[~is_node], hy[~is_node]], axis=1)
        exact = map_narrow_to_wide(narrow, wide, H, mid)
        err = np.hypot(*(lut.map_points(mid) - exact).T)
        err = err[np.isfinite(err)]
        object.__setattr__(lut, "max_error_px", float(err.max()) if err.size else 0.0)
        return lut

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) nodes."""
        return self.table.shape[0], self.table.shape[1]

    def check_built_for(self, narrow: CameraModel, wide: CameraModel, H_wide_from_narrow: Any) -> None:
        """Raise CameraModelError unless this table was built for these cameras and H."""
        same = (narrow is self.narrow or narrow == self.narrow) and (wide is self.wide or wide == self.wide)
        H = H_wide_from_narrow
        if not (same and (H is self.H_wide_from_narrow or np.array_equal(np.asarray(H, dtype=np.float64),
                                                                          self.H_wide_from_narrow))):
            raise CameraModelError("lut was built for other cameras or another H_wide_from_narrow")

    def map_points(self, points: Any) -> np.ndarray:
        """Distorted narrow pixels (N, 2) -> distorted wide pixels (N, 2), interpolated."""
        p = as_points(points, 2, "points")
        return np.stack(self._map_xy(p[:, 0], p[:, 1]), axis=1)

    def _map_xy(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.shape
        inv = 1.0 / self.step_px
        u = (px - self.origin_px[0]) * inv
        v = (py - self.origin_px[1]) * inv
        # NaN fails every comparison, so it takes the slow path too
        fast = u.size > 0 and bool(u.min() >= 0 and u.max() <= nx - 1 and v.min() >= 0 and v.max() <= ny - 1)
        if not fast:
            inside = (u >= 0) & (u <= nx - 1) & (v >= 0) & (v <= ny - 1)
            u[~inside] = 0.0
            v[~inside] = 0.0
        j = np.minimum(u.astype(np.intp), nx - 2)  # u >= 0: truncation is floor
        i = np.minimum(v.astype(np.intp), ny - 2)
        fu = u - j
        fv = v - i
        c = np.take(self._coef, i * (nx - 1) + j, axis=1)  # type: ignore[attr-defined]
        x = c[0] + fu * c[2] + fv * (c[4] + fu * c[6])
        y = c[1] + fu * c[3] + fv * (c[5] + fu * c[7])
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


# ------------------------------------------------------------------------ exact predicates
def _orient_exact(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> int:
    fa = [Fraction(v) for v in (ax, ay, bx, by, cx, cy)]
    det = (fa[0] - fa[4]) * (fa[3] - fa[5]) - (fa[1] - fa[5]) * (fa[2] - fa[4])
    return (det > 0) - (det < 0)


def _orient(ax: Any, ay: Any, bx: Any, by: Any, cx: Any, cy: Any) -> np.ndarray:
    """Exact sign (int8, broadcast) of ``orient2d(a, b, c) = cross(b - a, c - a)``.

    Positive when a, b, c turn the way this package's polygons run (positive shoelace area).
    The float value decides where Shewchuk's bound proves its sign; the rest are exact
    rationals (floats convert to fractions without rounding).
    """
    detleft = (ax - cx) * (by - cy)
    detright = (ay - cy) * (bx - cx)
    det = detleft - detright
    sign = np.sign(det).astype(np.int8)
    # detleft == 0 is exact (a float difference is 0 only for equal operands), and then so is
    # the sign of det = -detright; otherwise the bound decides
    unsure = (np.abs(det) <= _CCW_ERRBOUND * (np.abs(detleft) + np.abs(detright))) & (detleft != 0)
    if unsure.any():
        args = np.broadcast_arrays(ax, ay, bx, by, cx, cy)
        for k in zip(*np.nonzero(unsure), strict=True):
            sign[k] = _orient_exact(*(float(a[k]) for a in args))
    return sign


@dataclass(frozen=True, eq=False)
class _Edges:
    """A polygon's edges ``a -> b`` prepared once, (K,) arrays each."""

    ax: np.ndarray
    ay: np.ndarray
    bx: np.ndarray
    by: np.ndarray
    xmin: np.ndarray
    xmax: np.ndarray
    ymin: np.ndarray
    ymax: np.ndarray
    up: np.ndarray  # by > ay
    # the non-vertical edges for areas, left to right: from (xl, yl) to x = xr with ``slope``;
    # ``sgn`` +1 where the edge runs towards +x
    xl: np.ndarray
    xr: np.ndarray
    yl: np.ndarray
    slope: np.ndarray
    sgn: np.ndarray
    tab: np.ndarray  # (5, K') rows xl, xr, yl, slope, sgn: one gather per batch of areas
    seg: np.ndarray  # (4, K) rows ax, ay, bx, by
    # for the float filter of "edge meets open box" (see _rect_areas_t): the vertical edges
    # (x, ymin, ymax), rows (3, V), and the filter's tolerance per unit of coordinate size;
    # ``tol_scale`` 0 when slopes are too steep for the filter (then only the exact test runs)
    vert: np.ndarray
    tol_scale: float
    cmax: float
    memo: dict = field(default_factory=dict, repr=False)  # _bbox_consts

    @classmethod
    def of(cls, poly: np.ndarray) -> _Edges:
        nxt = np.roll(poly, -1, axis=0)
        ax, ay, bx, by = poly[:, 0], poly[:, 1], nxt[:, 0], nxt[:, 1]
        keep = ax != bx  # vertical edges carry no area
        fwd = bx[keep] > ax[keep]
        xl = np.where(fwd, ax[keep], bx[keep])
        xr = np.where(fwd, bx[keep], ax[keep])
        yl = np.where(fwd, ay[keep], by[keep])
        yr = np.where(fwd, by[keep], ay[keep])
        slope, sgn = (yr - yl) / (xr - xl), np.where(fwd, 1.0, -1.0)
        smax = float(np.abs(slope).max()) if slope.size else 0.0
        tol_scale = 1e-12 * (1.0 + smax) if np.isfinite(smax) and smax < 1e12 else 0.0
        vert = np.stack([ax[~keep], np.minimum(ay, by)[~keep], np.maximum(ay, by)[~keep]])
        return cls(ax.copy(), ay.copy(), bx, by, np.minimum(ax, bx), np.maximum(ax, bx), np.minimum(ay, by),
                   np.maximum(ay, by), by > ay, xl, xr, yl, slope, sgn, np.stack([xl, xr, yl, slope, sgn]),
                   np.stack([ax, ay, bx, by]), vert, tol_scale, float(np.abs(poly).max()))


_PREPARED: weakref.WeakKeyDictionary[Region, _Edges] = weakref.WeakKeyDictionary()


def _region_edges(region: Any) -> _Edges:
    if not isinstance(region, Region):
        raise CameraModelError(f"region must be a dualcam_calib.region.Region, got {type(region).__name__}")
    e = _PREPARED.get(region)
    if e is None:
        e = _PREPARED[region] = _Edges.of(region.polygon_px)
    return e


def _inside_even_odd(px: np.ndarray, py: np.ndarray, e: _Edges) -> np.ndarray:
    """(n,) bool, exact for points off the boundary: even-odd crossing number with exact signs."""
    x, y = px[:, None], py[:, None]
    straddle = (e.ay > y) != (e.by > y)
    s = _orient(e.ax, e.ay, e.bx, e.by, x, y)
    # the edge crosses the ray to the right of p iff p lies on the edge's left, seen going up in y
    right = straddle & np.where(e.up, s > 0, s < 0)
    return np.count_nonzero(right, axis=1) % 2 == 1


def _on_boundary(px: np.ndarray, py: np.ndarray, e: _Edges) -> np.ndarray:
    """(n,) bool: exactly on the polygon's boundary."""
    x, y = px[:, None], py[:, None]
    within = (x >= e.xmin) & (x <= e.xmax) & (y >= e.ymin) & (y <= e.ymax)
    s = _orient(e.ax, e.ay, e.bx, e.by, x, y)
    return np.any(within & (s == 0), axis=1)


def _in_closed(px: np.ndarray, py: np.ndarray, e: _Edges) -> np.ndarray:
    return _on_boundary(px, py, e) | _inside_even_odd(px, py, e)


def _segment_in_polygon(x0: float, y0: float, x1: float, y1: float, e: _Edges) -> bool:
    """Is the axis-aligned segment (or point) ``(x0, y0)-(x1, y1)`` inside the closed polygon?

    The segment is cut wherever the boundary meets it (vertices on it, proper crossings); each
    piece then lies wholly inside, outside or on the boundary, and its midpoint decides.
    """
    if not _in_closed(np.array([x0, x1]), np.array([y0, y1]), e).all():
        return False
    if x0 == x1 and y0 == y1:
        return True
    horizontal = y0 == y1
    lo, hi = (x0, x1) if horizontal else (y0, y1)
    va, vb = (e.ax, e.bx) if horizontal else (e.ay, e.by)  # along the segment
    wa, wb = (e.ay, e.by) if horizontal else (e.ax, e.bx)  # across it; the segment sits at c
    c = y0 if horizontal else x0
    proper = ((wa < c) & (wb > c)) | ((wa > c) & (wb < c))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = va + (c - wa) * (vb - va) / (wb - wa)
    cuts = np.concatenate([[lo, hi], va[(wa == c) & (va > lo) & (va < hi)], t[proper & (t > lo) & (t < hi)]])
    params = np.unique(cuts)
    mids = 0.5 * (params[:-1] + params[1:])
    fixed = np.full(mids.shape, c)
    mx, my = (mids, fixed) if horizontal else (fixed, mids)
    return bool(_in_closed(mx, my, e).all())


def _misses_boundary(f: np.ndarray, e: _Edges) -> np.ndarray:
    """(F,) bool: no polygon edge meets the open box, for boxes (4, F) (rows x0, y0, x1, y1)
    with positive area.

    An edge misses the open box iff an axis separates them: x, y, or the edge's normal (the
    separating-axis theorem; with ``<=`` it is exact for sets that touch, too).
    """
    x0, y0, x1, y1 = f[:, :, None]
    near = (e.xmax > x0) & (e.xmin < x1) & (e.ymax > y0) & (e.ymin < y1)  # no x or y separation
    clear = np.ones(f.shape[1], dtype=bool)
    fi, ki = near.nonzero()
    if fi.size:
        c = f.take(fi, axis=1)
        ax, ay, bx, by = e.seg.take(ki, axis=1)
        s = _orient(ax, ay, bx, by, c[[0, 2, 2, 0]], c[[1, 1, 3, 3]])  # the 4 corners, (4, P)
        meets = (s.max(axis=0) > 0) & (s.min(axis=0) < 0)
        clear[fi[meets]] = False
    return clear


def boxes_inside_region(boxes: Any, region: Region) -> np.ndarray:
    """(M,) bool: each box (closed rectangle) lies wholly inside the closed polygon of ``region``.

    Exact (see the module docstring): a box touching the boundary from inside, or with an edge
    along a polygon edge, is inside; step 1 of :func:`fuse`.
    """
    b = validate_boxes(boxes)
    return _geometry(np.empty((0, 4)), b, _region_edges(region), region.bbox_px)[0]


# ------------------------------------------------------------------------ areas
def _rect_areas(r: np.ndarray, e: _Edges) -> np.ndarray:
    return _rect_areas_t(np.ascontiguousarray(r.T), e)


def _rect_areas_t(r: np.ndarray, e: _Edges, tol: float = 0.0) -> Any:
    """Areas (R,) of ``rect & polygon`` for rectangles (4, R), rows x0, y0, x1, y1.

    ``tol > 0``: also a float filter for "a non-vertical polygon edge meets the open rect",
    per rect ``>= 1`` where one surely does, ``0`` where none does, in between where the
    float values cannot tell (the edge's y within ``tol`` of touching); ``tol`` must exceed
    the rounding error of the edge's y over its piece (``p``, ``p + d`` below).
    """
    # only (rectangle, edge) pairs overlapping in x contribute
    ri, ei = ((e.xl < r[2, :, None]) & (e.xr > r[0, :, None])).nonzero()
    x0, y0, x1, y1 = r.take(ri, axis=1)
    xl, xr, yl, sl, sg = e.tab.take(ei, axis=1)
    u0 = np.maximum(xl, x0)
    length = np.minimum(xr, x1) - u0  # > 0
    p = (u0 - xl) * sl + (yl - y0)  # the edge's y at the piece's left end, relative to y0
    d = length * sl  # and its rise over the piece
    span = y1 - y0
    # the piece in t = 0..1 splits where y crosses y0 and y1: constant (clamped) on [0, t1] and
    # [t2, 1], linear in between. d == 0 gives t1 = t2 in {0, 1}, or 0 and 1 for 0 < p < span:
    # the right answer either way; 0 / 0 only for span == 0, zeroed below
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = -(p / d)
        tb = (span - p) / d
    t1 = np.minimum(np.maximum(np.fmin(ta, tb), 0.0), 1.0)
    t2 = np.minimum(np.maximum(np.fmax(ta, tb), 0.0), 1.0)
    cp = np.minimum(np.maximum(p, 0.0), span)
    q = p + d
    cq = np.minimum(np.maximum(q, 0.0), span)
    val = (t1 * cp + (t2 - t1) * (p + 0.5 * (t1 + t2) * d) + (1.0 - t2) * cq) * length * sg
    val[span == 0] = 0.0
    areas = np.abs(np.bincount(ri, weights=val, minlength=r.shape[1]))
    if tol <= 0.0:
        return areas
    # the edge meets the open rect iff over its piece (open in x) its y, from p to q, takes a
    # value in (0, span): iff min(p, q) < span and max(p, q) > 0
    lo, hi = np.minimum(p, q) - span, np.maximum(p, q)
    meet = (lo < -tol) & (hi > tol)
    miss = (lo >= tol) | (hi <= -tol)
    return areas, np.bincount(ri, weights=np.where(meet, 1.0, np.where(miss, 0.0, 1e-300)),
                              minlength=r.shape[1])


def rect_polygon_areas(rects: Any, polygon: Any) -> np.ndarray:
    """Area (R,) of ``rect & polygon`` for axis-aligned rectangles (R, 4) and a simple polygon (K, 2).

    Green's theorem (see the module docstring): ``area = -sum_edges sign(dx) * integral over the
    edge's x-range inside [x0, x1] of clamp(y(x), y0, y1) - y0``, the clamped linear function
    integrated exactly piece by piece. Either polygon orientation. Vectorised over rectangles x
    edges.
    """
    r = validate_boxes(rects, "rects")
    poly = polygon.polygon_px if isinstance(polygon, Region) else np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3 or not np.all(np.isfinite(poly)):
        raise CameraModelError(f"polygon must be a finite (K, 2) array with K >= 3, got shape {poly.shape}")
    e = _region_edges(polygon) if isinstance(polygon, Region) else _Edges.of(poly)
    return _rect_areas(r, e)


_SIGNS = np.array([[-1.0], [-1.0], [1.0], [1.0]])
_all_rows = functools.partial(np.logical_and.reduce, axis=0)
_any_rows = functools.partial(np.logical_or.reduce, axis=0)
_any_cols = functools.partial(np.logical_or.reduce, axis=1)


_DENSE_PAIRS = 65536  # up to this many box x rect pairs (2 MB), test them all: no grid set-up cost


def _pair_rects(nb: np.ndarray, rects: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Narrow boxes (4, N) and rects (4, R), rows x0, y0, x1, y1: the pairs overlapping with
    positive area, ``(i, k, nb[i] & rects[k])`` (the last (4, P)), ordered by (i, k).

    Candidates come from a uniform grid of cells at least as large as the largest rect, so a
    rect sits in at most 2 x 2 cells and a box meets only the rects of the cells it covers
    [broad phase of collision detection; Ericson, Real-Time Collision Detection, ch. 7]: the
    work grows with the boxes and their overlaps, not with N x R. The exact test follows.
    Small sets are tested pair by pair at once (the same pairs in the same order).
    """
    n, r = nb.shape[1], rects.shape[1]
    if n * r <= _DENSE_PAIRS:  # a frame's worth of boxes: all pairs at once is quicker
        both = np.empty((4, n, r))
        np.maximum(nb[:2, :, None], rects[:2, None, :], out=both[:2])
        np.minimum(nb[2:, :, None], rects[2:, None, :], out=both[2:])
        ok = (both[2] > both[0]) & (both[3] > both[1])
        pi, pk = ok.nonzero()
        return pi, pk, both[:, ok]
    ox, oy = float(rects[0].min()), float(rects[1].min())
    span = max(float(rects[2].max()) - ox, float(rects[3].max()) - oy, 1e-300)
    # cells no smaller than the largest rect, and no more of them than ~4 per rect
    cell = max(float(np.max(rects[2] - rects[0])), float(np.max(rects[3] - rects[1])),
               span / max(np.sqrt(4.0 * r), 1.0), 1e-300) * (1 + 1e-9)
    ncol = int(span / cell) + 2

    def cells(x: np.ndarray, o: float) -> np.ndarray:
        return np.clip(np.floor((x - o) / cell), -1, ncol).astype(np.int64) + 1

    # rects into cells: each covers columns c0..c1 and rows r0..r1 (at most 2 of each)
    rc0, rc1, rr0, rr1 = cells(rects[0], ox), cells(rects[2], ox), cells(rects[1], oy), cells(rects[3], oy)
    keys, owners = [], []
    for dc in (0, 1):
        for dr in (0, 1):
            sel = (rc0 + dc <= rc1) & (rr0 + dr <= rr1)
            k = np.nonzero(sel)[0]
            keys.append((rr0[k] + dr) * (ncol + 2) + rc0[k] + dc)
            owners.append(k)
    key, owner = np.concatenate(keys), np.concatenate(owners)
    order = np.argsort(key, kind="stable")
    key, owner = key.take(order), owner.take(order)
    # boxes: the cells they cover (outside the grid clipped to its border cells)
    bc0, bc1, br0, br1 = cells(nb[0], ox), cells(nb[2], ox), cells(nb[1], oy), cells(nb[3], oy)
    nc, nr = np.maximum(bc1 - bc0 + 1, 0), np.maximum(br1 - br0 + 1, 0)
    per = nc * nr
    bi = np.repeat(np.arange(n), per)
    local = np.arange(bi.size) - np.repeat(np.cumsum(per) - per, per)
    cell_key = ((br0.take(bi) + local // nc.take(bi)) * (ncol + 2) + bc0.take(bi)
                + local % nc.take(bi))
    lo, hi = np.searchsorted(key, cell_key, "left"), np.searchsorted(key, cell_key, "right")
    cnt = hi - lo
    pi = np.repeat(bi, cnt)
    pk = owner.take(np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(pi.size))
    # a rect in several cells a box covers is met several times: once is enough
    pair = np.unique(pi * r + pk)
    pi, pk = pair // r, pair % r
    both = np.empty((4, pi.size))
    np.maximum(nb[:2].take(pi, axis=1), rects[:2].take(pk, axis=1), out=both[:2])
    np.minimum(nb[2:].take(pi, axis=1), rects[2:].take(pk, axis=1), out=both[2:])
    ok = (both[2] > both[0]) & (both[3] > both[1])
    return pi[ok], pk[ok], both[:, ok]


def _inside(wb: np.ndarray, wj: np.ndarray, g: np.ndarray, e: _Edges, cand: np.ndarray,
            touch: np.ndarray | None = None) -> np.ndarray:
    """Step 1 of :func:`fuse`: (M,) bool, box ``k`` of ``wb`` (4, M) subset of the closed polygon.

    ``wj``: the boxes meeting R0's bbox with positive area, ``g`` their areas inside the
    polygon; ``cand``: the boxes within R0's bbox (only those can lie inside R0); ``touch``:
    the float filter of :func:`_rect_areas_t` for the ``wj`` boxes, or None.
    """
    inside = np.zeros(wb.shape[1], dtype=bool)
    if not cand.any():
        return inside
    flat = _any_rows(wb[2:] == wb[:2])
    for k in (cand & flat).nonzero()[0]:
        inside[k] = _segment_in_polygon(*wb[:, k].tolist(), e)
    full = (cand & ~flat).nonzero()[0]  # a subset of wj
    if full.size:
        f = wb.take(full, axis=1)
        # the open box misses the boundary: it lies wholly inside or wholly outside, so
        # area(B & R0) is area(B) or 0 and the computed area (error ~1e-15 relative) tells
        # which; where it cannot (sub-ulp boxes), the centre's exact even-odd test does
        a = (f[2] - f[0]) * (f[3] - f[1])
        at = np.searchsorted(wj, full)
        ratio = g[at] / np.where(a > 0, a, 1.0)
        tiny = a < 1e-250
        if touch is None:
            # a box with ratio <= 0.25 (and not tiny) is outside whether or not it misses the
            # boundary: only the others need the test
            nk = (tiny | (ratio > 0.25)).nonzero()[0]
            if nk.size == 0:
                return inside
            if nk.size < full.size:
                f, ratio, tiny, full = f.take(nk, axis=1), ratio[nk], tiny[nk], full[nk]
            clear = _misses_boundary(f, e)
        else:
            t = touch[at]
            clear = t < 1.0
            if e.vert.shape[1]:  # vertical edges, exactly
                vx, vy0, vy1 = e.vert[:, None, :]
                x0, y0, x1, y1 = f[:, :, None]
                clear &= ~_any_cols((vx > x0) & (vx < x1) & (vy0 < y1) & (vy1 > y0))
            unsure = clear & (t > 0.0)
            if unsure.any():
                clear[unsure] = _misses_boundary(f[:, unsure], e)
        verdict = ratio > 0.5
        unsure = clear & (tiny | ((ratio > 0.25) & (ratio < 0.75)))
        if unsure.any():
            c = f[:, unsure]
            verdict[unsure] = _inside_even_odd(0.5 * (c[0] + c[2]), 0.5 * (c[1] + c[3]), e)
        inside[full] = clear & verdict
    return inside


def _ious(nb: np.ndarray, pi: np.ndarray, gp: np.ndarray, inter: np.ndarray) -> np.ndarray:
    x0, y0, x1, y1 = nb.take(pi, axis=1)
    a = (x1 - x0) * (y1 - y0)
    inter = np.minimum(inter, np.minimum(a, gp))  # rounding must not push the IoU past 1
    union = a + gp - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _bbox_consts(e: _Edges, rbox: np.ndarray) -> tuple[Any, ...]:
    """What :func:`_geometry` derives from R0's bbox (read-only), kept with ``e``."""
    c = e.memo.get("bbox")
    if c is None or c[0] is not rbox:
        sg = _SIGNS[:, 0]
        c = e.memo["bbox"] = (rbox, (rbox[[2, 3, 0, 1]] * sg)[:, None], (rbox * sg)[:, None], rbox[:2, None],
                              rbox[2:, None], e.tol_scale * (1.0 + max(e.cmax, *map(abs, rbox.tolist()))))
    return c[1:]


def _geometry(nb: np.ndarray, wb: np.ndarray, e: _Edges, rbox: np.ndarray, live_only: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 1 and the IoUs of step 2 of :func:`fuse`, sharing one batch of areas.

    ``nb`` (N, 4) finite narrow boxes, ``wb`` (M, 4) wide boxes. Returns ``inside`` (M,) (box
    subset of the closed polygon) and the pairs ``(i, j, iou)`` with positive IoU between
    ``nb[i]`` and ``G_j = wb[j] & polygon``, for every j (``live_only``: only the j with
    ``inside[j]`` False, all :func:`fuse` needs); all other pairs have IoU 0.
    """
    nb, wb = np.ascontiguousarray(nb.T), np.ascontiguousarray(wb.T)  # rows x0, y0, x1, y1
    # wide boxes meeting R0's bbox with positive area (G is empty for the others), and the
    # narrow-wide pairs overlapping with positive area there
    # rows -x0, -y0, x1, y1 (negation is exact): both bbox tests are one comparison per row
    meets_lim, cand_lim, lo, hi, tol = _bbox_consts(e, rbox)
    ws = wb * _SIGNS
    meets_bbox = _all_rows(ws > meets_lim)
    cand = _all_rows(ws <= cand_lim)  # wholly within R0's bbox
    wj = meets_bbox.nonzero()[0]
    # clipped to R0's bbox, which changes no area inside R0
    w = wb.take(wj, axis=1)
    rects = np.concatenate([np.maximum(w[:2], lo), np.minimum(w[2:], hi)])
    pi = pk = np.empty(0, np.intp)
    if nb.shape[1] and wj.size:
        pi, pk, pr = _pair_rects(nb, rects)
        if pi.size:
            rects = np.concatenate([rects, pr], axis=1)
    if tol > 0.0:
        areas, touch = _rect_areas_t(rects, e, tol)
        touch = touch[:wj.size]
    else:
        areas, touch = _rect_areas_t(rects, e), None
    g, inter = areas[:wj.size], areas[wj.size:]
    inside = _inside(wb, wj, g, e, cand, touch)
    if live_only and pi.size:
        live = ~inside[wj[pk]]
        if not live.all():
            pi, pk, inter = pi[live], pk[live], inter[live]
    if pi.size == 0:
        return inside, pi, pk, np.empty(0)
    return inside, pi, wj[pk], _ious(nb, pi, g[pk], inter)


def region_ious(narrow_boxes_mapped: Any, wide_boxes: Any, region: Region) -> np.ndarray:
    """(N, M) IoU of each mapped narrow box with each wide box's part inside R0 (step 2 of :func:`fuse`).

    ``IoU(b, G) = area(b & G) / area(b | G)``, ``G = wide box & R0``; 0 when the union has zero
    area; NaN rows for NaN (unmappable) narrow boxes. Every pair is evaluated, whether or not
    step 1 of :func:`fuse` keeps the wide box.
    """
    nb = validate_boxes(narrow_boxes_mapped, "narrow_boxes_mapped", allow_nan_rows=True)
    wb = validate_boxes(wide_boxes, "wide_boxes")
    e = _region_edges(region)
    ok = ~np.isnan(nb[:, 0])
    out = np.zeros((nb.shape[0], wb.shape[0]))
    out[~ok] = np.nan
    idx = np.nonzero(ok)[0]
    _, pi, pj, iou = _geometry(nb[idx], wb, e, region.bbox_px)
    out[idx[pi], pj] = iou
    return out


# ------------------------------------------------------------------------ fusion
@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused set of K boxes in distorted wide pixels.

    Attributes:
        boxes: (K, 4) float64; the kept narrow boxes (mapped) first, then the kept wide boxes,
            each group in input order.
        source: (K,) int8, :data:`NARROW` (0) or :data:`WIDE` (1).
        index: (K,) intp, row of the box in its input array.
        scores: (K,) float64, or None when no scores were given.
        classes: (K,) array (the inputs' dtype), or None when no classes were given.
        dropped_unmappable: (U,) intp, rows of ``narrow_boxes_mapped`` that are NaN (the box
            could not be mapped into the wide frame, see :func:`map_boxes`); never in the output.
    """

    boxes: np.ndarray
    source: np.ndarray
    index: np.ndarray
    scores: np.ndarray | None
    classes: np.ndarray | None
    dropped_unmappable: np.ndarray


def _carried(narrow: Any, wide: Any, n: int, m: int, what: str, numeric: bool) -> tuple[Any, Any]:
    if narrow is None and wide is None:
        return None, None
    if narrow is None or wide is None:
        raise CameraModelError(f"give both narrow_{what} and wide_{what}, or neither")
    out = []
    for name, values, size in ((f"narrow_{what}", narrow, n), (f"wide_{what}", wide, m)):
        try:
            arr = np.asarray(values, dtype=np.float64) if numeric else np.asarray(values)
        except (TypeError, ValueError) as exc:
            raise CameraModelError(f"{name} is not a numeric array: {exc}") from None
        if arr.shape != (size,):
            raise CameraModelError(f"{name} must have shape ({size},), one per box, got {arr.shape}")
        out.append(arr)
    return out[0], out[1]


#: the fusion IoU threshold of Algorithm 1 when a calibration does not set one
DEFAULT_ZETA = 0.5


def zeta_problem(zeta: Any) -> str:
    """Why ``zeta`` is not a fusion IoU threshold, or "": the one rule for the CLI option, the
    calib.yaml reader and :func:`fuse`."""
    if isinstance(zeta, bool) or not isinstance(zeta, (int, float, np.floating, np.integer)) \
            or not (0.0 < zeta <= 1.0):
        return f"must be a number in (0, 1], got {zeta!r}"
    return ""


def fuse(narrow_boxes_mapped: Any, wide_boxes: Any, region: Region, zeta: float = 0.5,
         narrow_scores: Any = None, wide_scores: Any = None, narrow_classes: Any = None,
         wide_classes: Any = None) -> FusionResult:
    """Fuse mapped narrow boxes (N, 4) with wide boxes (M, 4), both in distorted wide pixels.

    The rule, exactly (R0 = ``region.polygon_px``, closed):
        1. drop every wide box B with ``B subset R0``;
        2. for each remaining wide box B, with ``G = B & R0``, drop every narrow box b with
           ``area(b & G) / area(b | G) >= zeta`` (a zero-area union gives IoU 0, so a zero-area
           box never drops or is dropped in this step); ties drop, and an IoU less than
           ``zeta *`` :data:`TIE_RTOL` below zeta counts as a tie;
        3. return the kept narrow boxes, then the kept wide boxes.
    Classes play no part in the rule; scores and classes are only carried along.

    A NaN row of ``narrow_boxes_mapped`` (a box :func:`map_boxes` could not map) has no place
    in the wide frame: it is not in the output and is listed in ``dropped_unmappable``. Boxes
    partly outside R0 or the wide image are used as they are (not clipped).

    Args:
        narrow_boxes_mapped: (N, 4), e.g. from :func:`map_boxes`; all-NaN rows allowed.
        wide_boxes: (M, 4), finite.
        region: R0, from :func:`~dualcam_calib.region.region_r0`; any simple polygon works.
        zeta: IoU threshold in (0, 1].
        narrow_scores, wide_scores: (N,), (M,) numbers, both or neither.
        narrow_classes, wide_classes: (N,), (M,) labels of any dtype, both or neither.
    Raises:
        CameraModelError: on malformed boxes, scores, classes, region or zeta.
    """
    nb, all_mappable = _boxes_fast(narrow_boxes_mapped, "narrow_boxes_mapped", True)
    wb = _boxes_fast(wide_boxes, "wide_boxes", False)[0]
    e = _region_edges(region)
    if problem := zeta_problem(zeta):
        raise CameraModelError(f"zeta {problem}")
    n, m = nb.shape[0], wb.shape[0]
    sn, sw = _carried(narrow_scores, wide_scores, n, m, "scores", True)
    cn, cw = _carried(narrow_classes, wide_classes, n, m, "classes", False)

    if all_mappable:
        inside, pi, _, iou = _geometry(nb, wb, e, region.bbox_px, True)
        keep_n = np.ones(n, dtype=bool)
        keep_n[pi[iou >= zeta * (1.0 - TIE_RTOL)]] = False
        unmappable = np.empty(0, np.intp)
    else:
        mappable = ~np.isnan(nb[:, 0])
        valid = mappable.nonzero()[0]
        inside, pi, _, iou = _geometry(nb if valid.size == n else nb[valid], wb, e, region.bbox_px, True)
        keep_n = mappable.copy()
        keep_n[valid[pi[iou >= zeta * (1.0 - TIE_RTOL)]]] = False
        unmappable = (~mappable).nonzero()[0].astype(np.intp)

    kn, kw = keep_n.nonzero()[0], (~inside).nonzero()[0]
    source = np.ones(kn.size + kw.size, np.int8)  # WIDE
    source[:kn.size] = NARROW
    return FusionResult(
        boxes=np.concatenate([nb[kn], wb[kw]]),
        source=source,
        index=np.concatenate([kn, kw]).astype(np.intp, copy=False),
        scores=None if sn is None else np.concatenate([sn[kn], sw[kw]]),
        classes=None if cn is None else np.concatenate([cn[kn], cw[kw]]),
        dropped_unmappable=unmappable,
    )
