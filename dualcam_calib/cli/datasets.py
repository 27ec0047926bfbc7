"""The runtime on datasets and targets: map-labels, fuse, make-target."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..errors import DualcamError
from .common import (
    _fail,
    _out,
    _warn,
    app,
)


@app.command("map-labels")
def map_labels_cmd(
    calib: Annotated[Path, typer.Argument(help="calib.yaml")],
    labels: Annotated[Path, typer.Option(help="Folder of YOLO label files of narrow images.")],
    out: Annotated[Path, typer.Option(help="Folder for the labels in the wide frame.")],
    force: Annotated[bool, typer.Option("--force", help="Replace existing files in OUT.")] = False,
) -> None:
    """Map YOLO labels (class cx cy w h) from the narrow frame into the wide frame."""
    from ..export.datasets import map_labels
    from ..io.fileio import lock_outputs
    from ..runtime import RigCalibration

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
    from ..export.datasets import fuse_detections
    from ..io.fileio import lock_outputs
    from ..runtime import RigCalibration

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
    from ..export.printable import write_target_pdf
    from ..io.fileio import lock_outputs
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
