//! Who listens where and over what: the coordinator's own session (its router, or a peer
//! of a standalone one), a secured run's certificates and access control, the endpoints its
//! local children dial, and the join lines it prints for other machines.

use crate::children;
use anyhow::Result;
use proto::acl::Identity;
use proto::config::{RunConfig, Security};
use runtime::{certs, net};
use std::path::Path;
use std::time::Duration;

/// The coordinator's session: its own router listening on `zenoh.listen`, or, when
/// `zenoh.connect` names a standalone router (`zenohd`, `coordinator router`), a peer of it.
/// A secured run's router speaks mutual TLS only and enforces [`proto::acl`]'s access control
/// for every identity whose certificate is in `zenoh.certs` (made there now for itself, the
/// learner and the local actors when missing).
pub(crate) fn session_options(cfg: &RunConfig) -> Result<net::NetOptions> {
    if !cfg.zenoh.connect.is_empty() {
        return Ok(net::NetOptions::peer(cfg.zenoh.connect.clone(), cfg.zenoh.multicast_scouting));
    }
    let router = net::NetOptions::router(cfg.zenoh.listen.clone(), cfg.zenoh.multicast_scouting);
    if cfg.zenoh.security == Security::None {
        if insecure(cfg) {
            tracing::warn!(listen = ?cfg.zenoh.listen, "INSECURE: this run serves other hosts over plain TCP (--insecure): anyone who reaches the port can read its messages, forge results and adapters, and take leases. Secure it with --listen tls/0.0.0.0:7447");
        }
        return Ok(router);
    }
    let dir = Path::new(&cfg.zenoh.certs);
    let mut who = vec![Identity::Coordinator, Identity::Learner];
    who.extend((0..local_actor_count(cfg)).map(|i| Identity::Actor(children::local_actor_id(i))));
    let dialled = listen_hosts(&cfg.zenoh.listen);
    let mut hosts = dialled.clone();
    hosts.extend(net::hostname());
    certs::ensure(dir, &who, &hosts)?;
    let tls = certs::Tls::of(dir, &Identity::Coordinator)?;
    let names = certs::names(&tls.cert)?;
    for h in dialled.iter().filter(|h| !certs::covers(&names, h)) {
        tracing::warn!(host = %h, certs = %dir.display(), "coordinator.pem is not valid for {h}, so actors that dial it fail the TLS check: remove coordinator.pem and coordinator.key and run `coordinator gen-certs DIR --host {h}`");
    }
    let mut identities = certs::identities(dir)?;
    // Ids for the machines that join later with a token: the access control is fixed now.
    for k in 1..=cfg.zenoh.join_slots {
        let slot = Identity::Actor(crate::tokens::slot_id(k));
        if !identities.contains(&slot) {
            identities.push(slot);
        }
    }
    tracing::info!(certs = %dir.display(), identities = %identities.iter().map(Identity::cn).collect::<Vec<_>>().join(","), "secured run: mutual TLS, each identity limited to its role's keys");
    Ok(router.secured(tls, Some(proto::acl::access_control(&cfg.run.name, &identities))))
}

/// Whether the run speaks plain TCP beyond loopback (allowed only by `zenoh.insecure`): said
/// at start and in every status.
pub(crate) fn insecure(cfg: &RunConfig) -> bool {
    cfg.zenoh.security == Security::None
        && !net::is_loopback(&[cfg.zenoh.listen.clone(), cfg.zenoh.connect.clone()].concat())
}

/// Says, once the run is up, how another machine joins it: a token for `zenoh.join_slots`
/// actors (and one for the learner's host when `learner.remote`), valid for a day.
pub(crate) fn print_join_commands(cfg: &RunConfig) -> Result<()> {
    let (certs, day) = (Path::new(&cfg.zenoh.certs), Duration::from_secs(24 * 3600));
    let Some(listen) = cfg.zenoh.listen.first() else { return Ok(()) };
    let endpoint = crate::tokens::dialled(listen);
    let mut kinds = vec![(proto::join::TokenKind::Actor, cfg.zenoh.join_slots)];
    if cfg.learner.remote {
        kinds.push((proto::join::TokenKind::Learner, 4));
    }
    for (kind, uses) in kinds {
        let line = crate::tokens::mint_command(certs, kind, uses, day, &endpoint)?;
        // The secret goes to the terminal only; the log names the token by its id.
        let id = line.split("--join ").nth(1).and_then(|t| t.split('.').nth(1)).unwrap_or("?");
        tracing::info!(uses, token = id, "a join token is printed on stdout (`coordinator token` makes more)");
        println!("join: {line}");
    }
    Ok(())
}

