//! Zenoh sessions from the run config.
//!
//! The coordinator runs a router (the rendezvous and the control path). Actors and the
//! learner run as peers that connect to it, listen on an endpoint of their own, and learn of
//! each other through the router's gossip, so that bulk data (trajectories, adapters) flows
//! peer to peer instead of hopping through the router (docs/measurements.md: a router hop
//! halves the throughput of large messages).

use anyhow::{Context, Result};

/// Zenoh's errors (boxed, without `std::error::Error` on the box) as `anyhow` errors, their
/// message and sources kept: `session.declare_subscriber(key).await.anyhow()?`.
pub trait IntoAnyhow<T> {
    /// The result with its error as an [`anyhow::Error`].
    fn anyhow(self) -> anyhow::Result<T>;
}

impl<T> IntoAnyhow<T> for Result<T, zenoh::Error> {
    fn anyhow(self) -> anyhow::Result<T> {
        self.map_err(anyhow::Error::from_boxed)
    }
}

/// How a process joins the fabric.
#[derive(Debug, Clone)]
pub struct NetOptions {
    /// `true` for the coordinator's embedded router.
    pub router: bool,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting (off unless configured).
    pub multicast_scouting: bool,
    /// Mutual TLS with these files (`zenoh.security = "tls"`): only `tls/` links, and a
    /// process other than the router joins as a client of it, so that every message passes
    /// the router's access control (peers that met directly would bypass it).
    pub tls: Option<crate::certs::Tls>,
    /// The router's `access_control` section ([`proto::acl::access_control`]).
    pub acl: Option<serde_json::Value>,
}

impl NetOptions {
    /// A peer that connects to `connect` and listens on a free port of the interface that
    /// faces it (loopback for a local router, every interface otherwise).
    pub fn peer(connect: Vec<String>, multicast_scouting: bool) -> Self {
        let listen =
            vec![if is_loopback(&connect) { "tcp/127.0.0.1:0".to_string() } else { "tcp/0.0.0.0:0".to_string() }];
        NetOptions { router: false, listen, connect, multicast_scouting, tls: None, acl: None }
    }

    /// The coordinator's embedded router, listening on `listen`.
    pub fn router(listen: Vec<String>, multicast_scouting: bool) -> Self {
        NetOptions { router: true, listen, connect: vec![], multicast_scouting, tls: None, acl: None }
    }

    /// The same over mutual TLS with `tls`: a client of the router (no listener of its own,
    /// no scouting), or the router enforcing `acl`.
    pub fn secured(mut self, tls: crate::certs::Tls, acl: Option<serde_json::Value>) -> Self {
        if !self.router {
            self.listen.clear();
        }
        self.multicast_scouting = false;
        self.tls = Some(tls);
        self.acl = acl;
        self
    }

    /// The same, listening on `listen` when given (`--listen`).
    pub fn listening(mut self, listen: Option<String>) -> Self {
        if let Some(l) = listen {
            self.listen = vec![l];
        }
        self
    }
}

/// How an actor or a learner joins the router at `connect`: a peer (listening on `listen`,
/// else [`NetOptions::peer`]'s choice), or, with `certs` (a secured run), a mutual-TLS client
/// presenting `who`'s certificate.
///
/// Without `certs` (plain TCP) the process stays on loopback unless `insecure`: a link to
/// another host, or a listener other hosts reach, lets anyone there read and forge the run.
pub fn joining(
    connect: Vec<String>,
    listen: Option<String>,
    scouting: bool,
    certs: Option<&std::path::Path>,
    who: &proto::acl::Identity,
    insecure: bool,
) -> Result<NetOptions> {
    match certs {
        None => {
            if let Some(e) = connect.iter().find(|e| e.starts_with("tls/")) {
                anyhow::bail!("--connect {e} is a TLS endpoint: give this process its certificates with --certs DIR (made by `coordinator gen-certs`)");
            }
            let outside = connect.iter().chain(&listen).find(|e| !proto::config::is_loopback_endpoint(e));
            if let Some(e) = outside {
                if !insecure {
                    anyhow::bail!("{e} is plain TCP to or from another host: anyone on that network could read and forge this run's messages. Join a secured run (`--connect tls/HOST:7447 --certs DIR`), or, on a network only the run's machines reach, say so with --insecure");
                }
                tracing::warn!(endpoint = %e, "INSECURE: plain TCP beyond this host (--insecure): anyone who reaches these endpoints can read and forge the run's messages");
            }
            Ok(NetOptions::peer(connect, scouting).listening(listen))
        }
        Some(dir) => {
            if let Some(e) = connect.iter().find(|e| !e.starts_with("tls/")) {
                anyhow::bail!(
                    "--certs needs a TLS endpoint: --connect {} instead of {e}",
                    e.replacen("tcp/", "tls/", 1)
                );
            }
            if listen.is_some() {
                anyhow::bail!("--listen does not apply with --certs: a process of a secured run reaches the others only through the router");
            }
            Ok(NetOptions::peer(connect, false).secured(crate::certs::Tls::of(dir, who)?, None))
        }
    }
}

