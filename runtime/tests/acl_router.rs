//! The access control a secured run generates ([`proto::acl::access_control`]), enforced by a
//! real Zenoh router over mutual TLS: each role's puts, queries, queryables and liveliness
//! tokens either reach the router or are dropped by Zenoh's own engine, per key. A rule that
//! grants too much (a wildcard where an actor's own id belongs) fails here, where comparing
//! rule strings could not tell.

use proto::acl::{access_control, Identity};
use proto::keys::{Keys, ROLE_ACTOR, ROLE_LEARNER};
use runtime::certs::{self, Tls};
use runtime::net::{self, NetOptions};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

/// How long a message is given to reach the router before it counts as dropped.
const SETTLE: Duration = Duration::from_millis(400);

/// A client of the router at `ep` presenting `who`'s certificate from `dir`.
async fn client(ep: &str, dir: &std::path::Path, who: &Identity) -> zenoh::Session {
    let opts = NetOptions::peer(vec![ep.into()], false).secured(Tls::of(dir, who).unwrap(), None);
    net::open(&opts).await.unwrap()
}

/// The replies a query from `s` on `key` gets within a second.
async fn replies(s: &zenoh::Session, key: &str) -> usize {
    net::request_all(s, key, vec![], Duration::from_secs(1)).await.unwrap().len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_router_lets_each_role_say_only_what_its_rules_allow() {
    let dir = std::env::temp_dir().join(format!("crl-acl-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let who = [
        Identity::Coordinator,
        Identity::Learner,
        Identity::Watcher,
        Identity::Actor("a".into()),
        Identity::Actor("b".into()),
    ];
    certs::ensure(&dir, &who, &[]).unwrap();
    let k = Keys::new("r");
    let ep = "tls/127.0.0.1:17419";
    let router_opts = NetOptions::router(vec![ep.into()], false)
        .secured(Tls::of(&dir, &Identity::Coordinator).unwrap(), Some(access_control("r", &who[1..])));
    let router = net::open(&router_opts).await.unwrap();

    // What reaches the router: every sample and every liveliness token under the run.
    let seen: Arc<Mutex<Vec<String>>> = Arc::default();
    let s = seen.clone();
    let _samples = router
        .declare_subscriber("crl/r/**")
        .callback(move |x| s.lock().unwrap().push(format!("put {}", x.key_expr())))
        .await
        .unwrap();
    let s = seen.clone();
    let _tokens = router
        .liveliness()
        .declare_subscriber("crl/r/alive/**")
        .callback(move |x| s.lock().unwrap().push(format!("token {}", x.key_expr())))
        .await
        .unwrap();
    // The coordinator answers every work query and every control query.
    let _work = router
        .declare_queryable(k.work_all())
        .callback(|q| drop(q.reply(q.key_expr().clone(), "ok").wait()))
        .await
        .unwrap();
    let got = |what: &str| seen.lock().unwrap().iter().any(|s| s == what);

    let a = client(ep, &dir, &Identity::Actor("a".into())).await;
    let learner = client(ep, &dir, &Identity::Learner).await;
    let watcher = client(ep, &dir, &Identity::Watcher).await;
    tokio::time::sleep(SETTLE).await;

    // An actor speaks under its own id, and nowhere else.
    for key in [
        k.traj("a"),
        k.eval("a"),
        k.actor_metrics("a"),
        k.traj("b"),
        k.eval("b"),
        k.adapter(),
        k.status(),
        k.work_ready(),
    ] {
        a.put(&key, "x").await.unwrap();
    }
    let _own = a.liveliness().declare_token(k.alive(ROLE_ACTOR, "a")).await.unwrap();
    let _other = a.liveliness().declare_token(k.alive(ROLE_ACTOR, "b")).await.unwrap();
    let _posing = a.liveliness().declare_token(k.alive(ROLE_LEARNER, "x")).await.unwrap();
    // The learner publishes adapters and its metrics, and holds a learner's token.
    for key in [k.adapter(), k.metrics("learner"), k.traj("a"), k.status()] {
        learner.put(&key, "x").await.unwrap();
    }
    let _learning = learner.liveliness().declare_token(k.alive(ROLE_LEARNER, "l")).await.unwrap();
    // A watcher says nothing.
    watcher.put(k.status(), "x").await.unwrap();
    watcher.put(k.metrics("learner"), "x").await.unwrap();
    tokio::time::sleep(SETTLE).await;

    for allowed in [
        format!("put {}", k.traj("a")),
        format!("put {}", k.eval("a")),
        format!("put {}", k.actor_metrics("a")),
        format!("put {}", k.adapter()),
        format!("put {}", k.metrics("learner")),
        format!("token {}", k.alive(ROLE_ACTOR, "a")),
        format!("token {}", k.alive(ROLE_LEARNER, "l")),
    ] {
        assert!(got(&allowed), "the router dropped an allowed message: {allowed}; it saw {:?}", seen.lock().unwrap());
    }
    let puts: Vec<String> = seen.lock().unwrap().clone();
    assert_eq!(
        puts.iter().filter(|s| *s == &format!("put {}", k.adapter())).count(),
        1,
        "only the learner's adapter arrives: {puts:?}"
    );
    assert_eq!(
        puts.iter().filter(|s| *s == &format!("put {}", k.traj("a"))).count(),
        1,
        "the learner's trajectory in a's name is dropped: {puts:?}"
    );
    for denied in [
        format!("put {}", k.traj("b")),
        format!("put {}", k.eval("b")),
        format!("put {}", k.status()),
        format!("put {}", k.work_ready()),
        format!("token {}", k.alive(ROLE_ACTOR, "b")),
        format!("token {}", k.alive(ROLE_LEARNER, "x")),
    ] {
        assert!(!got(&denied), "the router let through {denied}");
    }
    assert_eq!(
        puts.iter().filter(|s| *s == &format!("put {}", k.metrics("learner"))).count(),
        1,
        "the watcher's put of learner metrics is dropped: {puts:?}"
    );

    // Queries: an actor asks for its own work only; the learner may ask to join.
    assert_eq!(replies(&a, &k.work("a")).await, 1, "an actor's own work query is answered");
    assert_eq!(replies(&a, &k.work("b")).await, 0, "an actor asks for work in another's name");
    assert_eq!(replies(&watcher, &k.work("a")).await, 0, "a watcher asks for work");

    // Queryables: the learner answers control queries, an actor answers nothing.
    let control = k.learner_control(1);
    let _answers = learner
        .declare_queryable(&control)
        .callback(|q| drop(q.reply(q.key_expr().clone(), "l").wait()))
        .await
        .unwrap();
    let _forges = a
        .declare_queryable(k.adapter_latest())
        .callback(|q| drop(q.reply(q.key_expr().clone(), "a").wait()))
        .await
        .unwrap();
    // The run's config: the coordinator's answer only, never an actor's or the learner's (an
    // answer of theirs could name a base by a path, or a venv to import from).
    let _config = router
        .declare_queryable(k.config())
        .callback(|q| drop(q.reply(q.key_expr().clone(), "coordinator").wait()))
        .await
        .unwrap();
    let forged: Vec<_> = [&a, &learner]
        .map(|s| {
            s.declare_queryable(k.config())
                .callback(|q| drop(q.reply(q.key_expr().clone(), "forged").wait()))
                .wait()
                .unwrap()
        })
        .into();
    tokio::time::sleep(SETTLE).await;
    assert_eq!(replies(&router, &control).await, 1, "the learner's control queryable answers");
    assert_eq!(replies(&router, &k.adapter_latest()).await, 0, "an actor's queryable answers the latest adapter");
    // (A session's own queryable answers its own queries without the router: ask as the watcher.)
    let answers: Vec<Vec<u8>> = net::request_all(&watcher, &k.config(), vec![], Duration::from_secs(1)).await.unwrap();
    assert_eq!(answers, vec![b"coordinator".to_vec()], "only the coordinator answers the config");
    drop(forged);

    // A watcher reads: it receives what the coordinator publishes.
    let heard: Arc<Mutex<usize>> = Arc::default();
    let h = heard.clone();
    let _reads = watcher.declare_subscriber(k.status()).callback(move |_| *h.lock().unwrap() += 1).await.unwrap();
    tokio::time::sleep(SETTLE).await;
    router.put(k.status(), "{}").await.unwrap();
    tokio::time::sleep(SETTLE).await;
    assert_eq!(*heard.lock().unwrap(), 1, "the watcher receives the status");
    for s in [a, learner, watcher, router] {
        s.close().await.unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
