//! `metrics/learner` and `metrics/actor/{id}`: every event copied to metrics.jsonl, actors' events held to their budget ([`crate::events`]).

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, log, .. } = *c;
    let learner_sub = session.declare_subscriber(keys.metrics(proto::keys::METRICS_LEARNER)).await.anyhow()?;
    let l = log.clone();
    tasks.spawn("metrics/learner", {
        let ledger = ledger.clone();
        async move {
            while let Ok(s) = learner_sub.recv_async().await {
                if let Ok(v) = serde_json::from_slice::<serde_json::Value>(&s.payload().to_bytes()) {
                    ledger.lock().unwrap().note_update(v["success_rate"].as_f64());
                    l.append(&v);
                }
            }
        }
    });
    let actor_sub = session.declare_subscriber(keys.actor_metrics_all()).await.anyhow()?;
    let l = log.clone();
    let ledger = ledger.clone();
    tasks.spawn("metrics/actor", async move {
        let mut budget = crate::events::EventBudget::default();
        while let Ok(s) = actor_sub.recv_async().await {
            let sender = Keys::last_chunk(s.key_expr().as_str()).to_string();
            match budget.admit(&sender, &s.payload().to_bytes(), Instant::now()) {
                Ok(v) => {
                    if v["event"] == "actor_failed" {
                        let error = v["error"].as_str().unwrap_or("?");
                        tracing::error!(actor = %sender, error, "an actor could not start");
                        ledger.lock().unwrap().note_actor_failure(format!("{sender}: {error}"));
                    }
                    l.append(&v);
                }
                Err(why) => {
                    let refused = {
                        let mut ledger = ledger.lock().unwrap();
                        ledger.set_refused_events(budget.refused);
                        budget.refused
                    };
                    if runtime::logging::sampled(refused, 1) {
                        tracing::warn!(key = %s.key_expr(), refused, "refused an actor event: {why}");
                    }
                }
            }
        }
    });
    Ok(())
}
