"""Box mapping into the wide frame, the mapping LUT and box fusion, against independent references.

References: the mapping chain rebuilt from OpenCV calls; the fusion rule rebuilt with shapely
(GEOS, exact predicates) box by box.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pairings
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon, box

from dualcam_calib.calib.region import region_r0
from dualcam_calib.errors import DualcamError, InputError
from dualcam_calib.geometry.boxes import bbox_of_outlines, box_outline, outline_xy
from dualcam_calib.geometry.polygon import Region
from dualcam_calib.geometry.predicates import rect_polygon_areas
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.calibfile import CalibrationFile
from dualcam_calib.runtime.fusion import (
    NARROW,
    WIDE,
    FusionResult,
    boxes_inside_region,
    fuse,
    region_ious,
    validate_boxes,
)
from dualcam_calib.runtime.mapping import MappingLUT, map_boxes, map_narrow_to_wide
from dualcam_calib.sim.render import RigTruth, make_rig

NORMAL = np.array([0.0, 0.0, 1.0])
DEPTH_M = 25.0
AMBIGUOUS = 1e-9  # reference IoUs this close to zeta are float-rounding ties: not compared


@pytest.fixture(scope="module")
def rig() -> RigTruth:
    return make_rig(0)


@pytest.fixture(scope="module")
def H(rig: RigTruth) -> np.ndarray:
    return rig.plane_homography(NORMAL, DEPTH_M)


@pytest.fixture(scope="module")
def lut(rig: RigTruth, H: np.ndarray) -> MappingLUT:
    return MappingLUT.build(rig.narrow, rig.wide, H, step_px=4.0)


R0_RIG = make_rig(0)
R0 = region_r0(R0_RIG.narrow, R0_RIG.wide, R0_RIG.plane_homography(NORMAL, DEPTH_M))
# a non-convex region with integer vertices: a notch with slanted sides; (55, 70) and (45, 70)
# lie exactly on the slanted edges, so the coordinate pools below hit the boundary exactly
NOTCH = Region.from_polygon([(0, 0), (100, 0), (100, 100), (60, 100), (50, 40), (40, 100), (0, 100)])


def _random_boxes(rng: np.random.Generator, n: int, w: int, h: int, max_size: float = 400.0) -> np.ndarray:
    p0 = rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (n, 2))
    size = rng.uniform(0.0, max_size, (n, 2))
    p1 = np.minimum(p0 + size, [w - 0.5, h - 0.5])
    return np.concatenate([p0, p1], axis=1)


# ------------------------------------------------------------------ validation
def test_validate_boxes_accepts_and_returns_float64() -> None:
    out = validate_boxes([[0, 0, 1, 2], [3, 3, 3, 3]])
    assert out.dtype == np.float64 and out.shape == (2, 4)
    assert validate_boxes([]).shape == (0, 4)
    assert validate_boxes(np.empty((0, 4))).shape == (0, 4)


@pytest.mark.parametrize(("boxes", "message"), [
    ([[0, 0, 1, 1], [0, 0, 1, 1], [5, 0, 4, 1]], r"boxes\[2\] has x1 < x0 \(4.0 < 5.0\)"),
    ([[0, 0, 1, 1], [0, 3, 1, 2]], r"boxes\[1\] has y1 < y0"),
    ([[0, 0, 1, 1], [0, np.nan, 1, 1]], r"boxes\[1\] is not finite"),
    ([[0, 0, np.inf, 1]], r"boxes\[0\] is not finite"),
    ([[0, 0, 1]], r"shape \(N, 4\).*\(1, 3\)"),
    ([0, 0, 1, 1], r"shape \(N, 4\).*\(4,\)"),
    (np.zeros((2, 4, 1)), r"shape \(N, 4\)"),
    ([["a", 0, 1, 1]], r"not a numeric array"),
])
def test_validate_boxes_names_the_problem(boxes: object, message: str) -> None:
    with pytest.raises(InputError, match=message) as info:
        validate_boxes(boxes)
    assert "\n" not in str(info.value)


def test_mapped_boxes_allow_only_whole_nan_rows() -> None:
    ok = validate_boxes([[np.nan] * 4, [0, 0, 1, 1]], "m", allow_nan_rows=True)
    assert np.isnan(ok[0]).all()
    with pytest.raises(InputError, match=r"m\[1\] is not finite \(a mapped box is all finite or all"):
        validate_boxes([[0, 0, 1, 1], [np.nan, 0, 1, 1]], "m", allow_nan_rows=True)


def test_fuse_rejects_bad_arguments() -> None:
    nb, wb = np.array([[10.0, 10, 20, 20]]), np.array([[0.0, 0, 5, 5], [1, 1, 2, 2]])
    with pytest.raises(InputError, match=r"wide_boxes\[1\] has x1 < x0"):
        fuse(nb, [[0, 0, 5, 5], [2, 1, 1, 2]], NOTCH)
    with pytest.raises(InputError, match=r"narrow_boxes_mapped\[0\] is not finite"):
        fuse([[np.nan, 0, 1, 1]], wb, NOTCH)
    for zeta in (0.0, -0.1, 1.5, np.nan, True, "0.5"):
        with pytest.raises(InputError, match="zeta must be a number in"):
            fuse(nb, wb, NOTCH, zeta=zeta)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"region must be a dualcam_calib\.geometry\.polygon\.Region"):
        fuse(nb, wb, NOTCH.polygon_px)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="give both narrow_scores and wide_scores"):
        fuse(nb, wb, NOTCH, narrow_scores=[0.5])
    with pytest.raises(InputError, match=r"wide_classes must have shape \(2,\)"):
        fuse(nb, wb, NOTCH, narrow_classes=[1], wide_classes=[1, 2, 3])


# ------------------------------------------------------------------ outline and mapping
def test_box_outline_runs_clockwise_through_exact_corners() -> None:
    b = np.array([[1.0, 2.0, 9.0, 6.0], [3.0, 3.0, 3.0, 3.0]])
    out = box_outline(b, samples_per_edge=4)
    assert out.shape == (2, 16, 2)
    np.testing.assert_array_equal(out[0, ::4], [[1, 2], [9, 2], [9, 6], [1, 6]])
    np.testing.assert_allclose(out[0, :4, 0], [1, 3, 5, 7])
    assert np.all(out[0, :4, 1] == 2) and np.all(out[0, 4:8, 0] == 9)
    np.testing.assert_array_equal(out[1], np.full((16, 2), 3.0))
    assert box_outline(np.empty((0, 4))).shape == (0, 32, 2)
    with pytest.raises(InputError, match="samples_per_edge must be a positive integer"):
        box_outline(b, samples_per_edge=0)


def _opencv_map(rig: RigTruth, H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """The chain from OpenCV calls alone: undistortPoints (P = K, iterated to convergence),
    perspectiveTransform by H, K_wide^-1, and fisheye.distortPoints, which takes *undistorted
    normalized* points (it assumes an identity camera matrix for its input) with K, D."""
    n, w = rig.narrow, rig.wide
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ideal_n = cv2.undistortPoints(pts.reshape(-1, 1, 2), n.camera_matrix, n.opencv_distortion(),
                                  P=n.camera_matrix, criteria=criteria)
    ideal_w = cv2.perspectiveTransform(ideal_n, H)
    normalized_w = cv2.perspectiveTransform(ideal_w, np.linalg.inv(w.camera_matrix))
    return cv2.fisheye.distortPoints(normalized_w, w.camera_matrix, w.opencv_distortion()).reshape(-1, 2)


def _opencv_map_boxes(rig: RigTruth, H: np.ndarray, boxes: np.ndarray, s: int) -> np.ndarray:
    out = []
    for x0, y0, x1, y1 in boxes:
        t = np.arange(s) / s
        xs = np.concatenate([x0 + t * (x1 - x0), np.full(s, x1), x1 - t * (x1 - x0), np.full(s, x0)])
        ys = np.concatenate([np.full(s, y0), y0 + t * (y1 - y0), np.full(s, y1), y1 - t * (y1 - y0)])
        m = _opencv_map(rig, H, np.stack([xs, ys], axis=1))
        out.append([m[:, 0].min(), m[:, 1].min(), m[:, 0].max(), m[:, 1].max()])
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 7])
def test_map_boxes_matches_opencv_chain(seed: int) -> None:
    rig = make_rig(seed)
    H = rig.plane_homography(NORMAL, DEPTH_M)
    assert rig.wide.is_fisheye and rig.narrow.model == "opencv-radtan"
    boxes = _random_boxes(np.random.default_rng(seed), 300, rig.narrow.width, rig.narrow.height)
    ours = map_boxes(rig.narrow, rig.wide, H, boxes, samples_per_edge=8)
    ref = _opencv_map_boxes(rig, H, boxes, 8)
    err = np.abs(ours - ref).max()
    assert err < 1e-3, err


def test_outline_bbox_contains_two_corner_mapping_near_edges(rig: RigTruth, H: np.ndarray) -> None:
    w, h = rig.narrow.width - 0.5, rig.narrow.height - 0.5
    boxes = np.array([[100, -0.5, 1800, 30], [-0.5, 100, 30, 1000], [-0.5, -0.5, 900, 500],
                      [1000, 1050, w, h], [1500, 200, w, 900], [300, 900, 1200, h]])
    full = map_boxes(rig.narrow, rig.wide, H, boxes)
    corners = map_narrow_to_wide(rig.narrow, rig.wide, H, boxes.reshape(-1, 2)).reshape(-1, 2, 2)
    two = np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)
    assert np.all(full[:, :2] <= two[:, :2]) and np.all(full[:, 2:] >= two[:, 2:])
    grow = np.concatenate([two[:, :2] - full[:, :2], full[:, 2:] - two[:, 2:]], axis=1).max(axis=1)
    assert np.all(grow > 0.1), grow  # the edges bend: corners alone miss part of every edge box


def test_map_boxes_nan_row_for_unmappable_box(rig: RigTruth) -> None:
    # H sends ideal narrow x = cx to infinity; the principal point undistorts to itself exactly
    cx, cy = rig.narrow.cx, rig.narrow.cy
    H_bad = np.array([[1.0, 0, 0], [0, 1, 0], [1, 0, -cx]])
    boxes = np.array([[cx, cy, cx + 50, cy + 50], [10, 10, 60, 60]])
    out = map_boxes(rig.narrow, rig.wide, H_bad, boxes)
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
    res = fuse(out, np.empty((0, 4)), NOTCH)
    np.testing.assert_array_equal(res.dropped_unmappable, [0])
    np.testing.assert_array_equal(res.index, [1])


# ------------------------------------------------------------------ LUT
def test_lut_error_below_reported_bound(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> None:
    assert 0 < lut.max_error_px < 0.01
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.5, -0.5], [rig.narrow.width - 0.5, rig.narrow.height - 0.5], (200_000, 2))
    err = np.hypot(*(lut.map_points(pts) - map_narrow_to_wide(rig.narrow, rig.wide, H, pts)).T)
    assert err.max() <= lut.max_error_px, (err.max(), lut.max_error_px)


@pytest.mark.parametrize("name", ["sample", *sorted(pairings.rigs())])
def test_default_table_maps_within_1e3_px_everywhere(name: str, tmp_path: Path) -> None:
    """The default load's table (bicubic, within 0.0005 px measured at its mid-points) against
    the exact chain on a dense grid of the whole narrow image, its edges and corners included,
    for every lens pairing."""
    path = pairings.SAMPLE
    if name != "sample":
        path = tmp_path / "calib.yaml"
        path.write_text(pairings.calibration(pairings.rigs()[name]).dumps(), encoding="utf-8")
    cal = RigCalibration.load(path)
    c = cal.calibration
    assert 0 < cal.lut.max_error_px <= 0.0005
    w, h = c.narrow.width, c.narrow.height
    gx, gy = np.meshgrid(np.linspace(-0.5, w - 0.5, 4 * w // 10 + 1),
                         np.linspace(-0.5, h - 0.5, 4 * h // 10 + 1))  # 2.5 px apart
    pts = np.concatenate([np.stack([gx.ravel(), gy.ravel()], axis=1),
                          [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]])
    err = np.hypot(*(cal.map_points(pts) - map_narrow_to_wide(c.narrow, c.wide, c.H_wide_from_narrow, pts)).T)
    assert np.all(np.isfinite(err))
    assert err.max() <= 1e-3, err.max()
    # the measured bound is the mid-points' peak: the error's variation over a cell moves the
    # true peak by a few parts in 1e5
    assert err.max() <= 1.001 * cal.lut.max_error_px, (err.max(), cal.lut.max_error_px)


def test_lut_falls_back_to_exact_outside_grid(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> None:
    pts = np.array([[-100.0, 50.0], [500.0, 5000.0], [np.nan, 3.0], [960.0, 540.0]])
    got = lut.map_points(pts)
    exact = map_narrow_to_wide(rig.narrow, rig.wide, H, pts)
    np.testing.assert_array_equal(got[:3], exact[:3])
    assert np.hypot(*(got[3] - exact[3])) <= lut.max_error_px
    # the last node row/column is inside the grid
    ny, nx = lut.shape
    corner = np.array([lut.origin_px]) + lut.step_px * np.array([[nx - 1, ny - 1]])
    np.testing.assert_allclose(lut.map_points(corner), lut.table[-1:, -1], atol=1e-9)


def test_map_boxes_with_lut(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> None:
    boxes = _random_boxes(np.random.default_rng(4), 500, rig.narrow.width, rig.narrow.height)
    exact = map_boxes(rig.narrow, rig.wide, H, boxes)
    fast = map_boxes(rig.narrow, rig.wide, H, boxes, lut=lut)
    assert np.abs(fast - exact).max() <= lut.max_error_px
    with pytest.raises(InputError, match="lut was built for other cameras"):
        map_boxes(rig.narrow, rig.wide, H * 1.001, boxes, lut=lut)
    assert map_boxes(rig.narrow, rig.wide, H, np.empty((0, 4)), lut=lut).shape == (0, 4)


def test_lut_box_path_is_the_point_path(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> None:
    # map_boxes through a table takes one pass over x and y together; it must give the very
    # numbers of the per-point interpolation, and fall back with it outside the grid
    inside = _random_boxes(np.random.default_rng(5), 200, rig.narrow.width, rig.narrow.height)
    beyond = np.array([[-300.0, 10.0, 40.0, 60.0], [100.0, 900.0, 400.0, 4000.0]])
    for boxes, fast in ((inside, True), (np.concatenate([inside[:5], beyond]), False)):
        assert (lut._map_boxes(boxes, 8) is not None) == fast
        xs, ys = outline_xy(boxes, 8)
        x, y = lut._map_xy(xs.ravel(), ys.ravel())
        np.testing.assert_array_equal(map_boxes(rig.narrow, rig.wide, H, boxes, lut=lut),
                                      bbox_of_outlines(x, y, boxes.shape[0]))


# ------------------------------------------------------------------ fusion: shapely reference
def _geom(b: np.ndarray) -> object:
    x0, y0, x1, y1 = (float(v) for v in b)
    if x0 == x1 and y0 == y1:
        return Point(x0, y0)
    if x0 == x1 or y0 == y1:
        return LineString([(x0, y0), (x1, y1)])
    return box(x0, y0, x1, y1)


def _reference(nb: np.ndarray, wb: np.ndarray, region: Region, zeta: float):
    """The fusion rule with shapely: kept wide, kept narrow, ambiguous narrow, IoU, IoU tolerance.

    Both sides compute areas to float64 rounding: each vertex is good to ~ulp(coordinate), so
    an area to ~100 ulp x perimeter and an IoU to that over the union; for well-shaped boxes
    that is 1e-12, for the 1e-9 px boxes the strategy draws it is percent. Reference IoUs
    within that tolerance (or AMBIGUOUS) of zeta are ties that rounding may break either way.
    """
    P = Polygon(region.polygon_px)
    inside = np.array([P.covers(_geom(b)) for b in wb], dtype=bool)
    iou = np.zeros((nb.shape[0], wb.shape[0]))
    tol = np.full(iou.shape, AMBIGUOUS)
    finite = ~np.isnan(nb[:, 0])
    iou[~finite] = np.nan
    ulp = np.spacing(max(1.0, float(np.abs(region.polygon_px).max()), *np.abs(wb).ravel().tolist(),
                         *np.abs(nb[finite]).ravel().tolist()))
    for j, bj in enumerate(wb):
        if bj[2] == bj[0] or bj[3] == bj[1]:
            continue  # G has zero area: every IoU is 0 (zero-area unions included)
        G = P.intersection(box(*bj))
        for i in np.nonzero(finite)[0]:
            bi = nb[i]
            if bi[2] == bi[0] or bi[3] == bi[1]:
                continue
            b = box(*bi)
            union = b.union(G).area
            iou[i, j] = b.intersection(G).area / union if union > 0 else 0.0
            if union > 0:
                tol[i, j] += 100 * ulp * (b.length + G.length) / union
    live, live_tol = iou[:, ~inside], tol[:, ~inside]
    drop = np.any(live >= zeta, axis=1)
    ambiguous = np.any(np.abs(live - zeta) <= live_tol, axis=1)
    keep_n = finite & ~drop
    return ~inside, keep_n, ambiguous, iou, tol


def _check_against_reference(nb: np.ndarray, wb: np.ndarray, region: Region, zeta: float) -> None:
    res = fuse(nb, wb, region, zeta=zeta)
    keep_w, keep_n, ambiguous, iou, tol = _reference(nb, wb, region, zeta)
    got_w = res.index[res.source == WIDE]
    got_n = res.index[res.source == NARROW]
    np.testing.assert_array_equal(got_w, np.nonzero(keep_w)[0])
    ours_keep_n = np.zeros(nb.shape[0], dtype=bool)
    ours_keep_n[got_n] = True
    clear = ~ambiguous
    np.testing.assert_array_equal(ours_keep_n[clear], keep_n[clear])
    # exact ties (shapely's IoU == zeta) of well-conditioned pairs drop
    live = (iou[:, keep_w] == zeta) & (tol[:, keep_w] <= 2 * AMBIGUOUS)
    assert not np.any(ours_keep_n & live.any(axis=1))
    np.testing.assert_array_equal(res.dropped_unmappable, np.nonzero(np.isnan(nb[:, 0]))[0])
    ours_iou = region_ious(nb, wb, region)
    assert np.array_equal(np.isnan(ours_iou), np.isnan(iou))
    assert not np.any(ours_iou < 0) and not np.any(ours_iou > 1)
    with np.errstate(invalid="ignore"):
        assert not np.any(np.abs(ours_iou - iou) > tol), np.nanmax(np.abs(ours_iou - iou) - tol)
    np.testing.assert_array_equal(res.boxes, np.concatenate([nb[got_n], wb[got_w]]))


def _pools(region: Region) -> tuple[list[float], list[float], float, float, float, float]:
    p = region.polygon_px
    x0, y0, x1, y1 = region.bbox_px
    mx, my = 0.15 * (x1 - x0), 0.15 * (y1 - y0)
    xs = sorted({*p[:, 0].tolist(), float(x0), float(x1), float(0.5 * (x0 + x1)), -0.5, 1919.5})
    ys = sorted({*p[:, 1].tolist(), float(y0), float(y1), float(0.5 * (y0 + y1)), -0.5, 1079.5})
    return xs, ys, float(x0 - mx), float(x1 + mx), float(y0 - my), float(y1 + my)


@st.composite
def _box_sets(draw: st.DrawFn, region: Region, extra: tuple[list[float], list[float]] = ([], [])):
    xs, ys, lx, hx, ly, hy = _pools(region)
    xs, ys = sorted({*xs, *extra[0]}), sorted({*ys, *extra[1]})
    poly = region.polygon_px
    k = poly.shape[0]

    def coord(pool: list[float], lo: float, hi: float) -> float:
        return draw(st.one_of(st.sampled_from(pool), st.floats(lo, hi, allow_nan=False)))

    def one_box() -> list[float]:
        kind = draw(st.sampled_from(["free", "free", "vertices", "at_vertex", "flat", "far"]))
        if kind == "vertices":  # corners at two polygon vertices: edges through the boundary
            a, d = draw(st.integers(0, k - 1)), draw(st.integers(1, 3))
            q = poly[[a, (a + d) % k]]
            return [*q.min(axis=0).tolist(), *q.max(axis=0).tolist()]
        if kind == "at_vertex":  # one corner exactly on a vertex, growing into one quadrant
            v = poly[draw(st.integers(0, k - 1))]
            sx, sy = draw(st.sampled_from([-1.0, 1.0])), draw(st.sampled_from([-1.0, 1.0]))
            size = draw(st.sampled_from([0.0, 1e-9, 0.5, 3.0, 40.0]))
            q = np.array([v, v + np.array([sx, sy]) * size])
            return [*q.min(axis=0).tolist(), *q.max(axis=0).tolist()]
        if kind == "far":  # partly outside the wide image
            a, b = coord(xs, -300.0, 2200.0), coord(xs, -300.0, 2200.0)
            c, d = coord(ys, -300.0, 1400.0), coord(ys, -300.0, 1400.0)
        else:
            a, b = coord(xs, lx, hx), coord(xs, lx, hx)
            c, d = coord(ys, ly, hy), coord(ys, ly, hy)
            if kind == "flat":
                b = a if draw(st.booleans()) else b
                d = c if b != a or draw(st.booleans()) else d
        return [min(a, b), min(c, d), max(a, b), max(c, d)]

    wb = np.array([one_box() for _ in range(draw(st.integers(0, 7)))]).reshape(-1, 4)
    nb = []
    for _ in range(draw(st.integers(0, 7))):
        how = draw(st.sampled_from(["free", "free", "from_wide", "from_wide", "nan"]))
        if how == "nan":
            nb.append([np.nan] * 4)
        elif how == "from_wide" and wb.shape[0]:
            # a narrow detection of a wide object, clipped to R0's bbox and jittered
            b = wb[draw(st.integers(0, wb.shape[0] - 1))].copy()
            b[:2] = np.maximum(b[:2], region.bbox_px[:2])
            b[2:] = np.minimum(b[2:], region.bbox_px[2:])
            b = b + np.array([draw(st.sampled_from([0.0, 0.0, 0.3, -2.0, 5.0])) for _ in range(4)])
            nb.append([min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3])])
        else:
            nb.append(one_box())
    zeta = draw(st.one_of(st.sampled_from([0.25, 0.5, 0.75, 1.0]), st.floats(0.01, 1.0)))
    return np.array(nb).reshape(-1, 4), wb, zeta


@settings(max_examples=100, deadline=None)
@given(_box_sets(R0))
def test_fuse_matches_shapely_on_r0(case: tuple[np.ndarray, np.ndarray, float]) -> None:
    nb, wb, zeta = case
    _check_against_reference(nb, wb, R0, zeta)


@settings(max_examples=100, deadline=None)
@given(_box_sets(NOTCH, ([20.0, 45.0, 50.0, 55.0, 70.0], [20.0, 40.0, 70.0])))
def test_fuse_matches_shapely_on_nonconvex_region(case: tuple[np.ndarray, np.ndarray, float]) -> None:
    nb, wb, zeta = case
    _check_against_reference(nb, wb, NOTCH, zeta)


def test_containment_matches_shapely_at_every_r0_vertex() -> None:
    """Boxes and segments with a corner exactly on each vertex, in all four quadrants."""
    boxes = []
    for v in R0.polygon_px:
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                for size in (0.0, 1e-9, 1.0, 25.0):
                    for fx, fy in ((1, 1), (1, 0), (0, 1)):
                        q = np.array([v, v + np.array([sx * fx, sy * fy]) * size])
                        boxes.append([*q.min(axis=0), *q.max(axis=0)])
    boxes = np.array(boxes)
    P = Polygon(R0.polygon_px)
    ref = np.array([P.covers(_geom(b)) for b in boxes])
    np.testing.assert_array_equal(boxes_inside_region(boxes, R0), ref)
    assert 0 < ref.sum() < ref.size


def test_rect_areas_match_shapely() -> None:
    rng = np.random.default_rng(5)
    x0, y0, x1, y1 = R0.bbox_px
    p = rng.uniform([x0 - 50, y0 - 50], [x1 + 50, y1 + 50], (3000, 2))
    rects = np.concatenate([p, p + rng.uniform(0, 300, (3000, 2))], axis=1)
    P = Polygon(R0.polygon_px)
    ref = np.array([P.intersection(box(*r)).area for r in rects])
    np.testing.assert_allclose(rect_polygon_areas(rects, R0), ref, rtol=0, atol=1e-8)
    q = rng.uniform(-20, 120, (500, 2))
    small = np.concatenate([q, q + rng.uniform(0, 60, (500, 2))], axis=1)
    ref_notch = np.array([Polygon(NOTCH.polygon_px).intersection(box(*r)).area for r in small])
    got_notch = rect_polygon_areas(small, NOTCH.polygon_px[::-1])  # either orientation
    np.testing.assert_allclose(got_notch, ref_notch, rtol=0, atol=1e-10)


# ------------------------------------------------------------------ fusion: exact cases
SQUARE = Region.from_polygon([(0, 0), (100, 0), (100, 100), (0, 100)])


def test_tie_at_zeta_drops() -> None:
    wide = np.array([[50.0, 0, 150, 100]])  # G = [50, 100] x [0, 100], area 5000
    narrow = np.array([[50.0, 0, 100, 50]])  # inside G, area 2500: IoU exactly 0.5
    np.testing.assert_array_equal(region_ious(narrow, wide, SQUARE), [[0.5]])
    assert fuse(narrow, wide, SQUARE, zeta=0.5).index.tolist() == [0]  # only the wide box
    kept = fuse(narrow, wide, SQUARE, zeta=0.5 + 1e-6)
    assert kept.source.tolist() == [NARROW, WIDE]


def test_boxes_on_the_border() -> None:
    boxes = np.array([
        [0, 0, 100, 100],  # the region itself: inside (closed sets)
        [0, 0, 100, 30],  # three edges on the border
        [0, 0, 100 + 1e-9, 30],  # a hair outside
        [100, 0, 120, 10],  # outside, touching along an edge
        [0, 0, 0, 100],  # a segment on the border
        [50, 50, 50, 50],  # a point inside
        [100, 100, 100, 100],  # a corner point
        [100, 50, 100.5, 50],  # a segment leaving the region
    ])
    np.testing.assert_array_equal(boxes_inside_region(boxes, SQUARE),
                                  [True, True, False, False, True, True, True, False])
    notch = np.array([[40, 40, 60, 60], [0, 0, 100, 40], [45, 40, 55, 70], [45, 70, 55, 70], [0, 95, 100, 95],
                      [50, 40, 50, 40], [40, 100, 60, 100]])
    P = Polygon(NOTCH.polygon_px)
    np.testing.assert_array_equal(boxes_inside_region(notch, NOTCH), [P.covers(_geom(b)) for b in notch])
    assert boxes_inside_region(notch, NOTCH).tolist() == [False, True, False, False, False, True, False]


def test_zero_area_boxes_and_empty_inputs() -> None:
    # a zero-area narrow box has IoU 0 with everything (zero-area unions too): always kept;
    # a zero-area wide box outside the region never drops anything
    narrow = np.array([[120, 10, 120, 40], [110, 10, 130, 40]])
    wide = np.array([[120, 10, 120, 40], [105, 5, 135, 45]])
    iou = region_ious(narrow, wide, SQUARE)
    np.testing.assert_array_equal(iou, np.zeros((2, 2)))  # both wide boxes miss the square
    assert fuse(narrow, wide, SQUARE).index.tolist() == [0, 1, 0, 1]
    empty = np.empty((0, 4))
    r = fuse(empty, empty, SQUARE)
    assert r.boxes.shape == (0, 4) and r.source.shape == (0,) and r.index.shape == (0,)
    assert r.scores is None and r.classes is None and r.dropped_unmappable.shape == (0,)
    r = fuse(narrow, empty, SQUARE)
    assert r.index.tolist() == [0, 1] and r.source.tolist() == [NARROW, NARROW]
    r = fuse(empty, [[10, 10, 20, 20], [90, 90, 120, 120]], SQUARE)
    assert r.index.tolist() == [1] and r.source.tolist() == [WIDE]


def test_zero_iou_never_drops_even_for_tiny_zeta() -> None:
    wide = np.array([[45.0, 60, 110, 110]])  # straddles NOTCH's border
    narrow = np.array([[48.0, 80, 52, 90], [60, 60, 100, 100]])  # in the notch (outside), inside
    iou = region_ious(narrow, wide, NOTCH)
    assert iou[0, 0] == 0 and iou[1, 0] > 0
    r = fuse(narrow, wide, NOTCH, zeta=1e-15)
    assert list(zip(r.source.tolist(), r.index.tolist(), strict=True)) == [(NARROW, 0), (WIDE, 0)]


def test_scores_and_classes_are_carried() -> None:
    narrow = np.array([[10.0, 10, 20, 20], [60, 10, 99, 40], [np.nan] * 4])
    wide = np.array([[10.0, 10, 20, 20], [60, 10, 130, 40], [200, 200, 220, 220]])
    r = fuse(narrow, wide, SQUARE, zeta=0.5, narrow_scores=[0.9, 0.8, 0.7], wide_scores=[0.6, 0.5, 0.4],
             narrow_classes=["red", "green", "amber"], wide_classes=["r", "g", "a"])
    assert isinstance(r, FusionResult)
    # wide 0 is inside the square: dropped; wide 1 straddles it and matches narrow 1 (IoU 39/40)
    assert list(zip(r.source.tolist(), r.index.tolist(), strict=True)) == [(0, 0), (1, 1), (1, 2)]
    np.testing.assert_array_equal(r.scores, [0.9, 0.5, 0.4])
    assert r.classes.tolist() == ["red", "g", "a"]
    assert r.dropped_unmappable.tolist() == [2]
    with pytest.raises(AttributeError):
        r.boxes = np.empty((0, 4))  # type: ignore[misc]


def test_realistic_frame(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> None:
    """Mapped narrow boxes vs jittered copies in the wide frame: the copies inside R0 go, the
    narrow boxes survive; a wide box straddling R0's edge replaces the narrow box it contains."""
    rng = np.random.default_rng(6)
    narrow = _random_boxes(rng, 30, rig.narrow.width, rig.narrow.height, max_size=150.0)
    region = region_r0(rig.narrow, rig.wide, H)
    mapped = map_boxes(rig.narrow, rig.wide, H, narrow, lut=lut)
    wide = mapped + rng.normal(0, 1.0, mapped.shape)
    wide = np.concatenate([np.minimum(wide[:, :2], wide[:, 2:]), np.maximum(wide[:, :2], wide[:, 2:])],
                          axis=1)
    _check_against_reference(mapped, wide, region, 0.5)


