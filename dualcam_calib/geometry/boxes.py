"""Axis-aligned boxes: validation, outlines, and which boxes of two sets overlap (numpy only).

Boxes are ``(N, 4)`` float64 ``x0, y0, x1, y1`` in pixels (convention: see
:mod:`dualcam_calib.geometry.camera`), ``x1 >= x0`` and ``y1 >= y0``.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..errors import InputError


def validate_boxes(boxes: Any, name: str = "boxes", *, allow_nan_rows: bool = False) -> np.ndarray:
    """Return ``boxes`` as a float64 ``(N, 4)`` array (N may be 0), or raise InputError.

    Every box must be finite with ``x1 >= x0`` and ``y1 >= y0``; the message names the first
    offending box. ``allow_nan_rows``: rows that are entirely NaN (boxes that failed to map)
    are accepted; a partly NaN row or an infinity is still an error. ``[]`` is an empty array.
    """
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not a numeric array: {exc}") from None
    if arr.ndim == 1 and arr.shape[0] == 0:
        arr = arr.reshape(0, 4)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise InputError(f"{name} must have shape (N, 4) as x0, y0, x1, y1, got {arr.shape}")
    finite = np.isfinite(arr)
    if not finite.all():
        bad = ~finite.all(axis=1)
        if allow_nan_rows:
            bad &= ~np.isnan(arr).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            rule = " (a mapped box is all finite or all NaN)" if allow_nan_rows else ""
            raise InputError(f"{name}[{i}] is not finite{rule}: {arr[i].tolist()}")
    bad_x = arr[:, 2] < arr[:, 0]  # False for NaN rows
    bad_y = arr[:, 3] < arr[:, 1]
    if bad_x.any() or bad_y.any():
        i = int(np.argmax(bad_x | bad_y))
        x0, y0, x1, y1 = arr[i].tolist()
        what = f"x1 < x0 ({x1!r} < {x0!r})" if bad_x[i] else f"y1 < y0 ({y1!r} < {y0!r})"
        raise InputError(f"{name}[{i}] has {what}; boxes are x0, y0, x1, y1")
    return arr


def validated_boxes(boxes: Any, name: str, allow_nan_rows: bool) -> tuple[np.ndarray, bool]:
    """:func:`validate_boxes`, with a shortcut for a finite float64 (N, 4) array; also whether
    every value is finite (no NaN rows)."""
    if type(boxes) is np.ndarray and boxes.dtype == np.float64 and boxes.ndim == 2 and boxes.shape[1] == 4 \
            and np.isfinite(boxes).all() and not (boxes[:, 2:] < boxes[:, :2]).any():
        return boxes, True
    arr = validate_boxes(boxes, name, allow_nan_rows=allow_nan_rows)
    return arr, bool(np.isfinite(arr).all())


def check_samples(samples_per_edge: Any) -> int:
    if isinstance(samples_per_edge, bool) or not isinstance(samples_per_edge, (int, np.integer)) \
            or samples_per_edge < 1:
        raise InputError(f"samples_per_edge must be a positive integer, got {samples_per_edge!r}")
    return int(samples_per_edge)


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


def outline_xy(b: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    Mx, My = _outline_matrices(s)
    return b @ Mx, b @ My


def box_outline(boxes: Any, samples_per_edge: int = 8) -> np.ndarray:
    """Points along each box's outline, ``(N, 4 * samples_per_edge, 2)``.

    Each edge contributes ``samples_per_edge`` evenly spaced points starting at its first
    corner: top (left to right from ``(x0, y0)``), right, bottom, left, i.e. clockwise as
    displayed, like :func:`~dualcam_calib.runtime.mapping.image_border`. Corners are exact.
    """
    xs, ys = outline_xy(validate_boxes(boxes), check_samples(samples_per_edge))
    return np.stack([xs, ys], axis=-1)


def bbox_of_outlines(x: np.ndarray, y: np.ndarray, n: int) -> np.ndarray:
    x, y = x.reshape(n, -1), y.reshape(n, -1)
    out = np.stack([x.min(axis=1), y.min(axis=1), x.max(axis=1), y.max(axis=1)], axis=1)  # NaN propagates
    out[np.isnan(out).any(axis=1)] = np.nan
    return out


_DENSE_PAIRS = 65536  # up to this many box x rect pairs (2 MB), test them all: no grid set-up cost
#: candidate pairs (and box-cell incidences) per block of :func:`pair_rect_blocks`: ~50 MB
_BLOCK_PAIRS = 2**20


def pair_rects(nb: np.ndarray, rects: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Narrow boxes (4, N) and rects (4, R), rows x0, y0, x1, y1: the pairs overlapping with
    positive area, ``(i, k, nb[i] & rects[k])`` (the last (4, P)), ordered by (i, k): the
    blocks of :func:`pair_rect_blocks` joined."""
    blocks = list(pair_rect_blocks(nb, rects))
    if len(blocks) == 1:
        return blocks[0]
    if not blocks:
        return np.empty(0, np.intp), np.empty(0, np.intp), np.empty((4, 0))
    return (np.concatenate([b[0] for b in blocks]), np.concatenate([b[1] for b in blocks]),
            np.concatenate([b[2] for b in blocks], axis=1))


