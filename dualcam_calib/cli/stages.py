"""One stage at a time: intrinsics, homography, match-plane.

Imports inside the commands: start-up time (see :mod:`dualcam_calib.cli`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..errors import CalibrationError, CaptureError, DualcamError
from ..geometry.homography import best_plane_depth
from ..io.fileio import atomic_write_files, dump_yaml, lock_outputs
from .common import (
    _cache_dir,
    _err,
    _fail,
    _load_camera,
    _out,
    _print_set_aside,
    _print_skipped,
    _progress,
    _refuse_existing,
    _warn,
    app,
    styled,
)


@app.command()
def intrinsics(
    capture: Annotated[Path, typer.Argument(help="Capture folder.")],
    camera: Annotated[str, typer.Option(help="narrow or wide.")] = "narrow",
    out: Annotated[Path, typer.Option(help="Camera block YAML to write (JSON data beside it).")] = Path(
        "camera.yaml"),
    model: Annotated[str, typer.Option(help="Override rig.yaml: auto, opencv-radtan, "
                                            "opencv-rational, opencv-fisheye, opencv-thinprism, "
                                            "opencv-tilted, fisheye-radtan-thinprism.")] = "",
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder "
                                                    "(default $DUALCAM_CACHE or ~/.cache).")] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Do not read or write the cache.")] = False,
    joint: Annotated[bool, typer.Option(help="Refine jointly with the other camera through the rig "
                                             "(boards with the same stem in both cameras).")] = True,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
) -> None:
    """Calibrate one camera's intrinsics and distortion from boards/<camera>/.

    With --joint (default) the other camera is calibrated too and both are refined together,
    since a board seen by both cameras at one instant has one pose through the rig.
    """
    from ..io.capture import LENS_MODELS, load_capture
    from ..pipeline.calibrate import intrinsics_options, run_intrinsics, run_rig_intrinsics
    from ..pipeline.metrics import camera_block, camera_report

    try:
        if camera not in ("narrow", "wide"):
            raise CaptureError(f"--camera must be narrow or wide, got {camera!r}")
        if model and model not in LENS_MODELS:
            raise CaptureError(f"--model must be one of {list(LENS_MODELS)}, got {model!r}")
        report_path = out.with_suffix(".json")
        with lock_outputs([out, report_path]) as locks:
            _refuse_existing([out, report_path], force)
            # one camera needs only its own board folder; joint refinement adds the other's
            cap = load_capture(capture, require_boards=(camera,))
            other = "wide" if camera == "narrow" else "narrow"
            if joint and not cap.boards[other]:
                _warn(f"no board images in boards/{other}: {camera} calibrated alone")
                joint = False
            hint = model or cap.rig.cameras[camera].model
            cache_dir = _cache_dir(cache, no_cache)
            with _progress() as bar:
                cams = ("narrow", "wide") if joint else (camera,)
                tasks = {cam: bar.add_task(f"detecting ({cam})", total=len(cap.boards[cam]), item="")
                         for cam in cams}

                def report(cam: str, p: Path, cached: bool) -> None:
                    bar.update(tasks[cam], advance=1, item=p.name + (" (cached)" if cached else ""))

                result = None
                if joint:
                    try:
                        result = getattr(run_rig_intrinsics(cap, cache_dir, report, {camera: hint}), camera)
                    except CalibrationError as exc:
                        if exc.path is None or exc.path.name != other:
                            raise
                        # the other camera cannot be calibrated: this one still can, alone
                        _warn(f"{exc}; {camera} calibrated alone")
                if result is None:
                    result = run_intrinsics(cap, camera, cache_dir,
                                            lambda p, cached: report(camera, p, cached),
                                            intrinsics_options(cap, camera, hint))
            block = camera_block(result)
            atomic_write_files({report_path: json.dumps(camera_report(result), indent=1, allow_nan=False),
                                out: dump_yaml(block)}, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _print_skipped(camera, result.skipped)
    _print_set_aside(camera, result.views_set_aside)
    for w in result.warnings:
        _warn(w)
    table = Table("model", "rms px", "held-out px", "views", "outliers", "uncertainty px")
    table.add_row(block["model"], f"{block['rms_px']:.4f}", f"{block['heldout_rms_px']:.4f}",
                  f"{block['views_used']}/{block['views_total']}", f"{block['outlier_share']:.2%}",
                  f"{block['projection_uncertainty_rms_px']:.4f}")
    _out.print(table)
    _out.print(f"wrote {out} and {report_path}")


@app.command()
def homography(
    capture: Annotated[Path, typer.Argument(help="Capture folder with scene/ pairs.")],
    narrow: Annotated[Path, typer.Option(help="Narrow camera block (from `intrinsics`).")],
    wide: Annotated[Path, typer.Option(help="Wide camera block (from `intrinsics`).")],
    out: Annotated[Path, typer.Option(help="YAML to write (JSON with every match beside it).")] = Path(
        "H.yaml"),
    estimator: Annotated[str, typer.Option(help="magsac (OpenCV USAC) or pycolmap (LO-RANSAC).")] = "magsac",
    threshold_px: Annotated[float, typer.Option(help="Inlier threshold, px.")] = 1.0,
    depth_min_m: Annotated[float, typer.Option(help="Nearest depth of interest, m.")] = 20.0,
    depth_max_m: Annotated[float, typer.Option(help="Farthest depth of interest, m.")] = 200.0,
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs.")] = False,
) -> None:
    """Fit H_wide_from_narrow to SIFT matches of the scene pairs; R0, extrinsics, depth budget."""

    from ..calib.homography import HomographyOptions
    from ..io.capture import load_capture
    from ..pipeline.calibrate import run_homography
    from ..pipeline.metrics import homography_json

    try:
        opt = HomographyOptions(estimator=estimator, threshold_px=threshold_px)
        best_plane_depth(depth_min_m, depth_max_m)  # the depth range's own check, before work
        data_path = out.with_suffix(".json")
        with lock_outputs([out, data_path]) as locks:
            _refuse_existing([out, data_path], force)
            cap = load_capture(capture, require_boards=False, require_scene=True)
            cams = _load_camera(narrow), _load_camera(wide)
            cache_dir = _cache_dir(cache)
            with _err.status("homography") as status:
                stage = run_homography(cap, cams[0], cams[1], cache_dir, opt,
                                       (depth_min_m, depth_max_m),
                                       progress=lambda msg: status.update(styled(f"homography: {msg}")))
            atomic_write_files({data_path: homography_json(stage), out: dump_yaml(stage.summary)},
                               locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _print_skipped("scene", {s["name"]: s["reason"] for s in stage.summary["skipped_pairs"]})
    m = stage.summary["matching"]
    table = Table("matches", "inliers", "inlier rms px", "mapping uncertainty px", "R0 bbox px")
    table.add_row(str(m["matches"]), str(m["inliers"]), f"{m['inlier_rms_px']:.3f}",
                  f"{stage.summary['mapping_uncertainty']['rms_px']:.4f}",
                  " ".join(f"{v:.1f}" for v in stage.summary["R0"]["bbox_px"]))
    _out.print(table)
    w = stage.summary["written"]
    if w["worst_px_written"] is not None:
        z0, z1 = w["depth_range_m"]
        _out.print(f"plane fitted at {stage.summary['plane']['distance_m']:.1f} m; written: "
                   f"{w['source']}, worst-case parallax over {z0:g}-{z1:g} m {w['worst_px_written']:.2f} px")
    _out.print(f"wrote {out} and {data_path}")


@app.command("match-plane")
def match_plane(
    image_a: Annotated[Path, typer.Argument(help="First image of a plane.")],
    image_b: Annotated[Path, typer.Argument(help="Second image of the same plane.")],
    out: Annotated[Path, typer.Option(help="YAML to write: H_b_from_a and inlier statistics.")] = Path(
        "H_ab.yaml"),
    estimator: Annotated[str, typer.Option(help="magsac or pycolmap.")] = "magsac",
    threshold_px: Annotated[float, typer.Option(help="Inlier threshold, px.")] = 2.0,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output.")] = False,
) -> None:
    """Homography between two images of a plane (pixels of A to pixels of B), no intrinsics."""
    from ..calib.homography import HomographyOptions, fit_plane_pair
    from ..io.images import read_grey

    try:
        opt = HomographyOptions(estimator=estimator, threshold_px=threshold_px, min_inliers=15)
        with lock_outputs([out]) as locks:
            _refuse_existing([out], force)
            H, stats = fit_plane_pair(read_grey(image_a), read_grey(image_b), opt,
                                      what=f"{image_a.name} / {image_b.name}")
            atomic_write_files({out: dump_yaml({"H_b_from_a": [[float(v) for v in row] for row in H],
                                                "a": str(image_a), "b": str(image_b), **stats})},
                               locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"{stats['inliers']} inliers of {stats['matches']} matches, rms "
               f"{stats['inlier_rms_px']:.3f} px; wrote {out}")
