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


def main() -> None:
    """Console-script entry point."""
    app(prog_name="dualcam-calib")


if __name__ == "__main__":
    main()
    sys.exit(0)
