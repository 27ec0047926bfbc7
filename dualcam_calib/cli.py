"""The ``dualcam-calib`` command line: parse, call a stage, write, print; nothing else."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import __version__
from .errors import DualcamError, OutputExistsError

app = typer.Typer(
    name="dualcam-calib",
    help="Calibrate a narrow + wide camera rig: intrinsics, homography, region R0, runtime file.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
_state = {"debug": False}
_err = Console(stderr=True)
_out = Console()


def _version(value: bool) -> None:
    if value:
        typer.echo(f"dualcam-calib {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
) -> None:
    _state["debug"] = debug


def _fail(exc: DualcamError) -> None:
    if _state["debug"]:
        raise exc
    _err.print(f"[bold red]error:[/] {exc}", markup=True, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


class _Progress(Progress):
    """A progress display that erases itself when its block fails: the error stays one line."""

    def __exit__(self, exc_type: Any, exc_val: Any, exc_tb: Any) -> None:
        if exc_type is not None:
            self.live.transient = True
        super().__exit__(exc_type, exc_val, exc_tb)


def _progress() -> Progress:
    return _Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("{task.fields[item]}"), console=_err, transient=False,
    )


def _warn(message: str) -> None:
    _err.print(f"[yellow]warning:[/] {message}", highlight=False, soft_wrap=True)


def _cache_dir(cache: Path | None, no_cache: bool = False) -> Path | None:
    """The detection cache to use: checked now; an unwritable one is a warning, not an error."""
    from .cache import default_cache_dir, open_cache

    path, warning = open_cache(None if no_cache else (cache or default_cache_dir()))
    if warning:
        _warn(warning)
    return path


def _print_skipped(cam: str, skipped: dict[str, str] | Any, limit: int = 20) -> None:
    """Every image a stage did not use, with the reason (the first ``limit``, then a count)."""
    items = list(skipped.items())
    if not items:
        return
    shown = "; ".join(f"{n}: {r}" for n, r in items[:limit])
    more = f"; and {len(items) - limit} more (see the JSON)" if len(items) > limit else ""
    _err.print(f"[yellow]skipped[/] {cam}: {len(items)} image(s): {shown}{more}", highlight=False,
               soft_wrap=True)


def _print_set_aside(cam: str, names: tuple[str, ...]) -> None:
    if names:
        _err.print(f"[yellow]set aside[/] {cam}: {len(names)} view(s) that fit far worse than the "
                   f"others (outliers): {', '.join(names)}", highlight=False, soft_wrap=True)


@app.command()
def simulate(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the capture into (new or empty).")],
    seed: Annotated[int, typer.Option(help="Seed of the rig, the poses, the textures and the noise.")] = 0,
    n_boards: Annotated[int, typer.Option(help="Board instants (one image per camera each).")] = 30,
    n_scenes: Annotated[int, typer.Option(help="Synchronized scene pairs.")] = 3,
    scene_depth_m: Annotated[float, typer.Option(help="Depth of the scene plane (narrow frame).")] = 25.0,
    supersample: Annotated[int, typer.Option(help="Samples per pixel along each axis.")] = 3,
    noise_dn: Annotated[float, typer.Option(help="Sensor noise at mid-grey, 8-bit DN.")] = 1.5,
    blur_px: Annotated[float, typer.Option(help="Optical blur (Gaussian sigma, px).")] = 0.6,
    exposure_ratio: Annotated[float, typer.Option(help="Wide exposure relative to narrow.")] = 0.8,
    vignetting: Annotated[float, typer.Option(help="Light lost in the image corners (0..1).")] = 0.25,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality; 0 writes PNG.")] = 92,
    wide_model: Annotated[str, typer.Option(help="opencv-fisheye or opencv-rational.")] = "opencv-fisheye",
    strong_distortion: Annotated[bool, typer.Option(help="Stronger lens distortion.")] = False,
    scene_facade: Annotated[bool, typer.Option(help="Repetitive window grid on the scene.")] = False,
    scene_pole: Annotated[bool, typer.Option(help="A pole off the scene plane, in front.")] = False,
    scene_lighting: Annotated[float, typer.Option(help="Lighting difference between the cameras "
                                                       "on the scene (0 off, 1 strong).")] = 0.0,
    rig_seed: Annotated[int | None, typer.Option(
        help="Seed of the rig alone (default: --seed): other captures of the same rig.")] = None,
    wide_rotation_deg: Annotated[tuple[float, float, float], typer.Option(
        help="Turn the wide camera about its centre by this rotation vector (deg, wide frame).")
    ] = (0.0, 0.0, 0.0),
    name: Annotated[str, typer.Option(help="Rig name written to rig.yaml.")] = "dualcam-sim",
    force: Annotated[bool, typer.Option("--force", help="Replace a non-empty OUT_DIR.")] = False,
) -> None:
    """Render a synthetic capture with ground truth (rig.yaml, boards/, scene/, ground_truth.yaml)."""
    from .fileio import atomic_directory, lock_outputs
    from .simulate import SimOptions, write_capture

    try:
        opt = SimOptions(seed=seed, n_boards=n_boards, n_scenes=n_scenes,
                         scene_depth_m=scene_depth_m, supersample=supersample, noise_dn=noise_dn,
                         blur_px=blur_px, exposure_ratio=exposure_ratio, vignetting=vignetting,
                         jpeg_quality=jpeg_quality, wide_model=wide_model,
                         strong_distortion=strong_distortion, scene_facade=scene_facade,
                         scene_pole=scene_pole, scene_lighting=scene_lighting, rig_seed=rig_seed,
                         wide_rotation_deg=tuple(wide_rotation_deg))
        total = 2 * (opt.n_boards + opt.n_scenes) + 2
        with lock_outputs([out_dir]) as locks, atomic_directory(out_dir, force=force, locks=locks) as tmp, \
                _progress() as bar:
            task = bar.add_task("rendering", total=total, item="rays")
            write_capture(tmp, opt, lambda rel: bar.update(task, advance=1, item=rel), name=name)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"wrote {out_dir} ({total - 2} images, rig.yaml, ground_truth.yaml)")


@app.command()
def inspect(
    capture: Annotated[Path, typer.Argument(help="Capture folder (see the layout in README.md).")],
) -> None:
    """Check a capture's layout and list what it holds."""
    from .capture import describe, load_capture

    try:
        info = describe(load_capture(capture))
    except DualcamError as exc:
        _fail(exc)
    target = info["target"]
    _out.print(f"[bold]{info['name']}[/]  ({capture})")
    _out.print("target: " + ", ".join(f"{k}={v}" for k, v in target.items()), highlight=False)
    table = Table("camera", "model", "image size", "board images")
    for cam, block in info["cameras"].items():
        size = block["image_size"]
        table.add_row(cam, block["model_hint"], f"{size[0]}x{size[1]}" if size else "-",
                      str(block["board_images"]))
    _out.print(table)
    _out.print(f"board pairs (same stem in both cameras): {info['board_pairs']}")
    _out.print(f"scene pairs: {info['scene_pairs']}")


