//! `work-ready`: the notice that work is waiting, put as it enters the queue, so that idle actors need not poll.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, .. } = *c;
    let ready = ledger.lock().unwrap().work_ready();
    let (ledger, s, key) = (ledger.clone(), session.clone(), keys.work_ready());
    tasks.spawn("work ready", async move {
        loop {
            ready.notified().await;
            let notice = {
                let ledger = ledger.lock().unwrap();
                WorkReady { epoch: ledger.epoch(), pending: ledger.pending() as u64 }
            };
            if notice.pending > 0 {
                if let Err(e) = s.put(&key, encode(&notice)).await {
                    tracing::warn!(error = %e, "could not announce waiting work (actors find it at their next retry)");
                }
            }
        }
    });
    Ok(())
}
