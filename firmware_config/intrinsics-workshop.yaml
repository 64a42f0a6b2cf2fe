# The workshop cell's camera (cell-workshop.toml): the OV5640 with a wider M12 lens (~69°
# horizontal field of view, more barrel distortion, principal point off centre) at 640x480,
# in the ROS camera_info format.
image_width: 640
image_height: 480
camera_name: ov5640_wrist_wide
camera_matrix:
  rows: 3
  cols: 3
  data: [468.2, 0.0, 328.4, 0.0, 467.5, 236.9, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1183, 0.0942, 0.00052, -0.00041, -0.0218]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [468.2, 0.0, 328.4, 0.0, 0.0, 467.5, 236.9, 0.0, 0.0, 0.0, 1.0, 0.0]
