type: charuco
squares_x: 14
squares_y: 10
square_size_m: 50
marker_size_m: 37
dictionary: DICT_5X5_250
