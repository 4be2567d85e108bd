//! The actor's side of the work queue: one client for the four requests it makes on its own
//! `work/{id}` key (lease, complete, renew, release), and the renewals that keep long work.

use anyhow::Result;
use proto::keys::Keys;
use proto::msg::{Lease, WorkReply, WorkRequest};
use proto::{decode, encode};
use runtime::net;
use runtime::shutdown::Tasks;
use std::time::Duration;

/// How long a lease request waits for the coordinator.
const ASK_TIMEOUT: Duration = Duration::from_secs(5);

/// Asks the coordinator for work in this actor's name.
#[derive(Clone)]
pub struct LeaseClient {
    session: zenoh::Session,
    key: String,
    id: String,
}

impl LeaseClient {
    /// The client of actor `id` of the run whose keys are `keys`.
    pub fn new(session: &zenoh::Session, keys: &Keys, id: &str) -> Self {
        LeaseClient { session: session.clone(), key: keys.work(id), id: id.to_string() }
    }

    /// One request; the answer's bytes, `None` when the coordinator did not answer within
    /// `timeout`.
    async fn ask(&self, req: WorkRequest, timeout: Duration) -> Result<Option<Vec<u8>>> {
        net::request(&self.session, &self.key, encode(&req), timeout).await
    }

    /// Asks for a lease; `None` when the coordinator did not answer.
    pub async fn lease(&self) -> Result<Option<WorkReply>> {
        match self.ask(WorkRequest::Lease { actor: self.id.clone() }, ASK_TIMEOUT).await? {
            Some(bytes) => Ok(Some(decode::<WorkReply>(&bytes)?)),
            None => Ok(None),
        }
    }

    /// Says `lease`'s work is done (its episodes published); whether the coordinator took it.
    pub async fn complete(&self, lease: &Lease) -> Result<bool> {
        let req = WorkRequest::Complete { actor: self.id.clone(), lease_id: lease.lease_id, epoch: lease.item.epoch };
        match self.ask(req, ASK_TIMEOUT).await?.map(|b| decode::<WorkReply>(&b)) {
            Some(Ok(WorkReply::Ack)) => Ok(true),
            other => {
                tracing::warn!(
                    lease = lease.lease_id,
                    ?other,
                    "completion not acknowledged: the lease expired, or belongs to an older incarnation of the run"
                );
                Ok(false)
            }
        }
    }

    /// Hands `lease` back (stopped or failed mid-item), so that it runs again at once.
    pub async fn release(&self, lease: &Lease) {
        let req = WorkRequest::Release { actor: self.id.clone(), lease_id: lease.lease_id, epoch: lease.item.epoch };
        match self.ask(req, Duration::from_secs(2)).await {
            Ok(_) => tracing::info!(lease = lease.lease_id, "lease handed back"),
            Err(e) => {
                tracing::warn!(lease = lease.lease_id, error = %e, "could not hand the lease back; it will expire")
            }
        }
    }

    /// Renews `lease` every third of its timeout until the returned tasks are shut down, so
    /// that work longer than the lease is not taken back and run again.
    pub fn renew_while_working(&self, lease: &Lease) -> Tasks {
        let mut tasks = Tasks::new();
        let (client, lease_id, epoch) = (self.clone(), lease.lease_id, lease.item.epoch);
        let every = Duration::from_millis((lease.deadline_ms / 3).max(100));
        tasks.spawn("renew lease", async move {
            loop {
                tokio::time::sleep(every).await;
                let req = WorkRequest::Renew { actor: client.id.clone(), lease_id, epoch };
                match client.ask(req, ASK_TIMEOUT).await {
                    Ok(Some(b)) if matches!(decode::<WorkReply>(&b), Ok(WorkReply::Ack)) => {
                        tracing::debug!(lease = lease_id, "lease renewed")
                    }
                    other => tracing::warn!(lease = lease_id, ?other, "lease not renewed"),
                }
            }
        });
        tasks
    }
}
