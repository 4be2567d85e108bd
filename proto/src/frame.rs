//! Binary frames: `magic (4) | protocol version (u16 LE) | kind (u8) | bincode body`.
//!
//! Decoding never panics: anything that is not a frame of this protocol is a typed
//! [`FrameError`], so a receiver counts, logs and drops it.

use crate::msg::*;
use serde::{de::DeserializeOwned, Serialize};

/// First bytes of every crl frame.
pub const MAGIC: [u8; 4] = *b"CRLW";
/// Bumped whenever a message's encoding changes.
pub const PROTOCOL_VERSION: u16 = 6;
/// Magic + version + kind.
pub const HEADER_LEN: usize = 7;
/// The largest frame a process decodes unless the run config says otherwise
/// (`zenoh.max_frame_mb`): room for the largest legitimate message, an adapter with RETAIN's
/// merged deltas or a long episode of camera frames, far below what would exhaust memory.
pub const DEFAULT_MAX_FRAME_BYTES: usize = 256 << 20;

static MAX_FRAME_BYTES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(DEFAULT_MAX_FRAME_BYTES);

/// Sets the process's frame limit (from `zenoh.max_frame_mb`, once the run config is known).
pub fn set_max_frame_bytes(limit: usize) {
    MAX_FRAME_BYTES.store(limit, std::sync::atomic::Ordering::Relaxed);
}

/// The process's frame limit: a larger frame is refused before any of it is decoded.
pub fn max_frame_bytes() -> usize {
    MAX_FRAME_BYTES.load(std::sync::atomic::Ordering::Relaxed)
}

/// Why bytes are not a message.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FrameError {
    /// Fewer bytes than a header.
    #[error("frame too short: {0} bytes, a header needs {HEADER_LEN}")]
    TooShort(usize),
    /// More bytes than the frame limit.
    #[error("frame too large: {size} bytes, the limit is {limit} (raise zenoh.max_frame_mb on every process if such messages are legitimate)")]
    TooLarge {
        /// The frame's size.
        size: usize,
        /// The limit.
        limit: usize,
    },
    /// Not a crl frame at all.
    #[error("not a crl frame: magic {0:02x?}, expected {MAGIC:02x?}")]
    BadMagic([u8; 4]),
    /// A frame of another protocol version.
    #[error("protocol version mismatch: frame has v{got}, this build speaks v{expected}; run the same crl version on every machine")]
    Version {
        /// In the frame.
        got: u16,
        /// Ours.
        expected: u16,
    },
    /// A kind byte no message has.
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// A valid header but the wrong kind of message for this topic.
    #[error("expected a {expected} frame, got {got}")]
    WrongKind {
        /// What the receiver wanted.
        expected: &'static str,
        /// What came.
        got: &'static str,
    },
    /// The body does not decode.
    #[error("{kind} body does not decode: {reason}")]
    Body {
        /// Message kind.
        kind: &'static str,
        /// bincode's reason.
        reason: String,
    },
}

/// A message type that travels in a frame, with its kind byte.
pub trait Message: Serialize + DeserializeOwned {
    /// Kind byte in the header.
    const KIND: u8;
    /// Human name, for errors and logs.
    const NAME: &'static str;
}

