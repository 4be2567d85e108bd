//! The coordinator: owns a run. It embeds the Zenoh router over the links [`topology`] sets
//! up, starts the learner and local actors ([`children`]), answers and listens on the fabric
//! ([`service`]: one file per handler in [`handlers`], what they learn in the [`ledger`]),
//! advances the task stream and hands out work ([`run`], [`queue`], [`seeds`]), fills the
//! success matrix and computes the paper's metrics ([`metrics`]), shows progress
//! ([`progress`]), and writes the run directory ([`state`], [`report`]). [`study`] runs
//! methods × seeds one after another and keeps their [`record`]s, [`analysis`] reads back what
//! `coordinator analyze` found in them and [`claims`] sets them against the paper; the
//! `crl-bench` crate (`bench/`) measures the lease path with many simulated actors.

pub mod analysis;
pub mod bootstrap;
pub mod children;
pub mod claims;
pub mod events;
pub mod handlers;
pub mod ledger;
pub mod metrics;
pub mod never_seen;
pub mod options;
pub mod progress;
pub mod queue;
pub mod record;
pub mod refusals;
pub mod report;
pub mod run;
pub mod seeds;
pub mod service;
pub mod state;
pub mod study;
pub mod suites;
pub mod tokens;
pub mod topology;