/// This host's name (`/etc/hostname`), if it has one: what other hosts dial it by.
pub fn hostname() -> Option<String> {
    std::fs::read_to_string("/etc/hostname").ok().map(|h| h.trim().to_string()).filter(|h| !h.is_empty())
}

/// Whether every endpoint is on this host's loopback ([`proto::config::is_loopback_endpoint`]).
pub fn is_loopback(endpoints: &[String]) -> bool {
    endpoints.iter().all(|e| proto::config::is_loopback_endpoint(e))
}

/// Builds the Zenoh config for `opts`.
pub fn config(opts: &NetOptions) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    let mode = match (opts.router, opts.tls.is_some()) {
        (true, _) => "router",
        (false, true) => "client",
        (false, false) => "peer",
    };
    set(&mut c, "mode", format!("{mode:?}"))?;
    set(&mut c, "listen/endpoints", serde_json::to_string(&opts.listen)?)?;
    set(&mut c, "connect/endpoints", serde_json::to_string(&opts.connect)?)?;
    set(&mut c, "scouting/multicast/enabled", opts.multicast_scouting.to_string())?;
    // Zenoh itself stops reassembling a message above the frame limit (plus room for its own
    // headers), so that an oversized one is never held in memory whole.
    set(&mut c, "transport/link/rx/max_message_size", (proto::frame::max_frame_bytes() + (1 << 20)).to_string())?;
    // Shared memory between sessions on one host carries only what crl puts there itself
    // (adapter frames, [`ShmPut`]); Zenoh's implicit copy of every message above 3 kB into a
    // 16 MB pool stays off, so trajectories and queries travel as they do between hosts.
    set(&mut c, "transport/shared_memory/transport_optimization/enabled", "false".into())?;
    if let Some(t) = &opts.tls {
        let file = |p: &std::path::Path| serde_json::to_string(&p.to_string_lossy()).expect("a path serialises");
        set(&mut c, "transport/link/protocols", r#"["tls"]"#.into())?;
        set(&mut c, "transport/link/tls/root_ca_certificate", file(&t.ca))?;
        set(&mut c, "transport/link/tls/enable_mtls", "true".into())?;
        let side = if opts.router { "listen" } else { "connect" };
        set(&mut c, &format!("transport/link/tls/{side}_certificate"), file(&t.cert))?;
        set(&mut c, &format!("transport/link/tls/{side}_private_key"), file(&t.key))?;
    }
    if let Some(acl) = &opts.acl {
        set(&mut c, "access_control", acl.to_string())?;
    }
    if !opts.router {
        // Keep retrying until the router answers (Zenoh's peer default, made explicit): an
        // actor started before the coordinator waits and connects when it comes up.
        set(&mut c, "connect/timeout_ms", "-1".into())?;
    }
    Ok(c)
}

