"""The harder scene pairs: facade windows, a pole off the plane, a lighting difference.

Each effect is checked against the ground truth it records, and the default options must keep
rendering exactly the images they rendered before the effects existed.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dualcam_calib.errors import DualcamError
from dualcam_calib.sim.render import SimOptions, load_ground_truth, render_capture

BASE = {"seed": 5, "n_boards": 0, "n_scenes": 1, "supersample": 1}
#: this module's fixtures that render or calibrate a whole capture (marked slow by conftest.py)
SLOW_FIXTURES = frozenset({"plain", "facade", "pole", "lit"})
# Mean grey of each of 6 x 8 blocks of the images of SimOptions(**BASE), as the renderer made
# them before the scene options were added (opencv 5.1.0, numpy 2.4.6). Not a hash of the bytes:
# the float rounding of numpy's and OpenCV's SIMD kernels differs between CPUs (one machine's
# wide image hashed c2df6f..., another's c21a5a...), which flips a few pixels by 1 DN and moves
# a block mean by ~1e-4 DN; any real change of the render moves them by far more than 0.02 DN.
PLAIN_BLOCK_MEANS = {
    "narrow": [[117.375, 110.456, 126.491, 120.798, 128.761, 105.845, 115.772, 105.432],
               [105.548, 107.262, 121.031, 122.475, 127.818, 120.484, 109.734, 114.33],
               [115.043, 117.092, 123.252, 129.126, 133.553, 137.463, 125.212, 111.777],
               [99.514, 136.733, 141.579, 137.134, 134.891, 123.884, 127.083, 103.567],
               [96.133, 105.173, 138.478, 118.365, 130.601, 127.362, 119.3, 108.1],
               [108.595, 95.957, 128.866, 138.686, 135.69, 128.438, 115.491, 107.33]],
    "wide": [[84.721, 92.364, 96.76, 97.807, 93.993, 88.627, 88.11, 80.859],
             [86.514, 90.773, 99.523, 95.77, 101.257, 101.536, 87.637, 86.194],
             [85.934, 93.125, 100.23, 101.395, 103.669, 101.594, 91.214, 84.301],
             [85.224, 94.375, 94.163, 109.238, 108.751, 97.211, 91.526, 82.0],
             [86.602, 89.103, 100.759, 102.107, 107.815, 99.62, 96.744, 83.57],
             [85.503, 92.863, 91.741, 99.776, 99.436, 99.997, 85.106, 85.687]],
}


def _render(**changes: object) -> dict:
    return dict(render_capture(SimOptions(**BASE, **changes)))


@pytest.fixture(scope="module")
def plain() -> dict:
    """The plain scene, with the new options given explicitly at their defaults."""
    return _render(scene_facade=False, scene_pole=False, scene_lighting=0.0)


@pytest.fixture(scope="module")
def facade() -> dict:
    return _render(scene_facade=True)


@pytest.fixture(scope="module")
def pole() -> dict:
    return _render(scene_pole=True)


@pytest.fixture(scope="module")
def lit() -> dict:
    return _render(scene_lighting=1.0)


def _block_means(image: np.ndarray) -> np.ndarray:
    h, w = image.shape
    return image.astype(np.float64).reshape(6, h // 6, 8, w // 8).mean(axis=(1, 3))


def _img(capture: dict, cam: str) -> np.ndarray:
    return capture[f"scene/{cam}/0000.jpg"]


# ------------------------------------------------------------------ defaults unchanged
def test_default_options_render_the_images_of_before(plain: dict) -> None:
    assert SimOptions(**BASE) == SimOptions(**BASE, scene_facade=False, scene_pole=False,
                                            scene_lighting=0.0)
    for cam in ("narrow", "wide"):
        diff = np.abs(_block_means(_img(plain, cam)) - PLAIN_BLOCK_MEANS[cam]).max()
        assert diff < 0.02, f"{cam} scene image changed: block means differ by {diff:.4f} DN"
    truth = plain["ground_truth.yaml"]
    assert truth["scene_objects"] == [] and truth["scene_appearance"] == {}
    assert truth["options"]["scene_lighting"] == 0.0 and truth["options"]["scene_pole"] is False


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"scene_lighting": -0.1}, "scene_lighting"), ({"scene_lighting": 2.5}, "scene_lighting"),
     ({"scene_lighting": True}, "scene_lighting"), ({"scene_facade": 1}, "scene_facade"),
     ({"scene_pole": "yes"}, "scene_pole")],
)
def test_bad_scene_options_are_refused(changes: dict, message: str) -> None:
    with pytest.raises(DualcamError, match=message):
        SimOptions(**changes)


# ------------------------------------------------------------------------------ facade
def _best_lag(image: np.ndarray, lag: tuple[int, int], search: int = 4) -> float:
    """Normalised correlation of a central patch with the image shifted by about ``lag``."""
    img = image.astype(np.float32)
    cy, cx = image.shape[0] // 2, image.shape[1] // 2
    th, tw = 150, 250
    tmpl = img[cy - th:cy + th, cx - tw:cx + tw]
    dx, dy = lag
    y0, x0 = cy - th + dy - search, cx - tw + dx - search
    region = img[y0:y0 + 2 * th + 2 * search, x0:x0 + 2 * tw + 2 * search]
    return float(cv2.matchTemplate(region, tmpl, cv2.TM_CCOEFF_NORMED).max())


def test_facade_repeats_at_the_window_pitch(facade: dict, plain: dict) -> None:
    rig, truth = load_ground_truth(facade["ground_truth.yaml"])
    grid = truth["scene_appearance"]["0000"]["facade"]
    depth = truth["scene_plane"]["distance_m"]
    cam = rig.narrow
    # the pitch in pixels at the image centre, from the geometry
    centre = cam.unproject([[cam.cx, cam.cy]])[0]
    X = centre * depth / centre[2]
    steps = np.array([[0.0, 0, 0], [grid["pitch_m"][0], 0, 0], [0, grid["pitch_m"][1], 0]])
    px = cam.project(X + steps)
    lags = [(round(px[1, 0] - px[0, 0]), 0), (0, round(px[2, 1] - px[0, 1]))]
    assert 250 < lags[0][0] < 280 and 290 < lags[1][1] < 325  # 3 m and 3.5 m at 25 m
    for lag in lags:
        with_windows = _best_lag(_img(facade, "narrow"), lag)
        without = _best_lag(_img(plain, "narrow"), lag)
        half_pitch = _best_lag(_img(facade, "narrow"), (lag[0] // 2, lag[1] // 2))
        print(f"facade lag {lag}: corr {with_windows:.3f} (plain {without:.3f}, half {half_pitch:.3f})")
        assert with_windows > 0.35 and without < 0.15 and half_pitch < with_windows - 0.2


def test_facade_windows_are_where_the_truth_says_in_both_cameras(facade: dict, plain: dict) -> None:
    rig, truth = load_ground_truth(facade["ground_truth.yaml"])
    grid = truth["scene_appearance"]["0000"]["facade"]
    depth = truth["scene_plane"]["distance_m"]
    (cu, cv), (pu, pv) = grid["window_centre_m"], grid["pitch_m"]
    i, j = np.meshgrid(np.arange(-8, 9), np.arange(-6, 7))
    # points in the glass, left and right of the mullion (they differ from window to window
    # only by the random texture around them, never inside)
    pts = [np.stack([cu + i.ravel() * pu + du, cv + j.ravel() * pv, np.full(i.size, depth)], 1)
           for du in (-0.3, 0.3)]
    X = np.concatenate(pts)
    dark = {}
    for name in ("narrow", "wide"):
        cam = rig.camera(name)
        Xc = X if name == "narrow" else X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m
        uv = cam.project(Xc)
        ok = np.all(np.isfinite(uv), 1) & (uv[:, 0] > 5) & (uv[:, 0] < cam.width - 6)
        ok &= (uv[:, 1] > 5) & (uv[:, 1] < cam.height - 6)
        r, c = np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)
        img_f = cv2.blur(_img(facade, name), (3, 3)).astype(np.float32)
        img_p = cv2.blur(_img(plain, name), (3, 3)).astype(np.float32)
        dark[name] = (img_f[r, c], img_p[r, c])
        print(f"{name}: {ok.sum()} glass points, median {np.median(img_f[r, c]):.0f} DN "
              f"(plain {np.median(img_p[r, c]):.0f})")
        assert ok.sum() >= 40
        assert np.percentile(img_f[r, c], 95) < 60 and np.median(img_p[r, c]) > 90
    assert dark["narrow"][0].size < dark["wide"][0].size  # the wide camera sees more windows


# -------------------------------------------------------------------------------- pole
def _pole_hits(rig, obj: dict, cam_name: str, pixels: np.ndarray) -> np.ndarray:
    """Narrow-frame (x, y) where each pixel's ray meets the pole's plane (N, 2)."""
    rays = rig.camera(cam_name).unproject(pixels)
    if cam_name == "narrow":
        o, d = np.zeros(3), rays
    else:  # X_narrow = R^T (X_wide - t)
        R, t = rig.R_wide_from_narrow, rig.t_wide_from_narrow_m
        o, d = -R.T @ t, rays @ R
    lam = (obj["depth_m"] - o[2]) / d[:, 2]
    return o[:2] + lam[:, None] * d[:, :2]


def _pole_mask(rig, obj: dict, cam_name: str) -> np.ndarray:
    """(H, W) bool: the pixels whose centre ray meets the pole (tested in a band of columns)."""
    cam = rig.camera(cam_name)
    y = np.linspace(*obj["y_range_m"], 4001)
    X = np.concatenate([np.column_stack([np.full_like(y, x), y, np.full_like(y, obj["depth_m"])])
                        for x in obj["x_range_m"]])
    if cam_name == "wide":
        X = X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m
    uv = cam.project(X)
    uv = uv[np.all(np.isfinite(uv), 1) & (uv[:, 1] > -1) & (uv[:, 1] < cam.height)]
    c0 = max(int(uv[:, 0].min()) - 20, 0)
    c1 = min(int(uv[:, 0].max()) + 20, cam.width)
    gx, gy = np.meshgrid(np.arange(c0, c1, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    mask = np.zeros((cam.height, cam.width), dtype=bool)
    hits = _pole_hits(rig, obj, cam_name, np.column_stack([gx.ravel(), gy.ravel()]))
    mask[:, c0:c1] = _on_pole(obj, hits, 0.0).reshape(gx.shape)
    return mask


def _on_pole(obj: dict, xy: np.ndarray, margin_m: float) -> np.ndarray:
    """Inside the pole rectangle shrunk by ``margin_m`` (negative: grown)."""
    (x0, x1), (y0, y1) = obj["x_range_m"], obj["y_range_m"]
    return ((xy[:, 0] > x0 + margin_m) & (xy[:, 0] < x1 - margin_m)
            & (xy[:, 1] > y0 + margin_m) & (xy[:, 1] < y1 - margin_m))


def test_pole_pixels_change_and_the_rest_do_not(pole: dict, plain: dict) -> None:
    rig, truth = load_ground_truth(pole["ground_truth.yaml"])
    (obj,) = truth["scene_objects"]
    assert obj["type"] == "pole" and obj["scene"] == "0000"
    assert 8 <= obj["depth_m"] <= 10 and obj["width_m"] == 0.4
    for name in ("narrow", "wide"):
        sees = _pole_mask(rig, obj, name)
        near = cv2.dilate(sees.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0
        inner = cv2.erode(sees.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        diff = np.abs(_img(pole, name).astype(int) - _img(plain, name).astype(int))
        print(f"{name}: {sees.sum()} pole px, {np.mean(diff[inner] > 0):.3f} of them changed, "
              f"mean |diff| {diff[inner].mean():.1f} DN; {np.count_nonzero(diff[~near])} changed far off")
        assert sees.sum() > (50_000 if name == "narrow" else 20_000)
        assert sees[0].any() and sees[-1].any()  # from above to below the image
        assert np.mean(diff[inner] > 0) > 0.9 and diff[inner].mean() > 15
        assert np.count_nonzero(diff[~near]) == 0


def _sift_matches(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sift = cv2.SIFT_create(nfeatures=6000)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in matches if m.distance < 0.75 * n.distance]
    pa = np.array([ka[m.queryIdx].pt for m in good], dtype=np.float64)
    pb = np.array([kb[m.trainIdx].pt for m in good], dtype=np.float64)
    return pa, pb


def test_matches_on_the_pole_break_the_plane_homography(pole: dict) -> None:
    rig, truth = load_ground_truth(pole["ground_truth.yaml"])
    (obj,) = truth["scene_objects"]
    H = np.array(truth["H_wide_from_narrow"])
    pa, pb = _sift_matches(_img(pole, "narrow"), _img(pole, "wide"))
    pred = rig.wide.distort_points(
        cv2.perspectiveTransform(rig.narrow.undistort_points(pa)[:, None, :], H).reshape(-1, 2))
    err = np.linalg.norm(pred - pb, axis=1)
    xy = _pole_hits(rig, obj, "narrow", pa)
    on = _on_pole(obj, xy, 0.06)
    off = ~_on_pole(obj, xy, -0.3)
    # where the pole's own points project: the matches on it are right, only not on the plane
    X = np.column_stack([xy, np.full(len(xy), obj["depth_m"])])
    true_wide = rig.wide.project(X @ rig.R_wide_from_narrow.T + rig.t_wide_from_narrow_m)
    err_pole = np.linalg.norm(true_wide - pb, axis=1)
    parallax = np.linalg.norm(true_wide[on] - pred[on], axis=1)
    print(f"{on.sum()} matches on the pole: H transfer error median {np.median(err[on]):.2f} px "
          f"(parallax {np.median(parallax):.2f} px), to the pole's true points "
          f"{np.median(err_pole[on]):.2f} px; {off.sum()} elsewhere: median {np.median(err[off]):.3f} px")
    assert on.sum() >= 15
    assert np.median(parallax) > 2.0
    assert np.median(err[on]) > 1.5 and np.mean(err[on] > 1.0) > 0.7
    assert np.median(err_pole[on]) < 0.7
    assert off.sum() >= 200 and np.median(err[off]) < 0.5


# ---------------------------------------------------------------------------- lighting
def _patch_pairs(capture: dict, rig, H: np.ndarray, step: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Mean DN of narrow patches and of the wide patches seeing the same plane area."""
    n, w = _img(capture, "narrow").astype(np.float32), _img(capture, "wide").astype(np.float32)
    pts = rig.narrow.pixel_grid(step, margin_px=-step)
    wide = rig.wide.distort_points(
        cv2.perspectiveTransform(rig.narrow.undistort_points(pts)[:, None, :], H).reshape(-1, 2))
    half_n, half_w = step // 2, step // 5  # the wide camera's scale is ~2.4x smaller
    mn = np.array([n[int(y) - half_n:int(y) + half_n, int(x) - half_n:int(x) + half_n].mean()
                   for x, y in pts])
    mw = np.array([w[int(y) - half_w:int(y) + half_w, int(x) - half_w:int(x) + half_w].mean()
                   for x, y in np.rint(wide)])
    return mn, mw


