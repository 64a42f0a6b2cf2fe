# A ROS camera_info calibration file (camera_calibration_parsers format), RealSense-like
# D435 colour camera at 1280x720 with mild plumb-bob distortion.
image_width: 1280
image_height: 720
camera_name: d435_color
camera_matrix:
  rows: 3
  cols: 3
  data: [912.35, 0.0, 641.82, 0.0, 911.27, 363.44, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.1283, -0.2641, 0.00071, -0.00042, 0.1017]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [912.35, 0.0, 641.82, 0.0, 0.0, 911.27, 363.44, 0.0, 0.0, 0.0, 1.0, 0.0]
