//! `crl-bench leases`: the coordinator's lease path with many simulated actors, over
//! a real Zenoh router and client sessions in this process, against bare Zenoh queries of the
//! same shape in the same command.
//!
//! Each simulated actor loops: ask `work` for a lease, complete it, until the queue is empty.
//! The baseline answers the same two queries per item from a queryable that does nothing but
//! reply with a lease-sized payload, so the ratio is what the coordinator's service (decode,
//! the ledger's lock, the queue, encode) costs over the transport itself.

use anyhow::{anyhow, Result};
use coordinator::service::Service;
use coordinator::state::RunDir;
use proto::config::RunConfig;
use proto::keys::Keys;
use proto::msg::{EpisodeSpec, Lease, WorkItem, WorkKind, WorkReply, WorkRequest};
use proto::{decode, encode};
use runtime::net::IntoAnyhow;
use runtime::net::{self, NetOptions};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One measured way of serving the leases.
#[derive(Debug, serde::Serialize)]
pub struct Rate {
    /// Items leased and completed.
    pub leases: u64,
    /// Leases (each a lease and a complete query) per second of wall time.
    pub leases_per_s: f64,
    /// Process CPU seconds (router, clients and the serving side together) per 1,000 leases.
    pub cpu_s_per_1000: f64,
}

/// A train item of `group` episodes, as the coordinator issues them.
fn item(work_id: u64, group: u64) -> WorkItem {
    let episodes =
        (0..group).map(|k| EpisodeSpec { episode_id: work_id * group + k, init_state: 0, seed: k }).collect();
    WorkItem {
        work_id,
        epoch: 1,
        kind: WorkKind::Train,
        stage: 1,
        task: "push-red-left".into(),
        episodes,
        min_policy_version: 0,
        adapter_slot: None,
        trains_version: 1,
    }
}

/// `actors` simulated actors spread over `sessions` client sessions lease and complete
/// until their key (`key(actor)`) answers anything but a lease; returns the leases done and
/// the wall time.
async fn drive(
    endpoint: &str,
    key: impl Fn(&str) -> String,
    actors: usize,
    sessions: usize,
) -> Result<(u64, Duration)> {
    let mut clients = vec![];
    for _ in 0..sessions.max(1) {
        clients.push(net::open(&NetOptions::peer(vec![endpoint.to_string()], false)).await?);
    }
    let done = Arc::new(AtomicU64::new(0));
    let start = Instant::now();
    let mut tasks = tokio::task::JoinSet::new();
    for a in 0..actors {
        let session = clients[a % clients.len()].clone();
        let actor = format!("sim-{a}");
        let (key, done) = (key(&actor), done.clone());
        tasks.spawn(async move {
            loop {
                let ask = encode(&WorkRequest::Lease { actor: actor.clone() });
                let Some(bytes) = net::request(&session, &key, ask, Duration::from_secs(30)).await? else {
                    return Err(anyhow!("no reply to a lease request"));
                };
                let WorkReply::Lease(l) = decode::<WorkReply>(&bytes)? else { return Ok(()) };
                let fin =
                    encode(&WorkRequest::Complete { actor: actor.clone(), lease_id: l.lease_id, epoch: l.item.epoch });
                net::request(&session, &key, fin, Duration::from_secs(30)).await?;
                done.fetch_add(1, Ordering::Relaxed);
            }
        });
    }
    while let Some(r) = tasks.join_next().await {
        r??;
    }
    Ok((done.load(Ordering::Relaxed), start.elapsed()))
}

/// A free TCP port on loopback for this run's router.
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// The rates of `leases` done in `wall` time with `cpu` CPU-seconds.
fn rate(leases: u64, wall: Duration, cpu: f64) -> Rate {
    Rate {
        leases,
        leases_per_s: leases as f64 / wall.as_secs_f64().max(1e-9),
        cpu_s_per_1000: cpu * 1000.0 / leases.max(1) as f64,
    }
}

/// Runs both ways: `items` leases by `actors` simulated actors over `sessions` sessions.
pub async fn run(actors: usize, items: u64, sessions: usize) -> Result<serde_json::Value> {
    let cfg = RunConfig::default();
    let group = cfg.grpo.group_size as u64;
    let keys = Keys::new("bench");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let router = net::open(&NetOptions::router(vec![endpoint.clone()], false)).await?;

    // Baseline: a queryable that answers every query with a lease of the same size, until
    // `items` leases were handed out, then with Idle.
    let bare_q = router.declare_queryable("crl/bench/bare/*").await.anyhow()?;
    let handed = Arc::new(AtomicU64::new(0));
    let h = handed.clone();
    let bare = tokio::spawn(async move {
        while let Ok(q) = bare_q.recv_async().await {
            let reply = match q.payload().map(|p| decode::<WorkRequest>(&p.to_bytes())) {
                Some(Ok(WorkRequest::Lease { .. })) => {
                    let n = h.fetch_add(1, Ordering::Relaxed);
                    if n < items {
                        WorkReply::Lease(Lease {
                            lease_id: n + 1,
                            deadline_ms: 300_000,
                            item: item(n, group),
                            tag: vec![0; 32],
                        })
                    } else {
                        WorkReply::Idle { retry_ms: 50 }
                    }
                }
                _ => WorkReply::Ack,
            };
            let _ = q.reply(q.key_expr().clone(), encode(&reply)).await;
        }
    });
    let cpu0 = runtime::cores::process_cpu_s();
    let (n_bare, wall_bare) = drive(&endpoint, |a| format!("crl/bench/bare/{a}"), actors, sessions).await?;
    let bare_rate = rate(n_bare, wall_bare, runtime::cores::process_cpu_s() - cpu0);
    bare.abort();

    // The coordinator's service with its queue filled.
    let dir = std::env::temp_dir().join(format!("crl-bench-leases-{}", std::process::id()));
    let run_dir = RunDir::create(&dir)?;
    let service = Service::start(&router, &keys, &cfg, &run_dir.metrics_log()?, Default::default(), 1).await?;
    {
        let mut sh = service.ledger.lock().unwrap();
        for w in 0..items {
            sh.push_work(item(w, group));
        }
    }
    let cpu0 = runtime::cores::process_cpu_s();
    let (n_service, wall_service) = drive(&endpoint, |a| keys.work(a), actors, sessions).await?;
    let service_rate = rate(n_service, wall_service, runtime::cores::process_cpu_s() - cpu0);
    std::fs::remove_dir_all(&dir).ok();
    if n_service != items || n_bare != items {
        return Err(anyhow!(
            "leased {n_service} items through the coordinator and {n_bare} bare, expected {items} each"
        ));
    }
    Ok(serde_json::json!({
        "bench": "leases", "actors": actors, "sessions": sessions, "items": items,
        "coordinator": service_rate, "bare_zenoh": bare_rate,
        "ratio": service_rate.leases_per_s / bare_rate.leases_per_s,
    }))
}
