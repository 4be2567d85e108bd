//! Who may say what: the identities of a secured run (`zenoh.security = "tls"`) and the access
//! control its router enforces, written from [`crate::keys`] so that a topic and its rule
//! cannot drift apart.
//!
//! An identity is the common name (CN) of the certificate a process presents on its mutual-TLS
//! link to the router: `learner`, `watcher`, or `actor-{id}` (the coordinator is the router's
//! own session, which Zenoh does not filter). Zenoh matches a message against a rule when the
//! rule's key expression includes the message's; whatever no rule allows is denied.

use crate::keys::{Keys, ROLE_ACTOR, ROLE_LEARNER};
use serde_json::{json, Value};

/// The certificate name of the coordinator's router (its TLS server certificate).
pub const COORDINATOR: &str = "coordinator";
/// The certificate name of the run's learner, whatever its incarnation.
pub const LEARNER: &str = "learner";
/// The certificate name of a read-only client: a notebook, a dashboard.
pub const WATCHER: &str = "watcher";
/// The certificate name of the run's CA.
pub const CA: &str = "ca";

/// A process of a secured run, as its certificate names it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum Identity {
    /// The router and the run's bookkeeping.
    Coordinator,
    /// The learner.
    Learner,
    /// The actor with this id: it may speak only under its own id.
    Actor(String),
    /// Reads metrics and status, says nothing.
    Watcher,
}

impl Identity {
    /// The certificate's common name (and its files' stem: `{cn}.pem`, `{cn}.key`).
    pub fn cn(&self) -> String {
        match self {
            Identity::Coordinator => COORDINATOR.into(),
            Identity::Learner => LEARNER.into(),
            Identity::Actor(id) => format!("actor-{id}"),
            Identity::Watcher => WATCHER.into(),
        }
    }

    /// The identity a common name stands for; `None` for a name crl does not issue.
    pub fn from_cn(cn: &str) -> Option<Identity> {
        match cn {
            COORDINATOR => Some(Identity::Coordinator),
            LEARNER => Some(Identity::Learner),
            WATCHER => Some(Identity::Watcher),
            _ => cn
                .strip_prefix("actor-")
                .filter(|id| crate::keys::validate_chunk("actor id", id).is_ok())
                .map(|id| Identity::Actor(id.into())),
        }
    }
}

/// One allow rule: these messages, arriving from the subject (ingress), on these keys.
fn allow(id: &str, messages: &[&str], keys: &[String]) -> Value {
    json!({ "id": id, "messages": messages, "flows": ["ingress"], "permission": "allow", "key_exprs": keys })
}