# ------------------------------------------------------------------ adversarial inputs (runtime)
@pytest.fixture(scope="module")
def runtime(rig: RigTruth, H: np.ndarray, lut: MappingLUT) -> tuple[RigCalibration, RigCalibration]:
    """The detector runtime on this rig, exact and with the lookup table."""
    cal = CalibrationFile("fuzz", "2024-05-01T12:00:00+00:00", "test", rig.narrow, rig.wide, H,
                          region_r0(rig.narrow, rig.wide, H), 0.5, None, None, {}, {})
    return RigCalibration(cal), RigCalibration(cal, lut)


_WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                  st.sampled_from([0.0, -0.5, 1919.5, 1e308, -1e308, 5e-324, 1e15, np.nan]))


@st.composite
def _box_like(draw: st.DrawFn) -> object:
    """Anything a caller might pass as boxes: good, broken and absurd."""
    kind = draw(st.sampled_from(["finite", "finite", "wild", "shape", "dtype", "python", "scalar"]))
    n = draw(st.integers(0, 6))
    if kind == "finite":  # in and far outside the narrow image, sorted or not
        vals = draw(st.lists(st.floats(-5000, 7000, allow_nan=False), min_size=4 * n, max_size=4 * n))
        arr = np.array(vals, dtype=np.float64).reshape(n, 4)
        if draw(st.booleans()):
            arr = np.concatenate([np.minimum(arr[:, :2], arr[:, 2:]), np.maximum(arr[:, :2], arr[:, 2:])], 1)
        return arr
    if kind == "wild":
        return np.array(draw(st.lists(_WILD, min_size=4 * n, max_size=4 * n)), np.float64).reshape(n, 4)
    if kind == "shape":
        shape = draw(st.lists(st.integers(0, 5), min_size=0, max_size=3))
        return np.zeros(shape)
    if kind == "dtype":
        base = np.arange(4 * n).reshape(n, 4)
        return base.astype(draw(st.sampled_from([np.int8, np.int64, np.uint16, np.float32, bool,
                                                 np.complex128, object, "U3"])))
    if kind == "python":
        return draw(st.lists(st.lists(st.one_of(st.integers(-10, 2000), st.floats(), st.none(),
                                                st.text(max_size=2)), max_size=5), max_size=4))
    return draw(st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=3)))


