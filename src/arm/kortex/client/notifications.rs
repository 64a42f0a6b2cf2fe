//! ActionTopic notifications: subscribing on the current connection, receiving (with
//! the interrupt and the connection's death as ends), and unsubscribing.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{unbounded, Receiver, RecvTimeoutError};
use prost::Message;

use super::connection::{Connection, WAIT_SLICE};
use super::{lock, KortexClient, KortexError};
use crate::arm::kortex::proto::{base, common};
use crate::arm::kortex::uids;

/// A live ActionTopic subscription on one connection.
pub struct ActionSubscription {
    handle: u32,
    generation: u64,
    rx: Receiver<base::ActionNotification>,
    conn: Arc<Connection>,
}

impl ActionSubscription {
    pub fn handle(&self) -> u32 {
        self.handle
    }

    /// Next notification, or `ConnectionLost` if the connection died, `Timeout`,
    /// or `Interrupted` as soon as the client's interrupt is raised.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<base::ActionNotification, KortexError> {
        let deadline = Instant::now() + timeout;
        let got = loop {
            if self.conn.interrupt.is_raised() {
                return Err(KortexError::Interrupted { call: "ActionTopic notification" });
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.rx.recv_timeout(left.min(WAIT_SLICE)) {
                Err(RecvTimeoutError::Timeout) if !left.is_zero() => continue,
                other => break other,
            }
        };
        match got {
            Ok(n) => Ok(n),
            Err(RecvTimeoutError::Timeout) => {
                Err(KortexError::Timeout { call: "ActionTopic notification", timeout_ms: timeout.as_millis() })
            }
            Err(RecvTimeoutError::Disconnected) if self.conn.is_alive() => {
                Err(KortexError::SubscriptionEnded { handle: self.handle })
            }
            Err(RecvTimeoutError::Disconnected) => {
                Err(KortexError::ConnectionLost { call: "ActionTopic notification", reason: self.conn.dead_reason() })
            }
        }
    }
}

impl KortexClient {
    /// Subscribes to ActionTopic (empty NotificationOptions, as the examples).
    pub fn subscribe_action_topic(&self) -> Result<ActionSubscription, KortexError> {
        let conn = self.connection_for(uids::ON_NOTIFICATION_ACTION_TOPIC)?;
        let reply = conn.call(
            uids::ON_NOTIFICATION_ACTION_TOPIC,
            common::NotificationOptions::default().encode_to_vec(),
            self.inner.cfg.call_timeout,
        )?;
        let handle = common::NotificationHandle::decode(&reply[..]).map_err(|source| KortexError::BadReply {
            call: "OnNotificationActionTopic",
            expected: "NotificationHandle",
            source,
        })?;
        let (tx, rx) = unbounded();
        {
            let mut r = lock(&conn.routes);
            // Notifications carry the handle in 16 bits (§6.1).
            if r.alive {
                r.action_subs.insert(handle.identifier as u16, tx);
            }
        }
        Ok(ActionSubscription { handle: handle.identifier, generation: conn.generation, rx, conn })
    }

    /// Ends a subscription. A subscription of a connection that has since
    /// died is already gone on the arm's side, so nothing is sent for it.
    pub fn unsubscribe(&self, sub: &ActionSubscription) -> Result<(), KortexError> {
        lock(&sub.conn.routes).action_subs.remove(&(sub.handle as u16));
        let current = lock(&self.inner.conn).clone();
        match current {
            Some(c) if c.generation == sub.generation && c.is_alive() => c
                .call(
                    uids::UNSUBSCRIBE,
                    common::NotificationHandle { identifier: sub.handle }.encode_to_vec(),
                    self.inner.cfg.call_timeout,
                )
                .map(|_| ()),
            _ => Ok(()),
        }
    }
}
