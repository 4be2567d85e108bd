//! The joiner's side of a token join ([`proto::join`]): `actor --join TOKEN` or `learner
//! --join TOKEN` gets its certificate from the coordinator's bootstrap endpoint (the router's
//! port + 1) and keeps it, with its key made here, in this machine's cache, where the next
//! start finds it.

use anyhow::{bail, Context, Result};
use proto::acl::{Identity, CA};
use proto::join::{proven, JoinReply, JoinRequest, JoinToken, TokenKind, MAX_LINE};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

/// The bootstrap endpoint of the router at `connect` (`tls/HOST:PORT` → `HOST:PORT+1`).
pub fn bootstrap_address(connect: &str) -> Result<String> {
    let Some(rest) = connect.strip_prefix("tls/") else {
        bail!("--join needs the run's TLS endpoint: --connect tls/HOST:PORT, not {connect}");
    };
    let rest = rest.split('#').next().unwrap_or(rest);
    let (host, port) = rest.rsplit_once(':').with_context(|| format!("{connect} has no port"))?;
    let port: u16 = port.parse().with_context(|| format!("{connect}: bad port"))?;
    Ok(format!("{host}:{}", port.checked_add(1).context("port 65535 has no bootstrap port after it")?))
}

/// SHA-256 of text, lower-case hex.
fn sha256_hex(s: &str) -> String {
    format!("{:x}", Sha256::digest(s.as_bytes()))
}

/// The coordinator's refusal of a token (used up, expired, revoked, unknown): no retry gets a
/// certificate from it, so a host's actor process that meets it is not started again.
#[derive(Debug, thiserror::Error)]
#[error("the coordinator refused token {token}: {reason}")]
pub struct Refused {
    /// The token's id.
    pub token: String,
    /// The coordinator's reason.
    pub reason: String,
}

/// The certificate directory of `token`'s run on this machine (owner-only); `slot` names one
/// of several (one per actor process of a host), each holding its own certificate.
fn dir_of(token: &JoinToken, slot: Option<&str>) -> Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    let mut dir = crate::artefact::cache_dir().join("certs").join(&token.ca_sha256[..16]);
    if let Some(slot) = slot {
        proto::keys::validate_chunk("certificate slot", slot).map_err(anyhow::Error::msg)?;
        dir = dir.join(slot);
    }
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// The identity of the kind `kind` already held in `dir` for a CA hashing to `pin`.
fn held(dir: &Path, kind: TokenKind, pin: &str) -> Option<Identity> {
    let ca = std::fs::read_to_string(dir.join(format!("{CA}.pem"))).ok()?;
    if sha256_hex(&ca) != pin {
        return None;
    }
    crate::certs::identities(dir).ok()?.into_iter().find(|w| match (kind, w) {
        (TokenKind::Actor, Identity::Actor(_)) | (TokenKind::Learner, Identity::Learner) => {
            dir.join(format!("{}.key", w.cn())).is_file()
        }
        _ => false,
    })
}

