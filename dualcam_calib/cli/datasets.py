"""The runtime on datasets and targets: map-labels, fuse, make-target.

Imports inside the commands: start-up time (see :mod:`dualcam_calib.cli`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ..errors import DualcamError, OptionError, SchemaError
from ..io.fileio import lock_outputs
from ..runtime import RigCalibration
from .common import (
    _fail,
    _out,
    _warn,
    app,
)


def _heights(object_height_m: float | None, class_heights: Path | None) -> float | dict[int, float] | None:
    """The size prior of ``--object-height-m`` / ``--class-heights`` (one of them at most)."""
    from ..export.datasets import load_class_heights

    if object_height_m is not None and class_heights is not None:
        raise OptionError("give --object-height-m or --class-heights, not both")
    if object_height_m is not None:
        if not 0 < object_height_m < 1000:
            raise OptionError(f"--object-height-m must be a positive number of metres, got {object_height_m}")
        return float(object_height_m)
    return None if class_heights is None else load_class_heights(class_heights)


def _load_runtime(calib: Path, heights: float | dict[int, float] | None) -> Any:
    """The runtime of ``calib``; with a size prior, refused up front without extrinsics."""
    rig = RigCalibration.load(calib, lookup_table=True)
    if heights is not None and rig.calibration.R_wide_from_narrow is None:
        raise SchemaError("has no wide_from_narrow extrinsics (no board view both cameras saw): "
                          "--object-height-m / --class-heights need them", calib)
    return rig


@app.command("map-labels")
def map_labels_cmd(
    calib: Annotated[Path, typer.Argument(help="calib.yaml")],
    labels: Annotated[Path, typer.Option(help="Folder of YOLO label files of narrow images.")],
    out: Annotated[Path, typer.Option(help="Folder for the labels in the wide frame.")],
    force: Annotated[bool, typer.Option("--force", help="Replace existing files in OUT.")] = False,
    object_height_m: Annotated[float | None, typer.Option(
        help="Height (m) of every labelled object, e.g. 0.3 for a traffic-light housing: each box "
             "maps at the depth its narrow height gives (needs the file's extrinsics).")] = None,
    class_heights: Annotated[Path | None, typer.Option(
        help="YAML mapping class id -> object height (m); classes not listed map with the "
             "file's homography.")] = None,
) -> None:
    """Map YOLO labels (class cx cy w h) from the narrow frame into the wide frame."""
    from ..export.datasets import map_labels

    try:
        heights = _heights(object_height_m, class_heights)
        rig = _load_runtime(calib, heights)
        with lock_outputs([out]) as locks:
            run = map_labels(rig, labels, out, force, locks=locks, object_height_m=heights)
    except DualcamError as exc:
        _fail(exc)
    for note in run.notes:
        _warn(note)
    _out.print(f"mapped {run.files} label files into {out}")


@app.command("fuse")
def fuse_cmd(
    calib: Annotated[Path, typer.Argument(help="calib.yaml")],
    narrow: Annotated[Path, typer.Option(help="Folder of YOLO detections (with confidence) "
                                              "on narrow images.")],
    wide: Annotated[Path, typer.Option(help="Folder of YOLO detections on wide images.")],
    out: Annotated[Path, typer.Option(help="Folder for the fused detections (wide frame).")],
    force: Annotated[bool, typer.Option("--force", help="Replace existing files in OUT.")] = False,
    object_height_m: Annotated[float | None, typer.Option(
        help="Height (m) of every detected object: narrow boxes map at the depth their height "
             "gives (needs the file's extrinsics).")] = None,
    class_heights: Annotated[Path | None, typer.Option(
        help="YAML mapping class id -> object height (m); classes not listed map with the "
             "file's homography.")] = None,
) -> None:
    """Fuse narrow and wide YOLO detections per synchronised pair (same file stem)."""
    from ..export.datasets import fuse_detections

    try:
        heights = _heights(object_height_m, class_heights)
        rig = _load_runtime(calib, heights)
        with lock_outputs([out]) as locks:
            run = fuse_detections(rig, narrow, wide, out, force, locks=locks, object_height_m=heights)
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
    from ..export.printable import write_target_pdf
    from ..io.targets import load_target

    try:
        target = load_target(spec)
        with lock_outputs([out]):
            layout = write_target_pdf(target, out, page=page, margin_mm=margin_mm, force=force)
    except DualcamError as exc:
        _fail(exc)
    bw, bh = layout.board_mm
    _out.print(f"wrote {out}: {layout.page_name}, board {bw:g} x {bh:g} mm; print at 100% "
               f"(actual size) and check the 100 mm scale bar")
