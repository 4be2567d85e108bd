//! The coordinator's Zenoh handlers, one file each: what it answers (`config`,
//! `learner/join`, `work/{actor}`, `blob/{sha256}`), what it puts (`work-ready`, `revoked`),
//! what it listens to (evaluation results, adapter versions, metrics, liveliness) and the
//! lease clock. Each file's one `spawn` declares its queryables or subscribers and starts a
//! task per key it serves, owned by the caller's [`Tasks`](runtime::shutdown::Tasks); what
//! they learn lands in [`crate::ledger::Ledger`].

pub mod adapter;
pub mod alive;
pub mod blob;
pub mod config;
pub mod eval;
pub mod learner_join;
pub mod lease_expiry;
pub mod metrics;
pub mod secured;
pub mod work;
pub mod work_ready;

use crate::ledger::Ledger;
use crate::state::MetricsLog;
use proto::config::RunConfig;
use proto::keys::Keys;
use std::sync::{Arc, Mutex};

/// What every handler may need: the session, the run's keys and config, the run's ledger
/// (shared with the stage loop), and the metrics log.
#[derive(Clone, Copy)]
pub struct Ctx<'a> {
    /// The coordinator's Zenoh session.
    pub session: &'a zenoh::Session,
    /// The run's key expressions.
    pub keys: &'a Keys,
    /// The resolved run config.
    pub cfg: &'a RunConfig,
    /// What the handlers share with the stage loop.
    pub ledger: &'a Arc<Mutex<Ledger>>,
    /// `metrics.jsonl`.
    pub log: &'a MetricsLog,
}

/// The names the handlers use.
mod prelude {
    pub use super::Ctx;
    pub use crate::ledger::{LearnerSlot, Ledger, Turn, IDLE_RETRY_MS};
    pub use crate::refusals::Refused;
    pub use anyhow::Result;
    pub use proto::keys::{Keys, ROLE_ACTOR, ROLE_LEARNER};
    pub use proto::msg::*;
    pub use proto::{decode, encode};
    pub use runtime::alive::{self, Change};
    pub use runtime::net::IntoAnyhow;
    pub use runtime::shutdown::Tasks;
    pub use std::sync::Arc;
    pub use std::time::{Duration, Instant};
}
