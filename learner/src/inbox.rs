//! The trainer thread's inbox: trajectory frames and commands in arrival order, bounded in
//! count and in bytes. When it is full (the trainer is busy with an update), the subscriber
//! waits instead of queueing more: Zenoh's own subscriber queue, [`ZENOH_QUEUE`] frames, fills
//! behind it, and actors' puts, sent with `CongestionControl::Block`, wait too. Back-pressure,
//! not drops: no legitimate episode is lost, and memory stays bounded by `capacity` frames
//! and `learner.inbox_mb` (a flood of large frames cannot hold 128 × the frame limit), plus
//! the few frames Zenoh holds.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvError, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};

/// Frames Zenoh queues for the subscriber ahead of the inbox. Its default queue, 256
/// samples, would hold 256 frames of any size behind a full inbox, beyond its byte bound.
pub const ZENOH_QUEUE: usize = 2;

/// The bytes held (and whether the trainer is gone), and the trainer's signal that some were
/// taken.
struct Budget {
    held: Mutex<Held>,
    freed: Condvar,
    max: usize,
}

/// What [`Budget`] guards.
#[derive(Default)]
struct Held {
    bytes: usize,
    closed: bool,
}

/// The sending side, one clone per producer (the subscriber, the control queryable, the
/// shutdown watcher).
pub struct Inbox<T> {
    tx: SyncSender<(T, usize)>,
    full: Arc<AtomicU64>,
    budget: Arc<Budget>,
}

impl<T> Clone for Inbox<T> {
    fn clone(&self) -> Self {
        Inbox { tx: self.tx.clone(), full: self.full.clone(), budget: self.budget.clone() }
    }
}

/// The trainer's end: jobs in arrival order, each freeing its bytes as it is taken.
pub struct Outlet<T> {
    rx: Receiver<(T, usize)>,
    budget: Arc<Budget>,
}

impl<T> Outlet<T> {
    /// The next job, waiting for one; an error once every producer is gone.
    pub fn recv(&self) -> Result<T, RecvError> {
        let (job, bytes) = self.rx.recv()?;
        self.budget.held.lock().unwrap().bytes -= bytes;
        self.budget.freed.notify_all();
        Ok(job)
    }
}

impl<T> Drop for Outlet<T> {
    /// The trainer is gone: a producer waiting for bytes to be freed is told so at once.
    fn drop(&mut self) {
        self.budget.held.lock().unwrap().closed = true;
        self.budget.freed.notify_all();
    }
}

/// An inbox of `capacity` jobs and at most `max_bytes` of them, and the trainer's end of it.
pub fn bounded<T>(capacity: usize, max_bytes: usize) -> (Inbox<T>, Outlet<T>) {
    let (tx, rx) = mpsc::sync_channel(capacity.max(1));
    let budget = Arc::new(Budget { held: Mutex::new(Held::default()), freed: Condvar::new(), max: max_bytes });
    (Inbox { tx, full: Arc::default(), budget: budget.clone() }, Outlet { rx, budget })
}

/// How many trajectory frames the learner holds unread: two updates' worth, at least 64.
pub fn capacity(group_size: u32, groups_per_update: u32) -> usize {
    (2 * group_size as usize * groups_per_update as usize).max(64)
}

impl<T> Inbox<T> {
    /// Queues `job` of `bytes`, waiting while the inbox is full in count or bytes (each wait
    /// counted, the first and every hundredth logged); false once the trainer is gone.
    pub fn put(&self, job: T, bytes: usize) -> bool {
        let over = |h: &Held| !h.closed && h.bytes > 0 && h.bytes + bytes > self.budget.max;
        let mut held = self.budget.held.lock().unwrap();
        if over(&held) {
            self.waited();
            held = block(|| self.budget.freed.wait_while(held, |h| over(h)).unwrap());
        }
        if held.closed {
            return false;
        }
        held.bytes += bytes;
        drop(held);
        let sent = match self.tx.try_send((job, bytes)) {
            Ok(()) => true,
            Err(TrySendError::Full(job)) => {
                self.waited();
                block(|| self.tx.send(job).is_ok())
            }
            Err(TrySendError::Disconnected(_)) => false,
        };
        if !sent {
            self.budget.held.lock().unwrap().bytes -= bytes;
        }
        sent
    }

