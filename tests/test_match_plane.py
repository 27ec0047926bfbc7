"""``fit_plane_pair`` and ``match-plane`` on a real photograph warped by known homographies.

Image A is matplotlib's ``grace_hopper.jpg`` (grey); image B is A warped by a known
``H_b_from_a`` (scale, in-plane rotation, viewpoint change), optionally with a photometric change,
noise or JPEG compression. The source is padded with an unrelated smooth random texture so that
B is filled with content wherever it sees beyond the photograph (a mirrored padding would repeat
the photograph, rotated by 180 deg in the corner tiles, which SIFT matches just as well). The error
of an estimate is the largest transfer error of A's four corners into B. A plain OpenCV pipeline
(SIFT, ratio 0.75, ``cv2.findHomography`` with RANSAC at 5 px) runs on the same pairs as a baseline.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest
import yaml
from conftest import checkout_env
from typer.testing import CliRunner

from dualcam_calib.calib.homography import fit_plane_pair
from dualcam_calib.cli import app
from dualcam_calib.errors import EstimationError
from dualcam_calib.runtime.mapping import apply_homography

PHOTO_PATH = os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg")
PAD_PX = 1200
SOLVED_PX = 2.0
runner = CliRunner()


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    img = cv2.imread(PHOTO_PATH, cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (600, 512)
    return img


@pytest.fixture(scope="module")
def canvas(photo: np.ndarray) -> np.ndarray:
    """The photograph inside PAD_PX of multi-scale random texture with its mean and contrast."""
    rng = np.random.default_rng(0)
    h, w = photo.shape
    shape = (h + 2 * PAD_PX, w + 2 * PAD_PX)
    acc = np.zeros(shape, np.float32)
    for sigma in (2.0, 6.0, 18.0, 54.0):
        acc += cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma) * sigma**0.5
    acc = (acc - acc.mean()) / acc.std() * photo.std() + photo.mean()
    out = np.clip(acc, 0, 255).astype(np.uint8)
    out[PAD_PX:PAD_PX + h, PAD_PX:PAD_PX + w] = photo
    return out


# ------------------------------------------------------------------ known homographies
W, H = 512, 600  # the photograph's size
CENTRE = np.array([(W - 1) / 2, (H - 1) / 2])


def _shift(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def similarity(scale: float = 1.0, rot_deg: float = 0.0) -> np.ndarray:
    """Scale and rotation about the image centre."""
    a = np.radians(rot_deg)
    M = np.array([[scale * np.cos(a), -scale * np.sin(a), 0.0],
                  [scale * np.sin(a), scale * np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return _shift(*CENTRE) @ M @ _shift(*-CENTRE)


def viewpoint(theta_deg: float, axis_deg: float = 0.0) -> np.ndarray:
    """A camera orbiting the photograph's centre by ``theta_deg`` about an in-plane axis.

    Camera A looks straight at the plane z = f (f = 1.2 x the image size, a 45 deg lens), so A's
    pixels are plane points; camera B is rotated about the plane centre: ``X_b = R (X_a - C) + C``
    with ``C = (0, 0, f)``, and ``H = K (R + t n^T / f) K^-1`` with ``t = C - R C``.
    """
    f = 1.2 * max(W, H)
    K = np.array([[f, 0.0, CENTRE[0]], [0.0, f, CENTRE[1]], [0.0, 0.0, 1.0]])
    ax, th = np.radians(axis_deg), np.radians(theta_deg)
    R, _ = cv2.Rodrigues(th * np.array([np.cos(ax), np.sin(ax), 0.0]))
    C = np.array([0.0, 0.0, f])
    M = K @ (R + np.outer(C - R @ C, [0.0, 0.0, 1.0]) / f) @ np.linalg.inv(K)
    return M / M[2, 2]


def zoom_on(point: tuple[float, float], factor: float) -> np.ndarray:
    """Magnify ``factor`` times about ``point`` of the photograph, centred in the output."""
    return _shift(W / 2, H / 2) @ np.diag([factor, factor, 1.0]) @ _shift(-point[0], -point[1])


def photometric(gain: float, offset: float, gamma: float) -> Callable[[np.ndarray], np.ndarray]:
    def apply(img: np.ndarray) -> np.ndarray:
        x = np.clip(img.astype(np.float32) * gain + offset, 0, 255) / 255.0
        return np.clip(255.0 * x**gamma + 0.5, 0, 255).astype(np.uint8)
    return apply


def add_noise(sigma_dn: float, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    def apply(img: np.ndarray) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return np.clip(img + rng.normal(0.0, sigma_dn, img.shape), 0, 255).astype(np.uint8)
    return apply


def jpeg(quality: int) -> Callable[[np.ndarray], np.ndarray]:
    def apply(img: np.ndarray) -> np.ndarray:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return apply


def chain(*fs: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    def apply(img: np.ndarray) -> np.ndarray:
        for f in fs:
            img = f(img)
        return img
    return apply


@dataclass(frozen=True)
class Case:
    """B = warp(A, H_b_from_a) then ``post``; ``zoom_a`` instead makes A the warp of the photo
    (a magnified crop) and B the photo itself. ``solvable``: we require it solved."""

    name: str
    H_b_from_a: np.ndarray
    post: Callable[[np.ndarray], np.ndarray] | None = None
    zoom_a: bool = False
    solvable: bool = True


Z5 = zoom_on((256.0, 220.0), 5.0)
CASES = [
    Case("scale 0.5x", similarity(0.5)),
    Case("scale 2x", similarity(2.0)),
    Case("scale 3x", similarity(3.0)),
    Case("5x zoom on a crop (A = crop)", np.linalg.inv(Z5), zoom_a=True),
    Case("rotation 30 deg", similarity(1.0, 30.0)),
    Case("rotation 90 deg", similarity(1.0, 90.0)),
    Case("rotation 45 deg, scale 1.5x", similarity(1.5, 45.0)),
    Case("viewpoint 20 deg", viewpoint(20.0)),
    Case("viewpoint 40 deg", viewpoint(40.0, 30.0)),
    Case("viewpoint 30 deg + rotation 60 deg", similarity(0.9, 60.0) @ viewpoint(30.0, 90.0)),
    Case("gain 0.6, offset +40, gamma 0.5", similarity(1.1, 5.0), photometric(0.6, 40.0, 0.5)),
    Case("noise 8 DN", similarity(0.9, -10.0), add_noise(8.0, 0)),
    Case("JPEG q15", similarity(0.8, 15.0), jpeg(15)),
    Case("all: 0.7x, 60 deg, view 25 deg, gamma, noise, JPEG q40",
         similarity(0.7, 60.0) @ viewpoint(25.0, 45.0),
         chain(photometric(0.8, 20.0, 1.4), add_noise(4.0, 1), jpeg(40))),
    # beyond what we require: reported and counted in the comparison only
    Case("scale 0.25x", similarity(0.25), solvable=False),
    Case("scale 4x", similarity(4.0), solvable=False),
    Case("viewpoint 60 deg", viewpoint(60.0, 20.0), solvable=False),
    Case("viewpoint 70 deg", viewpoint(70.0), solvable=False),
]


def make_pair(case: Case, photo: np.ndarray, canvas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    def warp(M: np.ndarray) -> np.ndarray:
        return cv2.warpPerspective(canvas, M @ _shift(-PAD_PX, -PAD_PX), (W, H), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT_101)

    if case.zoom_a:
        a, b = warp(np.linalg.inv(case.H_b_from_a)), photo.copy()
    else:
        a, b = photo, warp(case.H_b_from_a)
    return a, (case.post(b) if case.post is not None else b)


def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, image_a: np.ndarray) -> float:
    """Largest transfer error (px in B) of A's four outer corners; inf without an estimate."""
    if H_est is None or not np.all(np.isfinite(H_est)):
        return float("inf")
    h, w = image_a.shape
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    err = np.linalg.norm(apply_homography(H_est, corners) - apply_homography(H_true, corners), axis=1)
    return float(np.max(err)) if np.all(np.isfinite(err)) else float("inf")