/// Runs a standalone Zenoh router from a `zenohd` configuration file (JSON5, as
/// `deploy/zenohd.json5`) until `shutdown`: the rendezvous for a coordinator, learner and
/// actors that all connect to it, for hosts without `zenohd` installed.
///
/// Plain `tcp/` endpoints beyond loopback are refused unless `insecure` (protected mode, as
/// for a run's own router).
pub async fn router(
    config_file: &std::path::Path,
    listen: Option<String>,
    insecure: bool,
    shutdown: &crate::shutdown::Shutdown,
) -> Result<()> {
    let mut c = zenoh::Config::from_file(config_file).map_err(|e| anyhow::anyhow!("{}: {e}", config_file.display()))?;
    if let Some(l) = listen {
        c.insert_json5("listen/endpoints", &serde_json::to_string(&[l])?).anyhow()?;
    }
    let mode = c.get_json("mode").unwrap_or_default();
    if !mode.contains("router") {
        anyhow::bail!("{} sets mode {mode}: a router config needs mode: \"router\"", config_file.display());
    }
    let listen = c.get_json("listen/endpoints").unwrap_or_default();
    // A list, or Zenoh's per-mode form ({router: [...], ...}); none given: Zenoh's default.
    let endpoints: Vec<String> = match serde_json::from_str::<serde_json::Value>(&listen).unwrap_or_default() {
        serde_json::Value::Array(a) => a.iter().filter_map(|e| e.as_str().map(String::from)).collect(),
        serde_json::Value::Object(m) => m
            .get("router")
            .and_then(|r| r.as_array())
            .map(|a| a.iter().filter_map(|e| e.as_str().map(String::from)).collect())
            .unwrap_or_default(),
        _ => vec![],
    };
    let endpoints = if endpoints.is_empty() { vec!["tcp/[::]:7447".to_string()] } else { endpoints };
    if let Some(e) = endpoints.iter().find(|e| !e.starts_with("tls/") && !proto::config::is_loopback_endpoint(e)) {
        if !insecure {
            anyhow::bail!("{}: {e} is an unencrypted endpoint other hosts reach: anyone who reaches it can read and forge every run's messages. Listen on tls/ (with transport/link/tls in the file), or, on a network only the run's machines reach, say so with --insecure", config_file.display());
        }
        tracing::warn!(endpoint = %e, "INSECURE: the router listens on plain TCP beyond loopback (--insecure)");
    }
    let session =
        zenoh::open(c).await.anyhow().with_context(|| format!("starting the router of {}", config_file.display()))?;
    tracing::info!(listen, zid = %session.zid(), "router up");
    shutdown.wait().await;
    session.close().await.anyhow()?;
    tracing::info!("router stopped");
    Ok(())
}

/// Opens a session. A peer waits here until its router is reachable, saying so once.
pub async fn open(opts: &NetOptions) -> Result<zenoh::Session> {
    let cfg = config(opts)?;
    let waiting = (!opts.router).then(|| {
        let eps = opts.connect.clone();
        tokio::spawn(async move {
            tokio::time::sleep(std::time::Duration::from_secs(1)).await;
            tracing::info!(connect = ?eps, "waiting for the router (is the coordinator up?)");
        })
    });
    let r = zenoh::open(cfg).await;
    if let Some(w) = waiting {
        w.abort();
    }
    r.anyhow().with_context(|| {
        format!(
            "cannot open a Zenoh session (listen {:?}, connect {:?}); is the port free / the address right?",
            opts.listen, opts.connect
        )
    })
}

/// A put that blocks, rather than drops, when the network is congested: every frame crl
/// publishes must arrive. Await it in async code, `.wait()` it on a plain thread.
pub fn reliable_put<'a>(
    session: &'a zenoh::Session,
    key: &'a str,
    payload: impl Into<zenoh::bytes::ZBytes>,
) -> zenoh::session::SessionPutBuilder<'a, 'a> {
    session.put(key, payload).congestion_control(zenoh::qos::CongestionControl::Block)
}

/// Publishes bytes reliably ([`reliable_put`]).
pub async fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>) -> Result<()> {
    reliable_put(session, key, bytes).await.map_err(|e| anyhow::anyhow!("put {key}: {e}"))
}

/// A received payload's bytes without copying them when they are one contiguous buffer (a
/// shared-memory frame from this host, or a frame that came in one piece): the returned
/// [`proto::Bytes`] keeps the payload alive, so [`proto::decode_adapter`] can hand out views.
pub fn shared_bytes(payload: &zenoh::bytes::ZBytes) -> proto::Bytes {
    /// A payload known to be one slice.
    struct OneSlice(zenoh::bytes::ZBytes);
    impl AsRef<[u8]> for OneSlice {
        fn as_ref(&self) -> &[u8] {
            self.0.slices().next().unwrap_or(&[])
        }
    }
    if payload.slices().count() <= 1 {
        proto::Bytes::from_owner(OneSlice(payload.clone()))
    } else {
        proto::Bytes::from(payload.to_bytes().into_owned())
    }
}

/// The replies to a query with `payload` from the queryables `target` picks, until `timeout`.
async fn replies(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: std::time::Duration,
    target: zenoh::query::QueryTarget,
) -> Result<tokio::sync::mpsc::UnboundedReceiver<zenoh::query::Reply>> {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    // No consolidation: every reply is an answer of its own (several adapter slots from one
    // learner, an artefact from several holders), never merged by key. A caller that stopped
    // listening after the answer it wanted drops the later replies, silently.
    session
        .get(key)
        .payload(payload)
        .target(target)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .callback(move |reply| {
            let _ = tx.send(reply);
        })
        .await
        .map_err(|e| anyhow::anyhow!("get {key}: {e}"))?;
    Ok(rx)
}

