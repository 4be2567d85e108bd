//! Large frames through POSIX shared memory to the sessions on this host.
//!
//! An adapter version goes to every actor at once; over TCP loopback each of N local actors
//! costs the learner one copy of the frame through the kernel. Put from a Zenoh SHM buffer,
//! the frame is written once into `/dev/shm` and every local subscriber maps the same pages
//! (Zenoh sends it a reference); a subscriber on another host, or one without shared memory,
//! gets the bytes over the network as before, so nothing changes for a spare machine. When
//! shared memory is short (a container's 64 MB `/dev/shm`, buffers still held by slow
//! readers) the frame goes the ordinary way.

use crate::net;
use anyhow::{anyhow, Result};
use std::sync::Mutex;
use zenoh::bytes::ZBytes;
use zenoh::shm::{GarbageCollect, PosixShmProviderBackend, ShmProvider, ShmProviderBuilder, ZShm};
use zenoh::Wait;

/// The default threshold (`zenoh.shm_min_kb`): below it a reference saves little over bytes.
pub const MIN_SHM_BYTES: usize = 1 << 20;

/// Puts frames through a shared-memory pool sized for the largest frame seen (room for three
/// in flight: the one being written and two still mapped by readers).
pub struct ShmPut {
    /// Frames below this size go the ordinary way.
    min_bytes: usize,
    /// The pool and its size; replaced by a larger one when a frame outgrows it.
    pool: Mutex<Option<(usize, ShmProvider<PosixShmProviderBackend>)>>,
    /// Set once shared memory has failed, so that the fallback is logged once, not per frame.
    failed: std::sync::atomic::AtomicBool,
    /// Set once a frame went through shared memory (said once in the log).
    announced: std::sync::atomic::AtomicBool,
}

/// How a frame travelled, for the caller's log and the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// Written once into shared memory; local readers map it.
    Shm,
    /// Sent as bytes (small frame, or no shared memory to be had).
    Bytes,
}

impl Default for ShmPut {
    fn default() -> Self {
        ShmPut::new(MIN_SHM_BYTES)
    }
}

impl ShmPut {
    /// Puts frames of at least `min_bytes` from shared memory (0: every frame).
    pub fn new(min_bytes: usize) -> Self {
        ShmPut { min_bytes, pool: Mutex::new(None), failed: Default::default(), announced: Default::default() }
    }

    /// A shared-memory buffer of `len` bytes, or `None` when `len` is small or none can be had.
    fn alloc(&self, len: usize) -> Option<zenoh::shm::ZShmMut> {
        if len < self.min_bytes.max(1) {
            return None;
        }
        let mut pool = self.pool.lock().unwrap();
        if pool.as_ref().is_none_or(|(size, _)| *size < 3 * len) {
            if pool.is_none() {
                // Segments of a process that was killed (a SIGKILLed learner's) go first.
                zenoh::shm::cleanup_orphaned_shm_segments();
            }
            let size = (3 * len).max(64 << 20).next_power_of_two();
            // A segment is sized with ftruncate and its pages taken as they are written: past
            // what /dev/shm has free, a write would kill the process (SIGBUS), not fail.
            let free = shm_free_bytes();
            if free < size as u64 {
                self.fallback(&format!("/dev/shm has {} MB free, a {} MB pool is needed", free >> 20, size >> 20));
                return None;
            }
            match ShmProviderBuilder::default_backend(size).wait() {
                Ok(p) => *pool = Some((size, p)),
                Err(e) => {
                    self.fallback(&format!("cannot create a {} MB shared-memory pool: {e}", size >> 20));
                    return None;
                }
            }
        }
        let (_, provider) = pool.as_ref().expect("the pool was just made");
        match provider.alloc(len).with_policy::<GarbageCollect>().wait() {
            Ok(buf) => Some(buf),
            Err(e) => {
                self.fallback(&format!("no {} MB shared-memory buffer free: {e:?}", len >> 20));
                None
            }
        }
    }

    /// `bytes` copied into a shared-memory buffer, or `None` when it is small or none can be had.
    pub fn buffer(&self, bytes: &[u8]) -> Option<ZShm> {
        let mut buf = self.alloc(bytes.len())?;
        buf.copy_from_slice(bytes);
        Some(buf.into())
    }

    fn fallback(&self, why: &str) {
        if !self.failed.swap(true, std::sync::atomic::Ordering::Relaxed) {
            tracing::warn!(
                "{why}: large frames go over the network instead (a larger /dev/shm lets local readers map them)"
            );
        }
    }