/// Every message kind Zenoh's access control knows.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// The router's `access_control` section for run `run` with these identities (learner,
/// watchers and actors; the coordinator needs no rule).
///
/// - every identity may receive anything under `crl/**` (all of them hold the run's
///   certificates), subscribe, watch liveliness, and ask for the config, artefacts and the
///   latest adapter;
/// - an actor puts trajectories, results and events, asks for work and holds a liveliness
///   token only under its own id;
/// - only the learner publishes adapters, answers control, adapter and artefact queries,
///   asks to join, and holds a token under `alive/learner/`.
pub fn access_control(run: &str, identities: &[Identity]) -> Value {
    let k = Keys::new(run);
    let mut rules = vec![
        json!({ "id": "receive", "messages": ALL_MESSAGES, "flows": ["egress"], "permission": "allow", "key_exprs": ["crl/**"] }),
        allow("read", &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], &["crl/**".into()]),
        allow("fetch", &["query"], &[Keys::config_any().into(), k.config(), k.blob("*"), k.adapter_latest()]),
        allow("learner", &["put"], &[k.adapter(), k.metrics(crate::keys::METRICS_LEARNER)]),
        allow("learner-asks", &["query"], &[k.learner_join()]),
        allow(
            "learner-answers",
            &["declare_queryable", "reply"],
            &[k.learner_control_any(), k.adapter_latest(), k.blob("*")],
        ),
        allow("learner-alive", &["liveliness_token"], &[k.alive_role(ROLE_LEARNER)]),
    ];
    let mut subjects = vec![];
    let mut policies = vec![];
    for who in identities {
        let cn = who.cn();
        let mut granted: Vec<String> = match who {
            Identity::Coordinator => continue,
            Identity::Watcher => vec![],
            Identity::Learner => {
                vec!["learner".into(), "learner-asks".into(), "learner-answers".into(), "learner-alive".into()]
            }
            Identity::Actor(id) => {
                let (speak, ask, alive) = (format!("{cn}-speaks"), format!("{cn}-asks"), format!("{cn}-alive"));
                rules.push(allow(&speak, &["put"], &[k.traj(id), k.eval(id), k.actor_metrics(id)]));
                rules.push(allow(&ask, &["query"], &[k.work(id)]));
                rules.push(allow(&alive, &["liveliness_token"], &[k.alive(ROLE_ACTOR, id)]));
                vec![speak, ask, alive]
            }
        };
        // What every identity may do, beside its own.
        granted.extend(["receive", "read", "fetch"].map(String::from));
        subjects.push(json!({ "id": cn, "cert_common_names": [cn] }));
        policies.push(json!({ "id": cn, "rules": granted, "subjects": [cn] }));
    }
    json!({ "enabled": true, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rule ids a policy grants `cn`, resolved to (message, key) pairs.
    fn grants(acl: &Value, cn: &str) -> Vec<(String, String, String)> {
        let policy = acl["policies"].as_array().unwrap().iter().find(|p| p["id"] == cn).expect("a policy per identity");
        let mut out = vec![];
        for rid in policy["rules"].as_array().unwrap() {
            let rule = acl["rules"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| &r["id"] == rid)
                .expect("every rule a policy names exists");
            for m in rule["messages"].as_array().unwrap() {
                for k in rule["key_exprs"].as_array().unwrap() {
                    out.push((
                        rule["flows"][0].as_str().unwrap().into(),
                        m.as_str().unwrap().into(),
                        k.as_str().unwrap().into(),
                    ));
                }
            }
        }
        out
    }

    fn may(acl: &Value, cn: &str, message: &str, key: &str) -> bool {
        grants(acl, cn).iter().any(|(f, m, k)| f == "ingress" && m == message && k == key)
    }

    #[test]
    fn identities_round_trip_through_their_common_names() {
        for who in [Identity::Coordinator, Identity::Learner, Identity::Watcher, Identity::Actor("gpu-1".into())] {
            assert_eq!(Identity::from_cn(&who.cn()), Some(who));
        }
        assert_eq!(Identity::from_cn("actor-a/b"), None, "an id must be one key chunk");
        assert_eq!(Identity::from_cn("ca"), None);
    }

    #[test]
    fn each_role_speaks_only_on_its_own_keys() {
        let k = Keys::new("r");
        let acl = access_control(
            "r",
            &[Identity::Learner, Identity::Watcher, Identity::Actor("a".into()), Identity::Actor("b".into())],
        );
        assert_eq!(acl["default_permission"], "deny");
        assert!(may(&acl, "actor-a", "put", &k.traj("a")) && may(&acl, "actor-a", "query", &k.work("a")));
        assert!(may(&acl, "actor-a", "liveliness_token", &k.alive(ROLE_ACTOR, "a")));
        assert!(!may(&acl, "actor-a", "put", &k.traj("b")), "an actor cannot speak for another");
        assert!(!may(&acl, "actor-a", "query", &k.work("b")));
        assert!(!may(&acl, "actor-a", "liveliness_token", &k.alive(ROLE_LEARNER, "x")), "nor hold a learner's token");
        assert!(!may(&acl, "actor-a", "put", &k.adapter()), "nor publish adapters");
        assert!(
            !may(&acl, "actor-a", "put", &k.work_ready()) && !may(&acl, "learner", "put", &k.work_ready()),
            "only the coordinator announces work"
        );
        assert!(
            !grants(&acl, "actor-a")
                .iter()
                .any(|(f, m, _)| f == "ingress" && (m == "declare_queryable" || m == "reply")),
            "nor answer anything"
        );
        assert!(
            may(&acl, "learner", "put", &k.adapter())
                && may(&acl, "learner", "declare_queryable", &k.learner_control_any())
        );
        assert!(!may(&acl, "learner", "put", &k.traj("a")), "the learner sends no trajectories");
        assert!(grants(&acl, "watcher").iter().all(|(f, m, _)| f == "egress"
            || m.starts_with("declare_")
            || m.starts_with("liveliness_q")
            || m == "query"));
        assert!(!may(&acl, "watcher", "put", &k.status()));
        assert_eq!(acl["subjects"].as_array().unwrap().len(), 4, "one subject per identity");
    }
}
