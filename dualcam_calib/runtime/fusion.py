"""Fusion of the two detectors' boxes (numpy only): the rule of the runtime.

Pixel convention and box layout: see :mod:`dualcam_calib.geometry.camera` (boxes are
``(N, 4)`` float64 ``x0, y0, x1, y1``). Narrow boxes come mapped into the wide frame
(:func:`~dualcam_calib.runtime.mapping.map_boxes`).

Fusion (:func:`fuse`), with R0 the narrow frame's outline in the wide image
(:func:`~dualcam_calib.calib.region.region_r0`):
    1. every wide box lying wholly inside R0 (box subset of the closed polygon) is dropped: the
       narrow camera sees that part of the scene with about 2.5 times the resolution;
    2. for every remaining wide box B, its part inside R0, ``G = B & R0``, is what the narrow
       camera saw of that object; every mapped narrow box b with ``IoU(b, G) =
       area(b & G) / area(b | G) >= zeta`` is dropped (the wide box is the complete view of an
       object the narrow frame cuts off);
    3. the result is the union of the kept narrow and kept wide boxes.

Geometry is exact up to float64 rounding and does not assume R0 convex (R0 is nearly convex,
but any simple polygon works):
The geometry (exact predicates, areas by Green's theorem) lives in
:mod:`dualcam_calib.geometry.predicates`:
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
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.boxes import (
    _DENSE_PAIRS,
    pair_ious,
    pair_rect_blocks,
    pair_rects,
    validate_boxes,
    validated_boxes,
)
from ..geometry.polygon import _SIGNS, Region
from ..geometry.predicates import (
    PreparedPolygon,
    misses_boundary,
    points_inside,
    rect_areas_t,
    segment_in_polygon,
)

#: ``FusionResult.source`` values.
NARROW, WIDE = 0, 1

#: IoU ties: an IoU less than ``zeta * TIE_RTOL`` below ``zeta`` counts as equal to it, so ties
#: that float64 rounding of the areas (~1e-16 relative) would break still drop.
TIE_RTOL = 1e-12

#: the fusion IoU threshold of Algorithm 1 when a calibration does not set one
DEFAULT_ZETA = 0.5

#: the most boxes one frame may hold, per camera: a detector gives tens to hundreds; the work
#: grows with the pairs that overlap, which for absurd input grow with the product
MAX_BOXES = 10_000


def check_box_count(n: int, name: str) -> None:
    """Refuse a frame of more than :data:`MAX_BOXES` boxes (InputError naming ``name``)."""
    if n > MAX_BOXES:
        raise InputError(f"{name} has {n} boxes; one frame holds at most {MAX_BOXES}")

_all_rows = functools.partial(np.logical_and.reduce, axis=0)
_any_rows = functools.partial(np.logical_or.reduce, axis=0)
_any_cols = functools.partial(np.logical_or.reduce, axis=1)


def _region(region: Any) -> Region:
    if not isinstance(region, Region):
        raise InputError(f"region must be a dualcam_calib.geometry.polygon.Region, got "
                         f"{type(region).__name__}")
    return region


def boxes_inside_region(boxes: Any, region: Region) -> np.ndarray:
    """(M,) bool: each box (closed rectangle) lies wholly inside the closed polygon of ``region``.

    Exact (see the module docstring): a box touching the boundary from inside, or with an edge
    along a polygon edge, is inside; step 1 of :func:`fuse`.
    """
    b = validate_boxes(boxes)
    return _geometry(np.empty((0, 4)), b, _region(region))[0]


def _inside(wb: np.ndarray, wj: np.ndarray, g: np.ndarray, e: PreparedPolygon, cand: np.ndarray,
            touch: np.ndarray | None = None) -> np.ndarray:
    """Step 1 of :func:`fuse`: (M,) bool, box ``k`` of ``wb`` (4, M) subset of the closed polygon.

    ``wj``: the boxes meeting R0's bbox with positive area, ``g`` their areas inside the
    polygon; ``cand``: the boxes within R0's bbox (only those can lie inside R0); ``touch``:
    the float filter of :func:`..geometry.predicates.rect_areas_t` for the ``wj`` boxes, or None.
    """
    inside = np.zeros(wb.shape[1], dtype=bool)
    if not cand.any():
        return inside
    flat = _any_rows(wb[2:] == wb[:2])
    for k in (cand & flat).nonzero()[0]:
        inside[k] = segment_in_polygon(*wb[:, k].tolist(), e)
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
            clear = misses_boundary(f, e)
        else:
            t = touch[at]
            clear = t < 1.0
            if e.vert.shape[1]:  # vertical edges, exactly
                vx, vy0, vy1 = e.vert[:, None, :]
                x0, y0, x1, y1 = f[:, :, None]
                clear &= ~_any_cols((vx > x0) & (vx < x1) & (vy0 < y1) & (vy1 > y0))
            unsure = clear & (t > 0.0)
            if unsure.any():
                clear[unsure] = misses_boundary(f[:, unsure], e)
        verdict = ratio > 0.5
        unsure = clear & (tiny | ((ratio > 0.25) & (ratio < 0.75)))
        if unsure.any():
            c = f[:, unsure]
            verdict[unsure] = points_inside(0.5 * (c[0] + c[2]), 0.5 * (c[1] + c[3]), e)
        inside[full] = clear & verdict
    return inside


def _clipped(b: np.ndarray, region: Region) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (4, K) against R0's bbox: ``j``, the boxes meeting it with positive area, their
    rects clipped to it (which changes no area inside R0), and ``cand`` (K,), the boxes wholly
    within it (only those can lie inside R0)."""
    # rows -x0, -y0, x1, y1 (negation is exact): both bbox tests are one comparison per row
    meets_lim, cand_lim, lo, hi, _ = region.bbox_limits
    bs = b * _SIGNS
    j = _all_rows(bs > meets_lim).nonzero()[0]
    w = b.take(j, axis=1)
    return j, np.concatenate([np.maximum(w[:2], lo), np.minimum(w[2:], hi)]), _all_rows(bs <= cand_lim)


