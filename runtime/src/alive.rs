//! Liveliness: every process declares a token at `alive/{role}/{id}`; the coordinator
//! watches them to know who is alive and to take back the leases of those who die.

use anyhow::Result;
use proto::keys::Keys;
use std::collections::BTreeSet;
use tokio::sync::mpsc;
use zenoh::sample::SampleKind;

/// Declares this process's token; it lives as long as the returned value (and the process).
pub async fn declare(
    session: &zenoh::Session,
    keys: &Keys,
    role: &str,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken> {
    session.liveliness().declare_token(keys.alive(role, id)).await.map_err(|e| anyhow::anyhow!("liveliness token: {e}"))
}

/// A process appearing or disappearing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// Token appeared.
    Joined(String),
    /// Token vanished (clean exit, crash, or lost connectivity).
    Left(String),
}

/// How long after a token's delete its absence is confirmed before it counts as gone.
pub const CONFIRM_LEFT: std::time::Duration = std::time::Duration::from_millis(500);

/// Watches the tokens of one role and reports changes, starting with those already alive.
/// A delete is reported only once a liveliness query, [`CONFIRM_LEFT`] later, no longer finds
/// the token: under load a router has been seen to report a token gone while its process,
/// link and token stayed up, and a learner taken for dead starts a new incarnation.
pub async fn watch(session: &zenoh::Session, keys: &Keys, role: &str) -> Result<mpsc::UnboundedReceiver<Change>> {
    let (tx, rx) = mpsc::unbounded_channel();
    let sub = session
        .liveliness()
        .declare_subscriber(keys.alive_role(role))
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let session = session.clone();
    tokio::spawn(async move {
        loop {
            // Ends with the session, or once the consumer is gone (it holds a session clone).
            let sample = tokio::select! {
                s = sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                _ = tx.closed() => break,
            };
            let id = Keys::last_chunk(sample.key_expr().as_str()).to_string();
            match sample.kind() {
                SampleKind::Put => {
                    if tx.send(Change::Joined(id)).is_err() {
                        break;
                    }
                }
                SampleKind::Delete => {
                    let (session, tx, key) = (session.clone(), tx.clone(), sample.key_expr().to_string());
                    tokio::spawn(async move {
                        tokio::time::sleep(CONFIRM_LEFT).await;
                        if still_alive(&session, &key).await {
                            tracing::warn!(token = %key, "a liveliness token was reported gone but is still alive; kept");
                        } else {
                            let _ = tx.send(Change::Left(id));
                        }
                    });
                }
            }
        }
    });
    Ok(rx)
}

/// Whether the token `key` answers a liveliness query within a second.
async fn still_alive(session: &zenoh::Session, key: &str) -> bool {
    let Ok(replies) = session.liveliness().get(key).timeout(std::time::Duration::from_secs(1)).await else {
        return false;
    };
    while let Ok(reply) = replies.recv_async().await {
        if reply.result().is_ok() {
            return true;
        }
    }
    false
}

/// The set of ids alive in a role, kept current from a [`watch`] stream.
#[derive(Debug, Default, Clone)]
pub struct AliveSet(pub BTreeSet<String>);

impl AliveSet {
    /// Applies a change; returns it back for the caller to act on.
    pub fn apply(&mut self, c: &Change) {
        match c {
            Change::Joined(id) => {
                self.0.insert(id.clone());
            }
            Change::Left(id) => {
                self.0.remove(id);
            }
        }
    }
}