def test_lighting_changes_brightness_and_contrast_between_cameras(lit: dict, plain: dict) -> None:
    rig, truth = load_ground_truth(lit["ground_truth.yaml"])
    light = truth["scene_appearance"]["0000"]["lighting"]
    H = np.array(truth["H_wide_from_narrow"])
    stats = {}
    for label, capture in (("plain", plain), ("lit", lit)):
        mn, mw = _patch_pairs(capture, rig, H)
        slope, intercept = np.polyfit(mn, mw, 1)
        # brightness: ratio of the means; contrast: ratio of the relative spreads (std / mean)
        brightness = mw.mean() / mn.mean()
        contrast = (mw.std() / mw.mean()) / (mn.std() / mn.mean())
        stats[label] = (brightness, contrast, intercept, mn)
        print(f"{label}: wide/narrow brightness {brightness:.3f}, contrast {contrast:.3f}, "
              f"fit wide = {slope:.3f} narrow + {intercept:.1f} DN")
    # without the option, the wide camera is the narrow one times the exposure ratio (and its
    # vignetting); with it, brighter and flatter: an offset and a gamma < 1
    assert abs(stats["plain"][2]) < 10 and abs(stats["plain"][1] - 1) < 0.1
    assert stats["lit"][0] > 1.25 * stats["plain"][0]
    assert stats["lit"][1] < 0.8 * stats["plain"][1]
    assert stats["lit"][2] > 30
    assert light["wide_gamma"] < 0.9 and light["wide_offset_dn"] > 5
    # and the narrow image carries the recorded illumination gradient
    cam = rig.narrow
    pts = cam.pixel_grid(48, margin_px=-48)
    rays = cam.unproject(pts)
    xy = rays[:, :2] * truth["scene_plane"]["distance_m"] / rays[:, 2:3]
    d = np.array(light["direction"])
    L = 1 - light["amplitude"] * (1 + np.tanh((xy @ d - light["offset_m"]) / light["width_m"]))
    ratio = stats["lit"][3] / stats["plain"][3]
    print(f"illumination over the narrow image {L.min():.2f}..{L.max():.2f}, "
          f"measured ratio error {np.abs(ratio - L).max():.3f}")
    assert L.max() - L.min() > 0.15
    assert np.abs(ratio - L).max() < 0.03
