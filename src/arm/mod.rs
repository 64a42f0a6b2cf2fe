//! Stage 4: the arm and gripper over Kinova's Kortex protocol, behind a safety envelope.
pub mod kortex;