macro_rules! messages {
    ($($ty:ident = $kind:literal),* $(,)?) => {
        $(impl Message for $ty { const KIND: u8 = $kind; const NAME: &'static str = stringify!($ty); })*
        /// The name of a kind byte, if any message has it.
        pub fn kind_name(kind: u8) -> Option<&'static str> {
            match kind { $($kind => Some(stringify!($ty)),)* _ => None }
        }
    };
}

messages! {
    WorkRequest = 1,
    WorkReply = 2,
    Trajectory = 3,
    EvalResult = 4,
    AdapterVersion = 5,
    LearnerCommand = 6,
    LearnerReply = 7,
    BlobRequest = 8,
    BlobReply = 9,
    LearnerJoin = 10,
    LearnerAssignment = 11,
    WorkReady = 12,
}

fn bincode_config() -> impl bincode::config::Config {
    // A fixed, explicit configuration: little-endian, variable-length integers, and a cap
    // on allocations so that a forged length cannot exhaust memory.
    bincode::config::standard().with_limit::<{ 1 << 30 }>()
}

/// Decodes `$body` with `$decode` (bincode's `decode_from_slice` or `borrow_decode_from_slice`)
/// under an allocation cap proportional to the body's size: bincode reserves what a length
/// prefix claims before it reads the bytes, so a 20-byte frame that claims a 1 GiB string
/// would otherwise reserve 1 GiB. The cap is a type-level constant, so bodies go by size class
/// (×16 apart), each class capped at 64× its largest body: a legitimate body claims at most a
/// few times its length (varint integers are claimed at their in-memory size), a forged one at
/// most 64 × 16 × its length, and never more than 1 GiB.
macro_rules! decode_capped {
    ($decode:path, $body:expr) => {{
        let body: &[u8] = $body;
        let config = bincode::config::standard();
        if body.len() <= 4096 {
            $decode(body, config.with_limit::<{ 4096 * 64 }>())
        } else if body.len() <= 65536 {
            $decode(body, config.with_limit::<{ 65536 * 64 }>())
        } else if body.len() <= 1048576 {
            $decode(body, config.with_limit::<{ 1048576 * 64 }>())
        } else if body.len() <= 16777216 {
            $decode(body, config.with_limit::<{ 16777216 * 64 }>())
        } else {
            $decode(body, bincode_config())
        }
    }};
}

/// Decodes a message body within its size class's allocation cap ([`decode_capped`]).
fn decode_body<M: Message>(body: &[u8]) -> Result<(M, usize), bincode::error::DecodeError> {
    decode_capped!(bincode::serde::decode_from_slice, body)
}

/// The header of an `M` frame: magic, protocol version, kind.
fn header<M: Message>() -> [u8; HEADER_LEN] {
    let v = PROTOCOL_VERSION.to_le_bytes();
    [MAGIC[0], MAGIC[1], MAGIC[2], MAGIC[3], v[0], v[1], M::KIND]
}

/// Encodes a message as a frame.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&header::<M>());
    // Encoding our own types into a Vec cannot fail: every type is plain data.
    let body = bincode::serde::encode_to_vec(msg, bincode_config()).expect("crl messages always encode");
    out.extend_from_slice(&body);
    out
}

/// The length of `msg`'s frame, for a caller that writes it into a buffer of its own
/// ([`encode_into`]: a shared-memory buffer, so that a large frame is written once).
pub fn encoded_len<M: Message>(msg: &M) -> usize {
    let mut size = bincode::enc::write::SizeWriter::default();
    bincode::serde::encode_into_writer(msg, &mut size, bincode_config()).expect("crl messages always encode");
    HEADER_LEN + size.bytes_written
}

/// Writes `msg`'s frame into `out`, which must be [`encoded_len`] bytes long.
pub fn encode_into<M: Message>(msg: &M, out: &mut [u8]) {
    assert!(out.len() >= HEADER_LEN, "encode_into: a buffer of {} bytes cannot hold a frame", out.len());
    out[..HEADER_LEN].copy_from_slice(&header::<M>());
    let used = bincode::serde::encode_into_slice(msg, &mut out[HEADER_LEN..], bincode_config())
        .expect("encode_into: the buffer is encoded_len bytes long");
    assert_eq!(HEADER_LEN + used, out.len(), "encode_into: the buffer is not encoded_len bytes long");
}

/// An [`AdapterVersion`] whose byte fields borrow from the frame (same fields, same order:
/// `decode_adapter` is tested to agree with [`decode`]).
#[derive(serde::Deserialize)]
struct AdapterVersionRef<'a> {
    epoch: Epoch,
    version: u64,
    stage: u32,
    slot: String,
    #[serde(borrow)]
    safetensors: &'a [u8],
    config_json: String,
    #[serde(borrow)]
    base_delta: &'a [u8],
}

