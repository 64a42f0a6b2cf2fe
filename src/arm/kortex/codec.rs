//! Kortex TCP framing and the four header words (kortex-wire.md §1.2, §2).
//!
//! On the stream: 8-byte magic, u32 big-endian length N, then N bytes of a
//! serialized `Kinova.Api.Frame`. The header words are protobuf `fixed32`
//! values whose bit layouts are decoded into the typed structs below.

use std::io::{self, Read};

use prost::Message;
use thiserror::Error;

use super::proto::{ErrorMsg, FrameMsg, HeaderMsg};

/// BEL "xEtRoK" BEL.
pub const MAGIC: [u8; 8] = [0x07, 0x78, 0x45, 0x74, 0x52, 0x6f, 0x4b, 0x07];
/// Magic + big-endian length.
pub const PREFIX_LEN: usize = 12;
/// Largest serialized Frame we accept or send (the C++ client's 16 MiB).
pub const MAX_FRAME_LEN: usize = 16 * 1024 * 1024;
/// `payload_info` holds the payload length in 24 bits.
pub const MAX_PAYLOAD_LEN: usize = 0x00FF_FFFF;
/// The only header and service version of Kortex 2.6.0.
pub const HEADER_VERSION: u8 = 1;
pub const SERVICE_VERSION: u8 = 1;

#[derive(Debug, Error)]
pub enum CodecError {
    #[error("bad frame magic {found:02x?}: the stream is out of sync or this is not a Kortex port")]
    BadMagic { found: [u8; 8] },
    #[error("frame length 0 is not valid (a Kortex frame always carries a header)")]
    EmptyFrame,
    #[error("frame length {len} exceeds the {MAX_FRAME_LEN}-byte limit")]
    FrameTooLarge { len: usize },
    #[error("frame length {len} exceeds this reader's {limit}-byte limit")]
    FrameOverLimit { len: usize, limit: usize },
    #[error("payload of {len} bytes does not fit the 24-bit payload_info field")]
    PayloadTooLarge { len: usize },
    #[error("frame is not valid protobuf: {0}")]
    Protobuf(#[from] prost::DecodeError),
    #[error("frame has no header")]
    MissingHeader,
    #[error("header version {0} is not supported (expected {HEADER_VERSION})")]
    UnsupportedHeaderVersion(u8),
    #[error("payload_info says {declared} bytes but the payload has {actual}")]
    PayloadLengthMismatch { declared: usize, actual: usize },
    #[error("connection closed by peer")]
    Closed,
    #[error("stream ended inside a frame ({got} of {expected} bytes)")]
    Truncated { expected: usize, got: usize },
    #[error("i/o error on the Kortex stream: {0}")]
    Io(#[from] io::Error),
}

/// `Frame.header.frame_info` frame types (§2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum FrameType {
    Request = 1,
    Raw = 2,
    Response = 3,
    Notification = 5,
    Ping = 7,
    Pong = 8,
}

impl FrameType {
    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::Request,
            2 => Self::Raw,
            3 => Self::Response,
            5 => Self::Notification,
            7 => Self::Ping,
            8 => Self::Pong,
            _ => return None,
        })
    }
}

/// frame_info: version 31..28, type 27..24, device 23..16, error 15..12, sub-error 11..0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameInfo {
    pub version: u8,
    pub frame_type: u8,
    pub device_id: u8,
    pub error_code: u8,
    pub sub_error_code: u16,
}

impl FrameInfo {
    pub fn new(frame_type: FrameType) -> Self {
        Self { version: HEADER_VERSION, frame_type: frame_type as u8, ..Self::default() }
    }
    pub fn to_word(self) -> u32 {
        (u32::from(self.version & 0xF) << 28)
            | (u32::from(self.frame_type & 0xF) << 24)
            | (u32::from(self.device_id) << 16)
            | (u32::from(self.error_code & 0xF) << 12)
            | u32::from(self.sub_error_code & 0x0FFF)
    }
    pub fn from_word(w: u32) -> Self {
        Self {
            version: (w >> 28) as u8,
            frame_type: ((w >> 24) & 0xF) as u8,
            device_id: ((w >> 16) & 0xFF) as u8,
            error_code: ((w >> 12) & 0xF) as u8,
            sub_error_code: (w & 0x0FFF) as u16,
        }
    }
}

