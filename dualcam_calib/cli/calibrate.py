"""The whole rig: calibrate, and report (re-render a calibration's report).

Imports inside the commands: start-up time (see :mod:`dualcam_calib.cli`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..errors import DualcamError, EstimationError, OptionError, OutputExistsError, SchemaError
from ..io.fileio import atomic_write_files, check_link, lock_outputs, read_text
from ..runtime.fusion import DEFAULT_ZETA, zeta_problem
from .common import (
    _cache_dir,
    _default_capture,
    _default_output,
    _err,
    _fail,
    _out,
    _print_set_aside,
    _print_skipped,
    _progress,
    _refuse_existing,
    _refuse_foreign,
    _utc_stamp,
    _warn,
    app,
    styled,
)


@app.command()
def calibrate(
    capture: Annotated[Path | None, typer.Argument(
        help="Capture folder (default: sample_captures/dualcam-sim).")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default: outputs/<rig>/<UTC time>/, with outputs/<rig>/latest).")] = None,
    zeta: Annotated[float, typer.Option(help="Fusion IoU threshold written to calib.yaml.")] = DEFAULT_ZETA,
    cache: Annotated[Path | None, typer.Option(help="Detection cache folder.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace calib.yaml in --out.")] = False,
) -> None:
    """Calibrate the whole rig: intrinsics, extrinsics, homography, R0 -> calib.yaml.

    scene/ is optional: without it the homography is the plane at the best depth from the
    extrinsics (the board views both cameras saw), unchecked by SIFT (a WARN in the verdict).

    Exits 0 when the verdict is PASS or WARN, 1 when it is FAIL (the files are written all the
    same, to be looked at), 2 on bad input.
    """
    from ..io.capture import load_capture
    from ..pipeline.calibrate import mapping_problem, run_calibration, write_run
    from ..report.summary import summary_rows

    try:
        if problem := zeta_problem(zeta):  # the rule calib.yaml's reader applies
            raise OptionError(problem, "--zeta")
        cap_path = capture if capture is not None else _default_capture()
        # scene/ is optional (boards only map through the extrinsics), but one that is there
        # must hold pairs: an empty one is a mistake, not a choice
        cap = load_capture(cap_path, require_scene=(cap_path / "scene").exists())
        if problem := mapping_problem(cap):
            raise EstimationError(problem, cap.root / "scene")
        for cam in ("narrow", "wide"):
            cap.image_size(cam)  # a bad image header: one line now, not after a progress bar
        created, stamp = _utc_stamp()
        if out is None:
            target, locks = _default_output(Path("outputs"), cap.rig.name, stamp,
                                            cap.root / "rig.yaml")
        else:
            target, locks = out, lock_outputs([out])
        with locks:
            if out is None:  # outputs/<rig>/latest will point at it: it must be ours to replace
                check_link(target.parent / "latest")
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
            with _progress() as bar:
                task = bar.add_task("report", total=None, item="")
                written = write_run(run, target, locks, latest=out is None,
                                    progress=lambda what: bar.update(task, item=what),
                                    cache_dir=cache_dir)
    except DualcamError as exc:
        _fail(exc)
    metrics = written.metrics
    for cam in ("narrow", "wide"):
        data = metrics["cameras"][cam]
        _print_skipped(f"boards/{cam}", {s["name"]: s["reason"] for s in data["skipped"]})
        _print_set_aside(f"boards/{cam}", tuple(v["name"] for v in data["views"] if not v["used"]))
    _print_skipped("scene", {s["name"]: s["reason"] for s in metrics["homography"]["skipped_pairs"]})
    for w in written.warnings:
        _warn(w)
    table = Table("stage", "result")
    for stage, result in summary_rows(metrics):
        table.add_row(stage, result)
    _out.print(table)
    _out.print(f"joint refinement: {metrics['joint_reason']}")
    verdict = written.verdict
    failed = [c for c in metrics["checks"] if c["status"] == "fail"]
    for c in failed:
        _err.print(styled(("FAIL", "red"), f" {c['name']}: {c['value']} {c['unit']} "
                          f"({c['threshold']}) {c['note']}".rstrip()), soft_wrap=True)
    _out.print(f"verdict: {verdict.upper()} (report: {target / 'report.html'})")
    _out.print(f"wrote {target / 'calib.yaml'}"
               + (" - the verdict is FAIL: do not use it before you have read the report"
                  if verdict == "fail" else ""))
    if verdict == "fail":
        raise typer.Exit(1)


@app.command()
def report(
    out: Annotated[Path, typer.Argument(help="Output folder of calibrate (holds metrics.json).")],
    html: Annotated[Path | None, typer.Option(help="HTML file to write (default OUT/report.html).")
                    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing HTML file.")] = False,
) -> None:
    """Re-render the HTML report of a calibration from its metrics.json."""
    from ..pipeline.checks import overall_status
    from ..pipeline.metrics import check_metrics
    from ..report.calibration import render_report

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
                try:
                    page = render_report(metrics, lambda what: bar.update(task, item=what))
                except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
                    # the report reads every number of the file: one missing or of the wrong
                    # kind is the file's problem, said in one line (check_metrics has the rest)
                    what = f"missing key {exc.args[0]!r}" if isinstance(exc, KeyError) else \
                        f"malformed data ({exc.__class__.__name__}: {str(exc)[:200]})".replace("\n", " ")
                    raise SchemaError(f"not a complete metrics file: {what}", source) from None
            atomic_write_files({target: page}, locks=locks)
    except DualcamError as exc:
        _fail(exc)
    _out.print(f"verdict: {overall_status(metrics).upper()}")
    _out.print(f"wrote {target}")
