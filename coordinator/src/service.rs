//! The coordinator's service on the fabric: [`Service`] starts every handler
//! ([`crate::handlers`], one file each) over one [`Ledger`], serves the run's artefacts, and
//! stops and awaits them all at shutdown.

use crate::handlers;
use crate::ledger::Ledger;
use crate::state::MetricsLog;
use anyhow::{Context, Result};
use proto::config::RunConfig;
use proto::keys::{Keys, ROLE_COORDINATOR};
use proto::msg::*;
use runtime::alive;
use runtime::artefact::Blobs;
use runtime::shutdown::Tasks;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The running handlers, the state they fill and the coordinator's liveliness token.
pub struct Service {
    /// What the handlers learn.
    pub ledger: Arc<Mutex<Ledger>>,
    tasks: Tasks,
    token: Option<zenoh::liveliness::LivelinessToken>,
}

impl Service {
    /// Declares the queryables and subscribers of run `cfg` and starts their handlers;
    /// `blobs` (hash → file) are the artefacts this coordinator owns (the base checkpoint);
    /// `epoch` is the run's incarnation.
    pub async fn start(
        session: &zenoh::Session,
        keys: &Keys,
        cfg: &RunConfig,
        log: &MetricsLog,
        blobs: Blobs,
        epoch: Epoch,
    ) -> Result<Service> {
        let lease_key = LeaseKey::random().context("reading /dev/urandom for the lease key")?;
        let ledger = Ledger::new(epoch, Duration::from_secs(cfg.actors.lease_timeout_s), lease_key)
            .with_max_leases_per_actor(cfg.actors.max_leases_per_actor as usize);
        let ledger = Arc::new(Mutex::new(ledger));
        let mut tasks = Tasks::new();
        let ctx = handlers::Ctx { session, keys, cfg, ledger: &ledger, log };

        handlers::config::spawn(&ctx, &mut tasks).await?;
        handlers::secured::spawn(&ctx, &mut tasks).await?;
        handlers::blob::spawn(&ctx, &mut tasks, blobs).await?;

        handlers::learner_join::spawn(&ctx, &mut tasks).await?;
        handlers::work::spawn(&ctx, &mut tasks).await?;
        handlers::work_ready::spawn(&ctx, &mut tasks).await?;
        handlers::eval::spawn(&ctx, &mut tasks).await?;
        handlers::adapter::spawn(&ctx, &mut tasks).await?;
        handlers::metrics::spawn(&ctx, &mut tasks).await?;
        handlers::alive::spawn(&ctx, &mut tasks).await?;
        handlers::lease_expiry::spawn(&ctx, &mut tasks).await?;
        let token = alive::declare(session, keys, ROLE_COORDINATOR, ROLE_COORDINATOR).await?;
        Ok(Service { ledger, tasks, token: Some(token) })
    }

    /// Stops every handler, waits for them, and drops the liveliness token.
    pub async fn shutdown(&mut self) {
        self.tasks.shutdown().await;
        self.token.take();
    }
}