    /// Counts one wait for room, logging the first and every hundredth; returns the count.
    fn waited(&self) -> u64 {
        let n = self.full.fetch_add(1, Ordering::Relaxed) + 1;
        if runtime::logging::sampled(n, 1) {
            tracing::warn!(times = n, "the learner's inbox is full (an update is running): actors' trajectories wait");
        }
        n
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
    fn the_learners_inbox_holds_two_updates_of_quickstart_trajectories_unread() {
        // Two updates of the quickstart's trajectories are about 40 MiB: the budget the learner
        // runs with takes them without making an actor wait, though nobody reads yet.
        let (inbox, _rx) = bounded::<u32>(capacity(8, 8), 512 << 20);
        for v in 0..40 {
            assert!(inbox.put(v, 1 << 20));
        }
        assert_eq!(inbox.full_counter().load(Ordering::Relaxed), 0, "a producer waited");
    }

    #[test]
    fn a_full_inbox_makes_producers_wait_and_loses_nothing() {
        let (inbox, rx) = bounded::<u32>(2, usize::MAX);
        let consumer = std::thread::spawn(move || {
            let mut got = vec![];
            while let Ok(v) = rx.recv() {
                std::thread::sleep(std::time::Duration::from_millis(5)); // a slow trainer
                got.push(v);
            }
            got
        });
        for v in 0..20 {
            assert!(inbox.put(v, 1));
        }
        let full = inbox.full_counter();
        drop(inbox);
        assert_eq!(consumer.join().unwrap(), (0..20).collect::<Vec<_>>());
        assert!(full.load(Ordering::Relaxed) > 0, "the producer never waited");
    }

    #[test]
    fn the_bytes_held_never_pass_the_budget_and_a_lone_large_frame_still_passes() {
        let (inbox, rx) = bounded::<usize>(1000, 100);
        let budget = inbox.budget.clone();
        let peak = Arc::new(Mutex::new(0usize));
        let p = peak.clone();
        let consumer = std::thread::spawn(move || {
            let mut got = vec![];
            while let Ok(v) = rx.recv() {
                std::thread::sleep(std::time::Duration::from_millis(2));
                got.push(v);
            }
            got
        });
        let sizes = [40, 40, 40, 250, 10, 60, 60, 60];
        for (i, &s) in sizes.iter().enumerate() {
            assert!(inbox.put(i, s));
            let held = budget.held.lock().unwrap().bytes;
            let mut m = p.lock().unwrap();
            *m = (*m).max(held);
        }
        let full = inbox.full_counter();
        drop(inbox);
        assert_eq!(consumer.join().unwrap(), (0..sizes.len()).collect::<Vec<_>>(), "nothing lost, in order");
        assert!(*peak.lock().unwrap() <= 250, "held {} bytes at once", peak.lock().unwrap());
        assert!(full.load(Ordering::Relaxed) > 0, "three 40-byte frames in a 100-byte inbox: a producer waited");
        assert_eq!(budget.held.lock().unwrap().bytes, 0);
    }

    #[test]
    fn a_producer_waiting_for_bytes_is_let_go_when_the_trainer_is_gone() {
        let (inbox, rx) = bounded::<u32>(10, 100);
        assert!(inbox.put(1, 90));
        let waiting = {
            let inbox = inbox.clone();
            std::thread::spawn(move || inbox.put(2, 50))
        };
        std::thread::sleep(std::time::Duration::from_millis(50));
        drop(rx);
        assert!(!waiting.join().unwrap(), "told the trainer is gone, not left waiting");
    }

    #[test]
    fn taking_a_frame_frees_exactly_its_bytes() {
        let (inbox, rx) = bounded::<u32>(10, 100);
        assert!(inbox.put(1, 30) && inbox.put(2, 20));
        assert_eq!(inbox.budget.held.lock().unwrap().bytes, 50);
        assert_eq!(rx.recv(), Ok(1));
        assert_eq!(inbox.budget.held.lock().unwrap().bytes, 20);
        // Filling the budget exactly does not wait (nobody reads here: a wait would never end).
        assert!(inbox.put(3, 80));
        assert_eq!(inbox.full_counter().load(Ordering::Relaxed), 0);
    }

    #[test]
    fn putting_after_the_trainer_is_gone_says_so() {
        let (inbox, rx) = bounded::<u32>(1, usize::MAX);
        drop(rx);
        assert!(!inbox.put(1, 1));
    }

    #[test]
    fn each_wait_for_room_is_counted() {
        let (inbox, _rx) = bounded::<u32>(1, usize::MAX);
        assert_eq!([inbox.waited(), inbox.waited(), inbox.waited()], [1, 2, 3]);
        assert_eq!(inbox.full_counter().load(Ordering::Relaxed), 3);
    }

    /// Runs `f` on a thread of its own and gives its answer, or fails after 20 s (a wait that
    /// never ends).
    fn within_20_s<R: Send + 'static>(f: impl FnOnce() -> R + Send + 'static) -> R {
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || tx.send(f()));
        rx.recv_timeout(std::time::Duration::from_secs(20)).expect("the producer's wait never ended")
    }

    #[test]
    fn a_producer_waiting_inside_the_async_runtime_lets_the_runtimes_other_tasks_run() {
        // One worker thread: a wait that held it would starve the task that drains the inbox.
        let drained = within_20_s(|| {
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
            rt.block_on(async {
                let (inbox, rx) = bounded::<u32>(1, usize::MAX);
                let drain = tokio::spawn(async move {
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                    (rx.recv(), rx.recv())
                });
                let put = tokio::spawn(async move { inbox.put(1, 1) && inbox.put(2, 1) });
                (put.await.unwrap(), drain.await.unwrap())
            })
        });
        assert_eq!(drained, (true, (Ok(1), Ok(2))));
    }

    #[test]
    fn a_producer_waiting_on_a_current_thread_runtime_waits_in_place() {
        // There is no other worker to hand the runtime to: the wait blocks this thread, and the
        // trainer (another thread) frees the room.
        let got = within_20_s(|| {
            let (inbox, rx) = bounded::<u32>(1, usize::MAX);
            let trainer = std::thread::spawn(move || {
                std::thread::sleep(std::time::Duration::from_millis(50));
                (rx.recv(), rx.recv())
            });
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            let put = rt.block_on(async move { inbox.put(1, 1) && inbox.put(2, 1) });
            (put, trainer.join().unwrap())
        });
        assert_eq!(got, (true, (Ok(1), Ok(2))));
    }

    #[test]
    fn the_capacity_is_two_updates_of_frames_and_at_least_64() {
        assert_eq!(capacity(8, 8), 128);
        assert_eq!(capacity(4, 2), 64);
    }
}
