"""Accuracy against ground truth per rendered rig: dualcam-calib vs the tools a user would pick.

    cd bench && python accuracy_rigs.py [--seeds 401 403 303] [--no-mrcal] [--no-splined]

Each rig is a full capture (30 board instants, 3 scene pairs; rendered once under
$DUALCAM_BENCH_WORK by ``common.full_capture``, as ``accuracy_homography.py`` renders them):
401 plain, 403 with a facade's window grid, a pole in front of the plane, strong lighting
differences and noise 2.5 DN, 303 with strong lens distortion, noise 3 DN and blur 1 px. Per rig
one table:

* intrinsics: projection error against the true lens model after the best-fit rotation
  (mrcal's projection diff, in the forward form of :func:`intrinsics_error`), RMS over the
  region our calibration observed (40 px grid);
* mapping: distorted narrow pixel -> distorted wide pixel against the true mapping for points
  on the scene plane, over the whole narrow image (10 px grid), RMS and max;
* R0: IoU with the true region (exact polygon IoU).

Methods, all on the same images in the same run:

* *dualcam-calib*: ``pipeline.run_calibration`` (what ``dualcam-calib calibrate`` runs: joint
  intrinsics with the model hints of rig.yaml (``auto``), extrinsics, homography, R0).
* *opencv-careful*: what a careful user writes with plain OpenCV (``baselines.py``). Corners:
  OpenCV's ``CharucoDetector`` (views whose corners span the board). Intrinsics:
  ``calibrateCamera`` (5 coefficients) for the narrow camera, ``fisheye.calibrate`` seeded with
  the nominal field of view for the wide one (the lens families are the true ones, which the
  user knows from the data sheet). Mapping: keypoints by ``cv2.SIFT_create()`` on every scene
  pair, ``BFMatcher`` 2-NN with Lowe's ratio 0.75, the matched coordinates undistorted with
  ``undistortPoints`` / ``fisheye.undistortPoints`` with strict termination (100
  iterations, eps 1e-12) and ``P = K``, pooled over all pairs, ``findHomography`` RANSAC at
  1 px (our threshold), 10,000 iterations, confidence 0.9999 (OpenCV refines the inliers by
  Levenberg-Marquardt); the runtime chain is the same undistortion -> H -> ``projectPoints`` /
  ``fisheye.distortPoints``. R0: the narrow image border (every 4 px) through that chain,
  ``convexHull``, ``intersectConvexConvex`` with the wide image rectangle.
* *research*: the original approach (``baselines.research_homography``): SIFT + FLANN, ratio
  0.7, RANSAC 5 px on the raw distorted pixels of one pair, no intrinsics; R0 = the narrow
  image's four corners through H, clipped to the wide image.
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

After the tables, the statistical floor of the homography per rig (:func:`floor_row`): with n
matches and Gaussian noise sigma per axis in one image, the estimated points are off the true
ones by sigma * sqrt(d / 2n) per axis, d = 8 (Hartley & Zisserman, 2nd ed., sec. 5.1.3). n =
final inliers; sigma = per-axis forward transfer residual of the inliers in ideal wide px (RMS
corrected by sqrt(1 - d / 2n), and 1.4826 x MAD); achieved = per-axis RMS at the inliers'
narrow positions of the mapped wide point against the true one (ideal px of the true wide
camera), for the whole chain (estimated intrinsics) and for H refitted to the same inliers with
the true intrinsics; MC: the same inlier positions, true wide points plus Gaussian noise of the
RMS sigma, fitted by our refinement (3 trials, seeds [seed, 9, k]).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import baselines as bl
import cv2
import mrcal_peer
import numpy as np
import results
from common import camera_model, full_capture, plain_opencv, truth

from dualcam_calib.calib.analysis import observed_pixels, projection_diff
from dualcam_calib.calib.homography import refine_homography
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
SPLINED = "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=30_Ny=18_fov_x_deg=135"


def intrinsics_error(model, true, pixels: np.ndarray) -> float:
    """RMS projection difference (px) after the best-fit rotation, in the forward form.

    The true camera's rays of ``pixels`` are rotated and projected by ``model``
    (``projection_diff(true, model)``): only the estimate's forward projection is used, which
    every model has, while its unprojection can be ambiguous (an OPENCV8 model fitted to a
    125 deg fisheye folds over beyond the data). To first order the same number as mrcal's
    direction (``accuracy_intrinsics.py``).
    """
    return bl.rms(projection_diff(true, model, pixels)[0])


def convex_region(points: np.ndarray, wide) -> Region:
    """A baseline's R0: the convex hull of ``points`` clipped to the wide image, by OpenCV."""
    return Region.from_polygon(bl.convex_region(points, wide.image_size))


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
    models = ["LENSMODEL_OPENCV8"] + ([SPLINED] if splined and cam == "wide" else [])
    out = {}
    for lens in models:
        # mrcal seeds a stereographic model: r = 2 f tan(theta / 2)
        focal = bl.focal_from_hfov(w, bl.NOMINAL_HFOV_DEG[cam], "stereographic")
        try:
            res = mrcal_peer.calibrate(views, spec.inner_corners, spec.square_size_m, (w, h),
                                       lens, focal, workdir / f"{cam}-{lens[10:18]}")
        except RuntimeError as exc:
            print(f"  mrcal {cam} {lens}: {exc}")
            continue
        diff = np.linalg.norm(mrcal_peer.projection_diff(res["path"], true.unproject(pixels), pixels,
                                                         workdir), axis=1)
        err = bl.rms(diff)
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
                         f"{bl.rms(d_in):.4f} px")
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
    sigma = bl.rms(fwd) / np.sqrt(2) / np.sqrt(1 - d / (2 * n))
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

    def per_axis(e: np.ndarray) -> float:  # the 2-D RMS spread over the two axes
        return bl.rms(e) / np.sqrt(2)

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
def _mapping(rows: dict, name: str, mapped: np.ndarray, true_map: np.ndarray, r0: Region,
             true_r0: np.ndarray, seconds: float, note: str, narrow=None, wide=None) -> None:
    e = np.linalg.norm(mapped - true_map, axis=1)
    rows[name] = {"narrow": narrow, "wide": wide, "map_rms": bl.rms(e), "map_max": float(np.nanmax(e)),
                  "iou": polygon_iou(r0.polygon_px, true_r0), "s": seconds, "note": note}