/// Joins the secured run at `connect` with `token_text`: the directory of the certificates
/// this machine holds for it in `slot` (made now, or kept from an earlier join) and who they
/// say it is. A refusal of the token is a [`Refused`] error.
pub async fn join(token_text: &str, connect: &[String], slot: Option<&str>) -> Result<(PathBuf, Identity)> {
    let token = JoinToken::parse(token_text).map_err(anyhow::Error::msg)?;
    let endpoint = connect.first().context("--join needs --connect tls/HOST:PORT")?;
    let address = bootstrap_address(endpoint)?;
    let dir = dir_of(&token, slot)?;
    if let Some(who) = held(&dir, token.kind, &token.ca_sha256) {
        tracing::info!(identity = %who.cn(), certs = %dir.display(), "joining with the certificate this machine was given before");
        return Ok((dir, who));
    }
    let csr = crate::certs::new_key_and_request(&dir, "joining")?;
    let proof = token.proof(&[&token.id, &csr]);
    let line = serde_json::to_string(&JoinRequest { token: token.id.clone(), csr_pem: csr, proof })? + "\n";
    let reply = ask(&address, &line).await?;
    let (cn, cert_pem, ca_pem) = match reply {
        JoinReply::Refused { reason } => return Err(Refused { token: token.id.clone(), reason }.into()),
        JoinReply::Signed { cn, cert_pem, ca_pem, proof } => {
            if !proven(&token.secret, &[&token.id, &cn, &cert_pem, &ca_pem], &proof) {
                bail!(
                    "the answer from {address} is not proven with the token's secret: it is not the run's coordinator"
                );
            }
            if sha256_hex(&ca_pem) != token.ca_sha256 {
                bail!(
                    "the CA {address} sent hashes to {}, not to the token's {}: it is not the run's CA",
                    sha256_hex(&ca_pem),
                    token.ca_sha256
                );
            }
            (cn, cert_pem, ca_pem)
        }
    };
    let who = Identity::from_cn(&cn)
        .with_context(|| format!("the coordinator named a certificate {cn:?} crl does not issue"))?;
    let fits =
        matches!((token.kind, &who), (TokenKind::Actor, Identity::Actor(_)) | (TokenKind::Learner, Identity::Learner));
    if !fits {
        bail!("a {} token was answered with a certificate for {cn}", token.kind.word());
    }
    crate::files::write_atomic(&dir.join(format!("{CA}.pem")), ca_pem.as_bytes())?;
    crate::files::write_atomic(&dir.join(format!("{cn}.pem")), cert_pem.as_bytes())?;
    std::fs::rename(dir.join("joining.key"), dir.join(format!("{cn}.key")))?;
    tracing::info!(identity = %cn, certs = %dir.display(), token = %token.id, "joined: certificate signed by the run's CA, key made here");
    Ok((dir, who))
}

/// Sends `line` to the bootstrap endpoint and reads its one-line answer, retrying for a
/// minute while nothing listens there (the coordinator may be starting).
async fn ask(address: &str, line: &str) -> Result<JoinReply> {
    let start = Instant::now();
    let mut stream = loop {
        match tokio::time::timeout(Duration::from_secs(10), tokio::net::TcpStream::connect(address)).await {
            Ok(Ok(s)) => break s,
            Ok(Err(e)) if start.elapsed() < Duration::from_secs(60) => {
                tracing::info!(%address, error = %e, "the bootstrap endpoint does not answer yet; trying again");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Ok(Err(e)) => return Err(e).with_context(|| format!("connecting to the bootstrap endpoint {address}")),
            Err(_) => bail!("connecting to the bootstrap endpoint {address} timed out"),
        }
    };
    stream.write_all(line.as_bytes()).await?;
    let mut answer = String::new();
    let mut reader = BufReader::new(stream).take(MAX_LINE as u64);
    tokio::time::timeout(Duration::from_secs(30), reader.read_line(&mut answer))
        .await
        .with_context(|| format!("{address} did not answer within 30 s"))??;
    serde_json::from_str(answer.trim())
        .with_context(|| format!("{address} answered something that is not a join reply"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_slot_is_a_directory_of_its_own_and_a_slot_that_is_a_path_is_refused() {
        let token =
            JoinToken::parse(&format!("actor.{}.{}.{}", "a".repeat(12), "b".repeat(32), "c".repeat(64))).unwrap();
        let base = dir_of(&token, None).unwrap();
        let slot = dir_of(&token, Some("member-1")).unwrap();
        assert_eq!(slot, base.join("member-1"));
        assert!(slot.is_dir());
        for bad in ["../evil", "/etc", "a/b", ""] {
            assert!(dir_of(&token, Some(bad)).is_err(), "{bad:?} was taken as a slot");
        }
        let _ = std::fs::remove_dir(&slot);
        let _ = std::fs::remove_dir(&base);
    }

    #[test]
    fn the_bootstrap_endpoint_is_the_router_port_plus_one() {
        assert_eq!(bootstrap_address("tls/10.0.0.1:7447").unwrap(), "10.0.0.1:7448");
        assert_eq!(bootstrap_address("tls/[::1]:7447").unwrap(), "[::1]:7448");
        assert!(bootstrap_address("tcp/10.0.0.1:7447").unwrap_err().to_string().contains("tls/HOST:PORT"));
        assert!(bootstrap_address("tls/h:65535").is_err());
    }
}
