//! The learner: consumes trajectories, forms GRPO groups, updates the adapter through the
//! embedded Python trainer and publishes each new adapter version.
//!
//! [`admission`] decides which episodes are taken, [`groups`] is the pure bookkeeping (dedup by episode id, staleness, group completion,
//! GRPO advantages); [`trainer`] the typed face of `crl.trainer.Trainer`; [`service`] the
//! process on the fabric; [`join`] how a learner of its own host is assigned its turn;
//! [`inbox`] the trainer thread's bounded queue. The learner's benchmarks are in the
//! `crl-bench` crate (`bench/`).

pub mod admission;
pub mod groups;
pub mod inbox;
pub mod join;
pub mod service;
pub mod trainer;
