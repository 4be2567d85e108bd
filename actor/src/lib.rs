//! The actor: K simulator instances and a copy of the policy, embedded from Python.
//!
//! It leases work from the coordinator ([`worker`], through [`leases`]), runs episodes in batches of K
//! ([`episodes`]), filling idle envs at an item's tail from the next lease ([`tail`]), publishes trajectories (train) or episode results (eval) ([`publish`]), hot-swaps adapter
//! versions between episodes ([`adapters`]), and can record what it ran to MCAP ([`record`]). `actor rollout`
//! runs a suite task locally without any network ([`rollout`]).

pub mod adapters;
pub mod engine;
pub mod episodes;
pub mod fleet;
pub mod leases;
pub mod publish;
pub mod record;
pub mod rollout;
pub mod tail;
pub mod worker;