/// message_info: session id 31..16, message id (or notification handle) 15..0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MessageInfo {
    pub session_id: u16,
    pub message_id: u16,
}

impl MessageInfo {
    pub fn to_word(self) -> u32 {
        (u32::from(self.session_id) << 16) | u32::from(self.message_id)
    }
    pub fn from_word(w: u32) -> Self {
        Self { session_id: (w >> 16) as u16, message_id: (w & 0xFFFF) as u16 }
    }
}

/// service_info: service version 31..28, function uid 27..0 (service id 27..16, rpc id 15..0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServiceInfo {
    pub version: u8,
    pub uid: u32,
}

impl ServiceInfo {
    pub fn new(uid: u32) -> Self {
        Self { version: SERVICE_VERSION, uid: uid & 0x0FFF_FFFF }
    }
    pub fn service_id(self) -> u16 {
        ((self.uid >> 16) & 0x0FFF) as u16
    }
    pub fn function_id(self) -> u16 {
        (self.uid & 0xFFFF) as u16
    }
    pub fn to_word(self) -> u32 {
        (u32::from(self.version & 0xF) << 28) | (self.uid & 0x0FFF_FFFF)
    }
    pub fn from_word(w: u32) -> Self {
        Self { version: (w >> 28) as u8, uid: w & 0x0FFF_FFFF }
    }
}

/// One decoded Kortex frame: typed header words plus the raw payload bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KortexFrame {
    pub frame_info: FrameInfo,
    pub message_info: MessageInfo,
    pub service_info: ServiceInfo,
    pub payload: Vec<u8>,
}

impl KortexFrame {
    /// A client request (device 0 = the base itself).
    pub fn request(session_id: u16, message_id: u16, uid: u32, payload: Vec<u8>) -> Self {
        Self {
            frame_info: FrameInfo::new(FrameType::Request),
            message_info: MessageInfo { session_id, message_id },
            service_info: ServiceInfo::new(uid),
            payload,
        }
    }

    /// A server reply to `req`, echoing its service_info and message id (§8).
    pub fn response_to(req: &KortexFrame, session_id: u16, payload: Vec<u8>) -> Self {
        Self {
            frame_info: FrameInfo::new(FrameType::Response),
            message_info: MessageInfo { session_id, message_id: req.message_info.message_id },
            service_info: req.service_info,
            payload,
        }
    }

    /// An error reply (§2.5): type 3, error nibble + sub-code in frame_info and an `Error` payload.
    pub fn error_response_to(req: &KortexFrame, session_id: u16, code: u8, sub_code: u16, text: &str) -> Self {
        let err = ErrorMsg {
            error_code: i32::from(code),
            error_sub_code: u32::from(sub_code),
            error_sub_string: text.to_owned(),
        };
        let mut f = Self::response_to(req, session_id, err.encode_to_vec());
        f.frame_info.error_code = code;
        f.frame_info.sub_error_code = sub_code;
        f
    }

    /// A topic notification: the low 16 bits of message_info carry the subscription handle (§6.1).
    pub fn notification(session_id: u16, handle: u16, topic_uid: u32, payload: Vec<u8>) -> Self {
        Self {
            frame_info: FrameInfo::new(FrameType::Notification),
            message_info: MessageInfo { session_id, message_id: handle },
            service_info: ServiceInfo::new(topic_uid),
            payload,
        }
    }

    pub fn frame_type(&self) -> Option<FrameType> {
        FrameType::from_u8(self.frame_info.frame_type)
    }

    pub fn uid(&self) -> u32 {
        self.service_info.uid
    }

    pub fn is_error(&self) -> bool {
        self.frame_info.error_code != 0
    }

    fn header_msg(&self) -> HeaderMsg {
        HeaderMsg {
            frame_info: self.frame_info.to_word(),
            message_info: self.message_info.to_word(),
            service_info: self.service_info.to_word(),
            payload_info: self.payload.len() as u32,
        }
    }

