//! Reproducible seeds: every initial state and episode seed of a run is a hash of the run
//! seed and where it is used (stage, round, group, episode; task and state for evaluation),
//! so that a run with the same config hands out the same work whichever actors take it.

/// SplitMix64 folded over `parts`.
pub fn hash_seed(parts: &[u64]) -> u64 {
    let mut h: u64 = 0x9E37_79B9_7F4A_7C15;
    for &p in parts {
        h ^= p.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
        h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h ^= h >> 31;
    }
    h
}

/// FNV-1a of a task name: the task's part of an evaluation seed.
pub fn task_hash(task: &str) -> u64 {
    task.bytes().fold(1469598103934665603u64, |h, b| (h ^ b as u64).wrapping_mul(1099511628211))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_depend_on_every_part_and_its_position() {
        assert_eq!(hash_seed(&[1, 2, 3]), hash_seed(&[1, 2, 3]));
        assert_ne!(hash_seed(&[1, 2, 3]), hash_seed(&[1, 2, 4]));
        assert_ne!(hash_seed(&[1, 2, 3]), hash_seed(&[3, 2, 1]));
        assert_ne!(task_hash("place-red-bowl"), task_hash("place-red-plate"));
    }
}
