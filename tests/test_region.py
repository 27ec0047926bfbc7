"""Region R0 (the narrow frame in the wide image), its polygon tools and polygon IoU."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dualcam_calib.calib.region import region_r0
from dualcam_calib.errors import EstimationError, InputError
from dualcam_calib.geometry.polygon import (
    Region,
    distance_to_boundary,
    intersection_area,
    polygon_iou,
    signed_area,
    simplify_closed,
)
from dualcam_calib.geometry.poses import rotation_from_rotvec
from dualcam_calib.runtime.mapping import image_border, map_narrow_to_wide
from dualcam_calib.sim.render import RigTruth, make_rig

NORMAL = np.array([0.0, 0.0, 1.0])
DEPTH_M = 25.0


@pytest.fixture(scope="module", params=[0, 7])
def rig(request: pytest.FixtureRequest) -> RigTruth:
    return make_rig(request.param)


def _H(rig: RigTruth) -> np.ndarray:
    return rig.plane_homography(NORMAL, DEPTH_M)


def _true_outline(rig: RigTruth, step_px: float) -> np.ndarray:
    """The narrow border through the true geometry (rays, plane z = 25 m, extrinsics), not H."""
    rays = rig.narrow.unproject(image_border(rig.narrow, step_px))
    X_n = rays * (DEPTH_M / rays[:, 2:3])
    X_w = X_n @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m
    return rig.wide.project(X_w)


def _translate(H: np.ndarray, tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]]) @ H


def _star(rng: np.random.Generator, centre: tuple[float, float], n: int, r0: float, r1: float
          ) -> np.ndarray:
    """A random star-shaped (simple, generally non-convex) polygon."""
    ang = (np.arange(n) + rng.uniform(0.1, 0.9, n)) * (2 * np.pi / n)  # gaps < pi: star-shaped
    rad = rng.uniform(r0, r1, n)
    return np.stack([centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang)], axis=1)


def _moved(poly: np.ndarray, dx: float, dy: float) -> np.ndarray:
    return poly + np.array([dx, dy])


def _rect(x0: float, y0: float, w: float, h: float) -> np.ndarray:
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])


# ------------------------------------------------------------------ R0 vs the truth
def test_r0_matches_true_geometry(rig: RigTruth) -> None:
    truth = _true_outline(rig, 1.0)
    denser = _true_outline(rig, 0.25)
    assert signed_area(truth) > 0  # same orientation as the Region convention
    for tol, min_iou in ((0.1, 0.9995), (0.02, 0.9999)):
        region = region_r0(rig.narrow, rig.wide, _H(rig), tolerance_px=tol)
        poly = region.polygon_px
        # the true outline lies well inside the wide image: nothing was clipped
        assert np.all(poly > 0) and np.all(poly[:, 0] < 1919) and np.all(poly[:, 1] < 1079)
        iou = polygon_iou(poly, truth)
        assert iou >= min_iou, (tol, iou)
        # chords of a curve within tol cover at most ~2/3 tol of perimeter in area difference
        perimeter = np.sum(np.hypot(*(np.roll(truth, -1, axis=0) - truth).T))
        assert 1 - iou <= 0.7 * tol * perimeter / region.area_px2()
        # vertices are mapped samples: on the true curve (H is exact for the plane)
        vertex_dev = distance_to_boundary(poly, truth).max()
        assert vertex_dev <= 0.1 + tol
        assert vertex_dev <= 1e-6
        # and the true curve (4x denser than the samples) is within tol of the polygon
        assert distance_to_boundary(denser, poly).max() <= tol + 1e-6
        np.testing.assert_allclose(region.bbox_px, [*truth.min(axis=0), *truth.max(axis=0)],
                                   atol=tol + 1e-6)


def test_simplified_polygon_within_tolerance_of_every_sample(rig: RigTruth) -> None:
    dense = map_narrow_to_wide(rig.narrow, rig.wide, _H(rig), image_border(rig.narrow, 1.0))
    for tol in (0.5, 0.1, 0.02):
        poly = region_r0(rig.narrow, rig.wide, _H(rig), tolerance_px=tol).polygon_px
        assert distance_to_boundary(dense, poly).max() <= tol + 1e-9
        assert 3 < poly.shape[0] < dense.shape[0] / 40
        # vertices are a subset of the samples, in order
        d = np.hypot(*(dense[:, None, :] - poly[None, :, :]).transpose(2, 0, 1))
        assert np.all(d.min(axis=0) <= 1e-9)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), tol=st.floats(0.001, 2.0),
       offset=st.floats(-2000.0, 2000.0))
def test_douglas_peucker_guarantee(seed: int, tol: float, offset: float) -> None:
    """Float64 DP: every point within tol of the simplified outline, also far from the origin."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, 800, endpoint=False)
    r = 300 * (1 + 0.05 * np.sin(3 * t + rng.uniform(0, 6)) + 0.01 * rng.standard_normal(t.size))
    pts = np.stack([offset + r * np.cos(t), offset + 0.6 * r * np.sin(t)], axis=1)
    simple = simplify_closed(pts, tol)
    assert simple.shape[0] >= 3
    assert distance_to_boundary(pts, simple).max() <= tol * (1 + 1e-12) + 1e-12


