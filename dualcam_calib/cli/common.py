"""What every command shares: the typer app, one-line errors, progress bars, output checks.

Imports inside the commands: start-up time (see :mod:`dualcam_calib.cli`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.text import Text

from .. import __version__
from ..errors import CameraModelError, DualcamError, OutputError, OutputExistsError, SchemaError
from ..geometry.camera import CameraModel
from ..io.fileio import load_yaml, lock_new_folder, path_component_problem
from ..io.fileio import utc_stamp as _utc_stamp  # noqa: F401  (the commands import it from here)

app = typer.Typer(
    name="dualcam-calib",
    help="Calibrate a narrow + wide camera rig: intrinsics, homography, region R0, runtime file.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
_state = {"debug": False}
# soft wrap: a message is never broken by a hard newline (a path in it stays one piece to copy);
# tables still fit the terminal. No markup and no highlighting: what we print holds text from
# files (names, values such as "[nan, ...]", a model named "[bold red]x[/]"), which must come
# out as written; styles are given as Text spans (styled()), never inside the string
_err = Console(stderr=True, soft_wrap=True, markup=False)
_out = Console(soft_wrap=True, markup=False)


def styled(*parts: str | tuple[str, str]) -> Text:
    """Plain text with styled pieces: ``styled(("error:", "bold red"), " ", message)``."""
    return Text.assemble(*parts)


def print_error(message: str) -> None:
    """The one error line: ``error: <message>`` on stderr, the message printed as it is."""
    _err.print(styled(("error:", "bold red"), " ", message), soft_wrap=True)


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
    print_error(str(exc))
    raise typer.Exit(2)


class _Progress(Progress):
    """A progress display that erases itself when its block fails: the error stays one line."""

    def __exit__(self, exc_type: Any, exc_val: Any, exc_tb: Any) -> None:
        if exc_type is not None:
            self.live.transient = True
        super().__exit__(exc_type, exc_val, exc_tb)


def _progress() -> Progress:
    return _Progress(
        TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), TextColumn("{task.fields[item]}", markup=False), console=_err,
        transient=False,
    )


def _warn(message: str) -> None:
    _err.print(styled(("warning:", "yellow"), " ", message), soft_wrap=True)


def _cache_dir(cache: Path | None, no_cache: bool = False) -> Path | None:
    """The detection cache to use: checked now; an unwritable one is a warning, not an error."""
    from ..io.cache import default_cache_dir, open_cache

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
    _err.print(styled(("skipped", "yellow"), f" {cam}: {len(items)} image(s): {shown}{more}"),
               soft_wrap=True)


def _print_set_aside(cam: str, names: tuple[str, ...]) -> None:
    if names:
        _err.print(styled(("set aside", "yellow"), f" {cam}: {len(names)} view(s) that fit far worse "
                          f"than the others (outliers): {', '.join(names)}"), soft_wrap=True)


def _refuse_existing(paths: list[Path], force: bool) -> None:
    for p in paths:
        if p.exists() and not force:
            raise OutputExistsError("already exists (use --force to replace it)", p)


def _load_camera(path: Path):
    data = load_yaml(path, SchemaError)
    try:
        return CameraModel.from_dict(data)
    except CameraModelError as exc:
        raise SchemaError(f"not a camera block: {exc.detail}", path) from None


def _default_capture() -> Path:
    rel = Path("sample_captures") / "dualcam-sim"
    if rel.exists():
        return rel
    bundled = Path(__file__).resolve().parents[2] / rel  # a source checkout's own sample
    _warn(f"no CAPTURE given and no {rel} here: calibrating the bundled sample capture {bundled}")
    return bundled


def _default_output(parent: Path, rig: str, stamp: str, source: Path) -> tuple[Path, Any]:
    """``parent/<rig>/<stamp>`` (``-2``, ``-3`` ... when taken), locked for this run."""
    if problem := path_component_problem(rig):
        raise OutputError(f"rig name {problem}: give --out", source)
    return lock_new_folder(parent / rig, stamp)


def _refuse_foreign(target: Path) -> None:
    """calibrate replaces its output folder as a whole: never one holding other people's files."""

    if not target.exists():
        return
    if not target.is_dir():
        raise OutputExistsError("exists and is not a folder", target)
    from ..pipeline.calibrate import OUTPUT_FILES

    # our own names, and temporaries an older version may have left there
    foreign = sorted(p.name for p in target.iterdir() if p.name not in OUTPUT_FILES
                     and not (p.name.startswith(".") and p.name.endswith(".tmp")))
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise OutputExistsError(f"holds files calibrate did not write ({shown}); calibrate "
                                "replaces its output folder as a whole: give a new or empty one",
                                target)
