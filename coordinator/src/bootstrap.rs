//! The bootstrap endpoint of a secured run: the router's port + 1, plain TCP, where a machine
//! with a join token trades a certificate request for its certificate ([`proto::join`]).
//!
//! It speaks one thing only: one JSON line in (at most [`MAX_LINE`] bytes, within 10 s), one
//! JSON line out, then the connection closes. Nothing secret crosses it (the token's secret
//! only as HMACs, the joiner's key never), so it needs no TLS of its own; a request that is
//! not proven with a live token's secret is refused with why, and counted.

use crate::tokens::JoinBook;
use anyhow::{Context, Result};
use proto::join::{JoinReply, JoinRequest, MAX_LINE};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

/// Where the bootstrap endpoint listens for a router listening on `tls/HOST:PORT`.
pub fn address_of(listen: &str) -> Result<String> {
    runtime::join::bootstrap_address(listen)
}

/// What the endpoint signs with.
pub struct Signer {
    /// The run's certificate directory (the CA and the join book).
    pub certs: PathBuf,
    /// Actor slots the router's access control reserves (`zenoh.join_slots`).
    pub slots: u32,
    /// Joins refused so far.
    pub refused: Arc<AtomicU64>,
    /// One join at a time: the book is read, changed and written whole.
    lock: Mutex<()>,
}

impl Signer {
    /// A signer for the certificates in `certs` with `slots` reserved actor ids.
    pub fn new(certs: PathBuf, slots: u32) -> Self {
        Signer { certs, slots, refused: Arc::default(), lock: Mutex::new(()) }
    }

    /// The answer to one request line.
    pub fn answer(&self, line: &str) -> JoinReply {
        let _one = self.lock.lock().unwrap();
        match self.sign(line) {
            Ok(r) => r,
            Err(e) => {
                let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
                let reason = format!("{e:#}");
                tracing::warn!(refused = n, "refused a join: {reason}");
                JoinReply::Refused { reason }
            }
        }
    }

    fn sign(&self, line: &str) -> Result<JoinReply> {
        let req: JoinRequest = serde_json::from_str(line.trim()).context("not a join request")?;
        let (token, cn, cert_pem) = JoinBook::update(&self.certs, |book| {
            let (token, cn) = book.redeem(&req, self.slots, runtime::now_ms()).map_err(anyhow::Error::msg)?;
            let cert_pem = runtime::certs::sign_request(&self.certs, &req.csr_pem, &cn)?;
            Ok((token, cn, cert_pem))
        })?;
        let ca_pem = std::fs::read_to_string(self.certs.join(format!("{}.pem", proto::acl::CA)))?;
        let proof = proto::join::proof(&token.secret, &[&token.id, &cn, &cert_pem, &ca_pem]);
        tracing::info!(token = %token.id, identity = %cn, uses_left = token.uses_left, "a machine joined with a token");
        Ok(JoinReply::Signed { cn, cert_pem, ca_pem, proof })
    }
}

/// Connections the endpoint serves at once; more wait in the kernel's backlog, so idle
/// sockets cannot take the coordinator's file descriptors.
pub const MAX_CONNECTIONS: usize = 32;

/// Listens on `address` and answers join requests until dropped (run it as a task).
pub async fn serve(address: &str, signer: Arc<Signer>) -> Result<impl std::future::Future<Output = ()>> {
    let listener = tokio::net::TcpListener::bind(address)
        .await
        .with_context(|| format!("listening for joins on {address} (the router's port + 1)"))?;
    tracing::info!(%address, "bootstrap endpoint up: machines join with `--join TOKEN`");
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    Ok(async move {
        loop {
            let Ok(slot) = slots.clone().acquire_owned().await else { return };
            let (stream, peer) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors, a connection reset before it was accepted: not fatal.
                    tracing::warn!(error = %e, "the bootstrap endpoint could not accept a connection");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            let signer = signer.clone();
            tokio::spawn(async move {
                let _slot = slot;
                let (read, mut write) = stream.into_split();
                let mut line = String::new();
                let mut reader = BufReader::new(read).take(MAX_LINE as u64);
                let got = tokio::time::timeout(Duration::from_secs(10), reader.read_line(&mut line)).await;
                let reply = match got {
                    Ok(Ok(n)) if n > 0 && line.ends_with('\n') => {
                        tokio::task::spawn_blocking(move || signer.answer(&line))
                            .await
                            .unwrap_or_else(|e| JoinReply::Refused { reason: format!("the signer failed: {e}") })
                    }
                    _ => {
                        signer.refused.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(%peer, "refused a join: no complete request line within 10 s and {MAX_LINE} bytes");
                        JoinReply::Refused { reason: format!("send one JSON line of at most {MAX_LINE} bytes") }
                    }
                };
                let text = serde_json::to_string(&reply).expect("a reply serialises") + "\n";
                let _ = write.write_all(text.as_bytes()).await;
            });
        }
    })
}