    /// Publishes `msg`'s frame on `key` reliably ([`net::reliable_put`]). A large frame is
    /// encoded straight into a shared-memory buffer when one is free (written once, however
    /// many local readers map it). Returns the route and the payload, which the caller may
    /// keep and send again (a reply on `adapter/latest`) without another copy.
    pub fn put_frame<M: proto::Message>(
        &self,
        session: &zenoh::Session,
        key: &str,
        msg: &M,
    ) -> Result<(Route, ZBytes)> {
        let len = proto::frame::encoded_len(msg);
        let (payload, route): (ZBytes, Route) = match self.alloc(len) {
            Some(mut buf) => {
                proto::frame::encode_into(msg, &mut buf);
                (ZShm::from(buf).into(), Route::Shm)
            }
            None => (proto::encode(msg).into(), Route::Bytes),
        };
        net::reliable_put(session, key, payload.clone()).wait().map_err(|e| anyhow!("put {key}: {e}"))?;
        if route == Route::Shm && !self.announced.swap(true, std::sync::atomic::Ordering::Relaxed) {
            tracing::info!(
                key,
                bytes = len,
                "frames of {} KiB and more go through shared memory to sessions on this host",
                self.min_bytes >> 10
            );
        }
        Ok((route, payload))
    }
}

/// Bytes free for unprivileged use in `/dev/shm` (0 when it cannot be read).
fn shm_free_bytes() -> u64 {
    let path = std::ffi::CString::new("/dev/shm").expect("no NUL in the path");
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a valid C string and a statvfs struct owned by this frame.
    if unsafe { libc::statvfs(path.as_ptr(), &mut st) } != 0 {
        return 0;
    }
    st.f_bavail as u64 * st.f_frsize as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A large frame is encoded into shared memory and arrives at another session of this
    /// host as a reference to the same pages, which the adapter decoder reads in place; a
    /// small one goes as bytes.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_large_frame_arrives_whole_through_shared_memory() {
        use proto::msg::AdapterVersion;
        let port = 27000 + (std::process::id() % 2000) as u16;
        let ep = format!("tcp/127.0.0.1:{port}");
        let a = crate::net::open(&crate::net::NetOptions::router(vec![ep.clone()], false)).await.unwrap();
        let b = crate::net::open(&crate::net::NetOptions::peer(vec![ep], false)).await.unwrap();
        let sub = b.declare_subscriber("shm/test").await.unwrap();
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        let shm = ShmPut::default();
        let adapter = |weights: Vec<u8>| AdapterVersion {
            epoch: 1,
            version: 2,
            stage: 1,
            slot: "default".into(),
            safetensors: weights.into(),
            config_json: "{}".into(),
            base_delta: Default::default(),
        };
        let (big, small) =
            (adapter((0..3 * MIN_SHM_BYTES).map(|i| (i % 251) as u8).collect()), adapter(vec![7u8; 100]));
        let (big_route, kept) = shm.put_frame(&a, "shm/test", &big).unwrap();
        let (small_route, _) = shm.put_frame(&a, "shm/test", &small).unwrap();
        assert_eq!((big_route, small_route), (Route::Shm, Route::Bytes));
        assert_eq!(
            proto::decode_adapter(crate::net::shared_bytes(&kept)).unwrap(),
            big,
            "the payload kept for adapter/latest"
        );
        let first = tokio::time::timeout(std::time::Duration::from_secs(10), sub.recv_async()).await.unwrap().unwrap();
        let pages = first.payload().as_shm().expect("the large frame should arrive as a shared-memory reference");
        let frame = crate::net::shared_bytes(first.payload());
        assert_eq!(frame.as_ptr(), pages.as_ptr(), "shared_bytes should view the mapped pages, not copy them");
        let got = proto::decode_adapter(frame.clone()).unwrap();
        assert_eq!(got, big);
        let at = got.safetensors.as_ptr() as usize - pages.as_ptr() as usize;
        assert!(at + got.safetensors.len() <= pages.len(), "the decoded weights should be a view of the shared pages");
        let second = tokio::time::timeout(std::time::Duration::from_secs(10), sub.recv_async()).await.unwrap().unwrap();
        assert_eq!(proto::decode_adapter(crate::net::shared_bytes(second.payload())).unwrap(), small);
    }

    #[test]
    fn dev_shm_reports_its_free_space() {
        assert!(shm_free_bytes() > 0, "/dev/shm should be a mounted tmpfs here");
    }
}
