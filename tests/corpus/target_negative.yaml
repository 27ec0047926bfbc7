type: charuco
squares_x: 14
squares_y: 10
square_size_m: -0.05
marker_size_m: -0.037
dictionary: DICT_5X5_250
