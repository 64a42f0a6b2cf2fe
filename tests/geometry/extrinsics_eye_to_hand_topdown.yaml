# Hand-written: a camera 1 m above the base origin plane at (0.5, 0), looking straight down.
# Camera x -> base -y, camera y -> base -x, camera z (optical axis) -> base -z.
setup: eye_to_hand
base_T_camera:
  - [ 0.0, -1.0,  0.0, 0.5]
  - [-1.0,  0.0,  0.0, 0.0]
  - [ 0.0,  0.0, -1.0, 1.0]
  - [ 0.0,  0.0,  0.0, 1.0]
