//! The frame decoder against arbitrary input: no panic, and no allocation that the input does
//! not pay for. A forged length prefix ("a vector of 2⁴⁰ tensors") must not make the decoder
//! reserve memory it will never fill; this binary's allocator records the largest single
//! allocation made while decoding.
//!
//! `make test` runs proptest's default number of cases; `make fuzz` runs 10⁶ of each
//! (`PROPTEST_CASES=1000000`, release build).

use proptest::prelude::*;
use proto::msg::*;
use proto::{decode, encode, Message, PROTOCOL_VERSION};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, noting the largest request of the current thread while armed.
struct Watch;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Watch {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

fn note(size: usize) {
    // `try_with`: the thread-locals may be gone while a thread exits.
    let _ = ARMED.try_with(|a| {
        if a.get() {
            let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
        }
    });
}

#[global_allocator]
static WATCH: Watch = Watch;

/// The largest single allocation `f` made on this thread.
fn largest_allocation(f: impl FnOnce()) -> usize {
    LARGEST.with(|l| l.set(0));
    ARMED.with(|a| a.set(true));
    f();
    ARMED.with(|a| a.set(false));
    LARGEST.with(|l| l.get())
}

/// What decoding `len` bytes may reserve at once, whatever a length prefix claims: the
/// decoder's cap for the size class of a body of `len` bytes (`proto::frame`: 64 × the
/// class's largest body, classes 16× apart, the smallest 4 KiB) for strings and byte
/// buffers, and 1 MiB for a sequence, which serde reserves at most before it has seen its
/// elements (`serde::de::size_hint::cautious`).
fn allowance(len: usize) -> usize {
    let cap = 64 * [4096usize, 65536, 1 << 20, 1 << 24].into_iter().find(|&c| len <= c).unwrap_or(1 << 24);
    cap.max(1 << 20)
}

fn with_header(kind: u8, body: &[u8]) -> Vec<u8> {
    let mut bytes = b"CRLW".to_vec();
    bytes.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    bytes.push(kind);
    bytes.extend_from_slice(body);
    bytes
}

fn decode_all(bytes: &[u8]) {
    let _ = decode::<WorkRequest>(bytes);
    let _ = decode::<WorkReply>(bytes);
    let _ = decode::<Trajectory>(bytes);
    let _ = decode::<EvalResult>(bytes);
    let _ = decode::<AdapterVersion>(bytes);
    let _ = proto::decode_adapter(proto::Bytes::copy_from_slice(bytes));
    let _ = decode::<LearnerCommand>(bytes);
    let _ = decode::<LearnerReply>(bytes);
    let _ = decode::<BlobRequest>(bytes);
    let _ = decode::<BlobReply>(bytes);
    let _ = decode::<LearnerJoin>(bytes);
    let _ = decode::<LearnerAssignment>(bytes);
}

/// A real frame of kind `M`, so that mutations start from something that nearly decodes.
fn seed<M: Message>(m: &M) -> Vec<u8> {
    encode(m)
}

/// A trajectory of `steps` single-step decisions whose camera image is `rgb`.
fn trajectory(rgb: Tensor, steps: u32) -> Trajectory {
    let n = steps as usize;
    Trajectory {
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
        obs: vec![("rgb".into(), rgb)],
        tokens: Tensor { dtype: DType::I64, shape: vec![steps, 7], data: vec![0; n * 56] },
        logp: Tensor::from_f32(vec![steps, 7], &vec![-0.5; n * 7]),
        decision_steps: vec![1; n],
        rewards: Tensor::from_f32(vec![steps], &vec![1.0; n]),
        success: true,
        error: None,
        lease_tag: vec![0; 32],
    }
}

fn seeds() -> Vec<Vec<u8>> {
    vec![
        seed(&WorkRequest::Complete { actor: "actor-0".into(), lease_id: 3, epoch: 1 }),
        seed(&trajectory(Tensor { dtype: DType::U8, shape: vec![2, 2, 2, 3], data: vec![0; 24] }, 2)),
        seed(&AdapterVersion {
            epoch: 1,
            version: 2,
            stage: 1,
            slot: "default".into(),
            safetensors: vec![1; 40].into(),
            config_json: "{}".into(),
            base_delta: Default::default(),
        }),
        seed(&LearnerReply::Ok {
            epoch: 1,
            version: 2,
            episodes: 3,
            files: vec![FileHash { path: "p".into(), sha256: "s".into(), size: 1 }],
            closed: vec![4, 5],
        }),
        seed(&LearnerAssignment::Assigned {
            epoch: 1,
            id: "learner-1".into(),
            resume_stage: 0,
            checkpoint: vec![],
            lease_key: vec![7; 32],
        }),
    ]
}

proptest! {
    #[test]
    fn arbitrary_bodies_behind_every_header_decode_within_their_allowance(kind in 0u8..13, body in prop::collection::vec(any::<u8>(), 0..512)) {
        let bytes = with_header(kind, &body);
        let largest = largest_allocation(|| decode_all(&bytes));
        prop_assert!(largest <= allowance(bytes.len()), "{} bytes allocated {largest} at once", bytes.len());
    }

    #[test]
    fn mutated_real_frames_decode_within_their_allowance(which in 0usize..5, edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), cut in any::<prop::sample::Index>()) {
        let mut bytes = seeds()[which].clone();
        for (at, b) in &edits {
            let i = at.index(bytes.len());
            bytes[i] = *b;
        }
        // Big length prefixes are what a forger writes: make some.
        let n = cut.index(bytes.len() + 1);
        bytes.truncate(n.max(proto::frame::HEADER_LEN));
        let largest = largest_allocation(|| decode_all(&bytes));
        prop_assert!(largest <= allowance(bytes.len()), "{} bytes allocated {largest} at once", bytes.len());
    }
}