/// The hosts in `tls/HOST:PORT` endpoints that actors may dial (not a wildcard address).
pub(crate) fn listen_hosts(endpoints: &[String]) -> Vec<String> {
    endpoints
        .iter()
        .filter_map(|e| e.split_once('/').map(|(_, rest)| rest.split('#').next().unwrap_or(rest)))
        .filter_map(|hp| hp.rsplit_once(':').map(|(h, _)| h.trim_start_matches('[').trim_end_matches(']').to_string()))
        .filter(|h| h != "0.0.0.0" && h != "::")
        .collect()
}

/// How many local actors the coordinator starts: `actors.count`, else one per CPU it may use.
pub(crate) fn local_actor_count(cfg: &RunConfig) -> u32 {
    cfg.actors.count.unwrap_or_else(|| runtime::cores::available().len() as u32)
}

/// Where local children connect: the standalone router, else the first listen endpoint with
/// 0.0.0.0 made loopback.
pub(crate) fn connect_endpoint(cfg: &RunConfig) -> String {
    let ep =
        cfg.zenoh.connect.first().or(cfg.zenoh.listen.first()).cloned().unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
}

/// Where the learner listens for its peers: on every interface when the run serves other
/// hosts, so that remote actors send trajectories to it and take adapters from it directly
/// rather than through the router; else the default (loopback for a local router).
pub(crate) fn learner_listen(cfg: &RunConfig) -> Option<String> {
    if cfg.zenoh.security == Security::Tls {
        return None; // a client of the router: it listens for nobody
    }
    let endpoints = if cfg.zenoh.connect.is_empty() { &cfg.zenoh.listen } else { &cfg.zenoh.connect };
    (!net::is_loopback(endpoints)).then(|| "tcp/0.0.0.0:0".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_children_connect_to_loopback_when_the_router_listens_everywhere() {
        let mut cfg = RunConfig::default();
        cfg.zenoh.listen = vec!["tcp/0.0.0.0:7447".into()];
        assert_eq!(connect_endpoint(&cfg), "tcp/127.0.0.1:7447");
        assert_eq!(learner_listen(&cfg).as_deref(), Some("tcp/0.0.0.0:0"), "remote actors reach the learner directly");
        cfg.zenoh.listen = vec!["tcp/127.0.0.2:7000".into()];
        assert_eq!(connect_endpoint(&cfg), "tcp/127.0.0.2:7000");
        cfg.zenoh.listen = vec!["tcp/127.0.0.1:7447".into()];
        assert_eq!(learner_listen(&cfg), None);
    }

    #[test]
    fn a_standalone_router_is_joined_as_a_peer_by_the_coordinator_and_its_children() {
        let mut cfg = RunConfig::default();
        cfg.zenoh.connect = vec!["tcp/10.0.0.5:7447".into()];
        let o = session_options(&cfg).unwrap();
        assert!(!o.router && o.connect == cfg.zenoh.connect);
        assert_eq!(connect_endpoint(&cfg), "tcp/10.0.0.5:7447");
        assert_eq!(learner_listen(&cfg).as_deref(), Some("tcp/0.0.0.0:0"));
    }

    #[test]
    fn a_secured_router_is_made_valid_for_the_hosts_it_listens_on_and_its_children_are_clients() {
        let dir = std::env::temp_dir().join(format!("crl-secured-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut cfg = RunConfig::default();
        cfg.zenoh.security = Security::Tls;
        cfg.zenoh.certs = dir.to_string_lossy().to_string();
        cfg.zenoh.listen = vec!["tls/0.0.0.0:7447".into(), "tls/10.1.2.3:7447".into(), "tls/[::1]:7448".into()];
        cfg.actors.count = Some(2);
        cfg.zenoh.join_slots = 2;
        assert_eq!(listen_hosts(&cfg.zenoh.listen), ["10.1.2.3", "::1"]);
        let o = session_options(&cfg).unwrap();
        assert!(o.router && o.tls.is_some());
        let acl = o.acl.unwrap();
        let subjects: Vec<&str> =
            acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        assert_eq!(
            subjects,
            ["learner", "actor-local-0", "actor-local-1", "actor-join-1", "actor-join-2"],
            "the coordinator needs no rule: it is the router; two ids wait for machines that join with a token"
        );
        assert!(certs::covers(&certs::names(&dir.join("coordinator.pem")).unwrap(), "10.1.2.3"));
        assert_eq!(connect_endpoint(&cfg), "tls/127.0.0.1:7447");
        assert_eq!(learner_listen(&cfg), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