def _check_mapped(out: np.ndarray, n: int) -> None:
    assert out.dtype == np.float64 and out.shape == (n, 4)
    rows_nan = np.isnan(out).any(axis=1)
    assert np.isnan(out[rows_nan]).all()  # a box maps whole, or is a NaN row
    ok = out[~rows_nan]
    assert np.isfinite(ok).all() and (ok[:, 2:] >= ok[:, :2]).all()


@settings(max_examples=150, deadline=None, database=None)
@given(boxes=_box_like(), use_lut=st.booleans())
def test_map_boxes_raises_only_its_own_error(runtime: tuple[RigCalibration, RigCalibration],
                                             boxes: object, use_lut: bool) -> None:
    cal = runtime[use_lut]
    with np.errstate(all="ignore"):
        try:
            out = cal.map_boxes(boxes)
        except DualcamError as exc:
            assert "\n" not in str(exc)
            return
    _check_mapped(out, np.asarray(boxes).shape[0])


@settings(max_examples=150, deadline=None, database=None)
@given(narrow=_box_like(), wide=_box_like(), zeta=st.one_of(st.floats(), st.sampled_from([0.5, 1.0, 1e-9])),
       scores=st.booleans())
def test_fuse_raises_only_its_own_error(runtime: tuple[RigCalibration, RigCalibration], narrow: object,
                                        wide: object, zeta: float, scores: bool) -> None:
    cal = runtime[1]

    def rows(x: object) -> int:
        try:
            return len(x) if isinstance(x, (list, np.ndarray)) and np.ndim(x) else 0
        except ValueError:  # a ragged list: the runtime must refuse it anyway
            return 0

    s = (np.linspace(0, 1, rows(narrow)), np.linspace(1, 0, rows(wide))) if scores else (None, None)
    with np.errstate(all="ignore"):
        try:
            res = cal.fuse(narrow, wide, narrow_scores=s[0], wide_scores=s[1], zeta=zeta)
        except DualcamError as exc:
            assert "\n" not in str(exc)
            return
    assert res.boxes.shape == (res.source.size, 4) and np.isfinite(res.boxes).all()
    assert set(res.source.tolist()) <= {NARROW, WIDE}
    if scores:
        assert res.scores is not None and res.scores.shape == (res.source.size,)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pair_candidates_from_the_grid_are_all_pairs(seed: int) -> None:
    """The grid broad phase of pair_rects finds exactly the overlapping pairs, in order."""
    from dualcam_calib.geometry import boxes as fusion

    rng = np.random.default_rng(seed)
    n, r = 400, 300  # 120,000 pairs: above the dense limit, so the grid path runs
    assert n * r > fusion._DENSE_PAIRS

    def boxes(m: int) -> np.ndarray:
        xy = rng.uniform(-50, 1950, (m, 2))
        wh = rng.exponential(30, (m, 2)) * (rng.random((m, 1)) > 0.05)  # some zero-size
        b = np.concatenate([xy, xy + wh], axis=1)
        if seed == 0:  # adversarial: huge, degenerate and whole-image boxes (a coarse grid)
            b[:3] = [[-1e4, -1e4, 1e4, 1e4], [5, 5, 5, 400], [0, 0, 1920, 1080]]
        return b.T.copy()

    nb, rects = boxes(n), boxes(r)
    rects[:, 0] = [100, 100, 100.5, 100.5]  # a tiny rect among the large ones
    pi, pk, both = fusion.pair_rects(nb, rects)
    lo = np.maximum(nb[:2, :, None], rects[:2, None, :])
    hi = np.minimum(nb[2:, :, None], rects[2:, None, :])
    ok = (hi[0] > lo[0]) & (hi[1] > lo[1])
    ei, ek = ok.nonzero()
    assert np.array_equal(pi, ei) and np.array_equal(pk, ek)
    assert np.array_equal(both, np.concatenate([lo, hi])[:, ok])
    # in blocks of a few candidates (memory bounded): the same pairs, in the same order
    blocks = list(fusion.pair_rect_blocks(nb, rects, max_pairs=50))
    assert len(blocks) > 5
    assert np.array_equal(np.concatenate([b[0] for b in blocks]), ei)
    assert np.array_equal(np.concatenate([b[1] for b in blocks]), ek)
    assert np.array_equal(np.concatenate([b[2] for b in blocks], axis=1), both)


