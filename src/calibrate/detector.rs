//! The calibration-target detector: the hardware-free boundary of the collect loop
//! ([`TargetDetector`]), implemented by libapriltag and by a scripted fake for tests.

use std::collections::VecDeque;

use image::GrayImage;

use super::{AprilTagDetector, CollectError, TagDetection};

/// The calibration-target detector (the hardware-free boundary of the loop).
pub trait TargetDetector {
    /// All tags in a grey image.
    fn detect(&mut self, grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError>;
    fn describe(&self) -> String;
}

impl TargetDetector for AprilTagDetector {
    fn detect(&mut self, grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError> {
        self.detect_grey(grey)
    }
    fn describe(&self) -> String {
        format!("libapriltag {}", self.config().family.name())
    }
}

/// Scripted detector for tests of the loop: each call returns the next list.
pub struct FakeTargetDetector {
    script: VecDeque<Vec<TagDetection>>,
    pub calls: usize,
}

impl FakeTargetDetector {
    pub fn new(script: impl IntoIterator<Item = Vec<TagDetection>>) -> Self {
        FakeTargetDetector { script: script.into_iter().collect(), calls: 0 }
    }
}

impl TargetDetector for FakeTargetDetector {
    fn detect(&mut self, _grey: &GrayImage) -> Result<Vec<TagDetection>, CollectError> {
        self.calls += 1;
        self.script
            .pop_front()
            .ok_or_else(|| CollectError::AprilTag(format!("fake detector: script exhausted at call {}", self.calls)))
    }
    fn describe(&self) -> String {
        "fake detector".into()
    }
}
