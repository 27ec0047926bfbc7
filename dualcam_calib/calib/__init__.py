"""Calibration: detection, bundle adjustment, intrinsics and their analysis, the rig (extrinsics,
joint refinement), SIFT features, the homography fit and R0's construction."""
