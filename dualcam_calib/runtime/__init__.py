"""The detector runtime: calib.yaml, the narrow-to-wide mapping and the fusion rule (numpy only).

    from dualcam_calib.runtime import RigCalibration
"""

from .rig import RigCalibration

__all__ = ["RigCalibration"]
