"""Every figure and HTML page (calibration, validation, diff), rendered from plain metrics data."""
