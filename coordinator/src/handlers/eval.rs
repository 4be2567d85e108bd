//! `eval/{actor}`: evaluation results, each counted only from its own actor, for an open episode.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, .. } = *c;
    let eval_sub = session.declare_subscriber(keys.eval_all()).await.anyhow()?;
    let ledger = ledger.clone();
    tasks.spawn("eval", async move {
        while let Ok(s) = eval_sub.recv_async().await {
            let mut ledger = ledger.lock().unwrap();
            let sender = Keys::last_chunk(s.key_expr().as_str());
            match decode::<EvalResult>(&s.payload().to_bytes()) {
                Ok(r) if r.actor != sender => {
                    ledger.refuse(Refused::Impersonation, 1);
                    tracing::warn!(key = %s.key_expr(), actor = %r.actor, "refused an evaluation result in another actor's name");
                }
                Ok(r) => ledger.offer_eval(r),
                Err(e) => {
                    ledger.refuse(Refused::BadFrame, 1);
                    tracing::warn!(error = %e, "dropped a bad frame on eval/*");
                }
            }
        }
    });
    Ok(())
}
