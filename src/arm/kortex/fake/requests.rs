//! One request, one reply: the per-call faults (no reply, late reply, error reply,
//! garbage), session creation and checking, and the function uids the fake answers.

use std::io::Write;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread;
use std::time::Instant;

use prost::Message;

use super::fault::take_fault;
use super::gripper::gripper_command;
use super::motion::{abort_motion, execute_action, start_motion};
use super::server::{FakeConn, Shared};
use super::state::{current_pose, stored_actions};
use super::{lock, FakeFault};
use crate::arm::kortex::codec::KortexFrame;
use crate::arm::kortex::proto::{base, common, session, ErrorCodes, SubErrorCodes};
use crate::arm::kortex::uids;

/// What to do with a request once its reply is built.
pub(super) enum Reply {
    Ok(Vec<u8>),
    Err(ErrorCodes, SubErrorCodes, String),
}

pub(super) fn handle_request(req: &KortexFrame, conn: &Arc<FakeConn>, shared: &Arc<Shared>) {
    let uid = req.uid();
    if shared.silent.load(Ordering::SeqCst) {
        log::debug!("fake arm: stalled, not answering {}", uids::uid_name(uid));
        return;
    }
    if take_fault(shared, |f| matches!(f, FakeFault::NoReply { uid: u } if *u == uid)).is_some() {
        log::info!("fake arm: not answering {} (injected)", uids::uid_name(uid));
        return;
    }
    let delay = match take_fault(shared, |f| matches!(f, FakeFault::DelayReply { uid: u, .. } if *u == uid)) {
        Some(FakeFault::DelayReply { delay, .. }) => Some(delay),
        _ => None,
    };
    let malformed = take_fault(shared, |f| matches!(f, FakeFault::MalformedReply { uid: u } if *u == uid)).is_some();
    let injected_error = match take_fault(shared, |f| matches!(f, FakeFault::ErrorReply { uid: u, .. } if *u == uid)) {
        Some(FakeFault::ErrorReply { code, sub_code, text, .. }) => Some(Reply::Err(code, sub_code, text)),
        _ => None,
    };

    let session = conn.session.load(Ordering::SeqCst);
    let mut after: Option<Box<dyn FnOnce() + Send>> = None;
    let reply = if let Some(r) = injected_error {
        r
    } else if uid == uids::CREATE_SESSION {
        create_session(req, conn, shared)
    } else if session == 0 || req.message_info.session_id != session {
        Reply::Err(
            ErrorCodes::ErrorProtocolServer,
            SubErrorCodes::InvalidSession,
            "no valid session on this connection".into(),
        )
    } else {
        serve(req, conn, shared, &mut after)
    };

    let session = conn.session.load(Ordering::SeqCst);
    let frame = match reply {
        Reply::Ok(payload) => KortexFrame::response_to(req, session, payload),
        Reply::Err(code, sub, text) => KortexFrame::error_response_to(req, session, code as u8, sub as u16, &text),
    };
    let send = {
        let conn = conn.clone();
        move || {
            if malformed {
                let _ = lock(&conn.writer).write_all(b"\x00garbage, not a Kortex frame\x00");
            } else {
                conn.send(&frame);
            }
            if uid == uids::CLOSE_SESSION {
                conn.session.store(0, Ordering::SeqCst);
            }
            if let Some(f) = after {
                f();
            }
        }
    };
    match delay {
        Some(d) => {
            let _ = thread::Builder::new().name("fake-arm-delay".into()).spawn(move || {
                thread::sleep(d);
                send();
            });
        }
        None => send(),
    }
}