/// Every successful reply to a query (a queryable may answer several times), until `timeout`.
pub async fn request_all(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: std::time::Duration,
) -> Result<Vec<Vec<u8>>> {
    let mut replies = replies(session, key, payload, timeout, zenoh::query::QueryTarget::BestMatching).await?;
    let mut out = vec![];
    while let Some(reply) = replies.recv().await {
        out.extend(reply_bytes(key, reply));
    }
    Ok(out)
}

/// The first successful reply's bytes, if any came before `timeout`.
pub async fn request(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: std::time::Duration,
) -> Result<Option<Vec<u8>>> {
    first_wanted(replies(session, key, payload, timeout, zenoh::query::QueryTarget::BestMatching).await?, key, |_| true)
        .await
}

/// The first reply that `wanted` accepts, asking every queryable on `key` (several processes
/// may serve it, some without what is asked for); else the last reply, if any came.
pub async fn request_first(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    timeout: std::time::Duration,
    wanted: impl Fn(&[u8]) -> bool,
) -> Result<Option<Vec<u8>>> {
    first_wanted(replies(session, key, payload, timeout, zenoh::query::QueryTarget::All).await?, key, wanted).await
}

async fn first_wanted(
    mut replies: tokio::sync::mpsc::UnboundedReceiver<zenoh::query::Reply>,
    key: &str,
    wanted: impl Fn(&[u8]) -> bool,
) -> Result<Option<Vec<u8>>> {
    let mut last = None;
    while let Some(reply) = replies.recv().await {
        if let Some(bytes) = reply_bytes(key, reply) {
            if wanted(&bytes) {
                return Ok(Some(bytes));
            }
            last = Some(bytes);
        }
    }
    Ok(last)
}

/// What Zenoh answers in a query's place when its deadline passes with no final reply.
const ZENOH_TIMEOUT: &[u8] = b"Timeout";

/// A reply's payload, or `None` when the queryable answered with an error (a warning) or the
/// deadline passed first (a debug line: every caller handles a missing answer, and a learner
/// in a long update answers its Ping late by design).
fn reply_bytes(key: &str, reply: zenoh::query::Reply) -> Option<Vec<u8>> {
    match reply.result() {
        Ok(sample) => Some(sample.payload().to_bytes().into_owned()),
        Err(err) if *err.payload().to_bytes() == *ZENOH_TIMEOUT => {
            tracing::debug!(key, "no answer before the query's deadline");
            None
        }
        Err(err) => {
            tracing::warn!(key, error = %String::from_utf8_lossy(&err.payload().to_bytes()), "query answered with an error");
            None
        }
    }
}

/// Refuses a config taken from the network that would choose the code this `role` imports
/// ([`proto::config::RunConfig::foreign_code`]) unless the process was started with
/// `--trust-run-code` (`trusted`); with `own_venv` (`--python`) the process embeds a venv of
/// its own choosing and the config's `actors.python` is not used.
pub fn admit_code(cfg: &proto::config::RunConfig, role: &str, trusted: bool, own_venv: bool) -> Result<()> {
    let foreign: Vec<String> =
        cfg.foreign_code().into_iter().filter(|k| !(own_venv && k.starts_with("actors.python"))).collect();
    if trusted || foreign.is_empty() {
        return Ok(());
    }
    anyhow::bail!(
        "run {}'s config, taken from the network, asks this {role} to import code from outside its checkout ({}); a {role} runs only its own checkout's code unless started with --trust-run-code{}",
        cfg.run.name,
        foreign.join(", "),
        if role == "actor" { " (or choose the venv yourself with --python DIR)" } else { "" }
    )
}

/// Asks `crl/*/config` until a coordinator answers with a run not in `done` (an actor or a
/// learner of its own host may start before the coordinator, and a study's next run starts
/// after the last one ends).
pub async fn fetch_config(
    session: &zenoh::Session,
    shutdown: &crate::shutdown::Shutdown,
    done: &[String],
) -> Result<Option<proto::config::RunConfig>> {
    let mut warned = false;
    loop {
        if shutdown.requested() {
            return Ok(None);
        }
        if let Some(bytes) =
            request(session, proto::keys::Keys::config_any(), vec![], std::time::Duration::from_secs(2)).await?
        {
            let text = String::from_utf8(bytes).context("the coordinator's config is not UTF-8")?;
            let cfg = proto::config::RunConfig::parse(&text, "the coordinator's config", &[])?;
            if !done.contains(&cfg.run.name) {
                return Ok(Some(cfg));
            }
        }
        if !warned {
            tracing::info!("waiting for a coordinator to answer on crl/*/config");
            warned = true;
        }
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
    }
}
