//! Stage 1: frames from the camera (V4L2) or from a recording.
