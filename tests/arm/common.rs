//! Shared helpers for the arm integration tests (loopback only).
#![allow(dead_code)]

use graspd::arm::kortex::fake::{FakeArmConfig, FakeKortexServer, RecordedFrame};
use graspd::arm::kortex::uids;
use graspd::arm::{ArmCredentials, ArmSettings, KortexClient};

/// A fake arm that runs its simulated motions 50x faster than real time.
pub fn fast_fake() -> FakeKortexServer {
    fake_with(FakeArmConfig { time_scale: 0.02, ..FakeArmConfig::default() })
}

pub fn fake_with(cfg: FakeArmConfig) -> FakeKortexServer {
    FakeKortexServer::start_local(cfg).expect("fake arm starts on loopback")
}

pub fn creds() -> ArmCredentials {
    ArmCredentials { username: "admin".into(), password: "admin".into() }
}

/// Settings pointing at the fake, with timeouts generous enough for a loaded CI box.
pub fn settings_for(fake: &FakeKortexServer) -> ArmSettings {
    ArmSettings {
        address: "127.0.0.1".into(),
        port: fake.addr().port(),
        call_timeout_ms: 3000,
        move_timeout_s: 10.0,
        ..ArmSettings::default()
    }
}

pub fn client(fake: &FakeKortexServer) -> KortexClient {
    KortexClient::connect(settings_for(fake).kortex_config(&creds())).expect("client connects to the fake")
}

/// Request uids of one connection, without KeepAlives, with runs of the same
/// polling call (GetMeasuredGripperMovement) collapsed into one.
pub fn call_sequence(frames: &[RecordedFrame], connection: usize) -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for f in frames.iter().filter(|f| f.connection == connection && f.uid() != uids::KEEP_ALIVE) {
        let name = uids::uid_name(f.uid());
        if name == "GetMeasuredGripperMovement" && out.last() == Some(&name) {
            continue;
        }
        out.push(name);
    }
    out
}

pub fn count_uid(frames: &[RecordedFrame], uid: u32) -> usize {
    frames.iter().filter(|f| f.uid() == uid).count()
}