def run_rig(seed: int, opts: dict, use_mrcal: bool, splined: bool, workdir: Path) -> dict:
    path = full_capture(seed, **opts)
    rig, gt = truth(path)
    H_true = np.array(gt["H_wide_from_narrow"])
    cap = load_capture(path)
    spec = cap.rig.target
    grid = rig.narrow.pixel_grid(10.0, margin_px=0.5)
    true_map = map_narrow_to_wide(rig.narrow, rig.wide, H_true, grid)
    true_r0 = region_r0(rig.narrow, rig.wide, H_true).polygon_px
    rows: dict[str, dict] = {}

    run = run_calibration(cap, None, "bench")
    cal = run.calibration
    pixels = {cam: observed_pixels(run.intrinsics[cam].camera, run.intrinsics[cam].coverage)
              for cam in ("narrow", "wide")}

    def intr_err(cam: str, model) -> float:
        return intrinsics_error(model, rig.camera(cam), pixels[cam])

    # the SIFT homography of the scene plane (calib.yaml carries the one chosen for the depth
    # range, which is not the scene plane's: depth_mapping.py measures that one)
    H_fit = run.homography.result.H_wide_from_narrow
    _mapping(rows, "dualcam-calib", map_narrow_to_wide(cal.narrow, cal.wide, H_fit, grid), true_map,
             region_r0(cal.narrow, cal.wide, H_fit), true_r0, run.timings["total"],
             f"{cal.narrow.model}, {cal.wide.model}; {run.homography.summary['matching']['inliers']} inliers",
             intr_err("narrow", cal.narrow), intr_err("wide", cal.wide))

    t0 = time.perf_counter()
    plain = {cam: plain_opencv(cap.boards[cam], spec, rig.camera(cam).model, cap.image_size(cam),
                               bl.NOMINAL_HFOV_DEG[cam])[0] for cam in ("narrow", "wide")}
    models = {cam: camera_model(plain[cam], cap.image_size(cam)) for cam in plain}
    t_intr = time.perf_counter() - t0
    pairs = [(read_grey(p.narrow), read_grey(p.wide)) for p in cap.scene]
    border = image_border(rig.narrow, 4.0)
    # and with SIFT's precise upscaling (what moves its keypoints by a quarter pixel)
    for name, precise, note in (("opencv-careful", False, "RANSAC inliers"),
                                ("  + precise SIFT", True, "inliers, enable_precise_upscale=True")):
        t0 = time.perf_counter()
        H, n = bl.plain_homography(plain["narrow"], plain["wide"], pairs, precise=precise)
        r0 = convex_region(bl.plain_map(plain["narrow"], plain["wide"], H, border), rig.wide)
        seconds = time.perf_counter() - t0 + (t_intr if not precise else 0.0)
        intr = (intr_err("narrow", models["narrow"]), intr_err("wide", models["wide"])) if not precise else ()
        _mapping(rows, name, bl.plain_map(plain["narrow"], plain["wide"], H, grid), true_map, r0, true_r0,
                 seconds, f"{n} {note}", *intr)

    t0 = time.perf_counter()
    H_raw = bl.research_homography(*pairs[0])
    w, h = rig.narrow.width - 0.5, rig.narrow.height - 0.5
    corners = np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])
    _mapping(rows, "research", apply_homography(H_raw, grid), true_map,
             convex_region(apply_homography(H_raw, corners), rig.wide), true_r0, time.perf_counter() - t0,
             "one pair, raw pixels")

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=list(VARIANTS))
    ap.add_argument("--no-mrcal", action="store_true")
    ap.add_argument("--no-splined", action="store_true", help="mrcal: OPENCV8 only")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    version = None if args.no_mrcal else mrcal_peer.available()
    mrcal = version if version else "not installed, skipped" if not args.no_mrcal else "off"
    tables, floors = [], {}
    with tempfile.TemporaryDirectory(prefix="dualcam-accuracy-rigs-") as tmp:
        for seed in args.seeds:
            opts = VARIANTS.get(seed, {})
            out = run_rig(seed, opts, version is not None, not args.no_splined, Path(tmp))
            floors[seed] = out["floor"]
            tag = ",".join(f"{k}={v}" for k, v in opts.items()) or "default"
            ours = out["rows"]["dualcam-calib"]["map_rms"]
            rows = [[name, r["narrow"], r["wide"], r["map_rms"], r["map_max"], r["iou"],
                     None if r["map_rms"] is None else r["map_rms"] / ours, r["s"], r["note"]]
                    for name, r in out["rows"].items()]
            columns = [("method", ""), ("narrow px", ".4f"), ("wide px", ".4f"), ("map rms", ".4f"),
                       ("map max", ".4f"), ("R0 IoU", ".5f"), ("rms/ours", ".1f"), ("s", ".1f"), ("note", "")]
            tables.append(results.table(f"Rig {seed} ({tag}): intrinsics px after the best-fit rotation, "
                                        "mapping px, R0 IoU against the truth", columns, rows))
            results.show(tables[-1:])
    rows = []
    for seed, f in floors.items():
        b, bm = f["bound_px"], f["bound_mad_px"]
        rows.append([seed, f["n"], f["sigma_px"], f["sigma_mad_px"], b, bm, f["chain_px"], f["chain_px"] / b,
                     f["chain_px"] / bm, f["h_only_px"], f["h_only_px"] / b, f["mc_px"], f["mc_px"] / b])
    columns = [("seed", ""), ("n", ""), ("sigma rms", ".4f"), ("sigma MAD", ".4f"), ("bound px", ".5f"),
               ("bound MAD", ".5f"), ("chain px", ".5f"), ("chain/bound", ".2f"), ("chain/bMAD", ".2f"),
               ("H-only px", ".5f"), ("H/bound", ".2f"), ("MC px", ".5f"), ("MC/bound", ".2f")]
    tables.append(results.table("The homography's statistical floor (see above)", columns, rows))
    notes = [f"mrcal: {mrcal}"]
    results.show(tables[-1:], notes)
    results.write("accuracy_rigs", "Accuracy per rig against the tools a user would pick",
                  results.about(__doc__), tables, notes, data={"floor": floors}, load_before=load)


if __name__ == "__main__":
    main()
