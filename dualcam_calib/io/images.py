"""Reading capture images: one decoder for every stage, raw sensor pixels as 8-bit grey.

* EXIF orientation is ignored (``IMREAD_IGNORE_ORIENTATION``): a calibration describes the
  sensor's pixel grid, and the header size check (PIL reads the stored size) must agree with
  the decoded array. A phone that rotates on display would otherwise hand us a transposed image.
* 16-bit PNGs are scaled by the bit depth their values actually use (10, 12, 14 or 16 bits),
  not by 256: a 12-bit sensor written into a 16-bit file (values up to 4095) would otherwise
  come out nearly black.
* Colour images are converted to grey with OpenCV's weights.

Unreadable files raise :class:`~..errors.CaptureError` naming the file; the caller decides
whether that frame is skipped (board views, scene pairs) or the command fails.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import CaptureError

_FLAGS = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR | cv2.IMREAD_IGNORE_ORIENTATION


def missing_image(path: str | Path) -> CaptureError:
    """The error for an image that is not there: a dangling symlink says where it points."""
    if Path(path).is_symlink():
        return CaptureError(f"unreadable image (a link to {os.readlink(path)}, which does not exist)",
                            path)
    return CaptureError("image not found", path)


def read_bytes(path: str | Path) -> bytes:
    """The file's bytes; a missing or unreadable file is a CaptureError naming it."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise missing_image(path) from None
    except OSError as exc:
        raise CaptureError(f"cannot read image ({exc.strerror or exc.__class__.__name__})",
                           path) from None


def to_grey8(image: np.ndarray) -> np.ndarray:
    """A decoded image (grey or BGR(A), 8 or 16 bit) as 8-bit grey."""
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        top = int(image.max()) if image.size else 0
        bits = max(8, top.bit_length())  # the depth the values use: 4095 -> 12 bits
        return (image >> (bits - 8)).astype(np.uint8)
    f = image.astype(np.float64)  # float or other integer types: scale by the range used
    top = float(np.nanmax(f)) if f.size else 0.0
    scale = 255.0 / top if top > 1.0 else 255.0
    return np.clip(np.nan_to_num(f) * scale, 0, 255).astype(np.uint8)


def decode_grey(data: bytes, path: str | Path) -> np.ndarray:
    """Image bytes as 8-bit grey (see the module docstring); CaptureError naming ``path``."""
    if not data:
        raise CaptureError("unreadable image (empty file)", path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), _FLAGS)
    if image is None or image.size == 0:
        raise CaptureError("unreadable image (cannot decode)", path)
    return to_grey8(image)


def read_grey(path: str | Path) -> np.ndarray:
    """An image file as 8-bit grey of its raw pixels; CaptureError naming ``path``."""
    return decode_grey(read_bytes(path), path)


def read_colour(path: str | Path) -> np.ndarray | None:
    """An image file as 8-bit BGR for figures (orientation ignored); None when unreadable."""
    try:
        data = read_bytes(path)
    except CaptureError:
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), _FLAGS) if data else None
    if image is None:
        return None
    if image.dtype != np.uint8:
        grey = to_grey8(image)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image[:, :, :3]
