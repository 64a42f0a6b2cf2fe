//! Stage 3: pixel grasp → base-frame arm pose (intrinsics, hand-eye calibration).