def _areas(rects: np.ndarray, region: Region) -> tuple[np.ndarray, np.ndarray | None]:
    """Areas of ``rects & R0`` and, when R0 needs it, the float filter of :func:`_inside`."""
    tol = region.bbox_limits[4]
    if tol > 0.0:
        return rect_areas_t(rects, region.prepared, tol)
    return rect_areas_t(rects, region.prepared), None


def _geometry(nb: np.ndarray, wb: np.ndarray, region: Region, live_only: bool = False
              ) -> tuple[np.ndarray, Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Step 1 and the IoUs of step 2 of :func:`fuse`.

    ``nb`` (N, 4) finite narrow boxes, ``wb`` (M, 4) wide boxes. Returns ``inside`` (M,) (box
    subset of the closed polygon) and the pairs ``(i, j, iou)`` with positive IoU between
    ``nb[i]`` and ``G_j = wb[j] & polygon``, for every j (``live_only``: only the j with
    ``inside[j]`` False, all :func:`fuse` needs), in blocks ordered by i; all other pairs have
    IoU 0. A frame's worth of boxes is one block, its areas one batch; more come in blocks of
    bounded size (:func:`..geometry.boxes.pair_rect_blocks`), so memory stays bounded however many pairs
    overlap, and a pair whose narrow box lies inside R0 (all but those at its border) has
    ``b & G = b & B``, a rectangle: no polygon integral for it.
    """
    nb, wb = np.ascontiguousarray(nb.T), np.ascontiguousarray(wb.T)  # rows x0, y0, x1, y1
    e = region.prepared
    # wide boxes meeting R0's bbox with positive area (G is empty for the others), and the
    # narrow-wide pairs overlapping with positive area there
    wj, rects, cand = _clipped(wb, region)
    if nb.shape[1] * wj.size <= _DENSE_PAIRS:
        pi = pk = np.empty(0, np.intp)
        if nb.shape[1] and wj.size:
            pi, pk, pr = pair_rects(nb, rects)
            if pi.size:
                rects = np.concatenate([rects, pr], axis=1)
        areas, touch = _areas(rects, region)
        g, inter = areas[:wj.size], areas[wj.size:]
        inside = _inside(wb, wj, g, e, cand, None if touch is None else touch[:wj.size])
        return inside, iter([_pair_ious(nb, pi, pk, g, inter, inside, wj, live_only)])
    g, touch = _areas(rects, region)
    inside = _inside(wb, wj, g, e, cand, touch)

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        nj, nrects, ncand = _clipped(nb, region)
        n_g, n_touch = _areas(nrects, region)
        n_in = _inside(nb, nj, n_g, e, ncand, n_touch)  # the narrow boxes inside R0
        for pi, pk, pr in pair_rect_blocks(nb, rects):
            if live_only and pi.size:
                live = ~inside[wj[pk]]
                pi, pk, pr = pi[live], pk[live], pr[:, live]
            inter = (pr[2] - pr[0]) * (pr[3] - pr[1])  # b & G for b inside R0
            border = ~n_in[pi]
            if border.any():
                inter[border] = _areas(pr[:, border], region)[0]
            yield _pair_ious(nb, pi, pk, g, inter, inside, wj, False)

    return inside, blocks()


def _pair_ious(nb: np.ndarray, pi: np.ndarray, pk: np.ndarray, g: np.ndarray, inter: np.ndarray,
               inside: np.ndarray, wj: np.ndarray, live_only: bool
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(i, j, iou)`` of the pairs ``(pi, pk)`` (``pk`` indexing ``wj``), ``inter`` their
    areas ``b & G``; ``live_only``: without the wide boxes inside R0."""
    if live_only and pi.size:
        live = ~inside[wj[pk]]
        if not live.all():
            pi, pk, inter = pi[live], pk[live], inter[live]
    if pi.size == 0:
        return pi, pi, np.empty(0)
    return pi, wj[pk], pair_ious(nb, pi, g[pk], inter)


def region_ious(narrow_boxes_mapped: Any, wide_boxes: Any, region: Region) -> np.ndarray:
    """(N, M) IoU of each mapped narrow box with each wide box's part inside R0 (step 2 of :func:`fuse`).

    ``IoU(b, G) = area(b & G) / area(b | G)``, ``G = wide box & R0``; 0 when the union has zero
    area; NaN rows for NaN (unmappable) narrow boxes. Every pair is evaluated, whether or not
    step 1 of :func:`fuse` keeps the wide box.
    """
    nb = validate_boxes(narrow_boxes_mapped, "narrow_boxes_mapped", allow_nan_rows=True)
    wb = validate_boxes(wide_boxes, "wide_boxes")
    region = _region(region)
    ok = ~np.isnan(nb[:, 0])
    out = np.zeros((nb.shape[0], wb.shape[0]))
    out[~ok] = np.nan
    idx = np.nonzero(ok)[0]
    for pi, pj, iou in _geometry(nb[idx], wb, region)[1]:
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
            could not be mapped into the wide frame, see :func:`.mapping.map_boxes`); never in the output.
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
        raise InputError(f"give both narrow_{what} and wide_{what}, or neither")
    out = []
    for name, values, size in ((f"narrow_{what}", narrow, n), (f"wide_{what}", wide, m)):
        try:
            arr = np.asarray(values, dtype=np.float64) if numeric else np.asarray(values)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name} is not a numeric array: {exc}") from None
        if arr.shape != (size,):
            raise InputError(f"{name} must have shape ({size},), one per box, got {arr.shape}")
        if numeric:
            bad = ~((arr >= 0.0) & (arr <= 1.0))  # NaN too
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(f"{name}[{i}] is {arr[i].item()!r}: scores are confidences in 0..1")
        else:
            check_classes(arr, name)
        out.append(arr)
    return out[0], out[1]