#[test]
fn a_forged_length_prefix_reserves_no_more_than_the_allowance() {
    // A trajectory whose observation list claims 2⁶⁴−1 entries, in 30 bytes.
    let mut body = vec![1, 1, 1, 4, 1, 1, b't', 1, b'i', 0, 0, 0, 1, b'a'];
    body.push(253);
    body.extend_from_slice(&u64::MAX.to_le_bytes());
    let bytes = with_header(Trajectory::KIND, &body);
    let mut result = None;
    let largest = largest_allocation(|| result = Some(decode::<Trajectory>(&bytes)));
    assert!(result.unwrap().is_err());
    assert!(largest <= allowance(bytes.len()), "allocated {largest} at once");
}

#[test]
fn a_forged_string_length_in_an_adapter_reserves_no_more_than_the_allowance() {
    // An adapter (epoch 0, version 0, stage 0) whose slot name claims 2²⁴ bytes, in 15; the
    // zero-copy decoder the actors use borrows the weights but owns the strings.
    let bytes = with_header(AdapterVersion::KIND, &[0, 0, 0, 252, 0, 0, 0, 1]);
    let mut result = None;
    let largest = largest_allocation(|| result = Some(proto::decode_adapter(proto::Bytes::copy_from_slice(&bytes))));
    assert!(result.unwrap().is_err());
    assert!(largest <= allowance(bytes.len()), "allocated {largest} at once");
}

/// Body lengths inside each size class of the decoder's cap (≤ 4 KiB, 64 KiB, 1 MiB,
/// 16 MiB, and beyond: the 1 GiB class), so that every class's cap is exercised.
const CLASS_LENGTHS: [usize; 5] = [3_000, 60_000, 1_000_000, 16_000_000, 17_000_000];

/// A real trajectory frame whose camera image holds `len` bytes, and where in it the image's
/// length prefix sits (bincode's varint: a marker byte, then the length little-endian).
fn trajectory_of(len: usize) -> (Vec<u8>, usize, usize) {
    let frame = encode(&trajectory(Tensor { dtype: DType::U8, shape: vec![len as u32], data: vec![7; len] }, 1));
    let prefix: Vec<u8> = if len < 65536 {
        [vec![251], (len as u16).to_le_bytes().to_vec()].concat()
    } else {
        [vec![252], (len as u32).to_le_bytes().to_vec()].concat()
    };
    // The image's prefix is followed by its bytes (all 7s): the first match with that tail.
    let at = (0..frame.len() - prefix.len())
        .find(|&i| frame[i..].starts_with(&prefix) && frame.get(i + prefix.len()) == Some(&7))
        .expect("the image's length prefix is in the frame");
    (frame, at, prefix.len())
}

#[test]
fn every_size_class_decodes_a_real_frame_and_caps_a_forged_length() {
    for len in CLASS_LENGTHS {
        let (frame, at, width) = trajectory_of(len);
        let mut decoded = None;
        let largest = largest_allocation(|| decoded = Some(decode::<Trajectory>(&frame)));
        let t = decoded.unwrap().unwrap_or_else(|e| panic!("a real {len}-byte image does not decode: {e}"));
        assert_eq!(t.obs[0].1.data.len(), len);
        assert!(largest <= allowance(frame.len()), "{len}: a real frame allocated {largest} at once");
        // The same frame claiming more than its class allows, and the most a prefix can
        // claim (4 GiB, beyond every class): refused, having reserved no more than the class
        // allows. A class capped too high would reserve the first claim here.
        for claim in [allowance(frame.len() + 2) + 1, u32::MAX as usize] {
            let forged = [&frame[..at], &[252], &(claim as u32).to_le_bytes(), &frame[at + width..]].concat();
            let mut result = None;
            let largest = largest_allocation(|| result = Some(decode::<Trajectory>(&forged)));
            assert!(result.unwrap().is_err(), "{len}: a claim of {claim} bytes decoded");
            assert!(largest <= allowance(forged.len()), "{len}: a claim of {claim} bytes allocated {largest} at once");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn mutated_frames_of_every_size_class_decode_within_their_allowance(class in 0usize..5, edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), cut in any::<prop::sample::Index>()) {
        let (mut bytes, at, width) = trajectory_of(CLASS_LENGTHS[class]);
        // One edit always lands on the image's length prefix, the rest anywhere.
        bytes[at + 1 + edits[0].0.index(width - 1)] = edits[0].1;
        for (i, b) in &edits[1..] {
            let i = i.index(bytes.len());
            bytes[i] = *b;
        }
        let n = cut.index(bytes.len() + 1).max(bytes.len() / 2);
        bytes.truncate(n.max(proto::frame::HEADER_LEN));
        let largest = largest_allocation(|| decode_all(&bytes));
        prop_assert!(largest <= allowance(bytes.len()), "{} bytes allocated {largest} at once", bytes.len());
    }
}