/// Decodes an adapter frame without copying its weights: `safetensors` and `base_delta`
/// are slices of `frame` (a 200 MB adapter reaches each local actor as a view of the
/// learner's shared-memory buffer, not as eight copies of it).
pub fn decode_adapter(frame: bytes::Bytes) -> Result<AdapterVersion, FrameError> {
    // The byte fields are borrowed, but the strings are owned: a forged length on one would
    // reserve what it claims, so the adapter's body has the same cap as every other body.
    let r: AdapterVersionRef = checked_decode::<AdapterVersion, _>(&frame, max_frame_bytes(), |body| {
        decode_capped!(bincode::serde::borrow_decode_from_slice, body)
    })?;
    let view = |part: &[u8]| frame.slice_ref(part);
    Ok(AdapterVersion {
        epoch: r.epoch,
        version: r.version,
        stage: r.stage,
        slot: r.slot,
        safetensors: view(r.safetensors),
        config_json: r.config_json,
        base_delta: view(r.base_delta),
    })
}

/// Reads a frame's header: its kind byte, after checking magic and version.
pub fn peek_kind(bytes: &[u8]) -> Result<u8, FrameError> {
    if bytes.len() < HEADER_LEN {
        return Err(FrameError::TooShort(bytes.len()));
    }
    let magic = [bytes[0], bytes[1], bytes[2], bytes[3]];
    if magic != MAGIC {
        return Err(FrameError::BadMagic(magic));
    }
    let got = u16::from_le_bytes([bytes[4], bytes[5]]);
    if got != PROTOCOL_VERSION {
        return Err(FrameError::Version { got, expected: PROTOCOL_VERSION });
    }
    Ok(bytes[6])
}

/// Decodes a frame that must hold an `M`, within the process's frame limit.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, FrameError> {
    decode_within(bytes, max_frame_bytes())
}

/// Decodes a frame that must hold an `M` and be at most `limit` bytes long.
pub fn decode_within<M: Message>(bytes: &[u8], limit: usize) -> Result<M, FrameError> {
    checked_decode::<M, _>(bytes, limit, decode_body::<M>)
}

