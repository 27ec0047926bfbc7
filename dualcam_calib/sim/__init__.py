"""The synthetic rig renderer: captures with ground truth for tests and benchmarks, and board
videos made from them (:mod:`.videos`)."""
