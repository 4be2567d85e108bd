//! `learner bench-broadcast`: how long an adapter version takes from the learner's session to
//! N actor sessions on one host, against a bare Zenoh put of the same bytes, interleaved.
//!
//! The fabric is the one a run builds: a router (the coordinator's), the learner and N actors
//! as peers of it on loopback (they meet through the router's gossip and connect directly).
//! crl's path is what the learner and an actor do with an adapter: encode an
//! [`AdapterVersion`] frame, put it with blocking congestion control, and on each actor take
//! the payload's bytes and decode the frame (header, lengths, the safetensors copied out). The
//! baseline puts raw bytes of the same size and counts arrivals (the version in the
//! attachment, the payload untouched). A repeat ends when all N have it; p50 and p99 over the
//! repeats (with fewer than 100 repeats, p99 is the slowest).

use anyhow::{anyhow, Result};
use proto::msg::AdapterVersion;
use proto::{decode, encode};
use runtime::net::{self, NetOptions};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// What one receiver reports: which version arrived, and whether it decoded.
type Arrival = (u64, bool);

/// Declares the crl and the bare subscriber of one actor session, reporting arrivals.
async fn receiver(session: &zenoh::Session, tx: mpsc::UnboundedSender<(bool, Arrival)>) -> Result<Vec<zenoh::pubsub::Subscriber<()>>> {
    let t = tx.clone();
    let crl = session
        .declare_subscriber("bench/adapter")
        .callback(move |s| {
            let got = decode::<AdapterVersion>(&s.payload().to_bytes()).map(|a| a.version);
            let _ = t.send((true, (got.as_ref().copied().unwrap_or(u64::MAX), got.is_ok())));
        })
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let bare = session
        .declare_subscriber("bench/bare")
        .callback(move |s| {
            let v = s.attachment().and_then(|a| <[u8; 8]>::try_from(&*a.to_bytes()).ok()).map(u64::from_le_bytes);
            let _ = tx.send((false, (v.unwrap_or(u64::MAX), v.is_some())));
        })
        .await
        .map_err(|e| anyhow!("{e}"))?;
    Ok(vec![crl, bare])
}

/// Waits until `n` receivers have reported `version` on the crl (`crl`) or the bare path.
async fn all_arrived(rx: &mut mpsc::UnboundedReceiver<(bool, Arrival)>, crl: bool, version: u64, n: usize, within: Duration) -> Result<()> {
    let mut got = 0;
    let deadline = tokio::time::Instant::now() + within;
    while got < n {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Ok(Some((path, (v, ok)))) if path == crl && v == version => {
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
        let a = AdapterVersion { epoch: 1, version, stage: 1, slot: "default".into(), safetensors: vec![0; 1000], config_json: "{}".into(), base_delta: vec![] };
        net::put(&learner, "bench/adapter", encode(&a)).await?;
        warm = if all_arrived(&mut rx, true, version, receivers, Duration::from_millis(500)).await.is_ok() { warm + 1 } else { 0 };
        if warm == 5 {
            break;
        }
    }
    if warm < 5 {
        return Err(anyhow!("the {receivers} actor sessions never all heard the learner's session"));
    }
    const WAIT: Duration = Duration::from_secs(60);
    let mut rows = vec![];
    for &mb in sizes_mb {
        let bytes = (mb * 1e6) as usize;
        let n = if mb >= 100.0 { repeats.div_ceil(3).max(5) } else { repeats };
        let (mut ours, mut bare) = (vec![], vec![]);
        let weights: Vec<u8> = (0..bytes).map(|i| (i % 251) as u8).collect();
        for r in 0..n {
            version += 1;
            let t0 = Instant::now();
            let a = AdapterVersion { epoch: 1, version, stage: 1, slot: "default".into(), safetensors: weights.clone(), config_json: "{}".into(), base_delta: vec![] };
            net::put(&learner, "bench/adapter", encode(&a)).await?;
            all_arrived(&mut rx, true, version, receivers, WAIT).await?;
            ours.push(t0.elapsed().as_secs_f64() * 1000.0);
            version += 1;
            let payload = weights.clone();
            let t0 = Instant::now();
            learner
                .put("bench/bare", payload)
                .attachment(version.to_le_bytes().to_vec())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .map_err(|e| anyhow!("{e}"))?;
            all_arrived(&mut rx, false, version, receivers, WAIT).await?;
            bare.push(t0.elapsed().as_secs_f64() * 1000.0);
            eprintln!("{mb} MB repeat {}/{n}: crl {:8.1} ms   bare {:8.1} ms", r + 1, ours[r], bare[r]);
        }
        rows.push(serde_json::json!({
            "mb": mb, "repeats": n,
            "crl_p50_ms": quantile(&mut ours.clone(), 0.5), "crl_p99_ms": quantile(&mut ours, 0.99),
            "bare_p50_ms": quantile(&mut bare.clone(), 0.5), "bare_p99_ms": quantile(&mut bare, 0.99),
        }));
    }
    Ok(serde_json::json!({"bench": "adapter_broadcast", "receivers": receivers, "transport": "tcp loopback, peer to peer", "sizes": rows}))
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