def test_float64_dp_keeps_exact_samples() -> None:
    """Our vertices are the float64 samples themselves; cv2.approxPolyDP's are float32-rounded."""
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    pts = np.stack([1000 + 500 * np.cos(t), 1000 + 300 * np.sin(t)], axis=1)
    tol = 1e-2
    ours = simplify_closed(pts, tol)
    assert distance_to_boundary(pts, ours).max() <= tol
    assert np.all((ours[:, None, :] == pts[None]).all(axis=2).any(axis=1))
    cv = cv2.approxPolyDP(pts.astype(np.float32).reshape(-1, 1, 2), tol, True).reshape(-1, 2)
    rounding = np.hypot(*(cv.astype(np.float64)[:, None, :] - pts[None]).transpose(2, 0, 1)).min(axis=1)
    assert 1e-6 < rounding.max() < 1e-4  # ~6e-5 px at 1000 px


# ------------------------------------------------------------------ clipping
@pytest.mark.parametrize("shift", [(1500.0, 0.0), (0.0, 800.0), (-1500.0, -900.0)])
def test_clipped_to_wide_image(shift: tuple[float, float]) -> None:
    rig = make_rig(3)
    H = _translate(_H(rig), *shift)
    region = region_r0(rig.narrow, rig.wide, H)
    W, Hh = rig.wide.width, rig.wide.height
    poly, bbox = region.polygon_px, region.bbox_px
    assert np.all(poly >= -0.5) and np.all(poly[:, 0] <= W - 0.5) and np.all(poly[:, 1] <= Hh - 0.5)
    assert bbox[0] >= -0.5 and bbox[1] >= -0.5 and bbox[2] <= W - 0.5 and bbox[3] <= Hh - 0.5
    np.testing.assert_array_equal(bbox, [*poly.min(axis=0), *poly.max(axis=0)])
    # the clipped region is the unclipped outline intersected with the image rectangle
    dense = map_narrow_to_wide(rig.narrow, rig.wide, H, image_border(rig.narrow, 4.0))
    assert np.any((dense[:, 0] > W - 0.5) | (dense[:, 1] > Hh - 0.5) | (dense < -0.5).any(axis=1))
    rect = _rect(-0.5, -0.5, W, Hh)
    expected = intersection_area(dense, rect)
    assert abs(region.area_px2() - expected) <= 0.1 * np.sum(np.hypot(*np.diff(dense, axis=0).T))
    rng = np.random.default_rng(0)
    pts = rng.uniform([-100, -100], [W + 100, Hh + 100], size=(2000, 2))
    inside_outline = Region.from_polygon(dense).contains(pts)
    in_rect = (pts[:, 0] > -0.5) & (pts[:, 0] < W - 0.5) & (pts[:, 1] > -0.5) & (pts[:, 1] < Hh - 0.5)
    far = distance_to_boundary(pts, dense) > 0.2
    np.testing.assert_array_equal(region.contains(pts)[far], (inside_outline & in_rect)[far])