def opencv_baseline(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Plain OpenCV: SIFT, brute-force 2-NN with Lowe's ratio 0.75, RANSAC at 5 px."""
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    if da is None or db is None or len(kb) < 2:
        return None
    good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    if len(good) < 4:
        return None
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    H_ab, _ = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
    return H_ab


@pytest.mark.slow  # the fast tier's budget: seconds of CPU each
def test_fit_plane_pair_against_the_opencv_baseline(photo: np.ndarray, canvas: np.ndarray) -> None:
    rows, missed = [], []
    t_ours = t_base = 0.0
    for case in CASES:
        a, b = make_pair(case, photo, canvas)
        t0 = time.perf_counter()
        try:
            H_ours, stats = fit_plane_pair(a, b, what=case.name)
            note = f"{stats['inliers']}/{stats['matches']} inliers"
        except EstimationError as exc:
            H_ours, note = None, str(exc)
        t1 = time.perf_counter()
        H_base = opencv_baseline(a, b)
        t2 = time.perf_counter()
        t_ours += t1 - t0
        t_base += t2 - t1
        e_ours, e_base = corner_error(H_ours, case.H_b_from_a, a), corner_error(H_base, case.H_b_from_a, a)
        rows.append((case, e_ours, e_base))
        print(f"{case.name:55s} ours {e_ours:9.3f} px  baseline {e_base:9.3f} px  ({note})")
        if case.solvable and not e_ours < SOLVED_PX:
            missed.append(f"{case.name}: {e_ours:.3f} px ({note})")
    solvable = [r for r in rows if r[0].solvable]
    ours_req = sum(r[1] < SOLVED_PX for r in solvable)
    ours_all = sum(r[1] < SOLVED_PX for r in rows)
    base_req = sum(r[2] < SOLVED_PX for r in solvable)
    base_all = sum(r[2] < SOLVED_PX for r in rows)
    print(f"solved (< {SOLVED_PX} px): required cases ours {ours_req}/{len(solvable)}, baseline "
          f"{base_req}/{len(solvable)}; all cases ours {ours_all}/{len(rows)}, baseline "
          f"{base_all}/{len(rows)}; time ours {t_ours:.1f} s, baseline {t_base:.1f} s")
    assert not missed, "fit_plane_pair missed solvable cases:\n" + "\n".join(missed)
    assert ours_req >= base_req and ours_all >= base_all


# ------------------------------------------------------------------ CLI
def test_cli_match_plane_writes_h_and_statistics(photo: np.ndarray, canvas: np.ndarray, tmp_path: Path
                                                 ) -> None:
    case = next(c for c in CASES if c.name == "viewpoint 30 deg + rotation 60 deg")
    a, b = make_pair(case, photo, canvas)
    pa, pb, out = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "H_ab.yaml"
    assert cv2.imwrite(str(pa), a) and cv2.imwrite(str(pb), b)
    result = runner.invoke(app, ["match-plane", str(pa), str(pb), "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(out.read_text())
    H_ab = np.array(data["H_b_from_a"])
    assert H_ab.shape == (3, 3)
    assert corner_error(H_ab, case.H_b_from_a, a) < SOLVED_PX
    assert data["a"] == str(pa) and data["b"] == str(pb)
    assert data["keypoints_a"] > 0 and data["keypoints_b"] > 0
    assert 15 <= data["inliers"] <= data["matches"] and 0 < data["inlier_rms_px"] < 2.0
    assert "inliers" in result.output and str(out) in result.output

    result = runner.invoke(app, ["match-plane", str(pa), str(pb), "--out", str(out)])
    assert result.exit_code == 2 and "already exists" in result.output



@pytest.mark.parametrize("kind", [
    "not_an_image", "empty",
    "missing",
    "folder",
])
def test_cli_match_plane_unreadable_image_is_one_line(photo: np.ndarray, tmp_path: Path, kind: str) -> None:
    good = tmp_path / "good.png"
    assert cv2.imwrite(str(good), photo)
    bad = tmp_path / "bad.png"
    if kind == "not_an_image":
        bad.write_bytes(b"\x89PNG\r\n\x1a\n but not really" + bytes(range(256)))
    elif kind == "empty":
        bad.write_bytes(b"")
    elif kind == "folder":
        bad.mkdir()
    out = tmp_path / "H_ab.yaml"
    result = runner.invoke(app, ["match-plane", str(good), str(bad), "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in result.output, result.output
    assert not out.exists()


def test_cli_corrupt_png_is_one_line_in_a_real_process(photo: np.ndarray, tmp_path: Path) -> None:
    good, bad = tmp_path / "good.png", tmp_path / "bad.png"
    assert cv2.imwrite(str(good), photo)
    bad.write_bytes(b"\x89PNG\r\n\x1a\n but not really" + bytes(range(256)))
    proc = subprocess.run([sys.executable, "-m", "dualcam_calib", "match-plane", str(good), str(bad),
                           "--out", str(tmp_path / "H_ab.yaml")], capture_output=True, text=True,
                          env=checkout_env())
    assert proc.returncode == 2
    lines = [line for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and str(bad) in lines[0], lines
