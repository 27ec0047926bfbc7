"""Exports of a calibration (OpenCV, ROS, Kalibr), YOLO dataset tools, printable targets."""
