//! A secured run's joins and revocations: machines join with a token on the router's port + 1 ([`crate::bootstrap`]), and the join book's revocations end an actor's access while the run goes on (its leases go back, the learner is told on `revoked`).

use super::prelude::*;

/// Starts the handler.
pub async fn spawn(c: &Ctx<'_>, tasks: &mut Tasks) -> Result<()> {
    let Ctx { session, keys, cfg, ledger, .. } = *c;
    // A secured run: machines join with a token on the router's port + 1, and the join
    // book's revocations end an actor's access while the run goes on.
    if cfg.zenoh.security == proto::config::Security::Tls && cfg.zenoh.connect.is_empty() {
        let certs = std::path::PathBuf::from(&cfg.zenoh.certs);
        if let Some(listen) = cfg.zenoh.listen.first() {
            let signer = Arc::new(crate::bootstrap::Signer::new(certs.clone(), cfg.zenoh.join_slots));
            let address = crate::bootstrap::address_of(listen)?;
            tasks.spawn("bootstrap", crate::bootstrap::serve(&address, signer).await?);
        }
        let ledger = ledger.clone();
        let (session, key) = (session.clone(), keys.revoked());
        tasks.spawn("revocations", async move {
            loop {
                tokio::time::sleep(Duration::from_secs(1)).await;
                let Ok(book) = crate::tokens::JoinBook::load(&certs) else { continue };
                let revoked = ledger.lock().unwrap().set_revoked(book.revoked).clone();
                // Told again every second, so that a learner started later learns it too.
                if !revoked.is_empty() {
                    let _ = session.put(&key, serde_json::to_string(&revoked).unwrap_or_default()).await;
                }
            }
        });
    }
    Ok(())
}
