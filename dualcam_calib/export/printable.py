"""Printable calibration targets: a one-page PDF at exact 1:1 scale.

The page is a matplotlib :class:`~matplotlib.figure.Figure` whose size in inches equals the paper
size, so figure-fraction coordinates are page positions. The board is a raster with an integer
number of pixels per square (so every square edge is a pixel edge) shown by one axes placed at the
board's exact position; it is drawn with ``interpolation="none"``, which makes the PDF backend embed
the array unresampled at its native size with a transform to the board rectangle (``"nearest"``
would resample it to the figure dpi first and move square edges by up to one resampled pixel).
Below the board, an annotation strip carries the spec, the size the board must measure, a 100 mm
scale bar and a 10 mm reference square, drawn in an axes whose data units are millimetres.

Units: lengths are millimetres unless the name says otherwise (``_m`` metres, ``_in`` inches,
``_pt`` PostScript points, 1 pt = 25.4 / 72 mm). Page positions are measured from the page's
bottom-left corner (PDF convention), x to the right, y up.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from ..errors import OutputExistsError, TargetError
from ..io.fileio import atomic_write_bytes
from ..io.targets import CharucoSpec, ChessboardSpec, TargetSpec

MM_PER_INCH = 25.4

#: Paper sizes in portrait orientation, (width, height) in mm (ISO 216; US letter and tabloid).
PAGE_SIZES_MM: dict[str, tuple[float, float]] = {
    "A0": (841.0, 1189.0),
    "A1": (594.0, 841.0),
    "A2": (420.0, 594.0),
    "A3": (297.0, 420.0),
    "A4": (210.0, 297.0),
    "letter": (215.9, 279.4),
    "tabloid": (279.4, 431.8),
}
#: Pages tried by ``page="auto"``, smallest first.
AUTO_PAGES: tuple[str, ...] = ("A4", "A3", "A2", "A1", "A0")

#: Annotation strip below the board: height (including the gap to the board) and minimum width, mm.
STRIP_HEIGHT_MM = 32.0
STRIP_MIN_WIDTH_MM = 120.0
SCALE_BAR_MM = 100.0
REFERENCE_SQUARE_MM = 10.0

#: Board raster resolution: aim for this many pixels per mm, within this pixel budget.
TARGET_PX_PER_MM = 20.0
MAX_RASTER_PIXELS = 24_000_000
MIN_PX_PER_SQUARE = 16

# Settings that must not come from a user's matplotlibrc: a tight bbox would crop the page, a
# transparent or coloured background would change the print, and fonts are resolved when the text
# artists are created, so the whole render runs inside this context.
_RC = {
    "savefig.bbox": "standard",
    "savefig.transparent": False,
    "savefig.facecolor": "white",
    "savefig.edgecolor": "white",
    "figure.facecolor": "white",
    "font.family": "DejaVu Sans",
    "text.usetex": False,
    "pdf.compression": 6,
    "pdf.fonttype": 42,
}

_PAGE_RE = re.compile(r"^(a[0-4]|letter|tabloid)(?:[\s_-]+(portrait|landscape))?$", re.IGNORECASE)


@dataclass(frozen=True)
class PrintLayout:
    """What was drawn on the page, in mm from the page's bottom-left corner.

    ``page_name`` is e.g. ``"A1 landscape"``; ``page_mm`` and ``board_mm`` are (width, height);
    ``board_origin_mm`` is the (x, y) of the board's bottom-left outer corner; ``scale_bar_mm`` is
    the printed length of the scale bar.
    """

    page_name: str
    page_mm: tuple[float, float]
    board_mm: tuple[float, float]
    board_origin_mm: tuple[float, float]
    scale_bar_mm: float


@contextmanager
def _render_context() -> Iterator[None]:
    with mpl.rc_context(_RC):
        yield


def _fmt_mm(value: float) -> str:
    return f"{round(value, 3):g}"


def board_size_mm(spec: TargetSpec) -> tuple[float, float]:
    """Printed board size (width, height) in mm: squares times the square size."""
    # Rounded to 1 nm so that 14 * 0.05 m reads 700 mm, not 700.0000000000001.
    return (round(spec.squares_x * spec.square_size_m * 1000.0, 6),
            round(spec.squares_y * spec.square_size_m * 1000.0, 6))


def _parse_page(page: str, source: str | Path | None) -> tuple[str, str | None]:
    """``(page key in PAGE_SIZES_MM, forced orientation or None)``."""
    match = _PAGE_RE.match(page.strip()) if isinstance(page, str) else None
    if match is None:
        raise TargetError(
            f"unknown page {page!r} (use auto, A0..A4, letter or tabloid, optionally with "
            "' portrait' or ' landscape')", source
        )
    name = match.group(1)
    key = name.upper() if name[0] in "aA" else name.lower()
    orientation = match.group(2).lower() if match.group(2) else None
    return key, orientation


def _place(spec: TargetSpec, key: str, orientation: str | None,
           margin_mm: float) -> PrintLayout | None:
    """The layout of ``spec`` on page ``key``, or None if it fits in no allowed orientation.

    The block (board above the annotation strip) is centred on the page. When both orientations
    fit, the one with the larger smallest slack (the most even white border) wins.
    """
    board_w, board_h = board_size_mm(spec)
    block_w = max(board_w, STRIP_MIN_WIDTH_MM)
    block_h = board_h + STRIP_HEIGHT_MM
    portrait = PAGE_SIZES_MM[key]
    candidates = {"portrait": portrait, "landscape": (portrait[1], portrait[0])}
    best: tuple[float, str] | None = None
    for name, (page_w, page_h) in candidates.items():
        if orientation not in (None, name):
            continue
        slack = min(page_w - 2 * margin_mm - block_w, page_h - 2 * margin_mm - block_h)
        if slack >= 0 and (best is None or slack > best[0]):
            best = (slack, name)
    if best is None:
        return None
    page_w, page_h = candidates[best[1]]
    x0 = (page_w - block_w) / 2.0
    y0 = (page_h - block_h) / 2.0 + STRIP_HEIGHT_MM
    return PrintLayout(
        page_name=f"{key} {best[1]}",
        page_mm=(page_w, page_h),
        board_mm=(board_w, board_h),
        board_origin_mm=(x0, y0),
        scale_bar_mm=SCALE_BAR_MM,
    )


def plan_layout(spec: TargetSpec, page: str = "auto", margin_mm: float = 10.0,
                source: str | Path | None = None) -> PrintLayout:
    """Choose the page and place the board on it, without rendering anything.

    ``page`` is ``"auto"`` (the smallest of A4..A0 that fits), a page name (``A0``..``A4``,
    ``letter``, ``tabloid``; the orientation that fits is chosen) or a page name with
    ``" portrait"``/``" landscape"``. ``margin_mm`` is the minimum white border on every side.
    Raises :class:`TargetError` naming ``source`` if the board plus margins plus the annotation
    strip does not fit.
    """
    if isinstance(margin_mm, bool) or not isinstance(margin_mm, (int, float)) or not (
        math.isfinite(margin_mm) and margin_mm >= 0
    ):
        raise TargetError(f"margin_mm must be a non-negative number of mm, got {margin_mm!r}", source)
    board_w, board_h = board_size_mm(spec)
    need = (f"board {_fmt_mm(board_w)} x {_fmt_mm(board_h)} mm (with {_fmt_mm(margin_mm)} mm "
            f"margins and the {_fmt_mm(STRIP_HEIGHT_MM)} mm annotation strip it needs "
            f"{_fmt_mm(max(board_w, STRIP_MIN_WIDTH_MM) + 2 * margin_mm)} x "
            f"{_fmt_mm(board_h + STRIP_HEIGHT_MM + 2 * margin_mm)} mm)")
    fitting = [lay for lay in (_place(spec, k, None, margin_mm) for k in AUTO_PAGES) if lay]
    if isinstance(page, str) and page.strip().lower() == "auto":
        if not fitting:
            a0_w, a0_h = PAGE_SIZES_MM["A0"]
            raise TargetError(
                f"{need} does not fit on the largest page, A0 ({_fmt_mm(a0_w)} x {_fmt_mm(a0_h)} mm); "
                "use a smaller target or smaller margins", source
            )
        return fitting[0]
    key, orientation = _parse_page(page, source)
    layout = _place(spec, key, orientation, margin_mm)
    if layout is None:
        page_w, page_h = PAGE_SIZES_MM[key]
        if orientation == "landscape":
            page_w, page_h = page_h, page_w
        shown = f"{key} {orientation}" if orientation else key
        hint = (f"use a larger page, e.g. {fitting[0].page_name.split()[0]} (or page='auto')" if fitting
                else "no page up to A0 is large enough; use a smaller target")
        raise TargetError(
            f"{need} does not fit on {shown} ({_fmt_mm(page_w)} x {_fmt_mm(page_h)} mm); {hint}",
            source,
        )
    return layout


def pixels_per_square(spec: TargetSpec) -> int:
    """Integer raster pixels per board square.

    ``TARGET_PX_PER_MM`` if the raster stays within ``MAX_RASTER_PIXELS``, otherwise the largest
    integer that does (never below ``MIN_PX_PER_SQUARE``).
    """
    wanted = math.ceil(TARGET_PX_PER_MM * spec.square_size_m * 1000.0)
    budget = math.isqrt(MAX_RASTER_PIXELS // (spec.squares_x * spec.squares_y))
    return max(MIN_PX_PER_SQUARE, min(wanted, budget))


def board_raster(spec: TargetSpec) -> np.ndarray:
    """The board artwork, uint8 (rows, cols) with 0 = black, 255 = white.

    Exactly ``pixels_per_square(spec)`` pixels per square, no margin; row 0 is the board's top edge
    (board y = 0), the top-left square is black.
    """
    pps = pixels_per_square(spec)
    w_px, h_px = spec.squares_x * pps, spec.squares_y * pps
    if isinstance(spec, CharucoSpec):
        img = spec.board().generateImage((w_px, h_px), marginSize=0, borderBits=1)
        return np.ascontiguousarray(img, dtype=np.uint8)
    if isinstance(spec, ChessboardSpec):
        jj, ii = np.mgrid[0:spec.squares_y, 0:spec.squares_x]
        cells = np.where((ii + jj) % 2 == 0, 0, 255).astype(np.uint8)
        return np.repeat(np.repeat(cells, pps, axis=0), pps, axis=1)
    raise TargetError(f"cannot print a target of type {type(spec).__name__}")


def describe_target(spec: TargetSpec) -> str:
    """One line naming the target: type, squares, square (and marker) size in mm, dictionary."""
    squares = f"{spec.squares_x} x {spec.squares_y} squares"
    square = f"square {_fmt_mm(spec.square_size_m * 1000.0)} mm"
    if isinstance(spec, CharucoSpec):
        marker = f"marker {_fmt_mm(spec.marker_size_m * 1000.0)} mm"
        return f"ChArUco {squares} | {square} | {marker} | {spec.dictionary}"
    return f"Chessboard {squares} | {square}"


def _mm_axes(fig: Figure, page_mm: tuple[float, float], x0: float, y0: float,
             w: float, h: float) -> Axes:
    """An invisible axes covering page rectangle (x0, y0, w, h) with data units of mm from x0, y0."""
    page_w, page_h = page_mm
    ax = fig.add_axes((x0 / page_w, y0 / page_h, w / page_w, h / page_h))
    ax.set_xlim(0.0, w)
    ax.set_ylim(0.0, h)
    ax.set_aspect("auto")
    ax.set_axis_off()
    return ax


def _black_box(ax: Axes, x: float, y: float, w: float, h: float) -> None:
    # Fill only (no stroke), so the printed size is exactly w x h.
    ax.add_patch(Rectangle((x, y), w, h, facecolor="black", edgecolor="none", linewidth=0))


def _draw_strip(fig: Figure, spec: TargetSpec, layout: PrintLayout) -> None:
    """The annotation strip: three text lines, the scale bar and the reference square."""
    board_w, board_h = layout.board_mm
    x0, y_board = layout.board_origin_mm
    strip_w = max(board_w, STRIP_MIN_WIDTH_MM)
    ax = _mm_axes(fig, layout.page_mm, x0, y_board - STRIP_HEIGHT_MM, strip_w, STRIP_HEIGHT_MM)
    text = {"fontsize": 6.5, "color": "black", "ha": "left", "va": "top"}
    ax.text(0.0, 28.0, describe_target(spec), **text)
    ax.text(0.0, 24.5, "PRINT AT 100% / ACTUAL SIZE, NO SCALING (turn off 'fit to page').",
            fontweight="bold", **text)
    ax.text(0.0, 21.0, f"Board must measure {_fmt_mm(board_w)} x {_fmt_mm(board_h)} mm; "
            f"check the bar and the square with a ruler.", **text)
    # Scale bar: x 0..100 mm, y 8..10 mm; ticks every 10 mm above it, longer every 50 mm.
    bar = layout.scale_bar_mm
    _black_box(ax, 0.0, 8.0, bar, 2.0)
    tick_w = 0.3
    for i in range(round(bar / 10.0) + 1):
        x = 10.0 * i
        length = 2.5 if i % 5 == 0 else 1.5
        _black_box(ax, x - tick_w / 2, 10.0, tick_w, length)
        ax.text(x, 13.0, f"{10 * i}", fontsize=5, ha="center", va="bottom")
    ax.text(bar / 2, 7.2, f"{_fmt_mm(bar)} mm", fontsize=6.5, ha="center", va="top")
    # Reference square to the right of the bar.
    sq = REFERENCE_SQUARE_MM
    _black_box(ax, bar + 10.0, 2.5, sq, sq)
    ax.text(bar + 10.0 + sq / 2, 13.0, f"{_fmt_mm(sq)} mm", fontsize=5, ha="center", va="bottom")


def render_target_figure(spec: TargetSpec, page: str = "auto", margin_mm: float = 10.0,
                         source: str | Path | None = None) -> tuple[Figure, PrintLayout]:
    """The printable page as a standalone matplotlib Figure (no pyplot state) and its layout.

    The figure is ``page_mm / 25.4`` inches, so saving it to PDF gives a page of exactly that size
    and saving it to PNG at ``dpi`` gives ``page_mm / 25.4 * dpi`` pixels. See :func:`plan_layout`
    for ``page`` and ``margin_mm``; ``source`` is the file named in errors.
    """
    layout = plan_layout(spec, page, margin_mm, source)
    img = board_raster(spec)
    page_w, page_h = layout.page_mm
    board_w, board_h = layout.board_mm
    with _render_context():
        fig = Figure(figsize=(page_w / MM_PER_INCH, page_h / MM_PER_INCH), dpi=72)
        ax = _mm_axes(fig, layout.page_mm, *layout.board_origin_mm, board_w, board_h)
        # extent (left, right, bottom, top) in the axes' mm units; origin="upper" puts row 0 (the
        # board's top edge) at the top. "none" = embed unresampled in vector output (see module doc).
        # interpolation_stage="data": raster backends sample the uint8 array before colour-mapping
        # (identical output for nearest sampling, without a float RGBA copy of the whole raster).
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="none",
                  interpolation_stage="data", origin="upper",
                  extent=(0.0, board_w, 0.0, board_h), aspect="auto", resample=False)
        ax.set_xlim(0.0, board_w)
        ax.set_ylim(0.0, board_h)
        _draw_strip(fig, spec, layout)
    return fig, layout


def write_target_pdf(spec: TargetSpec, out_path: str | Path, page: str = "auto",
                     margin_mm: float = 10.0, force: bool = False) -> PrintLayout:
    """Write ``spec`` as a one-page PDF at 1:1 scale to ``out_path`` and return the layout.

    ``page`` and ``margin_mm`` (mm) as in :func:`plan_layout`. An existing ``out_path`` is an
    :class:`OutputExistsError` unless ``force``. The output is byte-for-byte deterministic (no
    creation date) and written atomically.
    """
    out_path = Path(out_path)
    layout = plan_layout(spec, page, margin_mm, out_path)
    if out_path.exists() and not force:
        raise OutputExistsError("already exists (use --force to replace it)", out_path)
    fig, layout = render_target_figure(spec, page, margin_mm, out_path)
    buf = io.BytesIO()
    board_w, board_h = layout.board_mm
    metadata = {
        "CreationDate": None,
        "Title": f"{describe_target(spec)} - {_fmt_mm(board_w)} x {_fmt_mm(board_h)} mm",
        "Subject": "Calibration target; print at 100% / actual size, no scaling",
    }
    with _render_context():
        fig.savefig(buf, format="pdf", metadata=metadata)
    atomic_write_bytes(out_path, buf.getvalue())
    return layout