def _refuse_existing(paths: list[Path], force: bool) -> None:
    for p in paths:
        if p.exists() and not force:
            raise OutputExistsError("already exists (use --force to replace it)", p)


@app.command()
def intrinsics(
    capture: Annotated[Path, typer.Argument(help="Capture folder.")],
    camera: Annotated[str, typer.Option(help="narrow or wide.")] = "narrow",
    out: Annotated[Path, typer.Option(help="Camera block YAML to write (JSON data beside it).")] = Path(
        "camera.yaml"),
    model: Annotated[str, typer.Option(help="Override rig.yaml: auto, opencv-radtan, "
                                            "opencv-rational, opencv-fisheye.")] = "",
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
    import json

    from .capture import LENS_MODELS, load_capture
    from .errors import CalibrationError, CaptureError
    from .fileio import atomic_write_files, dump_yaml, lock_outputs
    from .intrinsics import IntrinsicsOptions
    from .pipeline import run_intrinsics, run_rig_intrinsics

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
                        result = run_rig_intrinsics(cap, cache_dir, report, {camera: hint})[0][camera]
                    except CalibrationError as exc:
                        if exc.path is None or exc.path.name != other:
                            raise
                        # the other camera cannot be calibrated: this one still can, alone
                        _warn(f"{exc}; {camera} calibrated alone")
                if result is None:
                    result = run_intrinsics(cap, camera, cache_dir,
                                            lambda p, cached: report(camera, p, cached),
                                            IntrinsicsOptions(model=hint))
            block = result.summary()
            atomic_write_files({report_path: json.dumps(result.report(), indent=1, allow_nan=False),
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


def _load_camera(path: Path):
    from .camera import CameraModel
    from .errors import CameraModelError, SchemaError
    from .fileio import load_yaml

    data = load_yaml(path, SchemaError)
    try:
        return CameraModel.from_dict(data)
    except CameraModelError as exc:
        raise SchemaError(f"not a camera block: {exc.detail}", path) from None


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
    import json

    from .capture import load_capture
    from .fileio import atomic_write_files, dump_yaml, lock_outputs
    from .homography import HomographyOptions, best_plane_depth
    from .pipeline import run_homography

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
                                       progress=lambda msg: status.update(f"homography: {msg}"))
            res = stage.result
            atomic_write_files({data_path: json.dumps({**stage.summary, "matches": res.matches_data()},
                                                      allow_nan=False),
                                out: dump_yaml(stage.summary)}, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _print_skipped("scene", {s["name"]: s["reason"] for s in stage.summary["skipped_pairs"]})
    m = stage.summary["matching"]
    table = Table("matches", "inliers", "inlier rms px", "mapping uncertainty px", "R0 bbox px")
    table.add_row(str(m["matches"]), str(m["inliers"]), f"{m['inlier_rms_px']:.3f}",
                  f"{stage.summary['mapping_uncertainty']['rms_px']:.4f}",
                  " ".join(f"{v:.1f}" for v in stage.summary["R0"]["bbox_px"]))
    _out.print(table)
    if "depth_budget" in stage.summary:
        b = stage.summary["depth_budget"]
        _out.print(f"plane fitted at {stage.summary['plane']['distance_m']:.1f} m; best plane for "
                   f"{b['depth_range_m'][0]:g}-{b['depth_range_m'][1]:g} m is at "
                   f"{b['best_plane_depth_m']:.1f} m, worst-case parallax "
                   f"{max(r['max_px'] for r in b['best']['rows']):.2f} px")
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
    from .fileio import atomic_write_files, dump_yaml, lock_outputs
    from .homography import HomographyOptions, fit_plane_pair
    from .images import read_grey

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


def _default_capture() -> Path:
    rel = Path("sample_captures") / "dualcam-sim"
    if rel.exists():
        return rel
    bundled = Path(__file__).resolve().parents[1] / rel  # a source checkout's own sample
    _warn(f"no CAPTURE given and no {rel} here: calibrating the bundled sample capture {bundled}")
    return bundled


def _utc_stamp() -> tuple[str, str]:
    """(ISO time, folder stamp) of now, UTC, to the second."""
    import datetime as dt

    now = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    return now.isoformat(), now.strftime("%Y%m%dT%H%M%SZ")


def _default_output(parent: Path, rig: str, stamp: str, source: Path) -> tuple[Path, Any]:
    """``parent/<rig>/<stamp>`` (``-2``, ``-3`` ... when taken), locked for this run."""
    from .errors import OutputError
    from .fileio import lock_new_folder, path_component_problem

    if problem := path_component_problem(rig):
        raise OutputError(f"rig name {problem}: give --out", source)
    return lock_new_folder(parent / rig, stamp)


@app.command()
def calibrate(
    capture: Annotated[Path | None, typer.Argument(
        help="Capture folder (default: sample_captures/dualcam-sim).")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default: outputs/<rig>/<UTC time>/, with outputs/<rig>/latest).")] = None,
    zeta: Annotated[float, typer.Option(help="Fusion IoU threshold written to calib.yaml.")] = 0.5,
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace calib.yaml in --out.")] = False,
) -> None:
    """Calibrate the whole rig: intrinsics, extrinsics, homography, R0 -> calib.yaml.

    Exits 0 when the verdict is PASS or WARN, 1 when it is FAIL (the files are written all the
    same, to be looked at), 2 on bad input.
    """
    import json

    from .capture import load_capture
    from .errors import OptionError
    from .exports import export_files
    from .fileio import atomic_directory, atomic_symlink, atomic_write_text, lock_outputs
    from .fusion import zeta_problem
    from .pipeline import run_calibration
    from .report import build_metrics, overall_status, render_report

    try:
        if problem := zeta_problem(zeta):  # the rule calib.yaml's reader applies
            raise OptionError(problem, "--zeta")
        cap_path = capture if capture is not None else _default_capture()
        cap = load_capture(cap_path, require_scene=True)
        for cam in ("narrow", "wide"):
            cap.image_size(cam)  # a bad image header: one line now, not after a progress bar
        created, stamp = _utc_stamp()
        if out is None:
            target, locks = _default_output(Path("outputs"), cap.rig.name, stamp,
                                            cap.root / "rig.yaml")
        else:
            target, locks = out, lock_outputs([out])
        with locks:
            if (target / "calib.yaml").exists() and not force:
                raise OutputExistsError("already exists (use --force to replace it)",
                                        target / "calib.yaml")
            _refuse_foreign(target)
            cache_dir = _cache_dir(cache)
            with _progress() as bar:
                task = bar.add_task("calibrate", total=1.0, item="")

                def report(stage: str, msg: str, frac: float) -> None:
                    bar.update(task, description=stage, completed=frac, item=msg)

                run = run_calibration(cap, cache_dir, created, report, zeta=zeta)
            files = run.stage_files()
            exported = export_files(run.calibration)
            files.update(exported.files)
            with _progress() as bar:
                task = bar.add_task("report", total=None, item="")
                metrics = build_metrics(run, cap, files=_file_notes([*files, "calib.yaml"]))
                page = render_report(metrics, lambda what: bar.update(task, item=what))
            files["metrics.json"] = json.dumps(metrics, allow_nan=False)
            files["report.html"] = page
            files["calib.yaml"] = run.calibration.dumps()  # last: its presence means "complete"
            # the set is built in a sibling folder and swapped in whole: an interruption leaves
            # the previous result (or none), never files of two runs side by side
            with atomic_directory(target, force=True, locks=locks) as tmp:
                for name, text in files.items():
                    atomic_write_text(tmp / name, text)
            if out is None:
                atomic_symlink(target.parent / "latest", target.name)
    except DualcamError as exc:
        _fail(exc)
    for cam in ("narrow", "wide"):
        _print_skipped(f"boards/{cam}", run.intrinsics[cam].skipped)
        _print_set_aside(f"boards/{cam}", run.intrinsics[cam].views_set_aside)
    _print_skipped("scene", {s["name"]: s["reason"] for s in run.homography.summary["skipped_pairs"]})
    for w in exported.warnings:
        _warn(w)
    q = run.calibration.quality
    table = Table("stage", "result")
    for cam in ("narrow", "wide"):
        c = run.intrinsics[cam]
        s = c.summary()
        table.add_row(f"{cam} intrinsics", f"{c.camera.model}, rms {c.rms_px:.4f} px, "
                      f"uncertainty {c.uncertainty['rms_px']:.4f} px, {s['views_used']} of "
                      f"{s['views_total']} views used")
    if run.homography.extrinsics is not None:
        e = run.homography.extrinsics.to_dict()
        table.add_row("extrinsics", f"baseline {1000 * e['baseline_m']:.2f} mm from "
                      f"{e['shared_instants']} shared board views")
    table.add_row("homography", f"{q['homography_inliers']} inliers, rms "
                  f"{q['homography_inlier_rms_px']:.3f} px, mapping uncertainty "
                  f"{q['mapping_uncertainty_rms_px']:.4f} px")
    if "best_plane_depth_m" in q:
        table.add_row("depth budget", f"plane {q['plane_distance_m']:.1f} m; best plane "
                      f"{q['best_plane_depth_m']:.1f} m, worst parallax "
                      f"{q['parallax_worst_px_at_best_plane']:.2f} px")
    bbox = run.calibration.region.bbox_px
    table.add_row("R0", "bbox " + " ".join(f"{v:.1f}" for v in bbox))
    _out.print(table)
    verdict = overall_status(metrics)
    failed = [c for c in metrics["checks"] if c["status"] == "fail"]
    for c in failed:
        _err.print(f"[red]FAIL[/] {c['name']}: {c['value']} {c['unit']} ({c['threshold']}) "
                   f"{c['note']}".rstrip(), highlight=False, soft_wrap=True)
    _out.print(f"verdict: {verdict.upper()} (report: {target / 'report.html'})")
    _out.print(f"wrote {target / 'calib.yaml'}"
               + (" - the verdict is FAIL: do not use it before you have read the report"
                  if verdict == "fail" else ""))
    if verdict == "fail":
        raise typer.Exit(1)


def _refuse_foreign(target: Path) -> None:
    """calibrate replaces its output folder as a whole: never one holding other people's files."""

    if not target.exists():
        return
    if not target.is_dir():
        raise OutputExistsError("exists and is not a folder", target)
    # our own names, and temporaries an older version may have left there
    foreign = sorted(p.name for p in target.iterdir() if p.name not in _FILE_NOTES
                     and not (p.name.startswith(".") and p.name.endswith(".tmp")))
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise OutputExistsError(f"holds files calibrate did not write ({shown}); calibrate "
                                "replaces its output folder as a whole: give a new or empty one",
                                target)


@app.command()
def validate(
    calib: Annotated[Path, typer.Argument(help="calib.yaml to check.")],
    capture: Annotated[Path, typer.Argument(help="Held-out capture of the rig (boards/ and/or scene/).")],
    max_error_px: Annotated[float, typer.Option(
        help="Pass threshold for the board RMS and the scene transfer RMS, px.")] = 1.0,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default: outputs/<rig>/validate-<UTC time>/).")] = None,
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace validation.json in --out.")] = False,
) -> None:
    """Check a calibration on a held-out capture: board reprojection and scene transfer error.

    Writes validation.json and validation.html; exits 0 on pass, 1 on fail, 2 on errors.
    """
    import json

    from rich.markup import escape

    from .calibfile import read_calibration
    from .capture import load_capture
    from .fileio import atomic_write_files, lock_outputs
    from .validate import check_capture, check_max_error_px, render_validation_html, validate_calibration

    try:
        max_error_px = check_max_error_px(max_error_px)
        cal = read_calibration(calib)
        cap = load_capture(capture, require_boards=False)
        _, stamp = _utc_stamp()
        if out is None:
            target, locks = _default_output(Path("outputs"), cal.rig, f"validate-{stamp}", calib)
        else:
            target, locks = out, lock_outputs([out / "validation.json", out / "validation.html"])
        with locks:
            check_capture(cal, cap)  # before the progress bar: an error stays one line
            _refuse_existing([target / "validation.json"], force)
            cache_dir = _cache_dir(cache)
            with _progress() as bar:
                task = bar.add_task("validate", total=1.0, item="")

                def progress(stage: str, msg: str, frac: float) -> None:
                    bar.update(task, description=stage, completed=frac, item=msg)

                result = validate_calibration(cal, cap, cache_dir, max_error_px, progress)
            data = result.data()
            data["calibration"]["file"] = str(calib)
            page = render_validation_html(data)
            # together; validation.json last: its presence means "complete", --force guards it
            atomic_write_files({target / "validation.html": page,
                                target / "validation.json": json.dumps(data, allow_nan=False)},
                               locks=locks)
    except DualcamError as exc:
        _fail(exc)
    for cam, board in result.boards.items():
        _print_skipped(f"boards/{cam}", board.skipped)
    table = Table("check", "value", "threshold", "status", "note")
    colour = {"pass": "green", "warn": "yellow", "fail": "red", "info": "blue"}
    for c in result.checks:
        value = "-" if c.value is None else (f"{c.value:.4g}" if isinstance(c.value, float)
                                             else str(c.value))
        table.add_row(c.name, f"{value} {c.unit}".strip(), c.threshold,
                      f"[{colour[c.status]}]{c.status.upper()}[/]", escape(c.note))
    _out.print(table)
    _out.print(f"verdict: [bold {colour[result.verdict]}]{result.verdict.upper()}[/]; wrote "
               f"{target / 'validation.json'} and validation.html", highlight=False)
    if not result.passed:
        raise typer.Exit(1)


_FILE_NOTES = {
    "calib.yaml": "the calibration the detector runtime loads (schema dualcam-calib/1)",
    "calib.opencv.yaml": "the same in OpenCV FileStorage form",
    "camera_info_narrow.yaml": "ROS camera_info of the narrow camera",
    "camera_info_wide.yaml": "ROS camera_info of the wide camera",
    "camchain.yaml": "Kalibr camchain",
    "intrinsics_narrow.json": "every view and corner of the narrow solve",
    "intrinsics_wide.json": "every view and corner of the wide solve",
    "homography.json": "the homography stage and every SIFT match",
    "metrics.json": "every number of this report (dualcam-calib report OUT re-renders it)",
    "report.html": "this report",
}


def _file_notes(names: list[str]) -> dict[str, str]:
    return {n: _FILE_NOTES.get(n, "") for n in [*names, "metrics.json", "report.html"]}


@app.command()
def report(
    out: Annotated[Path, typer.Argument(help="Output folder of calibrate (holds metrics.json).")],
    html: Annotated[Path | None, typer.Option(help="HTML file to write (default OUT/report.html).")
                    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing HTML file.")] = False,
) -> None:
    """Re-render the HTML report of a calibration from its metrics.json."""
    import json

    from .errors import SchemaError
    from .fileio import atomic_write_files, lock_outputs, read_text
    from .report import check_metrics, overall_status, render_report

    try:
        source = out / "metrics.json"
        target = html if html is not None else out / "report.html"
        with lock_outputs([target]) as locks:
            _refuse_existing([target], force)
            try:
                data = json.loads(read_text(source, SchemaError))
            except json.JSONDecodeError as exc:
                raise SchemaError(f"not JSON: {exc.msg} at line {exc.lineno}", source) from None
            metrics = check_metrics(data, source)
            with _progress() as bar:
                task = bar.add_task("report", total=None, item="")
                page = render_report(metrics, lambda what: bar.update(task, item=what))
            atomic_write_files({target: page}, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"verdict: {overall_status(metrics).upper()}")
    _out.print(f"wrote {target}")


@app.command()
def extract(
    narrow_video: Annotated[Path, typer.Argument(help="The narrow camera's recording.")],
    wide_video: Annotated[Path, typer.Argument(help="The wide camera's recording.")],
    out: Annotated[Path, typer.Option(help="Capture folder to write into (see the layout).")],
    kind: Annotated[str, typer.Option(help="boards (target views) or scene (pairs for SIFT).")
                    ] = "boards",
    rig: Annotated[Path | None, typer.Option(
        help="rig.yaml to write into OUT (default: OUT/rig.yaml must exist).")] = None,
    pair_by: Annotated[str, typer.Option(help="Pair frames by 'index' or 'timestamp'.")] = "index",
    offset_frames: Annotated[int, typer.Option(
        help="By index: wide frame i + N pairs narrow frame i.")] = 0,
    offset_ms: Annotated[float, typer.Option(help="By timestamp: wide time = narrow time + X.")
                         ] = 0.0,
    stride: Annotated[int, typer.Option(help="Boards: look at every n-th pair.")] = 3,
    max_views: Annotated[int, typer.Option(help="Boards: at most this many views per camera.")] = 100,
    novelty: Annotated[float, typer.Option(help="Boards: how different a kept view must be "
                                                "(L1 over x, y, size, skew, tilt).")] = 0.2,
    max_blur_px: Annotated[float, typer.Option(help="Boards: widest edge accepted (px).")] = 4.0,
    max_motion_px: Annotated[float, typer.Option(help="Boards: fastest corner motion accepted "
                                                      "(px per frame).")] = 2.0,
    max_scenes: Annotated[int, typer.Option(help="Scene: at most this many pairs.")] = 10,
    force: Annotated[bool, typer.Option("--force", help="Replace OUT's boards/ (or scene/) and "
                                                        "rig.yaml.")] = False,
) -> None:
    """Extract synchronised, selected frame pairs from two videos into a capture folder."""
    import json

    import cv2

    from .capture import RIG_FILE, load_rig
    from .errors import CaptureError, OutputExistsError
    from .fileio import atomic_directory, atomic_write_bytes, atomic_write_files, dump_yaml, lock_outputs
    from .targets import target_to_dict
    from .video import (
        BoardSelection,
        Pairing,
        SceneSelection,
        check_streams,
        probe_video,
        select_board_frames,
        select_scene_frames,
    )

    try:
        if kind not in ("boards", "scene"):
            raise CaptureError(f"--kind must be 'boards' or 'scene', not {kind!r}")
        pairing = Pairing(pair_by, offset_frames, offset_ms)
        board_sel = BoardSelection(stride=stride, max_blur_px=max_blur_px,
                                   max_motion_px=max_motion_px, novelty=novelty,
                                   max_views=max_views)
        scene_sel = SceneSelection(max_pairs=max_scenes)
        with lock_outputs([out / kind, out / f"extract_{kind}.json", out / RIG_FILE]) as locks:
            infos = probe_video(narrow_video), probe_video(wide_video)
            check_streams(*infos, pairing)  # before anything is written
            rig_path = rig if rig is not None else out / RIG_FILE
            if not rig_path.is_file():
                raise CaptureError("no rig.yaml: give --rig (the rig's name and target)", rig_path)
            rig_cfg = load_rig(rig_path)
            rig_text = dump_yaml({"name": rig_cfg.name, "target": target_to_dict(rig_cfg.target),
                                  "cameras": {c: {"model": h.model} for c, h in rig_cfg.cameras.items()}})
            existing = out / RIG_FILE
            if rig is not None and existing.is_file() and not force and \
                    load_rig(existing) != rig_cfg:
                raise OutputExistsError("a different rig.yaml is already there (use --force to "
                                        "replace it)", existing)
            with atomic_directory(out / kind, force=force, locks=locks) as tmp, _progress() as bar:
                task = bar.add_task(f"extract {kind}", total=infos[0].frames, item="")
                written = {"narrow": 0, "wide": 0}

                def write(cam: str, frame: int, image: object) -> None:
                    ok, buf = cv2.imencode(".png", image)
                    if not ok:
                        raise CaptureError(f"could not encode frame {frame}", narrow_video)
                    (tmp / cam).mkdir(exist_ok=True)
                    atomic_write_bytes(tmp / cam / f"{frame:06d}.png", buf.tobytes())
                    written[cam] += 1
                    bar.update(task, item=f"{written['narrow']} narrow, {written['wide']} wide kept")

                def seen(n: int) -> None:
                    bar.update(task, completed=n)

                if kind == "boards":
                    rep = select_board_frames(*infos, rig_cfg.target, write, pairing, board_sel, seen)
                else:
                    rep = select_scene_frames(*infos, write, pairing, scene_sel, seen)
                for cam in ("narrow", "wide"):
                    (tmp / cam).mkdir(exist_ok=True)
                if not any(rep.kept.values()):
                    raise CaptureError(f"no frame passed the {kind} selection "
                                       f"({json.dumps(rep.reasons)})", narrow_video)
            files = {out / f"extract_{kind}.json": json.dumps(rep.data(), indent=1)}
            if rig is not None or not existing.is_file():
                files[existing] = rig_text
            atomic_write_files(files, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    table = Table("camera", "views kept", "dropped (reason: frames)", "coverage")
    for cam in ("narrow", "wide"):
        dropped = ", ".join(f"{k}: {v}" for k, v in sorted(rep.reasons[cam].items())
                            if not k.startswith("kept"))
        cov = rep.coverage[cam]
        cov_text = (f"{cov['cells_covered']:.0%} of cells, corners "
                    f"{'covered' if cov['corners_covered'] else 'NOT covered'}"
                    if "cells_covered" in cov else f"{cov['slots_filled']} of {cov['slots']} slots")
        table.add_row(cam, str(len(rep.kept[cam])), dropped or "-", cov_text)
    _out.print(table)
    _out.print(f"read {rep.frames_read} frame pairs, looked at {rep.frames_processed}; "
               f"wrote {out / kind}")


@app.command("map-labels")
def map_labels_cmd(
    calib: Annotated[Path, typer.Argument(help="calib.yaml")],
    labels: Annotated[Path, typer.Option(help="Folder of YOLO label files of narrow images.")],
    out: Annotated[Path, typer.Option(help="Folder for the labels in the wide frame.")],
    force: Annotated[bool, typer.Option("--force", help="Replace existing files in OUT.")] = False,
) -> None:
    """Map YOLO labels (class cx cy w h) from the narrow frame into the wide frame."""
    from .datasets import map_labels
    from .fileio import lock_outputs
    from .runtime import RigCalibration

    try:
        rig = RigCalibration.load(calib, lookup_table=True)
        with lock_outputs([out]) as locks:
            run = map_labels(rig, labels, out, force, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"mapped {run.files} label files into {out}")


@app.command("fuse")
def fuse_cmd(
    calib: Annotated[Path, typer.Argument(help="calib.yaml")],
    narrow: Annotated[Path, typer.Option(help="Folder of YOLO detections (with confidence) "
                                              "on narrow images.")],
    wide: Annotated[Path, typer.Option(help="Folder of YOLO detections on wide images.")],
    out: Annotated[Path, typer.Option(help="Folder for the fused detections (wide frame).")],
    force: Annotated[bool, typer.Option("--force", help="Replace existing files in OUT.")] = False,
) -> None:
    """Fuse narrow and wide YOLO detections per synchronised pair (same file stem)."""
    from .datasets import fuse_detections
    from .fileio import lock_outputs
    from .runtime import RigCalibration

    try:
        rig = RigCalibration.load(calib, lookup_table=True)
        with lock_outputs([out]) as locks:
            run = fuse_detections(rig, narrow, wide, out, force, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    for note in run.notes:
        _warn(note)
    _out.print(f"fused {run.files} pairs into {out}")


@app.command("make-target")
def make_target(
    spec: Annotated[Path, typer.Argument(help="Target spec YAML (e.g. targets/charuco_14x10_50mm.yaml).")],
    out: Annotated[Path, typer.Option(help="PDF to write.")] = Path("target.pdf"),
    page: Annotated[str, typer.Option(help="auto, A0..A4, letter, tabloid (optionally "
                                           "'A1 landscape').")] = "auto",
    margin_mm: Annotated[float, typer.Option(help="Page margin, mm.")] = 10.0,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing PDF.")] = False,
) -> None:
    """Write a printable target at exact 1:1 scale, with its dimensions and a scale bar."""
    from .fileio import lock_outputs
    from .printable import write_target_pdf
    from .targets import load_target

    try:
        target = load_target(spec)
        with lock_outputs([out]):
            layout = write_target_pdf(target, out, page=page, margin_mm=margin_mm, force=force)
    except DualcamError as exc:
        _fail(exc)
    bw, bh = layout.board_mm
    _out.print(f"wrote {out}: {layout.page_name}, board {bw:g} x {bh:g} mm; print at 100% "
               f"(actual size) and check the 100 mm scale bar")


@app.command("diff")
def diff_cmd(
    calib_a: Annotated[Path, typer.Argument(help="calib.yaml A (the reference).")],
    calib_b: Annotated[Path, typer.Argument(help="calib.yaml B (e.g. the recalibration).")],
    out: Annotated[Path | None, typer.Option(
        help="Folder for diff.json, diff.png, diff.html (default: outputs/diff/<UTC time>/).")] = None,
    step_px: Annotated[float, typer.Option(help="Grid spacing over each image, px.")] = 40.0,
    max_diff_px: Annotated[float | None, typer.Option(
        help="Exit 1 when the mapping difference's maximum exceeds this (px).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace existing outputs in --out.")] = False,
) -> None:
    """Compare two calibrations: mapping and projection differences against their uncertainty."""
    import json

    from .compare import compare_calibrations, diff_figure, render_diff_html, summary_rows
    from .fileio import atomic_write_files, lock_new_folder, lock_outputs
    from .htmlpage import figure_png

    try:
        _, stamp = _utc_stamp()
        if out is None:
            target, locks = lock_new_folder(Path("outputs") / "diff", stamp)
        else:
            target = out
            locks = lock_outputs([out / n for n in ("diff.json", "diff.png", "diff.html")])
        paths = [target / n for n in ("diff.json", "diff.png", "diff.html")]
        with locks:
            _refuse_existing(paths, force)
            result = compare_calibrations(calib_a, calib_b, step_px=step_px)
            data = result.data()
            png = figure_png(diff_figure(data))
            atomic_write_files({paths[0]: json.dumps(data, indent=1, allow_nan=False), paths[1]: png,
                                paths[2]: render_diff_html(data, png, max_diff_px)}, locks=locks)
    except DualcamError as exc:
        _fail(exc)

    def fmt(v: float | None, spec: str = ".4f") -> str:
        return "-" if v is None else format(v, spec)

    table = Table("difference", "rms px", "p95 px", "max px", "predicted", "ratio", "rot deg", "excl")
    for r in summary_rows(data):
        table.add_row(r["quantity"], fmt(r["rms_px"]), fmt(r["p95_px"]), fmt(r["max_px"]),
                      fmt(r["predicted_rms_px"]), fmt(r["ratio"], ".2f"), fmt(r["rotation_deg"]),
                      str(r["excluded"]))
    _out.print(table)
    e = data["extrinsics"]
    if e is not None:
        _out.print(f"extrinsics: rotation {e['rotation_deg']:.4f} deg, translation "
                   f"{e['translation_mm']:.3f} mm")
    for note in data["notes"]:
        _err.print(f"[yellow]note:[/] {note}", highlight=False)
    _out.print(f"wrote {paths[0]}, {paths[1].name}, {paths[2].name}")
    worst_px = result.mapping.max_px
    if max_diff_px is not None and (worst_px is None or worst_px > max_diff_px):
        _err.print(f"mapping difference max {fmt(worst_px)} px exceeds --max-diff-px {max_diff_px:g}",
                   highlight=False)
        raise typer.Exit(1)


def _terminated(signum: int, _frame: Any) -> None:
    # SIGTERM's default ends the process on the spot; as an exception it unwinds like Ctrl-C,
    # so temporary files and folders are removed and the previous outputs stay as they were
    raise SystemExit(128 + signum)


def main() -> None:
    """Console-script entry point."""
    import signal

    import cv2

    # a bad image is reported once, by us, as one line naming the file; OpenCV's own decoder
    # warnings would add lines of their own
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:  # an ignored SIGTERM stays ignored
        signal.signal(signal.SIGTERM, _terminated)
    try:
        app(prog_name="dualcam-calib")
    except OSError as exc:
        # a file system failure no check could foresee (a disk filling up mid-run): one line
        # naming the path, like every other error; the atomic writers left nothing behind
        if _state["debug"]:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        _err.print(f"[bold red]error:[/] {where}{exc.strerror or exc}", markup=True, highlight=False,
                   soft_wrap=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
    sys.exit(0)
