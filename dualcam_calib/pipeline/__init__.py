"""Stages in order over a capture: calibrate (and write its outputs), validate, compare."""
