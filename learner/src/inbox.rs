//! The trainer thread's inbox: trajectory frames and commands in arrival order, bounded. When
//! it is full (the trainer is busy with an update), the subscriber waits instead of queueing
//! more: Zenoh's own subscriber queue fills behind it and actors' puts, sent with
//! `CongestionControl::Block`, wait too. Back-pressure, not drops: no legitimate episode is
//! lost and memory stays bounded by `capacity` frames.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::Arc;

/// The sending side, one clone per producer (the subscriber, the control queryable, the
/// shutdown watcher).
pub struct Inbox<T> {
    tx: SyncSender<T>,
    full: Arc<AtomicU64>,
}

impl<T> Clone for Inbox<T> {
    fn clone(&self) -> Self {
        Inbox { tx: self.tx.clone(), full: self.full.clone() }
    }
}

/// An inbox of `capacity` jobs and the trainer's end of it.
pub fn bounded<T>(capacity: usize) -> (Inbox<T>, Receiver<T>) {
    let (tx, rx) = mpsc::sync_channel(capacity.max(1));
    (Inbox { tx, full: Arc::default() }, rx)
}

/// How many trajectory frames the learner holds unread: two updates' worth, at least 64.
pub fn capacity(group_size: u32, groups_per_update: u32) -> usize {
    (2 * group_size as usize * groups_per_update as usize).max(64)
}

impl<T> Inbox<T> {
    /// Queues `job`, waiting while the inbox is full (each wait counted, the first and every
    /// hundredth logged); false once the trainer is gone.
    pub fn put(&self, job: T) -> bool {
        match self.tx.try_send(job) {
            Ok(()) => true,
            Err(TrySendError::Full(job)) => {
                let n = self.full.fetch_add(1, Ordering::Relaxed) + 1;
                if n == 1 || n.is_multiple_of(100) {
                    tracing::warn!(
                        times = n,
                        "the learner's inbox is full (an update is running): actors' trajectories wait"
                    );
                }
                block(|| self.tx.send(job).is_ok())
            }
            Err(TrySendError::Disconnected(_)) => false,
        }
    }

    /// Times a producer found the inbox full, readable once every sender is gone.
    pub fn full_counter(&self) -> Arc<AtomicU64> {
        self.full.clone()
    }
}

/// Runs a blocking wait without stalling the async runtime's other tasks.
fn block<R>(f: impl FnOnce() -> R) -> R {
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => tokio::task::block_in_place(f),
        _ => f(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_inbox_makes_producers_wait_and_loses_nothing() {
        let (inbox, rx) = bounded::<u32>(2);
        let consumer = std::thread::spawn(move || {
            let mut got = vec![];
            while let Ok(v) = rx.recv() {
                std::thread::sleep(std::time::Duration::from_millis(5)); // a slow trainer
                got.push(v);
            }
            got
        });
        for v in 0..20 {
            assert!(inbox.put(v));
        }
        let full = inbox.full_counter();
        drop(inbox);
        assert_eq!(consumer.join().unwrap(), (0..20).collect::<Vec<_>>());
        assert!(full.load(Ordering::Relaxed) > 0, "the producer never waited");
    }

    #[test]
    fn putting_after_the_trainer_is_gone_says_so() {
        let (inbox, rx) = bounded::<u32>(1);
        drop(rx);
        assert!(!inbox.put(1));
    }

    #[test]
    fn the_capacity_is_two_updates_of_frames_and_at_least_64() {
        assert_eq!(capacity(8, 8), 128);
        assert_eq!(capacity(4, 2), 64);
    }
}
