"""dualcam-calib: calibration, narrow-to-wide homography and box fusion for a two-camera rig."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dualcam-calib")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