def test_rect_area_on_a_nearly_flat_edge() -> None:
    # the edge rises 1e-9 px over 1000 px, so each piece's y range is ~1e-9 wide: the mean over
    # it (a difference over b - a) must not blow up; Green's sum errs by about float64's
    # epsilon times the rect's area (its terms are of that size), and no more
    from fractions import Fraction

    rise = 1e-9
    poly = np.array([[0.0, 0.0], [1000.0, rise], [1000.0, 10.0], [0.0, 10.0]])
    rect = np.array([[0.0, -1.0, 1000.0, rise], [250.0, -1.0, 750.0, 0.5 * rise]])
    got = rect_polygon_areas(rect, poly)
    r = Fraction(rise)
    slope = r / 1000
    # under y = top, above the edge y = slope * x, for x from x0 until the edge reaches top
    exact = [r * 1000 - slope * 1000**2 / 2,
             r / 2 * 250 - slope * (500**2 - 250**2) / 2]
    tol = 16 * np.finfo(float).eps * (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
    assert np.all(np.abs(got - np.array([float(v) for v in exact])) <= tol), (got, exact, tol)


# ------------------------------------------------------------------ many boxes (issue 27)
def _frame(rng: np.random.Generator, n: int, w: float, h: float, max_frac: float) -> np.ndarray:
    size = rng.uniform(2.0, max_frac * w, (n, 2))
    p0 = np.stack([rng.uniform(-0.5, w - 0.5 - size[:, 0]), rng.uniform(-0.5, h - 0.5 - size[:, 1])], 1)
    return np.concatenate([p0, p0 + size], axis=1)


def test_many_boxes_in_blocks_fuse_as_in_one_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    """Above a frame's worth of pairs the pairs come in blocks of bounded size, and a narrow box
    inside R0 skips the polygon integral (b & G = b & B): the same boxes kept, the same IoUs to
    rounding, as the one-batch path (forced here by raising its limit), blocks of 200 pairs."""
    from dualcam_calib.geometry import boxes as boxes_mod
    from dualcam_calib.runtime import fusion as fusion_mod

    rng = np.random.default_rng(4)
    x0, y0, x1, y1 = R0.bbox_px
    # narrow boxes inside R0, across its border and outside it; wide boxes everywhere
    nb = _frame(rng, 300, x1 - x0 + 200, y1 - y0 + 200, 0.15) + [x0 - 100, y0 - 100] * 2
    wb = _frame(rng, 300, 1920, 1080, 0.3)
    assert nb.shape[0] * wb.shape[0] > fusion_mod._DENSE_PAIRS
    blocks = fuse(nb, wb, R0, zeta=0.3), region_ious(nb, wb, R0)
    monkeypatch.setattr(boxes_mod, "_BLOCK_PAIRS", 200)
    small_blocks = fuse(nb, wb, R0, zeta=0.3), region_ious(nb, wb, R0)
    monkeypatch.setattr(fusion_mod, "_DENSE_PAIRS", 10**9)
    one = fuse(nb, wb, R0, zeta=0.3), region_ious(nb, wb, R0)
    inside = boxes_inside_region(nb, R0)
    assert 50 < inside.sum() < 250  # both kinds of narrow box
    for got in (blocks, small_blocks):
        np.testing.assert_array_equal(got[0].index, one[0].index)
        np.testing.assert_array_equal(got[0].source, one[0].source)
        np.testing.assert_allclose(got[1], one[1], rtol=1e-12, atol=1e-15)
    assert (one[1] > 0).sum() > 5000 and one[0].source.tolist().count(NARROW) < 300


_MANY_BOXES_CHILD = """
import json, resource, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from test_calibfile import _calibration
from dualcam_calib.errors import InputError
from dualcam_calib.runtime import RigCalibration
from dualcam_calib.runtime.fusion import fuse
def vm_bytes():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
cal = RigCalibration(_calibration())
rng = np.random.default_rng(0)
def frame(n, frac):
    s = rng.uniform(5.0, frac * 1920, (n, 2))
    p = np.stack([rng.uniform(0, 1920 - s[:, 0]), rng.uniform(0, 1080 - s[:, 1])], 1)
    return np.concatenate([p, p + s], 1)
huge_n, huge_w = frame(100_000, 0.05), frame(100_000, 0.05)
busy_n, busy_w = frame(3000, 0.5), frame(3000, 0.5)  # boxes up to half the image: 3.4M pairs overlap
limit = vm_bytes() + 2**30  # 1 GB above what the interpreter, numpy and the inputs hold
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
out = {}
for name, call in (("runtime 100k + 100k", lambda: cal.fuse(huge_n, huge_w)),
                   ("fusion rule 100k + 100k", lambda: fuse(huge_n, huge_w, cal.calibration.region)),
                   ("runtime 3k + 3k, half-image boxes", lambda: cal.fuse(busy_n, busy_w))):
    t0 = time.process_time()
    try:
        res = call()
        what = f"fused: {res.boxes.shape[0]} boxes"
    except InputError as exc:
        what = f"refused: {exc}"
    except MemoryError:
        what = "MemoryError"
    out[name] = [what, time.process_time() - t0]
print(json.dumps(out))
"""


def test_many_boxes_are_refused_at_once_or_fused_within_1_gb(tmp_path: Path) -> None:
    """One frame of 100k + 100k boxes (issue 27: killed by the OOM killer at 21.7 GB) is
    refused at once; 3,000 + 3,000 boxes of up to half the image, 3.4 million overlapping
    pairs, fuse within 1 GB more address space (all three were a MemoryError under this limit
    before the pairs came in blocks)."""
    import json
    import subprocess
    import sys

    tests = Path(__file__).resolve().parent
    proc = subprocess.run([sys.executable, "-c", _MANY_BOXES_CHILD, str(tests)], capture_output=True,
                          text=True, timeout=900, cwd=tests.parent)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout)
    for name, (what, cpu_s) in got.items():
        print(f"{name}: {what} ({cpu_s:.2f} s CPU)")
    for name in ("runtime 100k + 100k", "fusion rule 100k + 100k"):
        what, cpu_s = got[name]
        assert what.startswith("refused: ") and "has 100000 boxes; one frame holds at most 10000" in what
        assert cpu_s < 1.0, (name, cpu_s)  # before any mapping or pairing
    assert got["runtime 3k + 3k, half-image boxes"][0].startswith("fused: ")


