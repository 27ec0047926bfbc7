"""Printable targets: page choice, PDF page size and image placement, and 1:1 scale on a raster."""

from __future__ import annotations

import io
import re
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from dualcam_calib.errors import OutputExistsError, TargetError
from dualcam_calib.export.printable import (
    board_raster,
    plan_layout,
    render_target_figure,
    write_target_pdf,
)
from dualcam_calib.io.targets import ChessboardSpec, load_target

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TARGET = ROOT / "targets" / "charuco_14x10_50mm.yaml"
PT_PER_MM = 72.0 / 25.4
SMALL = ChessboardSpec(9, 7, 0.02)   # 180 x 140 mm
TINY = ChessboardSpec(4, 3, 0.01)    # 40 x 30 mm, a cheap raster for file tests


def _mediabox_pt(pdf: bytes) -> list[float]:
    boxes = re.findall(rb"/MediaBox\s*\[\s*([-\d.\s]+?)\s*\]", pdf)
    assert len(boxes) == 1, "expected a one-page PDF"
    return [float(v) for v in boxes[0].split()]


def _content_streams(pdf: bytes) -> list[bytes]:
    out = []
    for match in re.finditer(rb"stream\r?\n", pdf):
        try:
            out.append(zlib.decompressobj().decompress(pdf[match.end():]))
        except zlib.error:
            continue
    return out


