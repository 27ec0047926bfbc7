"""Accuracy against ground truth per rendered rig: dualcam-calib vs the tools a user would pick.

    cd bench && python accuracy_rigs.py [--seeds 401 403 303] [--no-mrcal] [--no-splined]

Each rig is a full capture (30 board instants, 3 scene pairs; rendered once under
$DUALCAM_BENCH_WORK by ``accuracy_homography.capture_for``): 401 plain, 403 with a facade's
window grid, a pole in front of the plane, strong lighting differences and noise 2.5 DN, 303
with strong lens distortion, noise 3 DN and blur 1 px. Per rig one table:

* intrinsics: projection error against the true lens model after the best-fit rotation
  (mrcal's projection diff, in the forward form of :func:`intrinsics_error`), RMS over the
  region our calibration observed (40 px grid);
* mapping: distorted narrow pixel -> distorted wide pixel against the true mapping for points
  on the scene plane, over the whole narrow image (10 px grid), RMS and max;
* R0: IoU with the true region (exact polygon IoU).

Methods, all on the same images in the same run:

* *dualcam-calib*: ``pipeline.run_calibration`` (what ``dualcam-calib calibrate`` runs: joint
  intrinsics with the model hints of rig.yaml (``auto``), extrinsics, homography, R0).
* *opencv-careful*: what a careful user writes with plain OpenCV. Corners: OpenCV's
  ``CharucoDetector`` (views with a 2-D spread of corners). Intrinsics: ``calibrateCamera``
  (5 coefficients) for the narrow camera, ``fisheye.calibrate`` seeded with the nominal field of
  view for the wide one (``common.plain_opencv``; the lens families are the true ones, which the
  user knows from the data sheet). Mapping: keypoints by ``cv2.SIFT_create()`` on every scene
  pair, ``BFMatcher`` 2-NN with Lowe's ratio 0.75, the matched coordinates undistorted with
  ``undistortPoints`` / ``fisheye.undistortPoints`` with strict termination (100
  iterations, eps 1e-12) and ``P = K``, pooled over all pairs, ``findHomography`` RANSAC at
  1 px (our threshold), 10,000 iterations, confidence 0.9999 (OpenCV refines the inliers by
  Levenberg-Marquardt); the runtime chain is the same undistortion -> H -> ``projectPoints`` /
  ``fisheye.distortPoints``. R0: the narrow image border (every 4 px) through that chain,
  ``convexHull``, ``intersectConvexConvex`` with the wide image rectangle.
* *research*: the original approach: SIFT + FLANN, ratio 0.7, RANSAC 5 px on the raw distorted
  pixels of one pair (``accuracy_homography.research_baseline``), no intrinsics; R0 = the
  narrow image's four corners through H, clipped to the wide image.
* *mrcal*: ``mrcal-calibrate-cameras`` (Debian's 2.2, a subprocess; never a dependency) on the
  same refined corners our pipeline solved with, ``LENSMODEL_OPENCV8`` for both cameras and
  ``LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=30_Ny=18_fov_x_deg=135`` for the wide one (mrcal's
  recommendation for wide lenses), focal from the nominal field of view; intrinsics only. Both
  are evaluated with mrcal's own projection in the subprocess (the OPENCV8 one also with our
  opencv-rational code, as a check of the conversion); the note adds the median and the RMS
  over the part of our region inside mrcal's own valid-intrinsics region (the contour it
  writes into the model, where it considers its model trustworthy; none when the tool could
  not compute it, see ``mrcal_peer``). mrcal counts the corners missing from partial views as
  outliers too; the note gives the corners it rejected / observed. Skipped cleanly when mrcal
  is absent.

After the tables, the statistical floor of the homography per rig (see :func:`floor_row`).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import mrcal_peer
import numpy as np
from accuracy_homography import capture_for, research_baseline
from common import plain_opencv, truth

from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.detect import detect_images
from dualcam_calib.calib.homography import refine_homography
from dualcam_calib.calib.intrinsics import observations_from_detections
from dualcam_calib.calib.region import region_r0
from dualcam_calib.geometry.polygon import Region, polygon_iou
from dualcam_calib.io.capture import load_capture
from dualcam_calib.io.images import read_grey
from dualcam_calib.pipeline.calibrate import run_calibration
from dualcam_calib.runtime.mapping import apply_homography, image_border, map_narrow_to_wide

VARIANTS = {
    401: {},
    403: {"scene_facade": True, "scene_pole": True, "scene_lighting": 1.0, "noise_dn": 2.5},
    303: {"strong_distortion": True, "noise_dn": 3.0, "blur_px": 1.0},
}
NOMINAL_HFOV_DEG = {"narrow": 48.0, "wide": 125.0}
SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=30_Ny=18_fov_x_deg=135"
STRICT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(np.sum(d * d, axis=1))))


def intrinsics_error(model, true, pixels: np.ndarray) -> float:
    """RMS projection difference (px) after the best-fit rotation, in the forward form.

    The true camera's rays of ``pixels`` are rotated and projected by ``model``
    (``projection_diff(true, model)``): only the estimate's forward projection is used, which
    every model has, while its unprojection can be ambiguous (an OPENCV8 model fitted to a
    125 deg fisheye folds over beyond the data). To first order the same number as mrcal's
    direction (``accuracy_intrinsics.py``).
    """
    return rms(projection_diff(true, model, pixels)[0])


# ------------------------------------------------------------------ opencv-careful
def cv_undistort(cam, px: np.ndarray) -> np.ndarray:
    """Distorted -> ideal pixels (P = K) with OpenCV and strict termination."""
    p = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 1, 2)
    K, D = cam.camera_matrix, cam.distortion
    if cam.is_fisheye:
        out = cv2.fisheye.undistortPoints(p, K, D, R=np.eye(3), P=K, criteria=STRICT)
    else:
        out = cv2.undistortPoints(p, K, D, R=np.eye(3), P=K, criteria=STRICT)
    return out.reshape(-1, 2)


def cv_distort(cam, ideal: np.ndarray) -> np.ndarray:
    """Ideal -> distorted pixels with OpenCV."""
    K, D = cam.camera_matrix, cam.distortion
    xy = (np.asarray(ideal, np.float64) - K[:2, 2]) / np.diag(K)[:2]
    if cam.is_fisheye:
        return cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    pts = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)
    return out.reshape(-1, 2)


def cv_map(narrow, wide, H: np.ndarray, px: np.ndarray) -> np.ndarray:
    return cv_distort(wide, apply_homography(H, cv_undistort(narrow, px)))


def cv_homography(narrow, wide, pairs, precise: bool = False) -> tuple[np.ndarray, int]:
    sift = cv2.SIFT_create(enable_precise_upscale=precise)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    src, dst = [], []
    for pair in pairs:
        ka, da = sift.detectAndCompute(read_grey(str(pair.narrow)), None)
        kb, db = sift.detectAndCompute(read_grey(str(pair.wide)), None)
        good = [m for m, n in matcher.knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        src.append(np.array([ka[m.queryIdx].pt for m in good], np.float64))
        dst.append(np.array([kb[m.trainIdx].pt for m in good], np.float64))
    s = cv_undistort(narrow, np.concatenate(src))
    d = cv_undistort(wide, np.concatenate(dst))
    cv2.setRNGSeed(0)
    H, mask = cv2.findHomography(s, d, cv2.RANSAC, 1.0, maxIters=10000, confidence=0.9999)
    return H / H[2, 2], int(mask.sum())


def convex_region(points: np.ndarray, wide) -> Region:
    """The convex hull of ``points`` clipped to the wide image, by OpenCV."""
    hull = cv2.convexHull(points.astype(np.float32))
    w, h = wide.width - 0.5, wide.height - 0.5
    rect = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]], np.float32)
    _, inter = cv2.intersectConvexConvex(hull, rect)
    return Region.from_polygon(inter.reshape(-1, 2).astype(np.float64))


# ------------------------------------------------------------------ mrcal
def mrcal_errors(result, cam: str, paths: dict[str, Path], true, pixels: np.ndarray,
                 spec, workdir: Path, splined: bool) -> dict[str, tuple[float, float]]:
    """{lensmodel: (error RMS px, solve s, median px, note)} of mrcal on our corners.

    The error is computed with mrcal's own projection (see :func:`intrinsics_error`).
    """
    obs = result.observations
    views = [(paths[name], obs.corner_id[obs.view == v], obs.image_points[obs.view == v])
             for v, name in enumerate(result.view_names)]
    w, h = true.image_size
    half = np.radians(NOMINAL_HFOV_DEG[cam] / 2)
    models = ["LENSMODEL_OPENCV8"] + ([SPLINED] if splined and cam == "wide" else [])
    out = {}
    for lens in models:
        # mrcal seeds a stereographic model: r = 2 f tan(theta / 2)
        focal = (w / 2) / (2 * np.tan(half / 2))
        try:
            res = mrcal_peer.calibrate(views, spec.inner_corners, spec.square_size_m, (w, h),
                                       lens, focal, workdir / f"{cam}-{lens[10:18]}")
        except RuntimeError as exc:
            print(f"  mrcal {cam} {lens}: {exc}")
            continue
        diff = np.linalg.norm(mrcal_peer.projection_diff(res["path"], true.unproject(pixels), pixels,
                                                         workdir), axis=1)
        err = float(np.sqrt(np.mean(diff**2)))
        ours = mrcal_peer.as_camera_model(res["model"])
        if ours is not None:  # the same model in our code: a check of the conversion
            e2 = intrinsics_error(ours, true, pixels)
            if abs(e2 - err) > 1e-4:
                print(f"  mrcal {cam}: our {ours.model} of its {lens} gives {e2:.5f} px, mrcal {err:.5f} px")
        # mrcal counts the corners missing from partial views as outliers too
        missing = sum(spec.inner_corners[0] * spec.inner_corners[1] - ids.size for _, ids, _ in views)
        counted = next((int(ln.split()[1]) for ln in res["log"] if ln.startswith("Noutliers")), None)
        observed = sum(ids.size for _, ids, _ in views)
        outl = "?" if counted is None else f"{counted - missing}/{observed}"
        # mrcal's own verdict on where its model holds: the valid-intrinsics region it writes
        region = res["model"].get("valid_intrinsics_region")
        valid = ""
        if region is not None and len(region) >= 3:
            contour = np.asarray(region, np.float32).reshape(-1, 1, 2)
            inside = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), False) >= 0
                               for x, y in pixels])
            if inside.sum() >= 10:
                d_in = np.linalg.norm(mrcal_peer.projection_diff(
                    res["path"], true.unproject(pixels[inside]), pixels[inside], workdir), axis=1)
                valid = (f"; in its valid region ({100 * inside.mean():.0f}% of ours) "
                         f"{np.sqrt(np.mean(d_in**2)):.4f} px")
        out[lens] = (err, res["seconds"], float(np.median(diff)), outl + valid)
    return out


# ------------------------------------------------------------------ floor
def floor_row(run, rig, H_true: np.ndarray, seed: int, trials: int = 3) -> dict[str, float]:
    """The homography's statistical floor next to what was achieved.

    n = final inliers; sigma = per-axis RMS of their forward transfer residuals (ideal wide
    px; the wide image is where the mapping error is measured), corrected by sqrt(1 - d / 2n);
    bound = sigma * sqrt(d / 2n), d = 8 [Hartley & Zisserman, 2nd ed., sec. 5.1.3, eq. 5.7:
    the expected per-coordinate RMS of the estimated points against the true ones, for
    Gaussian errors in one image]. Achieved: per-axis RMS, over the inliers' narrow positions,
    of the mapped wide pixel against the true one, undistorted with the true wide model (ideal
    wide px): (a) the calibration's whole chain; (b) H refitted to the same inliers with the
    true intrinsics (the estimator alone). (c) Monte-Carlo check of the bound itself: the true
    positions of the same inliers, Gaussian noise of that sigma added to the wide ones, H
    fitted by the same refinement (mean over ``trials``, seeds [seed, 9, k]).
    """
    res = run.homography.result
    inl = res.inlier
    n = int(inl.sum())
    d = 8
    fwd = res.refinement.residuals[:, :2]
    sigma = float(np.sqrt(np.mean(fwd**2)) / np.sqrt(1 - d / (2 * n)))
    sigma_mad = float(1.4826 * np.median(np.abs(fwd - np.median(fwd, axis=0))))
    bound = sigma * np.sqrt(d / (2 * n))
    narrow_px = res.narrow_px[inl]
    src = rig.narrow.undistort_points(narrow_px)
    true_ideal = apply_homography(H_true, src)
    cal = run.calibration
    mapped = map_narrow_to_wide(cal.narrow, cal.wide, res.H_wide_from_narrow, narrow_px)
    e_chain = rig.wide.undistort_points(mapped) - true_ideal
    dst = rig.wide.undistort_points(res.wide_px[inl])
    scale = res.options.threshold_px / 2
    H_tk = refine_homography(res.H_wide_from_narrow, src, dst, loss_scale_px=scale).H
    e_h = apply_homography(H_tk, src) - true_ideal

    def per_axis(e: np.ndarray) -> float:
        return float(np.sqrt(np.nanmean(e**2)))

    mc = []
    for k in range(trials):
        noisy = true_ideal + np.random.default_rng([seed, 9, k]).normal(0.0, sigma, true_ideal.shape)
        H_mc = refine_homography(H_true, src, noisy, loss_scale_px=scale).H
        mc.append(per_axis(apply_homography(H_mc, src) - true_ideal))
    return {"n": n, "sigma_px": sigma, "sigma_mad_px": sigma_mad,
            "bound_mad_px": sigma_mad * np.sqrt(d / (2 * n)),
            "sigma_refinement_px": res.refinement.sigma_px, "bound_px": bound,
            "chain_px": per_axis(e_chain), "h_only_px": per_axis(e_h), "mc_px": float(np.mean(mc))}


# ------------------------------------------------------------------ one rig
def run_rig(seed: int, opts: dict, use_mrcal: bool, splined: bool, workdir: Path) -> dict:
    path = capture_for(seed, opts)
    rig, gt = truth(path)
    H_true = np.array(gt["H_wide_from_narrow"])
    cap = load_capture(path)
    spec = cap.rig.target
    grid = rig.narrow.pixel_grid(10.0, margin_px=0.5)
    true_map = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    true_r0 = region_r0(rig.narrow, rig.wide, H_true).polygon_px
    rows: dict[str, dict] = {}

    t0 = time.perf_counter()
    run = run_calibration(cap, None, "bench")
    t_ours = time.perf_counter() - t0
    cal = run.calibration
    pixels = {cam: observed_pixels(run.intrinsics[cam].camera, run.intrinsics[cam].coverage)
              for cam in ("narrow", "wide")}

    def intr_err(cam: str, model) -> float:
        return intrinsics_error(model, rig.camera(cam), pixels[cam])

    e = np.linalg.norm(map_narrow_to_wide(cal.narrow, cal.wide, cal.H_wide_from_narrow, grid)
                       - true_map, axis=1)
    rows["dualcam-calib"] = {
        "narrow": intr_err("narrow", cal.narrow), "wide": intr_err("wide", cal.wide),
        "map_rms": float(np.sqrt(np.mean(e**2))), "map_max": float(e.max()),
        "iou": polygon_iou(run.homography.region.polygon_px, true_r0), "s": t_ours,
        "note": f"{cal.narrow.model}, {cal.wide.model}; "
                f"{run.homography.summary['matching']['inliers']} inliers"}

    t0 = time.perf_counter()
    cv_cams = {}
    for cam in ("narrow", "wide"):
        raw = detect_images(cap.boards[cam], spec, None, refine=False)
        _, names, _ = observations_from_detections(raw)
        true = rig.camera(cam)
        cv_cams[cam] = plain_opencv([d for d in raw if d.path.name in names], true.model,
                                    true.image_size)
    H_cv, n_cv = cv_homography(cv_cams["narrow"], cv_cams["wide"], cap.scene)
    e = np.linalg.norm(cv_map(cv_cams["narrow"], cv_cams["wide"], H_cv, grid) - true_map, axis=1)
    border = image_border(rig.narrow, 4.0)
    r0_cv = convex_region(cv_map(cv_cams["narrow"], cv_cams["wide"], H_cv, border), rig.wide)
    rows["opencv-careful"] = {
        "narrow": intr_err("narrow", cv_cams["narrow"]), "wide": intr_err("wide", cv_cams["wide"]),
        "map_rms": float(np.sqrt(np.nanmean(e**2))), "map_max": float(np.nanmax(e)),
        "iou": polygon_iou(r0_cv.polygon_px, true_r0), "s": time.perf_counter() - t0,
        "note": f"{n_cv} RANSAC inliers"}
    # the same with SIFT's precise upscaling (what moves its keypoints by a quarter pixel)
    t0 = time.perf_counter()
    H_cvp, n_cvp = cv_homography(cv_cams["narrow"], cv_cams["wide"], cap.scene, precise=True)
    e = np.linalg.norm(cv_map(cv_cams["narrow"], cv_cams["wide"], H_cvp, grid) - true_map, axis=1)
    r0_cvp = convex_region(cv_map(cv_cams["narrow"], cv_cams["wide"], H_cvp, border), rig.wide)
    rows["  + precise SIFT"] = {
        "narrow": None, "wide": None,
        "map_rms": float(np.sqrt(np.nanmean(e**2))), "map_max": float(np.nanmax(e)),
        "iou": polygon_iou(r0_cvp.polygon_px, true_r0), "s": time.perf_counter() - t0,
        "note": f"SIFT_create(enable_precise_upscale=True); {n_cvp} inliers"}

    t0 = time.perf_counter()
    pair = cap.scene[0]
    H_raw = research_baseline(read_grey(str(pair.narrow)), read_grey(str(pair.wide)))
    e = np.linalg.norm(apply_homography(H_raw, grid) - true_map, axis=1)
    w, h = rig.narrow.width - 0.5, rig.narrow.height - 0.5
    corners = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])
    r0_raw = convex_region(apply_homography(H_raw, corners), rig.wide)
    rows["research"] = {"narrow": None, "wide": None, "map_rms": float(np.sqrt(np.mean(e**2))),
                        "map_max": float(e.max()), "iou": polygon_iou(r0_raw.polygon_px, true_r0),
                        "s": time.perf_counter() - t0, "note": "one pair, raw pixels"}

    if use_mrcal:
        paths = {cam: {p.name: p for p in cap.boards[cam]} for cam in ("narrow", "wide")}
        got = {cam: mrcal_errors(run.intrinsics[cam], cam, paths[cam], rig.camera(cam),
                                 pixels[cam], spec, workdir / f"mrcal{seed}", splined)
               for cam in ("narrow", "wide")}
        for lens, label in (("LENSMODEL_OPENCV8", "mrcal opencv8"), (SPLINED, "mrcal splined")):
            if lens not in got["narrow"] and lens not in got["wide"]:
                continue
            pick = {cam: got[cam].get(lens) for cam in ("narrow", "wide")}
            rows[label] = {cam: (v[0] if v else None) for cam, v in pick.items()}
            note = "; ".join(f"{cam} median {v[2]:.4f} px, rejected {v[3]}"
                             for cam, v in pick.items() if v)
            rows[label].update({"map_rms": None, "map_max": None, "iou": None,
                                "s": sum(v[1] for v in pick.values() if v), "note": note})
    return {"rows": rows, "floor": floor_row(run, rig, H_true, seed), "path": path}


def _f(v: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:>{width}{fmt}}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    ap.add_argument("--no-mrcal", action="store_true")
    ap.add_argument("--no-splined", action="store_true", help="mrcal: OPENCV8 only")
    args = ap.parse_args()
    version = None if args.no_mrcal else mrcal_peer.available()
    print(f"cv2 {cv2.__version__}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} before; mrcal: "
          f"{version if version else 'not installed, skipped' if not args.no_mrcal else 'off'}")
    floors = {}
    with tempfile.TemporaryDirectory(prefix="dualcam-accuracy-rigs-") as tmp:
        for seed in args.seeds:
            opts = VARIANTS.get(seed, {})
            out = run_rig(seed, opts, version is not None, not args.no_splined, Path(tmp))
            floors[seed] = out["floor"]
            tag = ",".join(f"{k}={v}" for k, v in opts.items()) or "default"
            print(f"\nrig {seed} ({tag}); intrinsics px after the best-fit rotation, mapping px, "
                  f"R0 IoU against the truth")
            print(f"{'method':16} {'narrow px':>9} {'wide px':>8} {'map rms':>8} {'map max':>8} "
                  f"{'R0 IoU':>8} {'rms/ours':>8} {'s':>6}  note")
            ours = out["rows"]["dualcam-calib"]["map_rms"]
            for name, r in out["rows"].items():
                ratio = None if r["map_rms"] is None else r["map_rms"] / ours
                print(f"{name:16} {_f(r['narrow'], '.4f', 9)} {_f(r['wide'], '.4f', 8)} "
                      f"{_f(r['map_rms'], '.4f', 8)} {_f(r['map_max'], '.4f', 8)} "
                      f"{_f(r['iou'], '.5f', 8)} {_f(ratio, '.1f', 8)} {r['s']:>6.1f}  {r['note']}",
                      flush=True)
    print("\nhomography floor: n inliers; sigma = per-axis forward transfer noise of the inliers "
          "(ideal wide px; RMS, and 1.4826 MAD);\nbound = sigma_rms sqrt(8 / 2n); achieved "
          "per-axis RMS at the inliers against the truth: the whole chain, H refitted with the "
          "true\nintrinsics, and H fitted to the true points plus Gaussian noise of sigma_rms "
          "(Monte-Carlo check of the bound)")
    print(f"{'seed':>5} {'n':>6} {'sigma rms':>9} {'sigma MAD':>9} {'bound px':>9} {'bound MAD':>9} "
          f"{'chain px':>9} {'chain/bound':>11} {'chain/bMAD':>10} {'H-only px':>9} {'H/bound':>8} "
          f"{'MC px':>8} {'MC/bound':>8}")
    for seed, f in floors.items():
        b, bm = f["bound_px"], f["bound_mad_px"]
        print(f"{seed:>5} {f['n']:>6} {f['sigma_px']:>9.4f} {f['sigma_mad_px']:>9.4f} {b:>9.5f} "
              f"{bm:>9.5f} {f['chain_px']:>9.5f} {f['chain_px'] / b:>11.2f} {f['chain_px'] / bm:>10.2f} "
              f"{f['h_only_px']:>9.5f} {f['h_only_px'] / b:>8.2f} {f['mc_px']:>8.5f} {f['mc_px'] / b:>8.2f}")
    print(f"load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
