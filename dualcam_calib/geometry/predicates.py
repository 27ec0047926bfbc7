"""Exact geometric predicates and polygon-rectangle measures (numpy only).

Signs of 2-D orientation determinants are evaluated exactly: a float filter with Shewchuk's
error bound [Shewchuk, "Adaptive precision floating-point arithmetic", DCG 18(3), 1997] decides
where it can, exact rationals (floats convert to fractions without rounding) decide the rest.
On them rest the point-in-polygon test (even-odd, exact off the boundary; the boundary itself
tested exactly), segment containment, the "edge meets an open box" test, and the area of a
rectangle's intersection with a polygon by Green's theorem: ``area(rect & P) = -contour(g(x)
H(y) dx)`` over P's boundary, with g the rectangle's x indicator and ``H(y) = clamp(y, y0, y1) -
y0``, piecewise linear per edge, integrated exactly and vectorised over rectangles x edges.

Polygons are :class:`PreparedPolygon` (edges arranged once per polygon; :class:`~.polygon.Region`
keeps its own), any orientation for areas.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from ..errors import InputError
from .boxes import validate_boxes

_EPS = 2.0**-53
_CCW_ERRBOUND = (3.0 + 16.0 * _EPS) * _EPS  # Shewchuk's ccwerrboundA for orient2d


def _orient_exact(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> int:
    fa = [Fraction(v) for v in (ax, ay, bx, by, cx, cy)]
    det = (fa[0] - fa[4]) * (fa[3] - fa[5]) - (fa[1] - fa[5]) * (fa[2] - fa[4])
    return (det > 0) - (det < 0)


def orient(ax: Any, ay: Any, bx: Any, by: Any, cx: Any, cy: Any) -> np.ndarray:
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
class PreparedPolygon:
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

    @classmethod
    def of(cls, poly: np.ndarray) -> PreparedPolygon:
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


def points_inside(px: np.ndarray, py: np.ndarray, e: PreparedPolygon) -> np.ndarray:
    """(n,) bool, exact for points off the boundary: even-odd crossing number with exact signs."""
    x, y = px[:, None], py[:, None]
    straddle = (e.ay > y) != (e.by > y)
    s = orient(e.ax, e.ay, e.bx, e.by, x, y)
    # the edge crosses the ray to the right of p iff p lies on the edge's left, seen going up in y
    right = straddle & np.where(e.up, s > 0, s < 0)
    return np.count_nonzero(right, axis=1) % 2 == 1


def points_on_boundary(px: np.ndarray, py: np.ndarray, e: PreparedPolygon) -> np.ndarray:
    """(n,) bool: exactly on the polygon's boundary."""
    x, y = px[:, None], py[:, None]
    within = (x >= e.xmin) & (x <= e.xmax) & (y >= e.ymin) & (y <= e.ymax)
    s = orient(e.ax, e.ay, e.bx, e.by, x, y)
    return np.any(within & (s == 0), axis=1)


def points_in_closed(px: np.ndarray, py: np.ndarray, e: PreparedPolygon) -> np.ndarray:
    return points_on_boundary(px, py, e) | points_inside(px, py, e)


def segment_in_polygon(x0: float, y0: float, x1: float, y1: float, e: PreparedPolygon) -> bool:
    """Is the axis-aligned segment (or point) ``(x0, y0)-(x1, y1)`` inside the closed polygon?

    The segment is cut wherever the boundary meets it (vertices on it, proper crossings); each
    piece then lies wholly inside, outside or on the boundary, and its midpoint decides.
    """
    if not points_in_closed(np.array([x0, x1]), np.array([y0, y1]), e).all():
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
    return bool(points_in_closed(mx, my, e).all())


def misses_boundary(f: np.ndarray, e: PreparedPolygon) -> np.ndarray:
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
        s = orient(ax, ay, bx, by, c[[0, 2, 2, 0]], c[[1, 1, 3, 3]])  # the 4 corners, (4, P)
        meets = (s.max(axis=0) > 0) & (s.min(axis=0) < 0)
        clear[fi[meets]] = False
    return clear


