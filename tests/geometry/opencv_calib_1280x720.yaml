%YAML:1.0
---
calibration_time: "Sat Dec 12 09:00:00 2026"
image_width: 1280
image_height: 720
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 9.1235000000000000e+02, 0., 6.4182000000000005e+02, 0.,
       9.1127000000000000e+02, 3.6344000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 1.2830000000000000e-01, -2.6410000000000000e-01,
       7.1000000000000002e-04, -4.2000000000000002e-04,
       1.0170000000000000e-01 ]
avg_reprojection_error: 2.1e-01
