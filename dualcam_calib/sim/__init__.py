"""The synthetic rig renderer: captures with ground truth for tests and benchmarks."""
