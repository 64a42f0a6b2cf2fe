# Hand-eye result for the wrist-mounted OV5640 (eye-in-hand): the camera frame in the
# tool frame. Written by `graspd calibrate`; this example is a nominal mount:
# 6 cm along tool y, 3 cm behind the tool origin, optical axis along tool z, image x
# along tool x.
setup: eye_in_hand
gripper_T_camera:
  translation_m: [0.0, 0.06, -0.03]
  quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
