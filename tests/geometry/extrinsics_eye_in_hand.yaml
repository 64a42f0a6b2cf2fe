# Hand-written: wrist camera 6 cm along tool y and 3 cm up tool z, optical axis along tool z,
# image x along tool x (translation + quaternion form).
setup: eye_in_hand
gripper_T_camera:
  translation_m: [0.0, 0.06, -0.03]
  quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