fn create_session(req: &KortexFrame, conn: &FakeConn, shared: &Shared) -> Reply {
    let info = match session::CreateSessionInfo::decode(&req.payload[..]) {
        Ok(i) => i,
        Err(e) => return Reply::Err(ErrorCodes::ErrorProtocolServer, SubErrorCodes::PayloadDecodingErr, e.to_string()),
    };
    if info.username != shared.cfg.username {
        return Reply::Err(
            ErrorCodes::ErrorDevice,
            SubErrorCodes::UserNotFound,
            format!("no user {:?}", info.username),
        );
    }
    if info.password != shared.cfg.password {
        return Reply::Err(ErrorCodes::ErrorDevice, SubErrorCodes::InvalidPassword, "wrong password".into());
    }
    // Non-zero, increasing session ids; 0 means "no session".
    let mut id = shared.next_session.fetch_add(1, Ordering::SeqCst).wrapping_add(1);
    if id == 0 {
        id = shared.next_session.fetch_add(1, Ordering::SeqCst).wrapping_add(1);
    }
    conn.session.store(id, Ordering::SeqCst);
    shared.sessions_created.fetch_add(1, Ordering::SeqCst);
    log::info!("fake arm: session {id} for {:?} on connection {}", info.username, conn.index);
    Reply::Ok(Vec::new())
}

fn decode<M: Message + Default>(req: &KortexFrame) -> Result<M, Reply> {
    M::decode(&req.payload[..])
        .map_err(|e| Reply::Err(ErrorCodes::ErrorProtocolServer, SubErrorCodes::PayloadDecodingErr, e.to_string()))
}

fn serve(
    req: &KortexFrame,
    conn: &Arc<FakeConn>,
    shared: &Arc<Shared>,
    after: &mut Option<Box<dyn FnOnce() + Send>>,
) -> Reply {
    let r = match req.uid() {
        uids::CLOSE_SESSION | uids::KEEP_ALIVE => Ok(Vec::new()),
        uids::ON_NOTIFICATION_ACTION_TOPIC => {
            let id = shared.next_handle.fetch_add(1, Ordering::SeqCst) + 1;
            lock(&conn.action_handles).push(id as u16);
            Ok(common::NotificationHandle { identifier: id }.encode_to_vec())
        }
        uids::UNSUBSCRIBE => decode::<common::NotificationHandle>(req).and_then(|h| {
            let mut hs = lock(&conn.action_handles);
            match hs.iter().position(|x| u32::from(*x) == h.identifier) {
                Some(i) => {
                    hs.remove(i);
                    Ok(Vec::new())
                }
                None => Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::EntityNotFound,
                    format!("no subscription {}", h.identifier),
                )),
            }
        }),
        uids::EXECUTE_ACTION => decode::<base::Action>(req).and_then(|a| execute_action(&a, conn, shared, after)),
        uids::EXECUTE_ACTION_FROM_REFERENCE => decode::<base::ActionHandle>(req).and_then(|h| {
            let stored = stored_actions();
            let Some(action) = stored.iter().find(|a| a.handle.map(|x| x.identifier) == Some(h.identifier)) else {
                return Err(Reply::Err(
                    ErrorCodes::ErrorDevice,
                    SubErrorCodes::EntityNotFound,
                    format!("no action {}", h.identifier),
                ));
            };
            let handle = action.handle.unwrap_or_default();
            // Joint actions are simulated as a move to the home pose for any stored action.
            let duration = shared.cfg.home_duration.mul_f64(shared.cfg.time_scale);
            start_motion(shared.cfg.home_pose, duration, handle, conn, shared, after)
        }),
        uids::READ_ALL_ACTIONS => decode::<base::RequestedActionType>(req).map(|t| {
            let list: Vec<_> = stored_actions()
                .into_iter()
                .filter(|a| t.action_type == 0 || a.handle.map(|h| h.action_type) == Some(t.action_type))
                .collect();
            base::ActionList { action_list: list }.encode_to_vec()
        }),
        uids::SEND_GRIPPER_COMMAND => decode::<base::GripperCommand>(req).and_then(|c| gripper_command(&c, shared)),
        uids::GET_MEASURED_GRIPPER_MOVEMENT => {
            let v = lock(&shared.sim).gripper.at(Instant::now());
            Ok(base::Gripper { finger: vec![base::Finger { finger_identifier: 1, value: v }] }.encode_to_vec())
        }
        uids::GET_MEASURED_CARTESIAN_POSE => {
            let sim = lock(&shared.sim);
            Ok(current_pose(&sim, Instant::now()).encode_to_vec())
        }
        uids::GET_ARM_STATE => {
            let state = lock(&shared.sim).state;
            Ok(base::ArmStateInformation { active_state: state, connection: None }.encode_to_vec())
        }
        uids::STOP | uids::STOP_ACTION => {
            abort_motion(shared, SubErrorCodes::ControlManualStop);
            Ok(Vec::new())
        }
        uids::APPLY_EMERGENCY_STOP => {
            abort_motion(shared, SubErrorCodes::RobotInEmergencyStop);
            lock(&shared.sim).state = common::ArmState::ArmstateInFault as i32;
            Ok(Vec::new())
        }
        uids::CLEAR_FAULTS => {
            lock(&shared.sim).state = common::ArmState::ArmstateServoingReady as i32;
            Ok(Vec::new())
        }
        uid => {
            let sub = match uids::service_of(uid) {
                uids::SERVICE_SESSION | uids::SERVICE_BASE => SubErrorCodes::UnsupportedMethod,
                _ => SubErrorCodes::UnsupportedService,
            };
            Err(Reply::Err(ErrorCodes::ErrorProtocolServer, sub, format!("function uid {uid:#x} is not supported")))
        }
    };
    match r {
        Ok(payload) => Reply::Ok(payload),
        Err(reply) => reply,
    }
}

