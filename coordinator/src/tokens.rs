//! The join book of a secured run: the tokens that may obtain a certificate, the actor ids
//! handed out, and the ids revoked. It lives beside the CA (`{certs}/join.json`, 0600) and is
//! read afresh on every join, so `coordinator token` and `coordinator revoke` act on a run
//! that is going.
//!
//! The router's access control is fixed when it starts, so a run reserves
//! `zenoh.join_slots` actor ids (`join-1` …) for machines that join later; a token gives the
//! next free one. Revoking an id makes the coordinator refuse its leases and results (its
//! leases go back to the queue); its certificate still opens a link, but not to work.

use anyhow::{Context, Result};
use proto::join::{proven, JoinRequest, JoinToken, TokenKind};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One token the coordinator minted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenEntry {
    /// Its public id.
    pub id: String,
    /// What it obtains.
    pub kind: TokenKind,
    /// Its secret (the book is as private as the CA's key beside it).
    pub secret: String,
    /// When it stops working (Unix ms).
    pub expires_ms: u64,
    /// Joins it may still make.
    pub uses_left: u32,
}

/// The join book.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JoinBook {
    /// Tokens that may still be used.
    pub tokens: Vec<TokenEntry>,
    /// Actor ids handed out, with the token that took each.
    pub issued: BTreeMap<String, String>,
    /// Actor ids whose access was ended.
    pub revoked: BTreeSet<String>,
    /// SHA-256 of every certificate request signed: a request heard on the way and sent
    /// again is refused, so it cannot spend the token's uses.
    pub signed: BTreeSet<String>,
}

/// The id of the `k`-th reserved actor slot.
pub fn slot_id(k: u32) -> String {
    format!("join-{k}")
}

impl JoinBook {
    /// Where the book of the certificates in `certs` lives.
    pub fn path(certs: &Path) -> PathBuf {
        certs.join("join.json")
    }

    /// The book in `certs` (empty when there is none yet).
    pub fn load(certs: &Path) -> Result<Self> {
        let p = Self::path(certs);
        match std::fs::read(&p) {
            Ok(b) => serde_json::from_slice(&b).with_context(|| format!("reading {}", p.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(JoinBook::default()),
            Err(e) => Err(e).with_context(|| format!("reading {}", p.display())),
        }
    }

    /// Loads the book, lets `change` act on it and saves it if `change` succeeds, holding an
    /// exclusive lock (`flock` on `{certs}/join.lock`) throughout, so that the running
    /// coordinator's joins, `coordinator token` and `coordinator revoke` never lose each
    /// other's changes.
    pub fn update<R>(certs: &Path, change: impl FnOnce(&mut JoinBook) -> Result<R>) -> Result<R> {
        use std::os::unix::io::AsRawFd;
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(certs.join("join.lock"))
            .with_context(|| format!("opening {}", certs.join("join.lock").display()))?;
        // SAFETY: flock on a descriptor this function owns; the lock ends when `lock` closes.
        if unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) } != 0 {
            return Err(std::io::Error::last_os_error()).context("locking the join book");
        }
        let mut book = JoinBook::load(certs)?;
        let r = change(&mut book)?;
        book.save(certs)?;
        Ok(r)
    }

    /// Writes the book atomically, owner-only.
    pub fn save(&self, certs: &Path) -> Result<()> {
        use std::os::unix::fs::PermissionsExt;
        let p = Self::path(certs);
        runtime::files::write_atomic(&p, &serde_json::to_vec_pretty(self)?)?;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600))
            .with_context(|| format!("chmod 600 {}", p.display()))
    }

    /// A new token of `kind` for `uses` joins within `ttl_ms` of `now_ms`, pinned to the CA
    /// whose `ca.pem` hashes to `ca_sha256`; expired and used-up tokens are dropped.
    pub fn mint(&mut self, kind: TokenKind, uses: u32, ttl_ms: u64, ca_sha256: &str, now_ms: u64) -> JoinToken {
        self.tokens.retain(|t| t.expires_ms > now_ms && t.uses_left > 0);
        let hex = |n: usize| (0..n).map(|_| format!("{:x}", rand::random::<u8>() & 15)).collect::<String>();
        let token = JoinToken { kind, id: hex(12), secret: hex(32), ca_sha256: ca_sha256.to_string() };
        self.tokens.push(TokenEntry {
            id: token.id.clone(),
            kind,
            secret: token.secret.clone(),
            expires_ms: now_ms.saturating_add(ttl_ms),
            uses_left: uses,
        });
        token
    }

    /// Takes one use of the request's token and gives the common name its certificate gets:
    /// the next free of `slots` reserved actor ids, or the learner's. Why not, otherwise.
    pub fn redeem(&mut self, req: &JoinRequest, slots: u32, now_ms: u64) -> Result<(TokenEntry, String), String> {
        let Some(t) = self.tokens.iter_mut().find(|t| t.id == req.token) else {
            return Err(format!(
                "no token {:?} (mint one with `coordinator token CERTS`)",
                proto::names::clip(&req.token)
            ));
        };
        if !proven(&t.secret, &[&req.token, &req.csr_pem], &req.proof) {
            return Err(format!("the request is not proven with token {}'s secret", t.id));
        }
        if t.expires_ms <= now_ms {
            return Err(format!("token {} has expired", t.id));
        }
        if t.uses_left == 0 {
            return Err(format!("token {} is used up", t.id));
        }
        let request = format!("{:x}", <sha2::Sha256 as sha2::Digest>::digest(req.csr_pem.as_bytes()));
        if !self.signed.insert(request) {
            return Err("this certificate request was answered before: a joiner makes a new key for each join".into());
        }
        let cn = match t.kind {
            TokenKind::Learner => proto::acl::LEARNER.to_string(),
            TokenKind::Actor => {
                let Some(id) = (1..=slots).map(slot_id).find(|id| !self.issued.contains_key(id)) else {
                    return Err(format!(
                        "all {slots} actor slots are taken (zenoh.join_slots); start the run with more"
                    ));
                };
                self.issued.insert(id.clone(), t.id.clone());
                proto::acl::Identity::Actor(id).cn()
            }
        };
        t.uses_left -= 1;
        Ok((t.clone(), cn))
    }

    /// Ends access for `who`: an actor id (its leases and results are refused from now on), or
    /// a token id (it can make no more joins). False when the book knows neither.
    pub fn revoke(&mut self, who: &str) -> bool {
        if self.issued.contains_key(who) {
            self.revoked.insert(who.to_string());
            return true;
        }
        let before = self.tokens.len();
        self.tokens.retain(|t| t.id != who);
        before != self.tokens.len()
    }
}

