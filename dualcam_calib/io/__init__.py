"""Input and output: the capture layout, target specs, image reading, atomic files, video."""