def _image_bbox_pt(pdf: bytes) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) in points of the page area the (only) image XObject is painted into."""
    page = next(s for s in _content_streams(pdf) if b" Do" in s)
    block = page[:page.index(b" Do")]
    block = block[block.rindex(b"q "):]
    m = np.eye(3)
    for nums in re.findall(rb"((?:-?[\d.]+\s+){6})cm", block):
        a, b, c, d, e, f = (float(v) for v in nums.split())
        # PDF: the new matrix is prepended, p' = p @ [[a b 0] [c d 0] [e f 1]] @ CTM.
        m = np.array([[a, b, 0.0], [c, d, 0.0], [e, f, 1.0]]) @ m
    corners = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]) @ m
    (x0, y0), (x1, y1) = corners[:, :2].min(0), corners[:, :2].max(0)
    return float(x0), float(y0), float(x1), float(y1)


def _render_gray(spec, page: str, dpi: float) -> tuple[np.ndarray, object]:
    fig, layout = render_target_figure(spec, page)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    img = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_GRAYSCALE)
    return img, layout


def test_auto_page_choice() -> None:
    default = load_target(DEFAULT_TARGET)
    layout = plan_layout(default)
    # 700 x 500 mm board + 2 x 10 mm margins + the 32 mm strip needs 720 x 552 mm: A1 landscape
    # (841 x 594) is the smallest ISO page; A2 (594 x 420 either way) is too small.
    assert layout.page_name == "A1 landscape"
    assert layout.page_mm == (841.0, 594.0)
    assert layout.board_mm == (700.0, 500.0)
    assert layout.board_origin_mm == pytest.approx(((841 - 700) / 2, (594 - 532) / 2 + 32))
    assert layout.scale_bar_mm == 100.0
    with pytest.raises(TargetError, match="does not fit"):
        plan_layout(default, "A2")
    small = plan_layout(SMALL)
    assert small.page_name.startswith("A4 ") and sorted(small.page_mm) == [210.0, 297.0]
    # The board plus strip stays inside the margins.
    x0, y0 = small.board_origin_mm
    assert x0 >= 10 and y0 - 32 >= 10
    assert x0 + 180 <= small.page_mm[0] - 10 and y0 + 140 <= small.page_mm[1] - 10


def test_named_pages_and_orientation() -> None:
    assert plan_layout(SMALL, "letter").page_mm in ((215.9, 279.4), (279.4, 215.9))
    assert plan_layout(SMALL, "Tabloid").page_name.startswith("tabloid ")
    assert plan_layout(SMALL, "A3 portrait").page_mm == (297.0, 420.0)
    assert plan_layout(SMALL, "a3-landscape").page_mm == (420.0, 297.0)
    with pytest.raises(TargetError, match="unknown page"):
        plan_layout(SMALL, "B5")


def test_pdf_mediabox_and_native_image(tmp_path: Path) -> None:
    out = tmp_path / "small.pdf"
    layout = write_target_pdf(SMALL, out, page="A4 portrait")
    pdf = out.read_bytes()
    assert pdf.startswith(b"%PDF-")
    w_mm, h_mm = layout.page_mm
    assert _mediabox_pt(pdf) == pytest.approx([0, 0, w_mm * PT_PER_MM, h_mm * PT_PER_MM], abs=1e-6)
    # The board raster is embedded at its native size (no resampling to the figure dpi)...
    rows, cols = board_raster(SMALL).shape
    assert (cols, rows) == (9 * 400, 7 * 400)
    sizes = re.findall(rb"/Width (\d+)\s*/Height (\d+)", pdf)
    assert sizes == [(str(cols).encode(), str(rows).encode())]
    # ...and painted exactly onto the board rectangle.
    ox, oy = layout.board_origin_mm
    expected = [ox, oy, ox + 180.0, oy + 140.0]
    assert np.array(_image_bbox_pt(pdf)) / PT_PER_MM == pytest.approx(expected, abs=1e-6)


def test_letter_mediabox(tmp_path: Path) -> None:
    out = tmp_path / "tiny.pdf"
    layout = write_target_pdf(TINY, out, page="letter")
    w_mm, h_mm = layout.page_mm
    assert sorted((w_mm, h_mm)) == [215.9, 279.4]
    assert _mediabox_pt(out.read_bytes()) == pytest.approx([0, 0, w_mm * PT_PER_MM, h_mm * PT_PER_MM])


def test_charuco_board_is_drawn_at_exact_scale() -> None:
    spec = load_target(DEFAULT_TARGET)
    dpi = 60.0
    img, layout = _render_gray(spec, "auto", dpi)
    px_per_mm = dpi / 25.4
    assert img.shape == (int(594 * px_per_mm), int(841 * px_per_mm))
    corners, ids, _, _ = cv2.aruco.CharucoDetector(spec.board()).detectBoard(img)
    assert ids is not None and len(ids) >= 110  # of 13 x 9 = 117
    board_mm = spec.corner_points_m()[ids.ravel()] * 1000.0  # x right, y down from the top-left
    uv = corners.reshape(-1, 2).astype(np.float64)
    fits = [np.polyfit(board_mm[:, i], uv[:, i], 1) for i in (0, 1)]
    # Corner spacing: square_size_m * 1000 / 25.4 * dpi px per square, to 0.5 %.
    expected = spec.square_size_m * 1000.0 * px_per_mm
    for slope, _ in fits:
        assert slope * spec.square_size_m * 1000.0 == pytest.approx(expected, rel=5e-3)
    # Board origin: OpenCV pixel centres are at integer coordinates, so page mm x maps to
    # x * px_per_mm - 0.5; the PNG's rows run down from the page top.
    ox = (fits[0][1] + 0.5) / px_per_mm
    oy = layout.page_mm[1] - layout.board_mm[1] - (fits[1][1] + 0.5) / px_per_mm
    assert (ox, oy) == pytest.approx(layout.board_origin_mm, abs=25.4 / dpi)


def test_chessboard_and_scale_bar_at_exact_scale() -> None:
    dpi = 150.0
    img, layout = _render_gray(SMALL, "auto", dpi)
    px_per_mm = dpi / 25.4
    found, corners = cv2.findChessboardCornersSB(img, (8, 6))
    assert found
    grid = corners.reshape(6, 8, 2).astype(np.float64)
    spacing = np.concatenate([np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
                              np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel()])
    assert spacing.mean() == pytest.approx(20.0 * px_per_mm, rel=5e-3)
    # The first inner corner is one square in from the board's top-left outer corner.
    ox = (grid[..., 0].min() + 0.5) / px_per_mm - 20.0
    top = (grid[..., 1].min() + 0.5) / px_per_mm - 20.0
    oy = layout.page_mm[1] - top - layout.board_mm[1]
    assert (ox, oy) == pytest.approx(layout.board_origin_mm, abs=25.4 / dpi)
    # The longest black run below the board is the scale bar: 100 mm long.
    board_bottom_row = round((layout.page_mm[1] - layout.board_origin_mm[1]) * px_per_mm) + 2
    strip = img[board_bottom_row:] < 128
    longest = 0
    for row in strip:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        if edges.size:
            longest = max(longest, int((edges[1::2] - edges[::2]).max()))
    assert longest == pytest.approx(layout.scale_bar_mm * px_per_mm, abs=2)


def test_too_large_board_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "big.pdf"
    with pytest.raises(TargetError) as info:
        write_target_pdf(load_target(DEFAULT_TARGET), out, page="A4")
    err = info.value
    assert err.path == out and "does not fit" in str(err)
    assert "700 x 500 mm" in err.detail and "210 x 297 mm" in err.detail
    assert "larger page" in err.detail and "A1" in err.detail
    assert not out.exists()


def test_existing_output_is_kept_without_force(tmp_path: Path) -> None:
    out = tmp_path / "target.pdf"
    out.write_bytes(b"keep me")
    with pytest.raises(OutputExistsError, match="use --force") as info:
        write_target_pdf(TINY, out)
    assert info.value.path == out and out.read_bytes() == b"keep me"
    write_target_pdf(TINY, out, force=True)
    assert out.read_bytes().startswith(b"%PDF-")
    assert not list(tmp_path.glob(".target.pdf.*")), "temporary file left behind"


def test_output_is_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a.pdf", tmp_path / "b.pdf"
    assert write_target_pdf(TINY, a) == write_target_pdf(TINY, b)
    assert a.read_bytes() == b.read_bytes()
    assert b"CreationDate" not in a.read_bytes()