/// Mints a token of `kind` in the book of `certs` (pinned to its `ca.pem`) and says the
/// command a machine joins with: `{binary} --connect {endpoint} --join TOKEN`.
pub fn mint_command(
    certs: &Path,
    kind: TokenKind,
    uses: u32,
    ttl: std::time::Duration,
    endpoint: &str,
) -> Result<String> {
    let ca = certs.join(format!("{}.pem", proto::acl::CA));
    let pin = runtime::artefact::sha256_file(&ca).with_context(|| {
        format!("{} is the run's CA: make it with `coordinator gen-certs {}`", ca.display(), certs.display())
    })?;
    let token =
        JoinBook::update(certs, |book| Ok(book.mint(kind, uses, ttl.as_millis() as u64, &pin, runtime::now_ms())))?;
    Ok(format!("{} --connect {endpoint} --join {}", kind.word(), token.text()))
}

/// The endpoint a machine on another host dials for a router listening on `listen`: the
/// listen address, or this host's name in place of a wildcard.
pub fn dialled(listen: &str) -> String {
    let host = runtime::net::hostname().unwrap_or_else(|| "HOST".to_string());
    listen.replace("0.0.0.0", &host).replace("[::]", &host)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(t: &JoinToken, csr: &str) -> JoinRequest {
        JoinRequest { token: t.id.clone(), csr_pem: csr.into(), proof: t.proof(&[&t.id, csr]) }
    }

    #[test]
    fn a_token_gives_its_uses_in_slots_and_then_says_why_not() {
        let mut b = JoinBook::default();
        let t = b.mint(TokenKind::Actor, 2, 1000, &"a".repeat(64), 0);
        assert_eq!(JoinToken::parse(&t.text()).unwrap(), t);
        assert_eq!(b.redeem(&request(&t, "csr1"), 8, 10).unwrap().1, "actor-join-1");
        assert!(b.redeem(&request(&t, "csr1"), 8, 10).unwrap_err().contains("answered before"), "a replayed request");
        assert_eq!(b.redeem(&request(&t, "csr2"), 8, 10).unwrap().1, "actor-join-2");
        assert!(b.redeem(&request(&t, "csr3"), 8, 10).unwrap_err().contains("used up"));
        assert_eq!(b.tokens[0].uses_left, 0, "the replay spent no use");
        let late = b.mint(TokenKind::Actor, 5, 1000, &"a".repeat(64), 0);
        assert!(b.redeem(&request(&late, "x"), 8, 1000).unwrap_err().contains("expired"));
        let one = b.mint(TokenKind::Actor, 5, 1000, &"a".repeat(64), 0);
        assert!(b.redeem(&request(&one, "x"), 2, 10).unwrap_err().contains("slots are taken"));
        let mut forged = request(&one, "x");
        forged.proof = one.proof(&[&one.id, "y"]);
        assert!(b.redeem(&forged, 8, 10).unwrap_err().contains("not proven"));
        forged.token = "ffffffffffff".into();
        assert!(b.redeem(&forged, 8, 10).unwrap_err().contains("no token"));
        let learner = b.mint(TokenKind::Learner, 1, 1000, &"a".repeat(64), 0);
        assert_eq!(b.redeem(&request(&learner, "l"), 8, 10).unwrap().1, "learner");
    }

    #[test]
    fn revoking_ends_an_actor_or_a_token_and_the_book_survives_a_reload() {
        let dir = std::env::temp_dir().join(format!("crl-join-book-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut b = JoinBook::default();
        let t = b.mint(TokenKind::Actor, 3, 1000, &"a".repeat(64), 0);
        b.redeem(&request(&t, "c"), 8, 1).unwrap();
        assert!(b.revoke("join-1") && b.revoked.contains("join-1"));
        assert!(!b.revoke("join-7"), "never issued");
        assert!(b.revoke(&t.id));
        assert!(b.redeem(&request(&t, "d"), 8, 1).unwrap_err().contains("no token"));
        b.save(&dir).unwrap();
        assert_eq!(JoinBook::load(&dir).unwrap(), b);
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(JoinBook::path(&dir)).unwrap().permissions().mode() & 0o777, 0o600);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
