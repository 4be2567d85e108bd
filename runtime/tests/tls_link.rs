//! A mutual-TLS link carrying large messages both ways at once stays up: two clients of a
//! TLS router each publish 256 KiB samples to the other as fast as they can for 5 s, so that
//! every link reads and writes at the same time, while the router watches the clients'
//! liveliness tokens. A link that closes (a token reported gone) fails the test.
//!
//! This is the traffic of a secured run (adapters one way, trajectories the other) pressed
//! hard. Zenoh's TLS link shares one rustls stream between its reading and its writing task
//! without a lock (eclipse-zenoh/zenoh#2557); under load the stream's state is corrupted
//! ("TX task failed: handshake not complete"), the router closes the link, and a lease reply
//! in flight is lost. `vendor/zenoh-link-tls` serialises the two on a lock; this test is
//! what shows the difference (docs/measurements.md).

use proto::acl::Identity;
use runtime::certs::{self, Tls};
use runtime::net::{self, NetOptions};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long the two clients stream (`CRL_TLS_SOAK_S`; by default 5 s, in which the
/// registry's crate closed a link 23 times).
fn soak() -> Duration {
    Duration::from_secs(std::env::var("CRL_TLS_SOAK_S").ok().and_then(|s| s.parse().ok()).unwrap_or(5))
}

/// A client of the router at `ep` presenting `who`'s certificate from `dir`.
async fn client(ep: &str, dir: &std::path::Path, who: &Identity) -> zenoh::Session {
    let opts = NetOptions::peer(vec![ep.into()], false).secured(Tls::of(dir, who).unwrap(), None);
    net::open(&opts).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_link_carrying_large_messages_both_ways_stays_up() {
    runtime::logging::init();
    let dir = std::env::temp_dir().join(format!("crl-tls-link-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (a_id, b_id) = (Identity::Actor("a".into()), Identity::Actor("b".into()));
    certs::ensure(&dir, &[Identity::Coordinator, a_id.clone(), b_id.clone()], &[]).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let ep = format!("tls/127.0.0.1:{port}");
    let router = net::open(
        &NetOptions::router(vec![ep.clone()], false).secured(Tls::of(&dir, &Identity::Coordinator).unwrap(), None),
    )
    .await
    .unwrap();
    let (joined, gone) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let (j, g) = (joined.clone(), gone.clone());
    let _watch = router
        .liveliness()
        .declare_subscriber("soak/alive/*")
        .callback(move |s| {
            let count = if s.kind() == zenoh::sample::SampleKind::Put { &j } else { &g };
            count.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .unwrap();

    let mut tasks = vec![];
    let received: Vec<Arc<AtomicU64>> = vec![Arc::default(), Arc::default()];
    let (a, b) = (client(&ep, &dir, &a_id).await, client(&ep, &dir, &b_id).await);
    for (k, (me, other, session)) in [("a", "b", a), ("b", "a", b)].into_iter().enumerate() {
        let token = session.liveliness().declare_token(format!("soak/alive/{me}")).await.unwrap();
        let n = received[k].clone();
        let sub = session
            .declare_subscriber(format!("soak/to/{me}"))
            .callback(move |_| {
                n.fetch_add(1, Ordering::Relaxed);
            })
            .await
            .unwrap();
        let publisher = session.declare_publisher(format!("soak/to/{other}")).await.unwrap();
        let until = Instant::now() + soak();
        tasks.push(tokio::spawn(async move {
            let payload = vec![k as u8; 256 << 10];
            while Instant::now() < until {
                publisher.put(payload.clone()).await.unwrap();
            }
            (session, token, sub)
        }));
    }
    let mut open = vec![];
    for t in tasks {
        open.push(t.await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(500)).await; // the last samples and token changes arrive
    let got: Vec<u64> = received.iter().map(|n| n.load(Ordering::Relaxed)).collect();
    eprintln!("samples received by a and b in {:?}: {got:?}", soak());
    assert!(got.iter().all(|&n| n >= 100), "too little traffic to test the link: {got:?} samples received");
    // Each client's token seen once and never gone: a token gone (and back) is a link that
    // closed and reopened.
    let (joined, gone) = (joined.load(Ordering::Relaxed), gone.load(Ordering::Relaxed));
    assert!(joined >= 2, "the router never saw the clients' tokens: the watch is empty");
    assert_eq!((joined, gone), (2, 0), "a TLS link closed under load and reopened ({got:?} samples received)");
    drop(open);
    drop(router);
    let _ = std::fs::remove_dir_all(&dir);
}
