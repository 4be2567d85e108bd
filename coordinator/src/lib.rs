//! The coordinator: owns a run. It embeds the Zenoh router, spawns the learner and local
//! actors, advances the task stream, hands out work ([`queue`]), fills the success matrix and
//! computes the paper's metrics ([`metrics`]), and writes the run directory ([`report`]).

pub mod metrics;
pub mod queue;
pub mod report;
pub mod run;
pub mod spawn;
pub mod study;
pub mod suites;