def test_runtime_refuses_what_the_cli_refuses() -> None:
    """NaN depths and heights, scores outside 0..1, class ids that are not whole numbers: the
    runtime API refuses them as the CLI does (they used to give silent NaN rows or the file's H)."""
    cal = RigCalibration(_calibration_with_extrinsics())
    nb = np.array([[900.0, 500.0, 940.0, 560.0], [100.0, 100.0, 120.0, 150.0]])
    wb = np.array([[10.0, 10.0, 40.0, 40.0]])
    with pytest.raises(InputError, match=r"depth_m must be positive and finite \(metres\), got NaN at \[1\]"):
        cal.map_boxes(nb, depth_m=[30.0, np.nan])
    with pytest.raises(InputError, match=r"depth_m must be positive and finite"):
        cal.map_points([[960.0, 540.0]], depth_m=np.nan)
    with pytest.raises(InputError, match=r"object_height_m must be positive and finite"):
        cal.map_boxes(nb, object_height_m=np.nan)
    with pytest.raises(InputError, match=r"object_height_m\[0\] must be positive and finite"):
        cal.map_boxes(nb, object_height_m={0: float("nan")}, classes=[0, 0])
    with pytest.raises(InputError, match=r"object_height_m gives class 0 twice"):
        cal.map_boxes(nb, object_height_m={0: 0.3, "0": 0.5}, classes=[0, 0])
    with pytest.raises(InputError, match=r"classes\[1\] is 0\.5: class ids are whole numbers"):
        cal.map_boxes(nb, object_height_m={0: 0.3}, classes=[0.0, 0.5])
    with pytest.raises(InputError, match=r"narrow_scores\[0\] is 1\.5: scores are confidences in 0\.\.1"):
        cal.fuse(nb, wb, narrow_scores=[1.5, 0.2], wide_scores=[0.5])
    with pytest.raises(InputError, match=r"wide_scores\[0\] is nan"):
        cal.fuse(nb, wb, narrow_scores=[0.5, 0.2], wide_scores=[np.nan])
    with pytest.raises(InputError, match=r"wide_classes\[0\] is nan: class ids are whole numbers"):
        cal.fuse(nb, wb, narrow_classes=[1, 2], wide_classes=[np.nan])
    # what is fine stays fine: whole numbers as floats (a detector's tensors), labels, 0 and 1
    res = cal.fuse(nb, wb, narrow_scores=[0.0, 1.0], wide_scores=[1.0], narrow_classes=[1.0, 2.0],
                   wide_classes=np.array([3.0]))
    assert res.classes.tolist() == [1.0, 2.0, 3.0]
    assert cal.fuse(nb, wb, narrow_classes=["car", "light"], wide_classes=["light"]).boxes.shape[0] == 3
    assert np.isfinite(cal.map_boxes(nb, object_height_m={0: 0.3}, classes=[0.0, 1.0])).all()


def _calibration_with_extrinsics() -> CalibrationFile:
    rig = make_rig(0)
    H = rig.plane_homography(NORMAL, DEPTH_M)
    return CalibrationFile("t", "2026-01-01T00:00:00+00:00", "test", rig.narrow, rig.wide, H,
                           region_r0(rig.narrow, rig.wide, H), 0.5, rig.R_wide_from_narrow,
                           rig.t_wide_from_narrow_m)