def test_big_rotation_rig_is_clipped() -> None:
    base = make_rig(5)
    rig = RigTruth(base.narrow, base.wide, rotation_from_rotvec(np.radians([0.0, 50.0, 0.0]))[0],
                   base.t_wide_from_narrow_m)
    region = region_r0(rig.narrow, rig.wide, _H(rig))
    assert region.bbox_px[2] == rig.wide.width - 0.5
    assert region.bbox_px[0] > -0.5 and region.polygon_px.shape[0] >= 3


@pytest.mark.parametrize("shift", [(3000.0, 0.0), (1e5, 0.0), (0.0, -1e5)])
def test_entirely_outside_raises(shift: tuple[float, float]) -> None:
    rig = make_rig(3)
    with pytest.raises(EstimationError, match=r"does not map into the wide image.*entirely outside"):
        region_r0(rig.narrow, rig.wide, _translate(_H(rig), *shift))


def test_behind_the_wide_camera_raises() -> None:
    rig = make_rig(3)
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1e-3, 0.0, 1.0]])  # w = 0 at x = 1000
    with pytest.raises(EstimationError, match="does not map into the wide image"):
        region_r0(rig.narrow, rig.wide, H)


@pytest.mark.parametrize("H, message", [
    (np.zeros((3, 3)), "singular"),
    (np.diag([1.0, 1.0, 0.0]), "singular"),
    (np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]), "singular"),
    (np.full((3, 3), np.nan), "finite 3x3"),
    (np.eye(2), "finite 3x3"),
])
def test_bad_homography_rejected(H: np.ndarray, message: str) -> None:
    rig = make_rig(3)
    with pytest.raises(EstimationError, match=message):
        region_r0(rig.narrow, rig.wide, H)


def test_bad_parameters_rejected() -> None:
    rig = make_rig(3)
    with pytest.raises(EstimationError, match="step_px"):
        region_r0(rig.narrow, rig.wide, _H(rig), step_px=0.0)
    with pytest.raises(EstimationError, match="tolerance_px"):
        region_r0(rig.narrow, rig.wide, _H(rig), tolerance_px=-1.0)


# ------------------------------------------------------------------ Region
def test_contains_agrees_with_opencv(rig: RigTruth) -> None:
    rng = np.random.default_rng(1)
    for poly in (region_r0(rig.narrow, rig.wide, _H(rig)).polygon_px,
                 _star(rng, (900.0, 500.0), 40, 100.0, 450.0)):
        region = Region.from_polygon(poly)
        lo, hi = poly.min(axis=0) - 50, poly.max(axis=0) + 50
        pts = rng.uniform(lo, hi, size=(5000, 2))
        contour = poly.astype(np.float32).reshape(-1, 1, 2)
        dist = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in pts])
        clear = np.abs(dist) > 1e-2  # away from the boundary (float32 contour)
        ours = region.contains(pts)
        np.testing.assert_array_equal(ours[clear], dist[clear] > 0)
        assert 0.2 < ours.mean() < 0.9
    assert region.contains(np.array([np.nan, 0.0])).tolist() == [False]


def test_orientation_is_normalised() -> None:
    poly = _rect(0, 0, 100, 50)
    a, b = Region.from_polygon(poly), Region.from_polygon(poly[::-1])
    assert signed_area(a.polygon_px) > 0 and signed_area(b.polygon_px) > 0
    assert a.area_px2() == b.area_px2() == 5000.0
    assert not a.polygon_px.flags.writeable


