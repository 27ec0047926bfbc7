# Default target of the DualCam rig: ChArUco, 14 x 10 squares of 50 mm, 37 mm markers.
# Printed size 700 x 500 mm (A1 landscape fits with a margin).
type: charuco
squares_x: 14
squares_y: 10
square_size_m: 0.05
marker_size_m: 0.037
dictionary: DICT_5X5_250
