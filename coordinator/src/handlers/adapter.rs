//! `adapter`: the versions the learner publishes (only their headers matter here).

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, ledger, .. } = *c;
    let adapter_sub = session.declare_subscriber(keys.adapter()).await.anyhow()?;
    let ledger = ledger.clone();
    tasks.spawn("adapter", async move {
        while let Ok(s) = adapter_sub.recv_async().await {
            if let Ok(a) = proto::decode_adapter(runtime::net::shared_bytes(s.payload())) {
                ledger.lock().unwrap().offer_adapter(&a);
            }
        }
    });
    Ok(())
}