def test_dict_round_trip(rig: RigTruth) -> None:
    region = region_r0(rig.narrow, rig.wide, _H(rig))
    d = region.to_dict()
    assert all(type(v) is float for xy in d["polygon_px"] for v in xy)
    assert all(type(v) is float for v in d["bbox_px"]) and len(d["bbox_px"]) == 4
    back = Region.from_dict(json.loads(json.dumps(d)))
    np.testing.assert_array_equal(back.polygon_px, region.polygon_px)
    np.testing.assert_array_equal(back.bbox_px, region.bbox_px)


@pytest.mark.parametrize("data, message", [
    ({"polygon_px": [[0, 0], [1, 0], [np.nan, 1]], "bbox_px": [0, 0, 1, 1]}, "non-finite"),
    ({"polygon_px": [[0, 0], [1, 0]], "bbox_px": [0, 0, 1, 1]}, "at least 3 vertices"),
    ({"polygon_px": [[0, 0, 0], [1, 0, 0], [1, 1, 0]], "bbox_px": [0, 0, 1, 1]}, r"shape \(K, 2\)"),
    ({"polygon_px": [0, 1, 2, 3], "bbox_px": [0, 0, 1, 1]}, r"shape \(K, 2\)"),
    ({"polygon_px": [[0, 0], [1], [1, 1]], "bbox_px": [0, 0, 1, 1]}, "not numeric"),
    ({"polygon_px": [["a", 0], [1, 0], [1, 1]], "bbox_px": [0, 0, 1, 1]}, "not numeric"),
    ({"polygon_px": [[0, 0], [1, 0], [1, 1]], "bbox_px": [0, 0, 1]}, r"bbox_px must have shape \(4,\)"),
    ({"polygon_px": [[0, 0], [1, 0], [1, 1]], "bbox_px": [0, 0, 1, np.inf]}, "bbox_px has non-finite"),
    ({"polygon_px": [[0, 0], [1, 0], [1, 1]], "bbox_px": [1, 0, 0, 1]}, "x0 <= x1"),
    ({"polygon_px": [[0, 0], [5, 0], [1, 1]], "bbox_px": [0, 0, 1, 1]}, "does not enclose"),
    ({"polygon_px": [[0, 0], [1, 0], [2, 0]], "bbox_px": [0, 0, 2, 0]}, "zero area"),
    ({"polygon_px": [[0, 0], [1, 0], [1, 1], [0, 0]], "bbox_px": [0, 0, 1, 1]}, "must not be closed"),
    ({"polygon_px": [[0, 0], [1, 0], [1, 1]]}, "keys 'polygon_px' and 'bbox_px'"),
    ([[0, 0], [1, 0], [1, 1]], "mapping"),
])
def test_from_dict_rejects(data: object, message: str) -> None:
    with pytest.raises(InputError, match=message):
        Region.from_dict(data)


# ------------------------------------------------------------------ IoU
def test_iou_rectangles() -> None:
    r = _rect(0, 0, 100, 50)
    assert polygon_iou(r, r) == pytest.approx(1.0, abs=1e-15)
    assert polygon_iou(r, r[::-1]) == pytest.approx(1.0, abs=1e-15)
    assert polygon_iou(r, _moved(r, 10, 0)) == pytest.approx(90 * 50 / (110 * 50), abs=1e-14)
    assert polygon_iou(r, _moved(r, 10, 5)) == pytest.approx(90 * 45 / (2 * 5000 - 90 * 45), abs=1e-14)
    assert polygon_iou(r, _rect(0, 0, 60, 50)) == pytest.approx(0.6, abs=1e-14)  # 3 shared edges
    assert polygon_iou(r, _moved(r, 1000, 0)) == 0.0
    assert polygon_iou(r, _moved(r, 100, 0)) == 0.0  # touching along an edge
    assert polygon_iou(r, _moved(r, 100, 50)) == 0.0  # touching at a corner
    # extra collinear vertices on the edges change nothing
    with_collinear = np.array([[0, 0], [50, 0], [100, 0], [100, 25], [100, 50], [30, 50], [0, 50.0]])
    assert polygon_iou(r, with_collinear) == pytest.approx(1.0, abs=1e-14)


