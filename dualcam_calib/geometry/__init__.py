"""Geometry: the camera model and pixel convention, poses, homographies, polygons, boxes.

numpy only; imports nothing else from the package but :mod:`dualcam_calib.errors`.
"""
