//! What crl's processes say to each other.
//!
//! Coordinator, actors and learner meet only on the wire (Zenoh). This crate is the one place
//! that defines what is said there: the message types ([`msg`]), the key expressions they are
//! said on ([`keys`]), who may say it in a secured run ([`acl`]), how a message becomes bytes ([`frame`]), the rules for names that arrive over the network ([`names`]), joining a secured run with a token ([`join`]) and the run configuration every
//! process reads ([`config`]).

pub mod acl;
pub mod config;
pub mod frame;
pub mod join;
pub mod keys;
pub mod msg;
pub mod names;

pub use bytes::Bytes;
pub use frame::{decode, decode_adapter, encode, FrameError, Message, PROTOCOL_VERSION};
