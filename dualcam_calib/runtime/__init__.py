"""The detector runtime: calib.yaml, the narrow-to-wide mapping and the fusion rule (numpy only).

    from dualcam_calib.runtime import RigCalibration, InputError, NARROW

    rig = RigCalibration.load("calib.yaml")               # SchemaError: a bad file
    fused = rig.fuse(narrow_boxes, wide_boxes)            # InputError: bad boxes
    from_narrow = fused.boxes[fused.source == NARROW]     # FusionResult.source: NARROW or WIDE

Arrays go in as anything :func:`numpy.asarray` takes (``numpy.typing.ArrayLike``); mapped
points and boxes come out as float64 arrays. Every error is a :class:`DualcamError` with a
one-line message: :class:`InputError` for the arguments, :class:`SchemaError` for the file.
A point or box with no wide pixel maps to a row of NaN, which :meth:`RigCalibration.fuse`
leaves out (``dropped_unmappable``); a non-finite point maps to NaN too, a non-finite box is
refused.

The same runtime in C++17 is one header, ``cpp/dualcam_runtime.hpp`` (standard library only):
compile with ``-I`` :func:`cpp_include_dir`.
"""

from pathlib import Path

from ..errors import DualcamError, InputError, SchemaError
from .fusion import NARROW, WIDE, FusionResult
from .rig import RigCalibration

__all__ = ["NARROW", "WIDE", "DualcamError", "FusionResult", "InputError", "RigCalibration", "SchemaError",
           "cpp_include_dir"]


def cpp_include_dir() -> str:
    """The folder of ``dualcam_runtime.hpp``, the C++ runtime (as ``numpy.get_include()``)."""
    return str(Path(__file__).resolve().parent / "cpp")