#[cfg(test)]
mod tests {
    use std::net::TcpStream;
    use std::time::Duration;

    use super::super::{raw_call, FakeArmConfig, FakeKortexServer};
    use super::*;

    #[test]
    fn speaks_the_documented_session_flow_and_errors() {
        let fake = FakeKortexServer::start_local(FakeArmConfig::default()).unwrap();
        let mut s = TcpStream::connect(fake.addr()).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        // A call without a session is refused.
        let r = raw_call(&mut s, 0, 1, uids::GET_ARM_STATE, vec![]);
        assert_eq!((r.frame_info.error_code, r.frame_info.sub_error_code), (1, SubErrorCodes::InvalidSession as u16));
        // Wrong password.
        let bad =
            session::CreateSessionInfo { username: "admin".into(), password: "nope".into(), ..Default::default() };
        let r = raw_call(&mut s, 0, 2, uids::CREATE_SESSION, bad.encode_to_vec());
        assert_eq!(r.frame_info.sub_error_code, SubErrorCodes::InvalidPassword as u16);
        // Good session: the id is in the reply's upper message_info bits.
        let good =
            session::CreateSessionInfo { username: "admin".into(), password: "admin".into(), ..Default::default() };
        let r = raw_call(&mut s, 0, 3, uids::CREATE_SESSION, good.encode_to_vec());
        assert!(!r.is_error());
        let sid = r.message_info.session_id;
        assert_ne!(sid, 0);
        assert_eq!(r.message_info.message_id, 3);
        assert_eq!(r.service_info.to_word(), 0x1001_0001);
        // Unknown uids get the doc's error reply.
        let r = raw_call(&mut s, sid, 4, 0x2002a, vec![]);
        assert_eq!(
            (r.frame_info.error_code, r.frame_info.sub_error_code),
            (1, SubErrorCodes::UnsupportedMethod as u16)
        );
        let r = raw_call(&mut s, sid, 5, 0x170001, vec![]);
        assert_eq!(r.frame_info.sub_error_code, SubErrorCodes::UnsupportedService as u16);
        assert_eq!(fake.frames().len(), 5);
        assert_eq!(fake.sessions_created(), 1);
    }
}
