"""Polygons and the Region type (numpy only).

Polygon convention (the whole package): ``(K, 2)`` float64 vertices in pixels, not closed
(first != last), ordered with a *positive* shoelace signed area in ``(x, y)`` pixel coordinates,
which is *clockwise as displayed* (y down), the same order as
:func:`~dualcam_calib.runtime.mapping.image_border`.

Outlines are simplified by a float64 Douglas-Peucker [Douglas & Peucker, Cartographica 10(2),
1973] that keeps every sample within the tolerance of the result, and clipped to a rectangle
by Sutherland-Hodgman [Sutherland & Hodgman, CACM 17(1), 1974].

:func:`polygon_iou` computes the IoU of two simple polygons exactly (up to float64 rounding),
without a geometry library: by Green's theorem the area of ``A & B`` is the contour integral
``1/2 (x dy - y dx)`` over its boundary, which is made of the pieces of A's edges inside B and
the pieces of B's edges inside A (a stretch where both boundaries coincide counted once when
they run the same way, not at all when they run opposite ways). Point-in-polygon is the exact
test of :mod:`.predicates`, the one used everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from .predicates import PreparedPolygon, points_inside

_CHUNK = 2_000_000  # elements per broadcast block (points x edges)
#: rows -x0, -y0, x1, y1 of a box: negated so that "within a bbox" is one comparison per row
_SIGNS = np.array([[-1.0], [-1.0], [1.0], [1.0]])


# ------------------------------------------------------------------ small geometry
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_area(poly: np.ndarray) -> float:
    """Shoelace signed area of a closed-implicitly polygon (positive = this module's order)."""
    p = np.asarray(poly, dtype=np.float64)
    if p.shape[0] < 3:
        return 0.0
    q = p - p.mean(axis=0)  # centred: no cancellation at ~1000 px
    return 0.5 * float(np.sum(_cross(q, np.roll(q, -1, axis=0))))


def oriented(poly: np.ndarray) -> np.ndarray:
    return poly[::-1].copy() if signed_area(poly) < 0 else poly


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each of ``points`` (N, 2) to the segment a-b."""
    d = b - a
    dd = float(d @ d)
    if dd == 0.0:
        return np.hypot(points[:, 0] - a[0], points[:, 1] - a[1])
    t = np.clip(((points - a) @ d) / dd, 0.0, 1.0)
    proj = a + t[:, None] * d
    return np.hypot(points[:, 0] - proj[:, 0], points[:, 1] - proj[:, 1])


def distance_to_boundary(points: Any, poly: Any) -> np.ndarray:
    """Distance (N,) of each point to the boundary (closed outline) of ``poly`` (K, 2)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(poly, dtype=np.float64)
    a, d = v, np.roll(v, -1, axis=0) - v
    dd = np.einsum("ij,ij->i", d, d)
    out = np.empty(p.shape[0])
    step = max(1, _CHUNK // max(v.shape[0], 1))
    for s in range(0, p.shape[0], step):
        w = p[s:s + step, None, :] - a[None]
        t = np.clip(np.divide(np.einsum("nkj,kj->nk", w, d), dd, out=np.zeros(w.shape[:2]),
                              where=dd > 0), 0.0, 1.0)
        r = w - t[..., None] * d[None]
        out[s:s + step] = np.sqrt(np.min(np.einsum("nkj,nkj->nk", r, r), axis=1))
    return out


def is_simple(poly: np.ndarray) -> bool:
    """No two non-adjacent edges of the closed polygon intersect (touching counts)."""
    k = poly.shape[0]
    p, r = poly, np.roll(poly, -1, axis=0) - poly
    step = max(1, _CHUNK // k)
    idx = np.arange(k)
    for s in range(0, k, step):
        i = idx[s:s + step, None]
        w = p[None, :, :] - p[s:s + step, None, :]  # q0 - p0
        den = _cross(r[s:s + step, None, :], r[None, :, :])
        ns = _cross(w, r[None, :, :])
        nt = _cross(w, r[s:s + step, None, :])
        with np.errstate(divide="ignore", invalid="ignore"):
            sp, tp = ns / den, nt / den
        hit = (den != 0) & (sp >= 0) & (sp <= 1) & (tp >= 0) & (tp <= 1)
        adjacent = (np.abs(i - idx[None, :]) <= 1) | (np.abs(i - idx[None, :]) == k - 1)
        if np.any(hit & ~adjacent):
            return False
    return True


# ------------------------------------------------------------------ Douglas-Peucker
def simplify_closed(points: Any, tolerance_px: float) -> np.ndarray:
    """Douglas-Peucker simplification of a closed outline, float64; returns a subset of vertices.

    Every input point is within ``tolerance_px`` (point-to-*segment* distance) of the edge of
    the output that replaced it, hence of the output polygon's boundary. The outline is split
    at vertex 0 and the vertex farthest from it, and each half is simplified recursively (with
    an explicit stack).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    if n <= 3:
        return pts.copy()
    j = int(np.argmax(np.hypot(pts[:, 0] - pts[0, 0], pts[:, 1] - pts[0, 1])))
    ext = np.concatenate([pts, pts[:1]])  # index n is vertex 0 again
    keep = np.zeros(n + 1, dtype=bool)
    keep[[0, j, n]] = True
    stack = [(0, j), (j, n)]
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        dist = _segment_distance(ext[i + 1:k], ext[i], ext[k])
        m = int(np.argmax(dist))
        if dist[m] > tolerance_px:
            mid = i + 1 + m
            keep[mid] = True
            stack.extend([(i, mid), (mid, k)])
    return pts[keep[:n]]


# ------------------------------------------------------------------ Sutherland-Hodgman
def _clip_halfplane(poly: np.ndarray, axis: int, value: float, keep_above: bool) -> np.ndarray:
    """Clip against ``poly[:, axis] >= value`` (or ``<=``), vectorised Sutherland-Hodgman step."""
    if poly.shape[0] == 0:
        return poly
    c = poly[:, axis]
    inside = c >= value if keep_above else c <= value
    nxt = np.roll(poly, -1, axis=0)
    inside_next = np.roll(inside, -1)
    crosses = inside != inside_next
    with np.errstate(divide="ignore", invalid="ignore"):  # t is used only where the edge crosses
        t = (value - c) / (nxt[:, axis] - c)
        hit = poly + t[:, None] * (nxt - poly)
    hit[:, axis] = value
    out = np.stack([hit, nxt], axis=1)  # per edge: entering/leaving point, then its end
    mask = np.stack([crosses, inside_next], axis=1)
    return out[mask]


def _drop_redundant(poly: np.ndarray, lines: list[tuple[int, float]]) -> np.ndarray:
    """Remove repeated vertices and the inner vertices of runs along one clip line."""
    if poly.shape[0] == 0:
        return poly
    poly = poly[np.any(poly != np.roll(poly, 1, axis=0), axis=1)]
    if poly.shape[0] < 3:
        return poly
    drop = np.zeros(poly.shape[0], dtype=bool)
    for axis, value in lines:
        on = poly[:, axis] == value
        drop |= on & np.roll(on, 1) & np.roll(on, -1)
    return poly[~drop]


def clip_to_rect(poly: Any, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Clip a polygon (K, 2) to the rectangle ``[x0, x1] x [y0, y1]`` (float64, order kept)."""
    p = np.asarray(poly, dtype=np.float64)
    for axis, value, above in ((0, x0, True), (0, x1, False), (1, y0, True), (1, y1, False)):
        p = _clip_halfplane(p, axis, value, above)
    return _drop_redundant(p, [(0, x0), (0, x1), (1, y0), (1, y1)])


# ------------------------------------------------------------------ the region
@dataclass(frozen=True, eq=False)
class Region:
    """A polygonal region of the wide image and its bounding box.

    Attributes:
        polygon_px: (K, 2) float64, K >= 3, not closed, positive shoelace area (clockwise as
            displayed); a polygon given the other way round is reversed on construction.
        bbox_px: (4,) float64 ``x0, y0, x1, y1``, enclosing the polygon.
    Both arrays are read-only copies. ``prepared`` (the polygon's edges arranged for the exact
    tests of :mod:`.predicates`) and ``bbox_limits`` (the bbox as the fusion rule compares
    against it) are derived on construction.
    """

    polygon_px: np.ndarray
    bbox_px: np.ndarray
    prepared: PreparedPolygon = field(init=False, repr=False)
    bbox_limits: tuple[Any, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            poly = np.array(self.polygon_px, dtype=np.float64)
            bbox = np.array(self.bbox_px, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"region polygon_px/bbox_px are not numeric arrays: {exc}") from None
        if poly.ndim != 2 or poly.shape[1] != 2:
            raise InputError(f"region polygon_px must have shape (K, 2), got {poly.shape}")
        if poly.shape[0] < 3:
            raise InputError(f"region polygon_px needs at least 3 vertices, got {poly.shape[0]}")
        if not np.all(np.isfinite(poly)):
            raise InputError("region polygon_px has non-finite (NaN/inf) coordinates")
        if np.array_equal(poly[0], poly[-1]):
            raise InputError("region polygon_px must not be closed (last vertex repeats the first)")
        if bbox.shape != (4,):
            raise InputError(f"region bbox_px must have shape (4,) as x0, y0, x1, y1, got {bbox.shape}")
        if not np.all(np.isfinite(bbox)):
            raise InputError("region bbox_px has non-finite (NaN/inf) values")
        if not (bbox[0] <= bbox[2] and bbox[1] <= bbox[3]):
            raise InputError(f"region bbox_px must have x0 <= x1 and y0 <= y1, got {bbox.tolist()}")
        area = signed_area(poly)
        if area == 0.0:
            raise InputError("region polygon_px has zero area")
        slack = 1e-6 * max(1.0, float(np.abs(bbox).max()))
        if np.any(poly.min(axis=0) < bbox[:2] - slack) or np.any(poly.max(axis=0) > bbox[2:] + slack):
            raise InputError(f"region bbox_px {bbox.tolist()} does not enclose polygon_px")
        if area < 0:
            poly = poly[::-1].copy()
        poly.flags.writeable = False
        bbox.flags.writeable = False
        object.__setattr__(self, "polygon_px", poly)
        object.__setattr__(self, "bbox_px", bbox)
        # what the exact tests and the fusion rule need of the region, prepared once
        prepared = PreparedPolygon.of(poly)
        sg = _SIGNS[:, 0]
        object.__setattr__(self, "prepared", prepared)
        object.__setattr__(self, "bbox_limits", (
            (bbox[[2, 3, 0, 1]] * sg)[:, None], (bbox * sg)[:, None], bbox[:2, None], bbox[2:, None],
            prepared.tol_scale * (1.0 + max(prepared.cmax, *map(abs, bbox.tolist())))))

    @classmethod
    def from_polygon(cls, polygon_px: Any) -> Region:
        """The region of a polygon, with its tight bounding box."""
        p = np.asarray(polygon_px, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] == 0:
            raise InputError(f"region polygon_px must have shape (K, 2), got {p.shape}")
        return cls(p, np.concatenate([p.min(axis=0), p.max(axis=0)]))

    def area_px2(self) -> float:
        """Area in square pixels."""
        return abs(signed_area(self.polygon_px))

    def contains(self, points: Any) -> np.ndarray:
        """(N,) bool: points (N, 2) inside (exact even-odd rule; points on the boundary: either)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 1 and p.shape[0] == 2:
            p = p[None]
        if p.ndim != 2 or p.shape[1] != 2:
            raise InputError(f"points must have shape (N, 2), got {np.shape(points)}")
        b = self.bbox_px
        with np.errstate(invalid="ignore"):
            near = (p[:, 0] >= b[0]) & (p[:, 0] <= b[2]) & (p[:, 1] >= b[1]) & (p[:, 1] <= b[3])
        out = np.zeros(p.shape[0], dtype=bool)
        out[near] = points_inside(p[near, 0], p[near, 1], self.prepared)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain data: ``{"polygon_px": [[x, y], ...], "bbox_px": [x0, y0, x1, y1]}``."""
        return {
            "polygon_px": [[float(x), float(y)] for x, y in self.polygon_px],
            "bbox_px": [float(v) for v in self.bbox_px],
        }

    @classmethod
    def from_dict(cls, data: Any) -> Region:
        """Inverse of :meth:`to_dict`, validated (InputError with the reason)."""
        if not isinstance(data, dict) or not {"polygon_px", "bbox_px"} <= set(data):
            raise InputError("region must be a mapping with keys 'polygon_px' and 'bbox_px'")
        return cls(data["polygon_px"], data["bbox_px"])


# ------------------------------------------------------------------ IoU
def _as_polygon(p: Any, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3 or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be a finite (K, 2) polygon with K >= 3, got shape {a.shape}")
    if np.array_equal(a[0], a[-1]):
        a = a[:-1]
    return oriented(a)


def _boundary_inside(P: np.ndarray, Q: np.ndarray, shared: bool, eps: float) -> float:
    """Sum of ``1/2 cross(start, end)`` over the pieces of P's edges inside Q.

    Pieces lying on Q's boundary count only if ``shared`` and the Q edge runs the same way.
    """
    k, m = P.shape[0], Q.shape[0]
    r_all = np.roll(P, -1, axis=0) - P
    u = np.roll(Q, -1, axis=0) - Q
    ulen = np.hypot(u[:, 0], u[:, 1])
    total = 0.0
    step = max(1, _CHUNK // m)
    for s in range(0, k, step):
        p0, r = P[s:s + step], r_all[s:s + step]
        rlen = np.hypot(r[:, 0], r[:, 1])[:, None]
        rr = rlen * rlen
        w = Q[None, :, :] - p0[:, None, :]  # (kc, m, 2)
        den = _cross(r[:, None, :], u[None, :, :])
        ns = _cross(w, u[None, :, :])
        nt = _cross(w, r[:, None, :])
        parallel = np.abs(den) <= 1e-12 * rlen * ulen[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            sp, tp = ns / den, nt / den
        tol_s, tol_t = eps / np.maximum(rlen, eps), eps / np.maximum(ulen[None, :], eps)
        ok = ~parallel & (sp >= -tol_s) & (sp <= 1 + tol_s) & (tp >= -tol_t) & (tp <= 1 + tol_t)
        kc = p0.shape[0]
        # cut parameters along each P edge as (edge, s) pairs: the ends, the crossings with Q's
        # edges and, for collinear overlaps, Q's edge end points projected on the P edge
        with np.errstate(divide="ignore", invalid="ignore"):
            collinear = parallel & (np.abs(nt) <= eps * rlen)
            ci_e, ci_q = np.nonzero(collinear)
            s0 = np.einsum("nj,nj->n", w[ci_e, ci_q], r[ci_e]) / rr[ci_e, 0]
            s1 = s0 + np.einsum("nj,nj->n", u[ci_q], r[ci_e]) / rr[ci_e, 0]
        xe, xq = np.nonzero(ok)
        edges = np.concatenate([np.arange(kc), np.arange(kc), xe, ci_e, ci_e])
        params = np.clip(np.concatenate([np.zeros(kc), np.ones(kc), sp[xe, xq], s0, s1]), 0.0, 1.0)
        order = np.lexsort((params, edges))
        edges, params = edges[order], params[order]
        valid = (edges[1:] == edges[:-1]) & (params[1:] - params[:-1] > 1e-13)
        if not np.any(valid):
            continue
        ei = edges[:-1][valid]
        sa, sb = params[:-1][valid], params[1:][valid]
        start = p0[ei] + sa[:, None] * r[ei]
        end = p0[ei] + sb[:, None] * r[ei]
        mid = 0.5 * (start + end)
        inside = points_inside(mid[:, 0], mid[:, 1], PreparedPolygon.of(Q))
        dist = distance_to_boundary(mid, Q)
        on = dist <= eps
        if np.any(on):
            # which Q edge the piece lies on, and does it run the same way
            idx = np.nonzero(on)[0]
            same = np.zeros(idx.size, dtype=bool)
            for j0 in range(0, idx.size, max(1, _CHUNK // m)):
                sel = idx[j0:j0 + max(1, _CHUNK // m)]
                dq = _distance_rows(mid[sel], Q, u)
                near = dq <= eps
                dots = r[ei[sel]] @ u.T
                same[j0:j0 + sel.size] = np.any(near & (dots > 0), axis=1)
            inside[idx] = same if shared else False
        total += 0.5 * float(np.sum(_cross(start[inside], end[inside])))
    return total


def _distance_rows(points: np.ndarray, Q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, M) distance of each point to each edge ``Q[j] -> Q[j] + u[j]``."""
    w = points[:, None, :] - Q[None]
    uu = np.einsum("mj,mj->m", u, u)
    t = np.clip(np.divide(np.einsum("nmj,mj->nm", w, u), uu, out=np.zeros(w.shape[:2]), where=uu > 0),
                0.0, 1.0)
    d = w - t[..., None] * u[None]
    return np.sqrt(np.einsum("nmj,nmj->nm", d, d))


def intersection_area(a: Any, b: Any) -> float:
    """Exact area (float64) of the intersection of two simple polygons (K, 2) and (L, 2)."""
    A, B = _as_polygon(a, "a"), _as_polygon(b, "b")
    lo = np.minimum(A.min(axis=0), B.min(axis=0))
    hi = np.maximum(A.max(axis=0), B.max(axis=0))
    if np.any(np.maximum(A.min(axis=0), B.min(axis=0)) > np.minimum(A.max(axis=0), B.max(axis=0))):
        return 0.0  # bounding boxes disjoint
    c = 0.5 * (lo + hi)
    A, B = A - c, B - c
    eps = 1e-9 * max(1.0, float(np.max(hi - lo)))
    area = _boundary_inside(A, B, True, eps) + _boundary_inside(B, A, False, eps)
    return max(0.0, area)


def polygon_iou(a: Any, b: Any) -> float:
    """Intersection over union of two simple polygons (K, 2), (L, 2), either orientation.

    Exact, by :func:`intersection_area` (float64 rounding only; the cost is O(K L)).
    """
    A, B = _as_polygon(a, "a"), _as_polygon(b, "b")
    inter = intersection_area(A, B)
    union = abs(signed_area(A)) + abs(signed_area(B)) - inter
    return float(inter / union) if union > 0 else 0.0
