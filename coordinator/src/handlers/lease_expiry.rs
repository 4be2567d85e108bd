//! Lease deadlines: an expired lease's work goes back to the queue.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { ledger, .. } = *c;
    let ledger = ledger.clone();
    tasks.spawn("lease expiry", async move {
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            for (lease, work, actor) in ledger.lock().unwrap().expire_leases(Instant::now()) {
                tracing::warn!(lease, work, actor = %actor, "lease expired; work goes back to the queue");
            }
        }
    });
    Ok(())
}
