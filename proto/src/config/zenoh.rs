//! `[zenoh]`: endpoints, scouting, frame limits, and a secured run's TLS.

use serde::{Deserialize, Serialize};

/// `[zenoh]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSection {
    /// Where the coordinator's embedded router listens.
    pub listen: Vec<String>,
    /// A standalone router (zenohd, `coordinator router`) that the coordinator and its
    /// learner and local actors join instead of the embedded one; empty: embedded.
    pub connect: Vec<String>,
    /// Multicast scouting (off: processes meet through the router).
    pub multicast_scouting: bool,
    /// The largest message any process of the run accepts, in MiB: a larger frame is refused
    /// unread (counted as a bad frame). Sized for the largest legitimate message.
    pub max_frame_mb: u32,
    /// "none" (plain TCP, for loopback or a network only the run's machines reach) or "tls":
    /// mutual TLS on every link, only `tls/` endpoints, and the router's access control
    /// ([`crate::acl`]) granting each certificate its role's keys.
    pub security: Security,
    /// With `security = "tls"`: the directory of the run's CA and certificates
    /// (`coordinator gen-certs DIR`); the coordinator makes what is missing there for itself,
    /// the learner and its local actors.
    pub certs: String,
    /// Adapter frames of at least this many KiB are put from shared memory: one copy for
    /// every actor on the learner's host (0: every adapter frame).
    pub shm_min_kb: u32,
    /// With `security = "none"`: serve other hosts over plain TCP all the same (`coordinator
    /// start --insecure`), on a network only the run's machines reach. Off (protected mode),
    /// a plain run listens and connects on loopback only.
    pub insecure: bool,
    /// With `security = "tls"`: actor ids (`join-1` …) the router's access control reserves
    /// for machines that join later with a token (`actor --join TOKEN`), without a restart.
    pub join_slots: u32,
}

impl Default for ZenohSection {
    fn default() -> Self {
        ZenohSection {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast_scouting: false,
            max_frame_mb: (crate::frame::DEFAULT_MAX_FRAME_BYTES >> 20) as u32,
            security: Security::None,
            certs: "certs".into(),
            shm_min_kb: 1024,
            insecure: false,
            join_slots: 16,
        }
    }
}

/// Whether endpoint `e` (`tcp/HOST:PORT`, `tls/…`) names this host's loopback: an IPv4
/// address in 127.0.0.0/8, `[::1]` or `localhost`, exactly (`127.0.0.1.example.org` is not).
pub fn is_loopback_endpoint(e: &str) -> bool {
    let rest = e.split_once('/').map_or(e, |(_, r)| r);
    let rest = rest.split('#').next().unwrap_or(rest);
    let host = match rest.rsplit_once(':') {
        Some((h, port)) if port.bytes().all(|b| b.is_ascii_digit()) => h,
        _ => return false,
    };
    match host {
        "localhost" | "[::1]" => true,
        h => h.parse::<std::net::Ipv4Addr>().is_ok_and(|ip| ip.is_loopback()),
    }
}

/// How the run's links are secured (`zenoh.security`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Security {
    /// Plain TCP, no authentication: loopback, or a network only the run's machines reach.
    None,
    /// Mutual TLS with the run's CA, and per-role access control at the router.
    Tls,
}

impl ZenohSection {
    /// Checks that the endpoints fit the security profile: once the command line's
    /// `--listen`/`--connect` are applied (a config may say `security = "tls"` and leave the
    /// endpoint to the command line).
    pub fn check_security(&self) -> Result<(), String> {
        match self.security {
            Security::Tls => {
                if let Some(e) = self.listen.iter().find(|e| !e.starts_with("tls/")) {
                    return Err(format!("zenoh.listen has {e:?} with zenoh.security = \"tls\": listen on tls/HOST:PORT (e.g. --listen tls/0.0.0.0:7447)"));
                }
                if !self.connect.is_empty() {
                    return Err("zenoh.security = \"tls\" with zenoh.connect: the access control lives in the coordinator's own router; leave zenoh.connect empty".into());
                }
                if self.certs.is_empty() {
                    return Err(
                        "zenoh.security = \"tls\" needs zenoh.certs, the directory of `coordinator gen-certs DIR`"
                            .into(),
                    );
                }
            }
            Security::None => {
                if let Some(e) = self.listen.iter().chain(&self.connect).find(|e| e.starts_with("tls/")) {
                    return Err(format!("zenoh endpoint {e:?} needs zenoh.security = \"tls\" (and zenoh.certs)"));
                }
                if self.multicast_scouting && !self.insecure {
                    return Err("zenoh.multicast_scouting = true with zenoh.security = \"none\": the run's peers would connect in plain TCP to any Zenoh peer on the network. Secure the run (zenoh.security = \"tls\") or say the network is the run's own with --insecure".into());
                }
                if let Some(e) = self.listen.iter().chain(&self.connect).find(|e| !is_loopback_endpoint(e)) {
                    if !self.insecure {
                        return Err(format!("{e:?} is plain TCP on an address other hosts reach: anyone who reaches it can read, forge and steer the run. Secure it with `--listen {}` (certificates are made when missing), or, on a network only the run's machines reach, say so with --insecure (zenoh.insecure = true)", e.replacen("tcp/", "tls/", 1)));
                    }
                }
            }
        }
        Ok(())
    }

    /// Makes this process refuse frames above `max_frame_mb`.
    pub fn apply_frame_limit(&self) {
        crate::frame::set_max_frame_bytes((self.max_frame_mb as usize) << 20);
    }
}