/// The checks every frame passes, around `body_decoder` (which reads the body into `T`, an
/// `M` or a view of one): the size limit, the header, `M`'s kind, a body that decodes
/// with no trailing bytes.
fn checked_decode<'a, M: Message, T>(
    bytes: &'a [u8],
    limit: usize,
    body_decoder: impl FnOnce(&'a [u8]) -> Result<(T, usize), bincode::error::DecodeError>,
) -> Result<T, FrameError> {
    if bytes.len() > limit {
        return Err(FrameError::TooLarge { size: bytes.len(), limit });
    }
    let kind = peek_kind(bytes)?;
    if kind != M::KIND {
        return Err(match kind_name(kind) {
            Some(got) => FrameError::WrongKind { expected: M::NAME, got },
            None => FrameError::UnknownKind(kind),
        });
    }
    let body = &bytes[HEADER_LEN..];
    let (msg, used) = body_decoder(body).map_err(|e| FrameError::Body { kind: M::NAME, reason: e.to_string() })?;
    if used != body.len() {
        return Err(FrameError::Body { kind: M::NAME, reason: format!("{} trailing bytes", body.len() - used) });
    }
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytes::Bytes;
    use proptest::prelude::*;

    #[test]
    fn a_forged_shape_is_inconsistent_without_overflowing() {
        let t = Tensor { dtype: DType::F32, shape: vec![u32::MAX; 4], data: vec![0; 16] };
        assert_eq!(t.numel(), usize::MAX);
        assert!(!t.is_consistent());
        assert!(Tensor::from_f32(vec![2, 2], &[1.0, 2.0, 3.0, 4.0]).is_consistent());
    }

    fn tensor() -> impl Strategy<Value = Tensor> {
        (prop::collection::vec(0u32..5, 0..4), prop::sample::select(vec![DType::U8, DType::F32, DType::I64])).prop_map(
            |(shape, dtype)| {
                let n: usize = shape.iter().map(|&d| d as usize).product::<usize>() * dtype.size();
                Tensor { dtype, shape, data: (0..n).map(|i| i as u8).collect() }
            },
        )
    }

    fn name() -> impl Strategy<Value = String> {
        "[a-z0-9_ -]{0,12}"
    }

    fn episodes() -> impl Strategy<Value = Vec<EpisodeSpec>> {
        prop::collection::vec(
            (any::<u64>(), any::<u32>(), any::<u64>()).prop_map(|(episode_id, init_state, seed)| EpisodeSpec {
                episode_id,
                init_state,
                seed,
            }),
            0..5,
        )
    }

    fn work_item() -> impl Strategy<Value = WorkItem> {
        (
            any::<u64>(),
            any::<u64>(),
            any::<bool>(),
            any::<u32>(),
            name(),
            episodes(),
            any::<u64>(),
            prop::option::of(name()),
            any::<u64>(),
        )
            .prop_map(
                |(work_id, epoch, train, stage, task, episodes, min_policy_version, adapter_slot, trains_version)| {
                    WorkItem {
                        work_id,
                        epoch,
                        kind: if train { WorkKind::Train } else { WorkKind::Eval },
                        stage,
                        task,
                        episodes,
                        min_policy_version,
                        adapter_slot,
                        trains_version,
                    }
                },
            )
    }

    fn trajectory() -> impl Strategy<Value = Trajectory> {
        (
            (any::<u64>(), any::<u64>(), any::<u32>(), any::<u32>(), name(), name(), any::<u32>()),
            (any::<u64>(), any::<u64>(), any::<u64>(), name(), prop::collection::vec((name(), tensor()), 0..3)),
            (
                tensor(),
                tensor(),
                prop::collection::vec(any::<u32>(), 0..5),
                tensor(),
                any::<bool>(),
                prop::option::of(name()),
                any::<u64>(),
                prop::collection::vec(any::<u8>(), 0..33),
            ),
        )
            .prop_map(
                |(
                    (episode_id, work_id, group_size, stage, task, instruction, init_state),
                    (seed, policy_version, trains_version, actor, obs),
                    (tokens, logp, decision_steps, rewards, success, error, epoch, lease_tag),
                )| Trajectory {
                    episode_id,
                    epoch,
                    work_id,
                    group_size,
                    stage,
                    task,
                    instruction,
                    init_state,
                    seed,
                    policy_version,
                    trains_version,
                    actor,
                    obs,
                    tokens,
                    logp,
                    decision_steps,
                    rewards,
                    success,
                    error,
                    lease_tag,
                },
            )
    }

    fn roundtrip<M: Message + PartialEq + std::fmt::Debug>(m: M) {
        let bytes = encode(&m);
        assert_eq!(decode::<M>(&bytes).unwrap(), m);
    }

    proptest! {
        #[test]
        fn work_requests_roundtrip(actor in name(), lease_id in any::<u64>(), epoch in any::<u64>(), which in 0u8..4) {
            roundtrip(match which {
                0 => WorkRequest::Lease { actor },
                1 => WorkRequest::Complete { actor, lease_id, epoch },
                2 => WorkRequest::Renew { actor, lease_id, epoch },
                _ => WorkRequest::Release { actor, lease_id, epoch },
            });
        }

        #[test]
        fn work_replies_roundtrip(item in work_item(), lease_id in any::<u64>(), deadline_ms in any::<u64>(), which in 0u8..5, reason in name()) {
            roundtrip(match which {
                0 => WorkReply::Lease(Lease { lease_id, deadline_ms, item, tag: reason.clone().into_bytes() }),
                1 => WorkReply::Idle { retry_ms: deadline_ms },
                2 => WorkReply::Finished,
                3 => WorkReply::Ack,
                _ => WorkReply::Rejected { reason },
            });
        }

        #[test]
        fn trajectories_roundtrip(t in trajectory()) { roundtrip(t); }

        #[test]
        fn eval_results_roundtrip(episode_id in any::<u64>(), epoch in any::<u64>(), work_id in any::<u64>(), stage in any::<u32>(), task in name(), init_state in any::<u32>(), policy_version in any::<u64>(), actor in name(), success in any::<bool>(), steps in any::<u32>(), error in prop::option::of(name())) {
            roundtrip(EvalResult { episode_id, epoch, work_id, stage, task, init_state, policy_version, actor, success, steps, error });
        }

        #[test]
        fn adapters_roundtrip(epoch in any::<u64>(), version in any::<u64>(), stage in any::<u32>(), slot in name(), safetensors in prop::collection::vec(any::<u8>(), 0..64), config_json in name(), base_delta in prop::collection::vec(any::<u8>(), 0..64)) {
            let a = AdapterVersion { epoch, version, stage, slot, safetensors: safetensors.into(), config_json, base_delta: base_delta.into() };
            let bytes = encode(&a);
            prop_assert_eq!(encoded_len(&a), bytes.len());
            let mut into = vec![0u8; bytes.len()];
            encode_into(&a, &mut into);
            prop_assert_eq!(&into, &bytes);
            // the zero-copy decoder reads what the copying one reads, and its weights are views
            let frame = Bytes::from(bytes.clone());
            let viewed = decode_adapter(frame.clone()).unwrap();
            prop_assert_eq!(&viewed, &a);
            if !viewed.safetensors.is_empty() {
                let at = viewed.safetensors.as_ptr() as usize - frame.as_ptr() as usize;
                prop_assert!(at + viewed.safetensors.len() <= frame.len(), "the weights should lie inside the frame");
            }
            roundtrip(a);
        }

        #[test]
        fn learner_messages_roundtrip(stage in any::<u32>(), tasks in prop::collection::vec(name(), 0..3), dir in name(), version in any::<u64>(), episodes in any::<u64>(), which in 0u8..4) {
            roundtrip(match which {
                0 => LearnerCommand::BeginStage { stage, tasks: tasks.clone() },
                1 => LearnerCommand::EndStage { stage },
                2 => LearnerCommand::Shutdown,
                _ => LearnerCommand::Ping,
            });
            let files = tasks.clone().iter().map(|t| FileHash { path: format!("learner/stage-{stage}/{t}"), sha256: dir.clone(), size: episodes }).collect::<Vec<_>>();
            roundtrip(LearnerReply::Ok { epoch: version ^ episodes, version, episodes, files: files.clone(), closed: vec![version, episodes] });
            roundtrip(LearnerReply::Error { reason: dir.clone() });
            roundtrip(LearnerReply::Stopping);
            roundtrip(LearnerJoin { host: dir.clone(), serving: (which > 1).then_some(version) });
            roundtrip(match which {
                0 => LearnerAssignment::Assigned { epoch: version, id: dir.clone(), resume_stage: stage, checkpoint: files, lease_key: dir.into_bytes() },
                1 => LearnerAssignment::Busy { epoch: version },
                2 => LearnerAssignment::Superseded { epoch: version },
                _ => LearnerAssignment::Local,
            });
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
            let _ = decode::<Trajectory>(&bytes);
            let _ = decode::<WorkRequest>(&bytes);
            let _ = decode::<WorkReply>(&bytes);
            let _ = decode::<AdapterVersion>(&bytes);
            let _ = decode_adapter(Bytes::from(bytes));
        }

        #[test]
        fn arbitrary_bodies_behind_a_valid_header_never_panic(body in prop::collection::vec(any::<u8>(), 0..256), kind in 0u8..13) {
            let mut bytes = MAGIC.to_vec();
            bytes.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
            bytes.push(kind);
            bytes.extend_from_slice(&body);
            let _ = decode::<Trajectory>(&bytes);
            let _ = decode::<EvalResult>(&bytes);
            let _ = decode::<LearnerCommand>(&bytes);
            let _ = decode::<LearnerAssignment>(&bytes);
            let _ = decode_adapter(Bytes::from(bytes));
        }
    }

    #[test]
    fn a_trajectory_that_cannot_be_trained_on_says_why() {
        let good = Trajectory {
            episode_id: 1,
            epoch: 1,
            work_id: 1,
            group_size: 4,
            stage: 1,
            task: "t".into(),
            instruction: "i".into(),
            init_state: 0,
            seed: 0,
            policy_version: 0,
            trains_version: 1,
            actor: "a".into(),
            obs: vec![("proprio".into(), Tensor::from_f32(vec![2, 3], &[0.0; 6]))],
            tokens: Tensor {
                dtype: DType::I64,
                shape: vec![2, ACTION_DIM],
                data: vec![0; 2 * ACTION_DIM as usize * 8],
            },
            logp: Tensor::from_f32(vec![2, ACTION_DIM], &[-0.5; 2 * ACTION_DIM as usize]),
            decision_steps: vec![1, 1],
            rewards: Tensor::from_f32(vec![2], &[0.0, 1.0]),
            success: true,
            error: None,
            lease_tag: vec![],
        };
        assert_eq!(good.check(4), Ok(()));
        let refused = |f: &dyn Fn(&mut Trajectory), why: &str| {
            let mut t = good.clone();
            f(&mut t);
            let e = t.check(4).unwrap_err();
            assert!(e.contains(why), "{e}");
        };
        refused(&|t| t.group_size = 1 << 30, "group_size");
        refused(&|t| t.rewards = Tensor::from_f32(vec![2], &[0.0, f32::NAN]), "not finite");
        refused(
            &|t| t.logp = Tensor::from_f32(vec![2, ACTION_DIM], &[f32::INFINITY; 2 * ACTION_DIM as usize]),
            "log-probability",
        );
        refused(&|t| t.logp = Tensor::from_f32(vec![2, ACTION_DIM], &[0.5; 2 * ACTION_DIM as usize]), "above 0");
        refused(&|t| t.tokens.shape = vec![2, 3], "tokens");
        refused(&|t| t.tokens.data[0..8].copy_from_slice(&(-3i64).to_le_bytes()), "negative");
        refused(&|t| t.obs[0].1 = Tensor::from_f32(vec![3, 2], &[0.0; 6]), "obs proprio");
        refused(&|t| t.obs[0].1.shape = vec![u32::MAX, u32::MAX, u32::MAX], "obs proprio");
        refused(&|t| t.rewards = Tensor::from_f32(vec![1, 2], &[0.0, 0.0]), "rewards");
        refused(&|t| t.decision_steps = vec![1, 0], "0 env steps");
        refused(&|t| t.decision_steps = vec![1, 2], "add up to 3");
        refused(&|t| t.decision_steps = vec![2], "1 rows");
        refused(&|t| t.logp = Tensor::from_f32(vec![2], &[-0.5; 2]), "logp");
        refused(&|t| t.tokens = Tensor { dtype: DType::U8, shape: vec![2, 7], data: vec![0; 14] }, "neither");
        // A chunk: one decision of 3 tokens' rows executed for both steps.
        let mut chunk = good.clone();
        chunk.tokens =
            Tensor { dtype: DType::I64, shape: vec![1, 2, ACTION_DIM], data: vec![0; 2 * ACTION_DIM as usize * 8] };
        chunk.logp = Tensor::from_f32(vec![1, 2 * ACTION_DIM], &[-0.5; 2 * ACTION_DIM as usize]);
        chunk.obs = vec![("proprio".into(), Tensor::from_f32(vec![1, 3], &[0.0; 3]))];
        chunk.decision_steps = vec![2];
        assert_eq!(chunk.check(4), Ok(()));
        // A flow chain: continuous samples, log-densities may be above 0 but must be finite.
        let mut flow = chunk.clone();
        flow.tokens = Tensor::from_f32(vec![1, 3, 2, ACTION_DIM], &[0.25; 6 * ACTION_DIM as usize]);
        flow.logp = Tensor::from_f32(vec![1, 2], &[3.5, 4.0]);
        assert_eq!(flow.check(4), Ok(()));
        let mut bad = flow.clone();
        bad.tokens = Tensor::from_f32(vec![1, 3, 2, ACTION_DIM], &[f32::NAN; 6 * ACTION_DIM as usize]);
        assert!(bad.check(4).unwrap_err().contains("continuous sample"));
        // An episode the simulator ended is not trained on: its columns are not checked.
        let mut errored = good.clone();
        errored.rewards = Tensor::from_f32(vec![1], &[f32::NAN]);
        errored.error = Some("the simulator raised".into());
        assert_eq!(errored.check(4), Ok(()));
    }

    #[test]
    fn a_frame_above_the_limit_is_refused_before_decoding() {
        let bytes = encode(&AdapterVersion {
            epoch: 1,
            version: 1,
            stage: 1,
            slot: "s".into(),
            safetensors: vec![0; 4096].into(),
            config_json: String::new(),
            base_delta: Bytes::new(),
        });
        assert!(decode_within::<AdapterVersion>(&bytes, bytes.len()).is_ok());
        let err = decode_within::<AdapterVersion>(&bytes, 1024).unwrap_err();
        assert_eq!(err, FrameError::TooLarge { size: bytes.len(), limit: 1024 });
        assert!(err.to_string().contains("zenoh.max_frame_mb"), "{err}");
    }

    fn unhex(hex: &str) -> Vec<u8> {
        (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect()
    }

    #[test]
    fn the_wire_format_is_what_tests_harness_py_writes_by_hand() {
        // tests/harness.py `eval_result(10**12, 1, 5, 2, "reach-left", 0, 3, "intruder", True, 4)`.
        let hex = "43524c57060004fd0010a5d4e80000000105020a72656163682d6c656674000308696e747275646572010400";
        let bytes = unhex(hex);
        let r = EvalResult {
            episode_id: 1_000_000_000_000,
            epoch: 1,
            work_id: 5,
            stage: 2,
            task: "reach-left".into(),
            init_state: 0,
            policy_version: 3,
            actor: "intruder".into(),
            success: true,
            steps: 4,
            error: None,
        };
        assert_eq!(decode::<EvalResult>(&bytes), Ok(r.clone()));
        assert_eq!(encode(&r), bytes);
        // `trajectory(9, 1, 5, 4, 2, "reach-up", 3, "intruder")`: one step, tensors included.
        let hex = "43524c5706000309010504020872656163682d7570000000030408696e7472756465720002020107380000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000010201071c000080bf000080bf000080bf000080bf000080bf000080bf000080bf0101010101040000803f010000";
        let bytes = unhex(hex);
        let t = Trajectory {
            episode_id: 9,
            epoch: 1,
            work_id: 5,
            group_size: 4,
            stage: 2,
            task: "reach-up".into(),
            instruction: String::new(),
            init_state: 0,
            seed: 0,
            policy_version: 3,
            trains_version: 4,
            actor: "intruder".into(),
            obs: vec![],
            tokens: Tensor { dtype: DType::I64, shape: vec![1, ACTION_DIM], data: vec![0; 8 * ACTION_DIM as usize] },
            logp: Tensor::from_f32(vec![1, ACTION_DIM], &[-1.0; ACTION_DIM as usize]),
            decision_steps: vec![1],
            rewards: Tensor::from_f32(vec![1], &[1.0]),
            success: true,
            error: None,
            lease_tag: vec![],
        };
        assert_eq!(decode::<Trajectory>(&bytes), Ok(t.clone()));
        assert_eq!(t.check(4), Ok(()), "it passes the shape checks: only its stage and task give it away");
    }

    #[test]
    fn another_version_names_both_versions() {
        let mut bytes = encode(&WorkRequest::Lease { actor: "a".into() });
        bytes[4..6].copy_from_slice(&7u16.to_le_bytes());
        let err = decode::<WorkRequest>(&bytes).unwrap_err();
        assert_eq!(err, FrameError::Version { got: 7, expected: PROTOCOL_VERSION });
        let text = err.to_string();
        assert!(text.contains("v7") && text.contains(&format!("v{PROTOCOL_VERSION}")), "{text}");
    }

    #[test]
    fn wrong_kind_and_garbage_are_typed() {
        let bytes = encode(&WorkRequest::Lease { actor: "a".into() });
        assert_eq!(
            decode::<Trajectory>(&bytes).unwrap_err(),
            FrameError::WrongKind { expected: "Trajectory", got: "WorkRequest" }
        );
        assert!(matches!(decode::<Trajectory>(b"hello world"), Err(FrameError::BadMagic(_))));
        assert_eq!(decode::<Trajectory>(b"CRL").unwrap_err(), FrameError::TooShort(3));
        let mut truncated = encode(&WorkRequest::Lease { actor: "abcdef".into() });
        truncated.truncate(truncated.len() - 2);
        assert!(matches!(decode::<WorkRequest>(&truncated), Err(FrameError::Body { .. })));
    }

    #[test]
    fn large_tensors_travel_as_bytes() {
        // serde_bytes keeps a frame's size equal to the payload plus a small header.
        let t = Tensor { dtype: DType::U8, shape: vec![40, 64, 64, 3], data: vec![7; 40 * 64 * 64 * 3] };
        let bytes = encode(&AdapterVersion {
            epoch: 1,
            version: 1,
            stage: 1,
            slot: "default".into(),
            safetensors: t.data.clone().into(),
            config_json: String::new(),
            base_delta: Bytes::new(),
        });
        assert!(bytes.len() < t.data.len() + 64);
    }
}