    /// Length of the serialized Frame; same field rules as prost's generated
    /// code (header always present, empty payload elided).
    fn body_len(&self, header: &HeaderMsg) -> usize {
        let payload = if self.payload.is_empty() { 0 } else { prost::encoding::bytes::encoded_len(2, &self.payload) };
        prost::encoding::message::encoded_len(1, header) + payload
    }

    fn encode_body_into(&self, header: &HeaderMsg, out: &mut Vec<u8>) {
        prost::encoding::message::encode(1, header, out);
        if !self.payload.is_empty() {
            prost::encoding::bytes::encode(2, &self.payload, out);
        }
    }

    fn checked_len(&self, header: &HeaderMsg) -> Result<usize, CodecError> {
        if self.payload.len() > MAX_PAYLOAD_LEN {
            return Err(CodecError::PayloadTooLarge { len: self.payload.len() });
        }
        let len = self.body_len(header);
        if len > MAX_FRAME_LEN {
            return Err(CodecError::FrameTooLarge { len });
        }
        Ok(len)
    }

    /// The serialized `Kinova.Api.Frame` (without the stream prefix).
    pub fn encode_body(&self) -> Result<Vec<u8>, CodecError> {
        let header = self.header_msg();
        let mut out = Vec::with_capacity(self.checked_len(&header)?);
        self.encode_body_into(&header, &mut out);
        Ok(out)
    }

    /// Magic + length + frame in one buffer, ready for a single `write_all`
    /// (§1.2). Encodes straight into that buffer: one allocation, no copy of
    /// the payload besides the final one.
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let header = self.header_msg();
        let len = self.checked_len(&header)?;
        let mut out = Vec::with_capacity(PREFIX_LEN + len);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&(len as u32).to_be_bytes());
        self.encode_body_into(&header, &mut out);
        debug_assert_eq!(out.len(), PREFIX_LEN + len);
        Ok(out)
    }

    /// Decodes a serialized `Frame` (the N bytes after the prefix).
    pub fn decode_body(body: &[u8]) -> Result<Self, CodecError> {
        let msg = FrameMsg::decode(body)?;
        let header = msg.header.ok_or(CodecError::MissingHeader)?;
        let frame_info = FrameInfo::from_word(header.frame_info);
        if frame_info.version != HEADER_VERSION {
            return Err(CodecError::UnsupportedHeaderVersion(frame_info.version));
        }
        let declared = (header.payload_info & 0x00FF_FFFF) as usize;
        if declared != msg.payload.len() {
            return Err(CodecError::PayloadLengthMismatch { declared, actual: msg.payload.len() });
        }
        Ok(Self {
            frame_info,
            message_info: MessageInfo::from_word(header.message_info),
            service_info: ServiceInfo::from_word(header.service_info),
            payload: msg.payload,
        })
    }
}

/// Checks the 12-byte prefix and returns the frame length N.
pub fn parse_prefix(prefix: &[u8; PREFIX_LEN]) -> Result<usize, CodecError> {
    let mut magic = [0u8; 8];
    magic.copy_from_slice(&prefix[..8]);
    if magic != MAGIC {
        return Err(CodecError::BadMagic { found: magic });
    }
    let len = u32::from_be_bytes([prefix[8], prefix[9], prefix[10], prefix[11]]) as usize;
    if len == 0 {
        return Err(CodecError::EmptyFrame);
    }
    if len > MAX_FRAME_LEN {
        return Err(CodecError::FrameTooLarge { len });
    }
    Ok(len)
}

/// Reads exactly `buf.len()` bytes; `Ok(false)` if the stream ended before the first byte.
fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> Result<bool, CodecError> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) if got == 0 => return Ok(false),
            Ok(0) => return Err(CodecError::Truncated { expected: buf.len(), got }),
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(CodecError::Io(e)),
        }
    }
    Ok(true)
}

/// Reads one frame from a blocking stream. A clean end of stream between
/// frames is `CodecError::Closed`.
pub fn read_frame<R: Read>(r: &mut R) -> Result<KortexFrame, CodecError> {
    read_frame_limited(r, MAX_FRAME_LEN)
}

