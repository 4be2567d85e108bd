//! Liveliness of actors and learners: an actor that leaves hands its leases back.

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, .. } = *c;
    let mut actors = alive::watch(session, keys, ROLE_ACTOR).await?;
    tasks.spawn("alive/actor", {
        let ledger = ledger.clone();
        async move {
            while let Some(c) = actors.recv().await {
                let mut ledger = ledger.lock().unwrap();
                let back = ledger.actor_changed(&c);
                match &c {
                    Change::Joined(id) => tracing::info!(actor = %id, alive = ledger.actors_alive(), "actor joined"),
                    Change::Left(id) => {
                        // Leaving with leases loses their work in progress; leaving idle (every
                        // actor at the end of a run) loses nothing.
                        if back.is_empty() {
                            tracing::info!(actor = %id, requeued = 0, alive = ledger.actors_alive(), "actor left; its leases go back to the queue");
                        } else {
                            tracing::warn!(actor = %id, requeued = back.len(), alive = ledger.actors_alive(), "actor left; its leases go back to the queue");
                        }
                    }
                }
            }
        }
    });
    let mut learners = alive::watch(session, keys, ROLE_LEARNER).await?;
    let ledger = ledger.clone();
    tasks.spawn("alive/learner", async move {
        while let Some(c) = learners.recv().await {
            ledger.lock().unwrap().learner_changed(&c);
        }
    });
    Ok(())
}