def check_classes(classes: np.ndarray, name: str) -> None:
    """Class labels of any kind, but a number must be a whole one (``3.0`` is class 3; ``0.5``
    or NaN is no class): the rule YOLO files follow too."""
    if classes.dtype.kind == "f":
        bad = ~np.isfinite(classes) | (classes != np.round(classes))
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"{name}[{i}] is {classes[i].item()!r}: class ids are whole numbers")


def zeta_problem(zeta: Any) -> str:
    """Why ``zeta`` is not a fusion IoU threshold, or "": the one rule for the CLI option, the
    calib.yaml reader and :func:`fuse`."""
    if isinstance(zeta, bool) or not isinstance(zeta, (int, float, np.floating, np.integer)) \
            or not (0.0 < zeta <= 1.0):
        return f"must be a number in (0, 1], got {zeta!r}"
    return ""


def fuse(narrow_boxes_mapped: Any, wide_boxes: Any, region: Region, zeta: float = DEFAULT_ZETA,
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

    A NaN row of ``narrow_boxes_mapped`` (a box :func:`.mapping.map_boxes` could not map) has no place
    in the wide frame: it is not in the output and is listed in ``dropped_unmappable``. Boxes
    partly outside R0 or the wide image are used as they are (not clipped).

    Args:
        narrow_boxes_mapped: (N, 4), e.g. from :func:`.mapping.map_boxes`; all-NaN rows allowed.
        wide_boxes: (M, 4), finite.
        region: R0, from :func:`~dualcam_calib.calib.region.region_r0`; any simple polygon works.
        zeta: IoU threshold in (0, 1].
        narrow_scores, wide_scores: (N,), (M,) confidences in 0..1, both or neither.
        narrow_classes, wide_classes: (N,), (M,) labels of any dtype (numbers whole), both or
            neither.
    Raises:
        InputError: on malformed boxes, scores, classes, region or zeta, or more than
            :data:`MAX_BOXES` boxes a side.
    """
    nb, all_mappable = validated_boxes(narrow_boxes_mapped, "narrow_boxes_mapped", True)
    wb = validated_boxes(wide_boxes, "wide_boxes", False)[0]
    region = _region(region)
    if problem := zeta_problem(zeta):
        raise InputError(f"zeta {problem}")
    n, m = nb.shape[0], wb.shape[0]
    check_box_count(n, "narrow_boxes_mapped")
    check_box_count(m, "wide_boxes")
    sn, sw = _carried(narrow_scores, wide_scores, n, m, "scores", True)
    cn, cw = _carried(narrow_classes, wide_classes, n, m, "classes", False)

    drops = zeta * (1.0 - TIE_RTOL)
    if all_mappable:
        inside, blocks = _geometry(nb, wb, region, True)
        keep_n = np.ones(n, dtype=bool)
        for pi, _, iou in blocks:
            keep_n[pi[iou >= drops]] = False
        unmappable = np.empty(0, np.intp)
    else:
        mappable = ~np.isnan(nb[:, 0])
        valid = mappable.nonzero()[0]
        inside, blocks = _geometry(nb if valid.size == n else nb[valid], wb, region, True)
        keep_n = mappable.copy()
        for pi, _, iou in blocks:
            keep_n[valid[pi[iou >= drops]]] = False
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