/// Bytes of a frame body allocated before any of them has arrived.
const BODY_PREALLOC: usize = 64 * 1024;

/// [`read_frame`] refusing frames longer than `limit` (at most [`MAX_FRAME_LEN`]) before
/// reading their body. The body buffer grows with the bytes that actually arrive, so a
/// prefix that claims 16 MB and sends nothing costs 64 KiB, not 16 MB.
pub fn read_frame_limited<R: Read>(r: &mut R, limit: usize) -> Result<KortexFrame, CodecError> {
    let mut prefix = [0u8; PREFIX_LEN];
    if !read_full(r, &mut prefix)? {
        return Err(CodecError::Closed);
    }
    let len = parse_prefix(&prefix)?;
    if len > limit {
        return Err(CodecError::FrameOverLimit { len, limit });
    }
    let mut body = Vec::with_capacity(len.min(BODY_PREALLOC));
    // read_to_end retries EINTR itself.
    r.by_ref().take(len as u64).read_to_end(&mut body)?;
    if body.len() < len {
        return Err(CodecError::Truncated { expected: len, got: body.len() });
    }
    KortexFrame::decode_body(&body)
}

/// Incremental decoder for bytes that arrive in arbitrary chunks.
#[derive(Debug, Default)]
pub struct StreamDecoder {
    buf: Vec<u8>,
}

