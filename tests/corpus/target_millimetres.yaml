type: charuco
squares_x: 14
squares_y: 10
square_size_m: 50000000.0
marker_size_m: 37000000.0
dictionary: DICT_5X5_250
