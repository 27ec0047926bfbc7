"""The capture page's previews: a small JPEG of a camera's newest frame with the guidance drawn on it.

On the image, where the person holding the board looks: the corners found now (green when the
board is still and sharp, orange otherwise), every view kept so far as faint marks (as OpenCV's
interactive calibration draws them), the image-corner blocks without observations outlined (the
2 x 2 cells of the calibration's coverage grid the corner hint names), on the narrow camera the
distance band (the board's outline at the near and the far end of the distances at which it is
seen whole), and a green frame with "KEPT" for a while after a view was kept. ``mirror`` flips
the image left to right (the holder's view, as a mirror shows it); the words are drawn after.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import CaptureError

#: BGR colours: all bright on the grey frames (the page's own text is held to WCAG AA)
STILL, OTHER, MARKS, MISSING, BAND, KEPT = ((80, 220, 80), (0, 165, 255), (120, 255, 120),
                                            (0, 215, 255), (255, 200, 80), (60, 210, 60))
_BLOCKS = {"top-left": (0, 0), "top-right": (0, 1), "bottom-left": (1, 0), "bottom-right": (1, 1)}


@dataclass(frozen=True)
class PreviewGuide:
    """What to draw beside the frame itself: ``missing`` image-corner blocks (image directions,
    :func:`~dualcam_calib.pipeline.hints.empty_corners`) of the ``grid`` (rows, cols);
    ``band``: the distance band's near and far ends (m), or None; ``kept``: the flash is on;
    ``still``: the board now is still and sharp."""

    missing: tuple[str, ...] = ()
    grid: tuple[int, int] = (9, 16)
    band: tuple[float, float] | None = None
    board_aspect: float = 1.0  # board width / height
    kept: bool = False
    still: bool = False
    mirror: bool = False


class PreviewPainter:
    """One camera's previews, with the faint marks of its kept views kept as a layer (drawn
    once per view, not once per frame). Thread-safe: an undo may reset the views mid-frame."""

    def __init__(self, width: int = 640, quality: int = 70) -> None:
        self.width, self.quality = width, quality
        self._lock = threading.Lock()
        self._marks: np.ndarray | None = None
        self._scale = 1.0
        self._views: list[np.ndarray] = []

    def _layer(self, shape: tuple[int, int]) -> np.ndarray:
        if self._marks is None or self._marks.shape[:2] != shape:
            self._marks = np.zeros((*shape, 3), np.uint8)
            for pts in self._views:
                self._draw_marks(pts)
        return self._marks

    def _draw_marks(self, points: np.ndarray) -> None:
        for x, y in np.asarray(points, dtype=np.float64) * self._scale:
            cv2.circle(self._marks, (round(float(x)), round(float(y))), 2, MARKS, -1, cv2.LINE_AA)

    def set_views(self, views: Sequence[np.ndarray]) -> None:
        """The pixels of every view kept so far (after an undo: the ones left)."""
        with self._lock:
            self._views = [np.asarray(v, dtype=np.float64) for v in views]
            self._marks = None

    def add_view(self, points: np.ndarray) -> None:
        with self._lock:
            self._views.append(np.asarray(points, dtype=np.float64))
            if self._marks is not None:
                self._draw_marks(self._views[-1])

    def draw(self, grey: np.ndarray | None, points: np.ndarray, guide: PreviewGuide) -> bytes:
        """The preview JPEG of ``grey`` (None: a black frame) with ``points`` (N, 2), the
        corners found now, and ``guide``."""
        if grey is None:
            grey = np.zeros((360, 640), np.uint8)
        self._scale = scale = self.width / grey.shape[1]
        h = max(1, round(grey.shape[0] * scale))
        small = cv2.resize(grey, (self.width, h), interpolation=cv2.INTER_AREA)
        img = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
        with self._lock:
            img = cv2.addWeighted(img, 1.0, self._layer((h, self.width)), 0.45, 0)
        rows, cols = guide.grid
        bw, bh = 2 * self.width / cols, 2 * h / rows
        for name in guide.missing:
            r, c = _BLOCKS[name]
            x0, y0 = (self.width - bw) * c, (h - bh) * r
            _dashed_rect(img, (x0 + 2, y0 + 2), (x0 + bw - 3, y0 + bh - 3), MISSING, 3)
        band = []
        if guide.band is not None:
            fit = min(self.width / guide.board_aspect, h)  # the board's height when it fills the image
            for frac, metres in zip((0.8, 0.4), guide.band, strict=True):
                # the board at the near end fills 80 % of the image, at the far end 40 %
                rh, rw = frac * fit, frac * fit * guide.board_aspect
                x0, y0 = (self.width - rw) / 2, (h - rh) / 2
                _dashed_rect(img, (x0, y0), (x0 + rw, y0 + rh), BAND, 2)
                band.append((f"{metres:.1f} m", (round(x0) + 6, round(y0) + 26)))
        colour = STILL if guide.still else OTHER
        for x, y in np.asarray(points, dtype=np.float64) * scale:
            cv2.circle(img, (round(float(x)), round(float(y))), 3, colour, -1, cv2.LINE_AA)
        if guide.kept:
            cv2.rectangle(img, (3, 3), (self.width - 4, h - 4), KEPT, 8)
        if guide.mirror:
            img = cv2.flip(img, 1)
        # words last, so that a mirrored image still reads left to right
        for text, org in band:  # the rectangles are centred: their corners stay put when mirrored
            _label(img, text, org, BAND)
        if guide.kept:
            _label(img, "KEPT", (16, 40), KEPT, 1.2)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise CaptureError("could not encode a preview image")
        return buf.tobytes()


def _dashed_rect(img: np.ndarray, p0: tuple[float, float], p1: tuple[float, float],
                 colour: tuple[int, int, int], thickness: int, dash: int = 14) -> None:
    (x0, y0), (x1, y1) = p0, p1
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        a, b = np.array(a), np.array(b)
        n = max(1, int(np.linalg.norm(b - a) // dash))
        for k in range(0, n, 2):
            s, e = a + (b - a) * k / n, a + (b - a) * min(k + 1, n) / n
            cv2.line(img, (round(s[0]), round(s[1])), (round(e[0]), round(e[1])), colour, thickness,
                     cv2.LINE_AA)


def _label(img: np.ndarray, text: str, org: tuple[int, int], colour: tuple[int, int, int],
           scale: float = 0.8) -> None:
    """Text on a dark box (readable on any frame)."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 2)
    x, y = org
    cv2.rectangle(img, (x - 4, y - th - 6), (x + tw + 4, y + base + 2), (0, 0, 0), -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 2, cv2.LINE_AA)
