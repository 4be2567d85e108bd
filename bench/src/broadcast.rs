//! `crl-bench broadcast`: how long an adapter version takes from the learner's session to
//! N actor sessions on one host, against a bare Zenoh put of the same bytes, interleaved.
//!
//! The fabric is the one a run builds: a router (the coordinator's), the learner and N actors
//! as peers of it on loopback (they meet through the router's gossip and connect directly).
//! crl's path is what the learner and an actor do with an adapter: take the weights from the
//! trainer (a view, as the learner holds the trainer's Python `bytes`), encode the
//! [`AdapterVersion`] frame straight into a shared-memory buffer and put it
//! ([`ShmPut::put_frame`]: from 1 MB up, blocking congestion control), and on each actor
//! decode the frame in place ([`proto::decode_adapter`]: header and lengths checked, the
//! weights a view of the mapped pages). Applying the weights to a policy is not in this
//! figure (`make bench-adapter` times publish → applied). The first frame of a size makes the
//! pool (the learner does so with version 0, at its start): one put of each size goes before
//! the measured repeats. Two baselines put raw bytes of the same size
//! and count arrivals (the version in the attachment, the payload untouched): over TCP
//! (`bare`, what a put of a `Vec` does) and from a shared-memory buffer filled once
//! (`bare_shm`, the transport's floor). A repeat ends when all N have it; p50 and p99 over the
//! repeats (with fewer than 100 repeats, p99 is the slowest).

use anyhow::{anyhow, Result};
use proto::msg::AdapterVersion;
use proto::{decode_adapter, encode};
use runtime::net::IntoAnyhow;
use runtime::net::{self, NetOptions};
use runtime::shm::ShmPut;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// What one receiver reports: on which path (`PATHS`' index) which version arrived, and
/// whether it decoded.
type Arrival = (usize, u64, bool);

/// The paths measured, in the order of each repeat.
const PATHS: [&str; 3] = ["crl", "bare", "bare_shm"];

/// Declares the crl and the bare subscribers of one actor session, reporting arrivals.
async fn receiver(
    session: &zenoh::Session,
    tx: mpsc::UnboundedSender<Arrival>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let t = tx.clone();
    let mut subs = vec![session
        .declare_subscriber("bench/adapter")
        .callback(move |s| {
            let got = decode_adapter(net::shared_bytes(s.payload())).map(|a| a.version);
            let _ = t.send((0, got.as_ref().copied().unwrap_or(u64::MAX), got.is_ok()));
        })
        .await
        .anyhow()?];
    for (path, name) in PATHS.iter().enumerate().skip(1) {
        let t = tx.clone();
        subs.push(
            session
                .declare_subscriber(format!("bench/{name}"))
                .callback(move |s| {
                    let v =
                        s.attachment().and_then(|a| <[u8; 8]>::try_from(&*a.to_bytes()).ok()).map(u64::from_le_bytes);
                    let _ = t.send((path, v.unwrap_or(u64::MAX), v.is_some()));
                })
                .await
                .anyhow()?,
        );
    }
    Ok(subs)
}

/// Waits until `n` receivers have reported `version` on `path`.
async fn all_arrived(
    rx: &mut mpsc::UnboundedReceiver<Arrival>,
    path: usize,
    version: u64,
    n: usize,
    within: Duration,
) -> Result<()> {
    let mut got = 0;
    let deadline = tokio::time::Instant::now() + within;
    while got < n {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Ok(Some((p, v, ok))) if p == path && v == version => {
                if !ok {
                    return Err(anyhow!("a receiver could not decode adapter version {version}"));
                }
                got += 1;
            }
            Ok(Some(_)) => {}
            Ok(None) => return Err(anyhow!("the receivers went away")),
            Err(_) => return Err(anyhow!("version {version}: {got} of {n} receivers had it after {within:?}")),
        }
    }
    Ok(())
}