def _fan(poly: np.ndarray, centre: tuple[float, float]) -> list[np.ndarray]:
    """Triangles (centre, v_i, v_i+1) tiling a star-shaped polygon."""
    c = np.asarray(centre, dtype=np.float64)
    return [np.array([c, poly[i], poly[(i + 1) % len(poly)]]) for i in range(len(poly))]


def test_iou_non_convex_against_triangle_decomposition() -> None:
    """Reference: both stars cut into fan triangles, pairwise cv2.intersectConvexConvex."""
    rng = np.random.default_rng(2)
    for _ in range(3):
        ca, cb = (110.0, 110.0), tuple(rng.uniform(80.0, 140.0, 2))
        a, b = _star(rng, ca, 30, 20.0, 90.0), _star(rng, cb, 25, 20.0, 90.0)
        inter = 0.0
        for ta in _fan(a, ca):
            for tb in _fan(b, cb):
                area, _ = cv2.intersectConvexConvex(ta.astype(np.float32), tb.astype(np.float32))
                inter += max(area, 0.0)
        area_a, area_b = abs(signed_area(a)), abs(signed_area(b))
        assert intersection_area(a, b) == pytest.approx(inter, rel=1e-5)
        assert polygon_iou(a, b) == pytest.approx(inter / (area_a + area_b - inter), abs=1e-5)
        assert polygon_iou(a, b) == pytest.approx(polygon_iou(b, a), abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_iou_properties(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = _star(rng, (0.0, 0.0), int(rng.integers(3, 20)), 5.0, 50.0)
    b = _star(rng, tuple(rng.uniform(-40, 40, 2)), int(rng.integers(3, 20)), 5.0, 50.0)
    iou = polygon_iou(a, b)
    assert 0.0 <= iou <= 1.0
    assert iou == pytest.approx(polygon_iou(b[::-1], a), abs=1e-12)
    inter = intersection_area(a, b)
    assert inter <= min(abs(signed_area(a)), abs(signed_area(b))) * (1 + 1e-12)


def _raster_iou(a: np.ndarray, b: np.ndarray, res: float) -> float:
    """An independent estimate: both polygons filled by cv2.fillPoly on cells of ``res`` px
    (sub-cell vertices via ``shift``). fillPoly also fills the cells the boundary touches, so it
    runs low: on R0 regions ~4e-4 at 0.5 px, ~2e-4 at 0.25 px."""
    lo = np.minimum(a.min(axis=0), b.min(axis=0))
    hi = np.maximum(a.max(axis=0), b.max(axis=0))
    w, h = (np.ceil((hi - lo) / res).astype(int) + 2).tolist()
    masks = []
    for P in (a, b):
        q = np.round(((P - lo) / res - 0.5) * 256).astype(np.int32)
        m = np.zeros((h, w), np.uint8)
        cv2.fillPoly(m, [q.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=8)
        masks.append(m.astype(bool))
    return np.count_nonzero(masks[0] & masks[1]) / np.count_nonzero(masks[0] | masks[1])


def test_exact_iou_against_a_raster_estimate() -> None:
    rig = make_rig(0)
    region = region_r0(rig.narrow, rig.wide, _H(rig))
    truth = _true_outline(rig, 1.0)
    exact = polygon_iou(region.polygon_px, truth)
    assert abs(_raster_iou(region.polygon_px, np.asarray(truth), 0.25) - exact) <= 3e-4
    r = _rect(0, 0, 100, 50)
    assert _raster_iou(r, _moved(r, 10, 0), 0.25) == pytest.approx(90 / 110, abs=2e-3)
    with pytest.raises(InputError, match=r"\(K, 2\) polygon"):
        polygon_iou(r[:2], r)
