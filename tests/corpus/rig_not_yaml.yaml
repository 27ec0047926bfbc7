name: dualcam-sim
target: {type: charuco, squares_x: 14
  cameras: [narrow
