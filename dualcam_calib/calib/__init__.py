"""Calibration: detection, bundle adjustment, intrinsics and their analysis, the rig (extrinsics,
joint refinement), SIFT features, the pair homography fit, the rig-mapping stage (the homography
written for a depth range, its uncertainty, R0's construction) and held-out measurements."""
