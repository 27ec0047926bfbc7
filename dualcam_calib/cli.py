"""The ``dualcam-calib`` command line: parse, call a stage, write, print; nothing else."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import __version__
from .errors import DualcamError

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


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("{task.fields[item]}"), console=_err, transient=False,
    )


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
    name: Annotated[str, typer.Option(help="Rig name written to rig.yaml.")] = "dualcam-sim",
    force: Annotated[bool, typer.Option("--force", help="Replace a non-empty OUT_DIR.")] = False,
) -> None:
    """Render a synthetic capture with ground truth (rig.yaml, boards/, scene/, ground_truth.yaml)."""
    from .fileio import atomic_directory
    from .simulate import SimOptions, write_capture

    try:
        opt = SimOptions(seed=seed, n_boards=n_boards, n_scenes=n_scenes,
                         scene_depth_m=scene_depth_m, supersample=supersample, noise_dn=noise_dn,
                         blur_px=blur_px, exposure_ratio=exposure_ratio, vignetting=vignetting,
                         jpeg_quality=jpeg_quality, wide_model=wide_model,
                         strong_distortion=strong_distortion)
        total = 2 * (opt.n_boards + opt.n_scenes) + 2
        with atomic_directory(out_dir, force=force) as tmp, _progress() as bar:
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
    from .errors import OutputExistsError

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

    from .capture import load_capture
    from .detect import default_cache_dir
    from .errors import CaptureError
    from .fileio import atomic_write_text, dump_yaml
    from .intrinsics import IntrinsicsOptions
    from .pipeline import run_intrinsics, run_rig_intrinsics

    try:
        if camera not in ("narrow", "wide"):
            raise CaptureError(f"--camera must be narrow or wide, got {camera!r}")
        report_path = out.with_suffix(".json")
        _refuse_existing([out, report_path], force)
        cap = load_capture(capture)
        hint = model or cap.rig.cameras[camera].model
        cache_dir = None if no_cache else (cache or default_cache_dir())
        models = {camera: hint}
        with _progress() as bar:
            tasks = {}
            cams = ("narrow", "wide") if joint else (camera,)
            for cam in cams:
                tasks[cam] = bar.add_task(f"detecting ({cam})", total=len(cap.boards[cam]), item="")

            def report(cam: str, p: Path, cached: bool) -> None:
                bar.update(tasks[cam], advance=1, item=p.name + (" (cached)" if cached else ""))

            if joint:
                results, _ = run_rig_intrinsics(cap, cache_dir, report, models)
                result = results[camera]
            else:
                result = run_intrinsics(cap, camera, cache_dir,
                                        lambda p, cached: report(camera, p, cached),
                                        IntrinsicsOptions(model=hint))
        block = result.summary()
        atomic_write_text(report_path, json.dumps(result.report(), indent=1, allow_nan=False))
        atomic_write_text(out, dump_yaml(block))
    except DualcamError as exc:
        _fail(exc)
    for w in result.warnings:
        _err.print(f"[yellow]warning:[/] {w}", highlight=False)
    table = Table("model", "rms px", "held-out px", "views", "outliers", "uncertainty px")
    table.add_row(block["model"], f"{block['rms_px']:.4f}", f"{block['heldout_rms_px']:.4f}",
                  f"{block['views_used']}/{block['views_total']}", f"{block['outlier_share']:.2%}",
                  f"{block['projection_uncertainty_rms_px']:.4f}")
    _out.print(table)
    _out.print(f"wrote {out} and {report_path}")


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
    from .printable import write_target_pdf
    from .targets import load_target

    try:
        layout = write_target_pdf(load_target(spec), out, page=page, margin_mm=margin_mm,
                                  force=force)
    except DualcamError as exc:
        _fail(exc)
    bw, bh = layout.board_mm
    _out.print(f"wrote {out}: {layout.page_name}, board {bw:g} x {bh:g} mm; print at 100% "
               f"(actual size) and check the 100 mm scale bar")


def main() -> None:
    """Console-script entry point."""
    app(prog_name="dualcam-calib")


if __name__ == "__main__":
    main()
    sys.exit(0)
