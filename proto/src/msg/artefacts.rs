//! Weights and files between processes: adapter versions, blobs by hash, run files by hash.

use super::Epoch;
use bytes::Bytes;
use serde::{Deserialize, Serialize};

/// An adapter version published by the learner: PEFT-format weights and config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterVersion {
    /// The learner's incarnation: a newer one replaces every version of an older one.
    pub epoch: Epoch,
    /// Monotonic within an epoch; 0 is the base policy's (untrained) adapter.
    pub version: u64,
    /// Stage it was trained in.
    pub stage: u32,
    /// Adapter slot: DWE trains one per task (the task's name); otherwise "default".
    pub slot: String,
    /// `adapter_model.safetensors` bytes. Shared, not owned: decoded with
    /// [`crate::frame::decode_adapter`], they stay in the received buffer (on one host, the
    /// learner's shared-memory pages), and a clone is a reference count.
    pub safetensors: Bytes,
    /// `adapter_config.json` text.
    pub config_json: String,
    /// Deltas merged into the base weights so far (RETAIN), as safetensors keyed by parameter
    /// name; empty when the base is unchanged. Shared like `safetensors`.
    pub base_delta: Bytes,
}

/// Asks an artefact's owner for up to `len` bytes from `offset` of the blob named by its
/// SHA-256 (lower-case hex): how a spare machine gets what is not in its checkout (the base
/// checkpoint), in chunks, resuming where a cut link left off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlobRequest {
    /// The blob's SHA-256, lower-case hex.
    pub sha256: String,
    /// First byte wanted.
    pub offset: u64,
    /// Bytes wanted (the owner may send fewer).
    pub len: u32,
}

/// The owner's answer to a [`BlobRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BlobReply {
    /// Bytes `offset..offset + data.len()` of a blob of `total` bytes.
    Chunk {
        /// The blob's size.
        total: u64,
        /// Where `data` starts.
        offset: u64,
        /// The bytes.
        #[serde(with = "serde_bytes")]
        data: Vec<u8>,
    },
    /// The owner does not have it (or the range is past its end), and why.
    Missing {
        /// Why.
        reason: String,
    },
}

/// One file of a run directory named by its content: how a stage's adapter and checkpoint
/// travel between a learner on its own host and the coordinator that keeps the run.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct FileHash {
    /// Path relative to the run directory, `/`-separated (`learner/stage-1/state.json`).
    pub path: String,
    /// SHA-256 of its bytes, lower-case hex.
    pub sha256: String,
    /// Size in bytes.
    pub size: u64,
}
