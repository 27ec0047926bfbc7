"""Checks of a calibration: validate (a held-out capture) and diff (two calibrations).

Imports inside the commands: start-up time (see :mod:`dualcam_calib.cli`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..errors import DualcamError, FailedCalibrationError
from ..io.fileio import atomic_write_files, lock_new_folder, lock_outputs
from ..runtime.calibfile import read_calibration
from .common import (
    _cache_dir,
    _default_output,
    _err,
    _fail,
    _out,
    _print_skipped,
    _progress,
    _refuse_existing,
    _state,
    _utc_stamp,
    app,
    print_error,
    styled,
)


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
    allow_failed: Annotated[bool, typer.Option(
        "--allow-failed", help="Validate a calibration whose own verdict was FAIL.")] = False,
) -> None:
    """Check a calibration on a held-out capture: board reprojection and scene transfer error.

    Writes validation.json and validation.html; exits 0 on pass, 1 on fail (also, before any
    work, when the calibration's own verdict was FAIL, unless --allow-failed), 2 on errors.
    """
    from ..io.capture import load_capture
    from ..pipeline.validate import (
        check_capture,
        check_max_error_px,
        own_verdict,
        refuse_failed,
        validate_calibration,
        write_validation,
    )

    try:
        max_error_px = check_max_error_px(max_error_px)
        cal = read_calibration(calib)
        own = own_verdict(cal, calib)  # calib.yaml's, else the metrics.json of its run
        if not allow_failed:
            refuse_failed(own, calib)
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

                result = validate_calibration(cal, cap, cache_dir, max_error_px, progress,
                                              allow_failed=allow_failed, own=own)
            write_validation(result, target, calib, locks)
    except FailedCalibrationError as exc:
        if _state["debug"]:
            raise
        print_error(str(exc))
        raise typer.Exit(1) from None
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
                      styled((c.status.upper(), colour[c.status])), c.note)
    _out.print(table)
    _out.print(styled("verdict: ", (result.verdict.upper(), f"bold {colour[result.verdict]}"),
                      f"; wrote {target / 'validation.json'} and validation.html"))
    if not result.passed:
        raise typer.Exit(1)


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
    from ..pipeline.compare import compare_calibrations
    from ..report.diff import diff_figure, render_diff_html, summary_rows
    from ..report.html import figure_png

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
        _err.print(styled(("note:", "yellow"), " ", note))
    _out.print(f"wrote {paths[0]}, {paths[1].name}, {paths[2].name}")
    worst_px = result.mapping.max_px
    if max_diff_px is not None and (worst_px is None or worst_px > max_diff_px):
        _err.print(f"mapping difference max {fmt(worst_px)} px exceeds --max-diff-px {max_diff_px:g}")
        raise typer.Exit(1)
