# OV5640 (USB module, M12 lens, ~60° horizontal field of view) at 640x480, in the ROS
# camera_info format written by camera_calibration. Replace with your camera's own
# calibration at the size configured in [camera]; graspd refuses a size mismatch.
image_width: 640
image_height: 480
camera_name: ov5640_wrist
camera_matrix:
  rows: 3
  cols: 3
  data: [554.3, 0.0, 319.6, 0.0, 553.8, 241.2, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.0412, 0.0871, 0.00031, -0.00027, -0.0395]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [554.3, 0.0, 319.6, 0.0, 0.0, 553.8, 241.2, 0.0, 0.0, 0.0, 1.0, 0.0]