impl StreamDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete frame, `Ok(None)` when more bytes are needed. After
    /// an error the stream is out of sync; the caller should drop the connection.
    pub fn next_frame(&mut self) -> Result<Option<KortexFrame>, CodecError> {
        if self.buf.len() < PREFIX_LEN {
            return Ok(None);
        }
        let mut prefix = [0u8; PREFIX_LEN];
        prefix.copy_from_slice(&self.buf[..PREFIX_LEN]);
        let len = parse_prefix(&prefix)?;
        if self.buf.len() < PREFIX_LEN + len {
            return Ok(None);
        }
        let frame = KortexFrame::decode_body(&self.buf[PREFIX_LEN..PREFIX_LEN + len]);
        self.buf.drain(..PREFIX_LEN + len);
        frame.map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm::kortex::proto::{base, common, session};
    use crate::arm::kortex::uids;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace().map(|b| u8::from_str_radix(b, 16).expect("hex byte")).collect()
    }

    fn roundtrip(wire: &[u8]) -> KortexFrame {
        let f = read_frame(&mut &wire[..]).expect("decodes");
        assert_eq!(f.encode().expect("encodes"), wire, "re-encoding must give the same bytes");
        // The hand-rolled field writer agrees with prost's generated encoder.
        let msg = FrameMsg { header: Some(f.header_msg()), payload: f.payload.clone() };
        assert_eq!(f.encode_body().unwrap(), msg.encode_to_vec());
        f
    }

    // §2.6 A
    #[test]
    fn example_a_create_session_request() {
        let payload_hex = "0a 05 61 64 6d 69 6e 10 90 4e 1a 05 61 64 6d 69 6e 20 d0 0f";
        let info = session::CreateSessionInfo {
            username: "admin".into(),
            session_inactivity_timeout: 10000,
            password: "admin".into(),
            connection_inactivity_timeout: 2000,
        };
        assert_eq!(info.encode_to_vec(), hex(payload_hex));
        let wire = hex("07 78 45 74 52 6f 4b 07 00 00 00 2c
             0a 14 0d 00 00 00 11 15 01 00 00 00 1d 01 00 01 10 25 14 00 00 00
             12 14 0a 05 61 64 6d 69 6e 10 90 4e 1a 05 61 64 6d 69 6e 20 d0 0f");
        let built = KortexFrame::request(0, 1, uids::CREATE_SESSION, info.encode_to_vec());
        assert_eq!(built.encode().unwrap(), wire);
        assert_eq!(built.frame_info.to_word(), 0x1100_0000);
        assert_eq!(built.message_info.to_word(), 0x0000_0001);
        assert_eq!(built.service_info.to_word(), 0x1001_0001);
        let f = roundtrip(&wire);
        assert_eq!(f.frame_type(), Some(FrameType::Request));
        assert_eq!(f.uid(), uids::CREATE_SESSION);
        assert_eq!(session::CreateSessionInfo::decode(&f.payload[..]).unwrap(), info);
    }

    // §2.6 B
    #[test]
    fn example_b_create_session_response() {
        let wire = hex("07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 13 15 01 00 07 00 1d 01 00 01 10");
        let req = KortexFrame::request(0, 1, uids::CREATE_SESSION, vec![]);
        assert_eq!(KortexFrame::response_to(&req, 7, vec![]).encode().unwrap(), wire);
        let f = roundtrip(&wire);
        assert_eq!(f.frame_info.to_word(), 0x1300_0000);
        assert_eq!(f.message_info, MessageInfo { session_id: 7, message_id: 1 });
        assert_eq!(f.service_info.to_word(), 0x1001_0001);
        assert!(f.payload.is_empty());
    }

    // §2.6 C
    #[test]
    fn example_c_keep_alive() {
        let wire = hex("07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 11 15 04 00 07 00 1d 03 00 01 10");
        assert_eq!(KortexFrame::request(7, 4, uids::KEEP_ALIVE, vec![]).encode().unwrap(), wire);
        roundtrip(&wire);
    }

    // §2.6 D
    #[test]
    fn example_d_action_topic_subscription() {
        let req = hex("07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 11 15 02 00 07 00 1d 6a 00 02 10");
        let opts = common::NotificationOptions::default().encode_to_vec();
        assert!(opts.is_empty());
        let built = KortexFrame::request(7, 2, uids::ON_NOTIFICATION_ACTION_TOPIC, opts);
        assert_eq!(built.encode().unwrap(), req);
        roundtrip(&req);

        let resp = hex(
            "07 78 45 74 52 6f 4b 07 00 00 00 1a 0a 14 0d 00 00 00 13 15 02 00 07 00 1d 6a 00 02 10 25 02 00 00 00 12 02 08 03",
        );
        let handle = common::NotificationHandle { identifier: 3 };
        assert_eq!(handle.encode_to_vec(), hex("08 03"));
        assert_eq!(KortexFrame::response_to(&built, 7, handle.encode_to_vec()).encode().unwrap(), resp);
        let f = roundtrip(&resp);
        assert_eq!(common::NotificationHandle::decode(&f.payload[..]).unwrap().identifier, 3);
    }

    // §2.6 E
    #[test]
    fn example_e_execute_action_reach_pose() {
        let payload = hex("12 04 6d 6f 76 65 4a 16 0a 14 0d 00 00 00 3f 1d cd cc cc 3e 25 00 00 b4 42 35 00 00 b4 42");
        let action = base::Action {
            name: "move".into(),
            action_parameters: Some(base::action::ActionParameters::ReachPose(base::ConstrainedPose {
                target_pose: Some(base::Pose { x: 0.5, y: 0.0, z: 0.4, theta_x: 90.0, theta_y: 0.0, theta_z: 90.0 }),
                constraint: None,
            })),
            ..Default::default()
        };
        assert_eq!(action.encode_to_vec(), payload);
        let mut wire = hex("07 78 45 74 52 6f 4b 07 00 00 00 36 0a 14 0d 00 00 00 11 15 03 00 07 00 1d 30 00 02 10 25 1e 00 00 00 12 1e");
        wire.extend_from_slice(&payload);
        assert_eq!(KortexFrame::request(7, 3, uids::EXECUTE_ACTION, action.encode_to_vec()).encode().unwrap(), wire);
        let f = roundtrip(&wire);
        assert_eq!(base::Action::decode(&f.payload[..]).unwrap(), action);
    }

    // §2.6 F
    #[test]
    fn example_f_action_end_notification() {
        let wire =
            hex("07 78 45 74 52 6f 4b 07 00 00 00 29 0a 14 0d 00 00 00 15 15 03 00 07 00 1d 6a 00 02 10 25 11 00 00 00
             12 11 08 01 12 05 08 90 4e 10 06 1a 06 08 80 e2 cf aa 06");
        let note = base::ActionNotification {
            action_event: base::ActionEvent::ActionEnd as i32,
            handle: Some(base::ActionHandle {
                identifier: 10000,
                action_type: base::ActionType::ReachPose as i32,
                permission: 0,
            }),
            timestamp: Some(common::Timestamp { sec: 1_700_000_000, usec: 0 }),
            ..Default::default()
        };
        let built = KortexFrame::notification(7, 3, uids::ON_NOTIFICATION_ACTION_TOPIC, note.encode_to_vec());
        assert_eq!(built.encode().unwrap(), wire);
        assert_eq!(built.service_info.to_word(), 0x1002_006a);
        assert_eq!(built.message_info.to_word(), 0x0007_0003);
        let f = roundtrip(&wire);
        assert_eq!(f.frame_type(), Some(FrameType::Notification));
        assert_eq!(base::ActionNotification::decode(&f.payload[..]).unwrap(), note);
    }

    // §2.6 G
    #[test]
    fn example_g_error_response() {
        let wire =
            hex("07 78 45 74 52 6f 4b 07 00 00 00 2c 0a 14 0d 16 30 00 13 15 03 00 07 00 1d 30 00 02 10 25 14 00 00 00
             12 14 08 03 10 16 1a 0e 72 6f 62 6f 74 20 69 6e 20 66 61 75 6c 74");
        let req = KortexFrame::request(7, 3, uids::EXECUTE_ACTION, vec![]);
        let built = KortexFrame::error_response_to(&req, 7, 3, 22, "robot in fault");
        assert_eq!(built.frame_info.to_word(), 0x1300_3016);
        assert_eq!(built.encode().unwrap(), wire);
        let f = roundtrip(&wire);
        assert!(f.is_error());
        assert_eq!(f.frame_info.error_code, 3);
        assert_eq!(f.frame_info.sub_error_code, 22);
        let e = ErrorMsg::decode(&f.payload[..]).unwrap();
        assert_eq!((e.error_code, e.error_sub_code, e.error_sub_string.as_str()), (3, 22, "robot in fault"));
    }

    #[test]
    fn bit_layouts_cover_every_field() {
        let fi = FrameInfo { version: 1, frame_type: 5, device_id: 0xAB, error_code: 0xC, sub_error_code: 0xDEF };
        assert_eq!(fi.to_word(), 0x15AB_CDEF);
        assert_eq!(FrameInfo::from_word(0x15AB_CDEF), fi);
        let mi = MessageInfo { session_id: 0x1234, message_id: 0xFFFF };
        assert_eq!(MessageInfo::from_word(mi.to_word()), mi);
        let si = ServiceInfo::from_word(0x1FFF_0001);
        assert_eq!((si.version, si.service_id(), si.function_id()), (1, 0xFFF, 1));
    }

    #[test]
    fn length_bounds_are_enforced() {
        let mut p = [0u8; PREFIX_LEN];
        p[..8].copy_from_slice(&MAGIC);
        assert!(matches!(parse_prefix(&p), Err(CodecError::EmptyFrame)));
        p[8..].copy_from_slice(&((MAX_FRAME_LEN as u32) + 1).to_be_bytes());
        assert!(matches!(parse_prefix(&p), Err(CodecError::FrameTooLarge { .. })));
        p[8..].copy_from_slice(&(MAX_FRAME_LEN as u32).to_be_bytes());
        assert_eq!(parse_prefix(&p).unwrap(), MAX_FRAME_LEN);
        p[0] = 0;
        assert!(matches!(parse_prefix(&p), Err(CodecError::BadMagic { .. })));
        let big = KortexFrame::request(1, 1, 0x20030, vec![0; MAX_PAYLOAD_LEN + 1]);
        assert!(matches!(big.encode(), Err(CodecError::PayloadTooLarge { .. })));
    }

    #[test]
    fn malformed_bodies_are_rejected_not_panicked_on() {
        // No header at all.
        assert!(matches!(KortexFrame::decode_body(&hex("12 00")), Err(CodecError::MissingHeader)));
        // Header version 2.
        assert!(matches!(
            KortexFrame::decode_body(&hex("0a 05 0d 00 00 00 21")),
            Err(CodecError::UnsupportedHeaderVersion(2))
        ));
        // payload_info disagrees with the payload.
        assert!(matches!(
            KortexFrame::decode_body(&hex("0a 0a 0d 00 00 00 13 25 05 00 00 00 12 01 00")),
            Err(CodecError::PayloadLengthMismatch { declared: 5, actual: 1 })
        ));
        // Garbage protobuf.
        assert!(matches!(KortexFrame::decode_body(&hex("ff ff ff")), Err(CodecError::Protobuf(_))));
        // Truncated stream.
        let wire = KortexFrame::request(7, 4, uids::KEEP_ALIVE, vec![]).encode().unwrap();
        assert!(matches!(read_frame(&mut &wire[..20]), Err(CodecError::Truncated { .. })));
        assert!(matches!(read_frame(&mut &wire[..0]), Err(CodecError::Closed)));
    }

    /// Issue 15 item 13: a prefix claiming a 16 MB frame is refused by a limited reader
    /// before any body byte is read, and an unlimited one allocates as bytes arrive.
    #[test]
    fn frame_length_limits_are_checked_before_the_body() {
        let mut claim = MAGIC.to_vec();
        claim.extend((MAX_FRAME_LEN as u32).to_be_bytes());
        let mut r = std::io::Cursor::new(claim.clone());
        assert!(matches!(
            read_frame_limited(&mut r, 1 << 20),
            Err(CodecError::FrameOverLimit { len: MAX_FRAME_LEN, limit: 1_048_576 })
        ));
        assert_eq!(r.position(), PREFIX_LEN as u64, "the body must not be read");
        claim.extend([0u8; 100]);
        assert!(matches!(
            read_frame(&mut &claim[..]),
            Err(CodecError::Truncated { expected: MAX_FRAME_LEN, got: 100 })
        ));
        // Within the limit, frames decode as before.
        let wire = KortexFrame::request(7, 4, uids::KEEP_ALIVE, vec![9; 300]).encode().unwrap();
        assert_eq!(read_frame_limited(&mut &wire[..], wire.len() - PREFIX_LEN).unwrap().payload, vec![9; 300]);
    }

    #[test]
    fn stream_decoder_handles_byte_by_byte_input() {
        let a = KortexFrame::request(7, 4, uids::KEEP_ALIVE, vec![]);
        let b = KortexFrame::request(7, 5, uids::STOP, vec![1, 2, 3]);
        let mut wire = a.encode().unwrap();
        wire.extend(b.encode().unwrap());
        let mut d = StreamDecoder::new();
        let mut got = Vec::new();
        for byte in wire {
            d.push(&[byte]);
            while let Some(f) = d.next_frame().unwrap() {
                got.push(f);
            }
        }
        assert_eq!(got, vec![a, b]);
    }

    /// Bounded property test: random and mutated inputs never panic the decoder.
    #[test]
    fn decoder_never_panics_on_random_or_mutated_input() {
        let mut seed: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let valid = KortexFrame::request(7, 3, uids::EXECUTE_ACTION, vec![0x12, 0x04, b'm', b'o', b'v', b'e'])
            .encode()
            .unwrap();
        for i in 0..20_000 {
            let mut input = if i % 2 == 0 {
                let mut v = valid.clone();
                for _ in 0..(next() % 4 + 1) {
                    let pos = (next() as usize) % v.len();
                    v[pos] = next() as u8;
                }
                v.truncate((next() as usize) % (v.len() + 1) + if i % 4 == 0 { v.len() } else { 0 });
                v
            } else {
                let mut v = MAGIC.to_vec();
                let len = (next() % 40) as u32;
                v.extend_from_slice(&len.to_be_bytes());
                for _ in 0..len {
                    v.push(next() as u8);
                }
                v
            };
            let _ = read_frame(&mut &input[..]);
            let mut d = StreamDecoder::new();
            d.push(&input);
            let _ = d.next_frame();
            input.clear();
        }
    }
}
