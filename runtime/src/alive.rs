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

/// Watches the tokens of one role and reports changes, starting with those already alive.
pub async fn watch(session: &zenoh::Session, keys: &Keys, role: &str) -> Result<mpsc::UnboundedReceiver<Change>> {
    let (tx, rx) = mpsc::unbounded_channel();
    let sub = session
        .liveliness()
        .declare_subscriber(keys.alive_role(role))
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    tokio::spawn(async move {
        while let Ok(sample) = sub.recv_async().await {
            let id = Keys::last_chunk(sample.key_expr().as_str()).to_string();
            let change = match sample.kind() {
                SampleKind::Put => Change::Joined(id),
                SampleKind::Delete => Change::Left(id),
            };
            if tx.send(change).is_err() {
                break;
            }
        }
    });
    Ok(rx)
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
