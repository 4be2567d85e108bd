//! `work/{actor}`: leases, completions, renewals and releases, each asked by an actor in its own name.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, cfg, ledger, .. } = *c;
    let work_q = session.declare_queryable(keys.work_all()).await.anyhow()?;
    let ledger = ledger.clone();
    let group = cfg.grpo.group_size as u64;
    tasks.spawn("work", async move {
        while let Ok(q) = work_q.recv_async().await {
            let asker = Keys::last_chunk(q.key_expr().as_str()).to_string();
            let named = proto::names::name("actor id", &asker);
            let reply = match (named, q.payload().map(|p| decode::<WorkRequest>(&p.to_bytes()))) {
                (Err(why), _) => {
                    ledger.lock().unwrap().refuse(Refused::BadFrame, 1);
                    tracing::warn!(key = %q.key_expr(), "refused a work request: {why}");
                    WorkReply::Rejected { reason: why }
                }
                (_, Some(Ok(req))) if req.actor() != asker => {
                    ledger.lock().unwrap().refuse(Refused::Impersonation, 1);
                    tracing::warn!(key = %q.key_expr(), actor = req.actor(), "refused a work request in another actor's name");
                    WorkReply::Rejected { reason: format!("a request on {} speaks for {:?}: an actor asks only as itself", q.key_expr(), req.actor()) }
                }
                (_, Some(Ok(req))) => handle_work(&mut ledger.lock().unwrap(), req, group),
                (_, Some(Err(e))) => {
                    ledger.lock().unwrap().refuse(Refused::BadFrame, 1);
                    tracing::warn!(error = %e, "dropped a bad frame on work");
                    WorkReply::Rejected { reason: e.to_string() }
                }
                (_, None) => WorkReply::Rejected { reason: "empty work request".into() },
            };
            let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
        }
    });
    Ok(())
}

/// The coordinator's answer to one work request.
pub fn handle_work(ledger: &mut Ledger, req: WorkRequest, group: u64) -> WorkReply {
    if ledger.is_finished() {
        return WorkReply::Finished;
    }
    if ledger.is_revoked(req.actor()) {
        return WorkReply::Rejected {
            reason: format!("actor {}'s access to the run was revoked (`coordinator revoke`)", req.actor()),
        };
    }
    let current = ledger.epoch();
    let stale = |ledger: &mut Ledger, actor: &str, lease_id: u64, epoch: Epoch| {
        ledger.refuse(Refused::Stale, 1);
        tracing::info!(actor, lease = lease_id, epoch, current, "refused a lease of another incarnation of the run");
        WorkReply::Rejected {
            reason: format!(
                "lease {lease_id} was given in incarnation {epoch}; the run is at incarnation {current} now"
            ),
        }
    };
    match req {
        WorkRequest::Complete { actor, lease_id, epoch }
        | WorkRequest::Renew { actor, lease_id, epoch }
        | WorkRequest::Release { actor, lease_id, epoch }
            if epoch != current =>
        {
            stale(ledger, &actor, lease_id, epoch)
        }
        WorkRequest::Lease { actor } => match ledger.lease_for(&actor, Instant::now()) {
            Some(l) => {
                tracing::debug!(actor = %actor, lease = l.lease_id, work = l.item.work_id, task = %l.item.task, "lease");
                WorkReply::Lease(l)
            }
            // Actors wait for a work-ready notice; the retry only bounds a lost one.
            None => WorkReply::Idle { retry_ms: IDLE_RETRY_MS },
        },
        WorkRequest::Complete { actor, lease_id, .. } => {
            if let Some(item) = ledger.complete_lease(&actor, lease_id) {
                ledger.note_completed(item, group);
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor} (expired?)") }
            }
        }
        WorkRequest::Renew { actor, lease_id, .. } => {
            if ledger.renew_lease(&actor, lease_id, Instant::now()) {
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor} (expired?)") }
            }
        }
        WorkRequest::Release { actor, lease_id, .. } => {
            if ledger.release_lease(&actor, lease_id) {
                tracing::info!(actor = %actor, lease = lease_id, "lease handed back");
                WorkReply::Ack
            } else {
                WorkReply::Rejected { reason: format!("lease {lease_id} is not out with {actor}") }
            }
        }
    }
}