/// The `q` quantile of `v` (nearest rank).
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// Runs the benchmark: `receivers` actor sessions, each adapter size (MB) `repeats` times
/// per path (fewer for the largest: a repeat moves `receivers` × the size).
pub async fn run(receivers: usize, sizes_mb: &[f64], repeats: usize, port: u16) -> Result<serde_json::Value> {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _router = net::open(&NetOptions::router(vec![endpoint.clone()], false)).await?;
    let learner = net::open(&NetOptions::peer(vec![endpoint.clone()], false)).await?;
    let (tx, mut rx) = mpsc::unbounded_channel();
    let mut actors = vec![];
    for _ in 0..receivers {
        let s = net::open(&NetOptions::peer(vec![endpoint.clone()], false)).await?;
        let subs = receiver(&s, tx.clone()).await?;
        actors.push((s, subs));
    }
    drop(tx);
    let largest = sizes_mb.iter().cloned().fold(0.0, f64::max);
    proto::frame::set_max_frame_bytes(proto::frame::max_frame_bytes().max(((largest * 1e6) as usize) + (1 << 20)));
    // Subscriptions and the peers' direct links come up through the router's gossip: until
    // every actor has had a small frame, some may not hear a put.
    let mut version = 0u64;
    let mut warm = 0;
    for _ in 0..100 {
        version += 1;
        let a = AdapterVersion {
            epoch: 1,
            version,
            stage: 1,
            slot: "default".into(),
            safetensors: vec![0; 1000].into(),
            config_json: "{}".into(),
            base_delta: Default::default(),
        };
        net::put(&learner, "bench/adapter", encode(&a)).await?;
        warm = if all_arrived(&mut rx, 0, version, receivers, Duration::from_millis(500)).await.is_ok() {
            warm + 1
        } else {
            0
        };
        if warm == 5 {
            break;
        }
    }
    if warm < 5 {
        return Err(anyhow!("the {receivers} actor sessions never all heard the learner's session"));
    }
    const WAIT: Duration = Duration::from_secs(60);
    let shm = ShmPut::default();
    let mut rows = vec![];
    for &mb in sizes_mb {
        let bytes = (mb * 1e6) as usize;
        let n = if mb >= 100.0 { repeats.div_ceil(3).max(5) } else { repeats };
        let mut ms: [Vec<f64>; 3] = Default::default();
        let mut route = None;
        let weights: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
        // the trainer's weights, which the learner holds as a view (not copied per version)
        let view = proto::Bytes::from(weights.clone());
        let adapter = |version| AdapterVersion {
            epoch: 1,
            version,
            stage: 1,
            slot: "default".into(),
            safetensors: view.clone(),
            config_json: "{}".into(),
            base_delta: Default::default(),
        };
        // the pool for this size, as the learner's version 0 makes it
        version += 1;
        shm.put_frame(&learner, "bench/adapter", &adapter(version))?;
        all_arrived(&mut rx, 0, version, receivers, WAIT).await?;
        // The floor: one shared-memory buffer, filled once, put again each repeat.
        let floor = ShmPut::default();
        let filled = floor.buffer(&weights);
        for r in 0..n {
            version += 1;
            let t0 = Instant::now();
            route = Some(shm.put_frame(&learner, "bench/adapter", &adapter(version))?.0);
            all_arrived(&mut rx, 0, version, receivers, WAIT).await?;
            ms[0].push(t0.elapsed().as_secs_f64() * 1000.0);
            for (path, name) in PATHS.iter().enumerate().skip(1) {
                version += 1;
                let payload: zenoh::bytes::ZBytes = if path == 2 {
                    filled.clone().map(Into::into).unwrap_or_else(|| weights.clone().into())
                } else {
                    weights.clone().into()
                };
                let t0 = Instant::now();
                learner
                    .put(format!("bench/{name}"), payload)
                    .attachment(version.to_le_bytes().to_vec())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await
                    .anyhow()?;
                all_arrived(&mut rx, path, version, receivers, WAIT).await?;
                ms[path].push(t0.elapsed().as_secs_f64() * 1000.0);
            }
            eprintln!(
                "{mb} MB repeat {}/{n}: crl {:8.1} ms   bare {:8.1} ms   bare shm {:8.1} ms",
                r + 1,
                ms[0][r],
                ms[1][r],
                ms[2][r]
            );
        }
        let mut row = serde_json::json!({"mb": mb, "repeats": n, "crl_route": format!("{:?}", route.expect("at least one repeat"))});
        for (path, v) in PATHS.iter().zip(ms.iter_mut()) {
            row[format!("{path}_p50_ms")] = quantile(&mut v.clone(), 0.5).into();
            row[format!("{path}_p99_ms")] = quantile(v, 0.99).into();
        }
        rows.push(row);
    }
    Ok(
        serde_json::json!({"bench": "adapter_broadcast", "receivers": receivers, "transport": "peers on loopback; crl and bare_shm from shared memory, bare over tcp", "sizes": rows}),
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn quantiles_are_nearest_rank() {
        let mut v = vec![5.0, 1.0, 3.0, 2.0, 4.0];
        assert_eq!(super::quantile(&mut v.clone(), 0.5), 3.0);
        assert_eq!(super::quantile(&mut v, 0.99), 5.0);
        assert_eq!(super::quantile(&mut [7.0], 0.99), 7.0);
    }
}
