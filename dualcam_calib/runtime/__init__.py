"""The detector runtime: calib.yaml, the narrow-to-wide mapping and the fusion rule (numpy only).

    from dualcam_calib.runtime import RigCalibration

The same runtime in C++17 is one header, ``cpp/dualcam_runtime.hpp`` (standard library only):
compile with ``-I`` :func:`cpp_include_dir`.
"""

from pathlib import Path

from .rig import RigCalibration

__all__ = ["RigCalibration", "cpp_include_dir"]


def cpp_include_dir() -> str:
    """The folder of ``dualcam_runtime.hpp``, the C++ runtime (as ``numpy.get_include()``)."""
    return str(Path(__file__).resolve().parent / "cpp")
