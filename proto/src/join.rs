//! Joining a secured run with a token (as `kubeadm join --token … --discovery-token-ca-cert-hash`):
//! `actor --connect tls/HOST:7447 --join TOKEN` makes its key on its own disk, sends the
//! coordinator's bootstrap endpoint a certificate request proven with the token's secret,
//! and gets back its certificate and the run's CA, which it accepts only if the CA hashes to
//! the token's pin and the answer is proven with the same secret.
//!
//! A token reads `{kind}.{id}.{secret}.{ca_sha256}`: kind `actor` or `learner`, a 12-digit
//! hex id (what `coordinator revoke` and the logs name), a 32-digit hex secret that never
//! travels (only HMACs of it do), and the SHA-256 of the run's `ca.pem`.

use hmac::Mac;
use serde::{Deserialize, Serialize};

/// Which certificate a token obtains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TokenKind {
    /// An actor's, under an id the coordinator assigns (`join-{n}`).
    Actor,
    /// The learner's (a learner host of `learner.remote = true`).
    Learner,
}

impl TokenKind {
    /// The word a token starts with.
    pub fn word(self) -> &'static str {
        match self {
            TokenKind::Actor => "actor",
            TokenKind::Learner => "learner",
        }
    }
}

/// A join token, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JoinToken {
    /// What it obtains.
    pub kind: TokenKind,
    /// Its public id (12 hex digits).
    pub id: String,
    /// Its secret (32 hex digits).
    pub secret: String,
    /// The SHA-256 of the run's `ca.pem`, which the joiner pins.
    pub ca_sha256: String,
}

fn hex_of(what: &str, s: &str, digits: usize) -> Result<(), String> {
    if s.len() == digits && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) {
        Ok(())
    } else {
        Err(format!("a join token's {what} is {digits} lower-case hex digits"))
    }
}

impl JoinToken {
    /// Reads `{kind}.{id}.{secret}.{ca_sha256}`; the error says what is wrong with it.
    pub fn parse(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.trim().split('.').collect();
        let [kind, id, secret, ca] = parts.as_slice() else {
            return Err(
                "a join token reads KIND.ID.SECRET.CA_SHA256 (as `coordinator start` or `coordinator token` prints it)"
                    .into(),
            );
        };
        let kind = match *kind {
            "actor" => TokenKind::Actor,
            "learner" => TokenKind::Learner,
            k => return Err(format!("a join token starts with actor or learner, not {k:?}")),
        };
        hex_of("id", id, 12)?;
        hex_of("secret", secret, 32)?;
        crate::names::sha256("a join token's CA hash", ca)?;
        Ok(JoinToken { kind, id: id.to_string(), secret: secret.to_string(), ca_sha256: ca.to_string() })
    }

    /// The token as it is printed and given to `--join`.
    pub fn text(&self) -> String {
        format!("{}.{}.{}.{}", self.kind.word(), self.id, self.secret, self.ca_sha256)
    }

    /// HMAC-SHA256 of `parts` under the secret, hex: what proves a message was made by a
    /// holder of the token.
    pub fn proof(&self, parts: &[&str]) -> String {
        proof(&self.secret, parts)
    }
}

/// HMAC-SHA256 of `parts` (each length-prefixed) under `secret`, lower-case hex.
pub fn proof(secret: &str, parts: &[&str]) -> String {
    let mut m = hmac::Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes()).expect("HMAC takes a key of any length");
    for p in parts {
        m.update(&(p.len() as u64).to_le_bytes());
        m.update(p.as_bytes());
    }
    m.finalize().into_bytes().iter().map(|b| format!("{b:02x}")).collect()
}

/// Whether `got` is the proof of `parts` under `secret`, compared in constant time.
pub fn proven(secret: &str, parts: &[&str], got: &str) -> bool {
    let want = proof(secret, parts);
    want.len() == got.len() && want.bytes().zip(got.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

/// What a joiner sends the bootstrap endpoint: one JSON line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoinRequest {
    /// The token's id.
    pub token: String,
    /// The certificate request for the key the joiner made (PEM).
    pub csr_pem: String,
    /// `proof(secret, [token, csr_pem])`.
    pub proof: String,
}

/// The bootstrap endpoint's answer: one JSON line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "answer", rename_all = "lowercase")]
pub enum JoinReply {
    /// Signed: the identity it was given (`actor-join-3`, `learner`), its certificate and
    /// the run's CA, proven with `proof(secret, [token, cn, cert_pem, ca_pem])`.
    Signed {
        /// The certificate's common name.
        cn: String,
        /// The certificate (PEM).
        cert_pem: String,
        /// The run's CA certificate (PEM).
        ca_pem: String,
        /// The proof.
        proof: String,
    },
    /// Refused, with why (an unknown, expired or used-up token, a bad proof, no free slot).
    Refused {
        /// Why.
        reason: String,
    },
}

/// The largest request or reply line the bootstrap endpoint reads.
pub const MAX_LINE: usize = 64 << 10;

#[cfg(test)]
mod tests {
    use super::*;

    fn token() -> JoinToken {
        JoinToken {
            kind: TokenKind::Actor,
            id: "0a1b2c3d4e5f".into(),
            secret: "ab".repeat(16),
            ca_sha256: "cd".repeat(32),
        }
    }

    #[test]
    fn a_token_reads_back_as_it_was_printed_and_a_bad_one_says_why() {
        let t = token();
        assert_eq!(JoinToken::parse(&t.text()), Ok(t.clone()));
        assert_eq!(JoinToken::parse(&format!(" {} \n", t.text())), Ok(t.clone()));
        for (bad, why) in [
            ("actor.0a1b", "KIND.ID.SECRET"),
            (&t.text().replacen("actor", "admin", 1), "actor or learner"),
            (&t.text().replacen("0a1b2c3d4e5f", "0A1B2C3D4E5F", 1), "id"),
            (&t.text().replacen(&"ab".repeat(16), "x", 1), "secret"),
            (&t.text().replacen(&"cd".repeat(32), "/etc/passwd", 1), "SHA-256"),
        ] {
            let e = JoinToken::parse(bad).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn a_proof_binds_the_secret_and_every_part() {
        let t = token();
        let p = t.proof(&["0a1b2c3d4e5f", "csr"]);
        assert!(proven(&t.secret, &["0a1b2c3d4e5f", "csr"], &p));
        assert!(!proven(&"00".repeat(16), &["0a1b2c3d4e5f", "csr"], &p), "another secret");
        assert!(!proven(&t.secret, &["0a1b2c3d4e5f", "csr2"], &p), "another request");
        assert!(!proven(&t.secret, &["0a1b2c3d4e5fc", "sr"], &p), "parts are length-prefixed");
        assert!(!proven(&t.secret, &["0a1b2c3d4e5f", "csr"], &p[..10]));
    }

    #[test]
    fn replies_travel_as_tagged_json_and_unknown_fields_are_refused() {
        let r = JoinReply::Refused { reason: "expired".into() };
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(s, r#"{"answer":"refused","reason":"expired"}"#);
        assert_eq!(serde_json::from_str::<JoinReply>(&s).unwrap(), r);
        assert!(serde_json::from_str::<JoinRequest>(r#"{"token":"a","csr_pem":"b","proof":"c","x":1}"#).is_err());
    }
}