# ------------------------------------------------------------------------ areas
def rect_areas(r: np.ndarray, e: PreparedPolygon) -> np.ndarray:
    return rect_areas_t(np.ascontiguousarray(r.T), e)


#: (rectangle, edge) tests per batch of :func:`rect_areas_t`: its memory stays ~150 MB however
#: many rectangles come (each rect's sum is its own: batches give the same bits)
_AREA_BATCH = 2**20


def rect_areas_t(r: np.ndarray, e: PreparedPolygon, tol: float = 0.0) -> Any:
    """Areas (R,) of ``rect & polygon`` for rectangles (4, R), rows x0, y0, x1, y1.

    ``tol > 0``: also a float filter for "a non-vertical polygon edge meets the open rect",
    per rect ``>= 1`` where one surely does, ``0`` where none does, in between where the
    float values cannot tell (the edge's y within ``tol`` of touching); ``tol`` must exceed
    the rounding error of the edge's y over its piece (``p``, ``p + d`` below).
    """
    step = max(1, _AREA_BATCH // max(1, e.xl.size))
    if r.shape[1] <= step:
        return _rect_areas_batch(r, e, tol)
    parts = [_rect_areas_batch(r[:, k:k + step], e, tol) for k in range(0, r.shape[1], step)]
    if tol <= 0.0:
        return np.concatenate(parts)
    return np.concatenate([a for a, _ in parts]), np.concatenate([t for _, t in parts])


def _rect_areas_batch(r: np.ndarray, e: PreparedPolygon, tol: float) -> Any:
    # only (rectangle, edge) pairs overlapping in x contribute
    ri, ei = ((e.xl < r[2, :, None]) & (e.xr > r[0, :, None])).nonzero()
    x0, y0, x1, y1 = r.take(ri, axis=1)
    xl, xr, yl, sl, sg = e.tab.take(ei, axis=1)
    u0 = np.maximum(xl, x0)
    length = np.minimum(xr, x1) - u0  # > 0
    p = (u0 - xl) * sl + (yl - y0)  # the edge's y at the piece's ends, relative to y0
    q = p + length * sl
    # the mean over the piece of clamp(y, 0, span), y running linearly from p to q, does not
    # depend on the direction: with a <= b the ends, it is the integral of the clamp over
    # [a, b] over (b - a): y^2 / 2 between the clamped ends, span times the part above span;
    # each term is a difference of the ends over b - a, a weight in [0, 1] however short
    # [a, b] (a nearly flat edge), so nothing blows up; a == b is clamp(a)
    a, b = np.minimum(p, q), np.maximum(p, q)
    span = y1 - y0
    lo = np.minimum(np.maximum(a, 0.0), span)
    hi = np.minimum(np.maximum(b, 0.0), span)
    num = (hi - lo) * (hi + lo) * 0.5 + span * (np.maximum(b, span) - np.maximum(a, span))
    width = b - a
    mean = np.divide(num, width, out=lo, where=width > 0.0)
    areas = np.abs(np.bincount(ri, weights=mean * length * sg, minlength=r.shape[1]))
    if tol <= 0.0:
        return areas
    # the edge meets the open rect iff over its piece (open in x) its y takes a value in
    # (0, span): iff a < span and b > 0
    a = a - span
    meet = (a < -tol) & (b > tol)
    miss = (a >= tol) | (b <= -tol)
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
    if isinstance(polygon, PreparedPolygon):
        return rect_areas(r, polygon)
    prepared = getattr(polygon, "prepared", None)  # a Region keeps its own
    if isinstance(prepared, PreparedPolygon):
        return rect_areas(r, prepared)
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3 or not np.all(np.isfinite(poly)):
        raise InputError(f"polygon must be a finite (K, 2) array with K >= 3, got shape {poly.shape}")
    return rect_areas(r, PreparedPolygon.of(poly))