def pair_rect_blocks(nb: np.ndarray, rects: np.ndarray, max_pairs: int | None = None
                     ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The pairs of :func:`pair_rects` in blocks of consecutive boxes, each from at most about
    ``max_pairs`` (default :data:`_BLOCK_PAIRS`) candidates: memory stays bounded however many
    pairs overlap (a box with more candidates than that is a block of its own).

    Candidates come from a uniform grid of cells at least as large as the largest rect, so a
    rect sits in at most 2 x 2 cells and a box meets only the rects of the cells it covers
    [broad phase of collision detection; Ericson, Real-Time Collision Detection, ch. 7]: the
    work grows with the boxes and their overlaps, not with N x R. The exact test follows.
    Small sets are tested pair by pair at once (the same pairs in the same order), one block.
    """
    n, r = nb.shape[1], rects.shape[1]
    max_pairs = _BLOCK_PAIRS if max_pairs is None else max_pairs
    if n * r <= _DENSE_PAIRS:  # a frame's worth of boxes: all pairs at once is quicker
        both = np.empty((4, n, r))
        np.maximum(nb[:2, :, None], rects[:2, None, :], out=both[:2])
        np.minimum(nb[2:, :, None], rects[2:, None, :], out=both[2:])
        ok = (both[2] > both[0]) & (both[3] > both[1])
        pi, pk = ok.nonzero()
        yield pi, pk, both[:, ok]
        return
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
    ends = np.cumsum(per)
    lo_box = 0
    while lo_box < n:  # boxes lo_box..hi_box: at most ~max_pairs box-cell incidences
        base = int(ends[lo_box - 1]) if lo_box else 0
        hi_box = max(int(np.searchsorted(ends, base + max_pairs, "right")), lo_box + 1)
        bi = np.repeat(np.arange(lo_box, hi_box), per[lo_box:hi_box])
        local = np.arange(bi.size) - np.repeat(ends[lo_box:hi_box] - per[lo_box:hi_box] - base,
                                               per[lo_box:hi_box])
        cell_key = ((br0.take(bi) + local // nc.take(bi)) * (ncol + 2) + bc0.take(bi)
                    + local % nc.take(bi))
        lo, hi = np.searchsorted(key, cell_key, "left"), np.searchsorted(key, cell_key, "right")
        cnt = hi - lo
        # sub-blocks of boxes with at most ~max_pairs candidates each
        cand_end = np.cumsum(cnt)
        at = 0
        while at < bi.size:
            done = int(cand_end[at - 1]) if at else 0
            stop = int(np.searchsorted(cand_end, done + max_pairs, "right"))
            # whole boxes only: up to the first incidence of the box at ``stop``
            stop = int(np.searchsorted(bi, bi[stop], "left")) if stop < bi.size else bi.size
            if stop <= at:  # one box beyond the bound alone: its own block
                stop = int(np.searchsorted(bi, bi[at], "right"))
            c = cnt[at:stop]
            pi = np.repeat(bi[at:stop], c)
            # candidate t of incidence j sits at key position lo_j + t
            pk = owner.take(np.repeat(lo[at:stop] - (cand_end[at:stop] - c) + done, c)
                            + np.arange(pi.size))
            yield _exact_pairs(nb, rects, pi, pk, r)
            at = stop
        lo_box = hi_box


def _exact_pairs(nb: np.ndarray, rects: np.ndarray, pi: np.ndarray, pk: np.ndarray, r: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidates ``(pi, pk)`` that overlap with positive area, once each, by (i, k)."""
    # a rect in several cells a box covers is met several times: once is enough (a sort, not
    # np.unique, whose hashing is many times slower on a million pairs)
    pair = np.sort(pi * r + pk)
    if pair.size > 1:
        pair = pair[np.concatenate([[True], pair[1:] != pair[:-1]])]
    pi, pk = pair // r, pair % r
    both = np.empty((4, pi.size))
    np.maximum(nb[:2].take(pi, axis=1), rects[:2].take(pk, axis=1), out=both[:2])
    np.minimum(nb[2:].take(pi, axis=1), rects[2:].take(pk, axis=1), out=both[2:])
    ok = (both[2] > both[0]) & (both[3] > both[1])
    return pi[ok], pk[ok], both[:, ok]


def pair_ious(nb: np.ndarray, pi: np.ndarray, gp: np.ndarray, inter: np.ndarray) -> np.ndarray:
    x0, y0, x1, y1 = nb.take(pi, axis=1)
    a = (x1 - x0) * (y1 - y0)
    inter = np.minimum(inter, np.minimum(a, gp))  # rounding must not push the IoU past 1
    union = a + gp - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


