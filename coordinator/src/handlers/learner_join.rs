//! `learner/join`: a learner of its own host asks for the run's turn, or whether its incarnation is still the run's.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, .. } = *c;
    let join_q = session.declare_queryable(keys.learner_join()).await.anyhow()?;
    let ledger = ledger.clone();
    tasks.spawn("learner/join", async move {
        while let Ok(q) = join_q.recv_async().await {
            let reply = match q.payload().map(|p| decode::<LearnerJoin>(&p.to_bytes())) {
                Some(Ok(req)) => handle_join(&mut ledger.lock().unwrap(), req),
                Some(Err(e)) => {
                    ledger.lock().unwrap().refuse(Refused::BadFrame, 1);
                    tracing::warn!(error = %e, "dropped a bad frame on learner/join");
                    continue;
                }
                None => continue,
            };
            let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
        }
    });
    Ok(())
}

/// The coordinator's answer to a learner of its own host that asks for its turn, or that
/// checks whether the incarnation it serves is still the run's.
pub fn handle_join(ledger: &mut Ledger, req: LearnerJoin) -> LearnerAssignment {
    let epoch = ledger.epoch();
    if let Some(serving) = req.serving {
        let current = serving == epoch && matches!(ledger.learner_slot(), LearnerSlot::Assigned { .. });
        return if current { LearnerAssignment::Busy { epoch } } else { LearnerAssignment::Superseded { epoch } };
    }
    let lease_key = ledger.lease_key().bytes().to_vec();
    let assigned = |turn: &Turn| LearnerAssignment::Assigned {
        epoch,
        id: crate::ledger::learner_id(epoch),
        resume_stage: turn.resume_stage,
        checkpoint: turn.checkpoint.clone(),
        lease_key: lease_key.clone(),
    };
    match ledger.learner_slot() {
        LearnerSlot::Local => LearnerAssignment::Local,
        LearnerSlot::Assigned { turn, host, .. } if *host == req.host => assigned(turn),
        LearnerSlot::Assigned { .. } => LearnerAssignment::Busy { epoch },
        LearnerSlot::Open(turn) => {
            let (a, turn) = (assigned(turn), turn.clone());
            tracing::info!(host = %req.host, epoch, resume_stage = turn.resume_stage, "a learner took the run's turn");
            ledger.set_learner_slot(LearnerSlot::Assigned { turn, host: req.host, at: Instant::now(), seen: false });
            a
        }
    }
}
