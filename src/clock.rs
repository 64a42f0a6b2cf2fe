//! The one clock graspd compares times on.
//!
//! CLOCK_MONOTONIC is what V4L2 (UVC, vivid) stamps frames with, what gpiocdev stamps button
//! edges with (`EventClock::Monotonic`), and what arm feedback is timed against, so a frame's
//! timestamp and a button press can be compared directly.

use std::time::Duration;

/// CLOCK_MONOTONIC now.
pub fn monotonic_now() -> Duration {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}
