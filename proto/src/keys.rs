//! Every Zenoh key expression crl uses, and nothing else: the one place that knows topic names.
//!
//! All keys live under `crl/{run}/`; docs/architecture.md, "Topics", says who publishes what.

/// The key expressions of one run, built once from its name.
#[derive(Debug, Clone)]
pub struct Keys {
    root: String,
}

/// Liveliness roles: the `{role}` in `alive/{role}/{id}`.
pub const ROLE_COORDINATOR: &str = "coordinator";
/// See [`ROLE_COORDINATOR`].
pub const ROLE_ACTOR: &str = "actor";
/// See [`ROLE_COORDINATOR`].
pub const ROLE_LEARNER: &str = "learner";

/// The metrics streams (`metrics/{name}`, JSON) that watchers read: the success-matrix row
/// after each evaluation, the whole matrix so far, and one line per learner update.
pub const METRICS_ROW: &str = "row";
/// See [`METRICS_ROW`].
pub const METRICS_MATRIX: &str = "success_matrix";
/// See [`METRICS_ROW`].
pub const METRICS_LEARNER: &str = "learner";

/// `python/crl/topics.py`: the topics a watcher reads, relative to `crl/{run}/`, for the
/// Python client, so that the two sides cannot name them differently (a test in this module
/// checks the file against it).
pub fn python_topics() -> String {
    let k = Keys::new("RUN");
    let rel = |key: String| key.trim_start_matches("crl/RUN/").to_string();
    format!(
        "\"\"\"The topics a watcher reads, relative to ``crl/{{run}}/``: generated from proto/src/keys.rs\n\
         (``CRL_WRITE_TOPICS=1 cargo test -p crl-proto topics`` writes this file; the same test fails\n\
         when it is out of date). Do not edit.\"\"\"\n\n\
         ROOT = {:?}\nSTATUS = {:?}\nROW = {:?}\nMATRIX = {:?}\nLEARNER = {:?}\nMETRICS_ALL = {:?}\n",
        k.root.replace("RUN", "{run}"),
        rel(k.status()),
        rel(k.metrics(METRICS_ROW)),
        rel(k.metrics(METRICS_MATRIX)),
        rel(k.metrics(METRICS_LEARNER)),
        rel(k.metrics_all()),
    )
}

impl Keys {
    /// Keys of run `run`. A run name must be a single key chunk (no `/`, `*`, `$`, `?`, `#`).
    pub fn new(run: &str) -> Self {
        Keys { root: format!("crl/{run}") }
    }

    /// Where actor `actor` asks the coordinator to lease, complete and release work: the id
    /// is in the key, so that the router's access control lets each actor ask only as itself
    /// (the coordinator refuses a request whose `actor` is not the key's).
    pub fn work(&self, actor: &str) -> String {
        format!("{}/work/{actor}", self.root)
    }
    /// The coordinator's notice that work is waiting ([`crate::msg::WorkReady`]): idle
    /// actors lease at once instead of polling.
    pub fn work_ready(&self) -> String {
        format!("{}/work-ready", self.root)
    }
    /// The coordinator's work queryable, for every actor.
    pub fn work_all(&self) -> String {
        format!("{}/work/*", self.root)
    }
    /// The coordinator's queryable that answers with the resolved run config (TOML), so that
    /// `actor --connect HOST` needs nothing else.
    pub fn config(&self) -> String {
        format!("{}/config", self.root)
    }
    /// Every run's config queryable: how an actor finds the run behind a router.
    pub fn config_any() -> &'static str {
        "crl/*/config"
    }
    /// Trajectories published by actor `actor`.
    pub fn traj(&self, actor: &str) -> String {
        format!("{}/traj/{actor}", self.root)
    }
    /// Subscription to every actor's trajectories.
    pub fn traj_all(&self) -> String {
        format!("{}/traj/*", self.root)
    }
    /// Evaluation episode results published by actor `actor`.
    pub fn eval(&self, actor: &str) -> String {
        format!("{}/eval/{actor}", self.root)
    }
    /// Subscription to every actor's evaluation results.
    pub fn eval_all(&self) -> String {
        format!("{}/eval/*", self.root)
    }
    /// Adapter versions, published by the learner after each update.
    pub fn adapter(&self) -> String {
        format!("{}/adapter", self.root)
    }
    /// The learner's queryable for late joiners: replies with the latest adapter version.
    pub fn adapter_latest(&self) -> String {
        format!("{}/adapter/latest", self.root)
    }
    /// The queryable for stage control (begin/end stage, shutdown) of the learner serving
    /// incarnation `epoch`: a learner presumed dead that comes back never takes its
    /// successor's commands.
    pub fn learner_control(&self, epoch: crate::msg::Epoch) -> String {
        format!("{}/learner/control/{epoch}", self.root)
    }
    /// The stage control of every incarnation (what the learner's certificate may answer).
    pub fn learner_control_any(&self) -> String {
        format!("{}/learner/control/*", self.root)
    }
    /// The coordinator's queryable where a learner on its own host learns which incarnation
    /// it serves and from which checkpoint ([`crate::msg::LearnerJoin`]).
    pub fn learner_join(&self) -> String {
        format!("{}/learner/join", self.root)
    }
    /// An artefact by its SHA-256, answered by every process that holds it (the base
    /// checkpoint and recorded stage checkpoints: the coordinator; a stage's new files: the
    /// learner that wrote them).
    pub fn blob(&self, sha256: &str) -> String {
        format!("{}/blob/{sha256}", self.root)
    }
    /// The actors whose access to a secured run was revoked (`coordinator revoke`): a JSON
    /// list the coordinator puts every second while there are any, so that the learner
    /// refuses their episodes as the coordinator refuses their work.
    pub fn revoked(&self) -> String {
        format!("{}/revoked", self.root)
    }
    /// Coordinator status, JSON.
    pub fn status(&self) -> String {
        format!("{}/status", self.root)
    }
    /// A metrics stream, JSON: `metrics/{name}` (e.g. `metrics/success_matrix`, `metrics/learner`).
    pub fn metrics(&self, name: &str) -> String {
        format!("{}/metrics/{name}", self.root)
    }
    /// Actor `id`'s events (adapter applied, failed to start), JSON.
    pub fn actor_metrics(&self, id: &str) -> String {
        self.metrics(&format!("actor/{id}"))
    }
    /// Subscription to every actor's events.
    pub fn actor_metrics_all(&self) -> String {
        self.metrics("actor/*")
    }
    /// Subscription to every metrics stream.
    pub fn metrics_all(&self) -> String {
        format!("{}/metrics/**", self.root)
    }
    /// The liveliness token of process `id` in role `role`.
    pub fn alive(&self, role: &str, id: &str) -> String {
        format!("{}/alive/{role}/{id}", self.root)
    }
    /// Liveliness subscription to every process of role `role`.
    pub fn alive_role(&self, role: &str) -> String {
        format!("{}/alive/{role}/*", self.root)
    }
    /// The id at the end of a key such as `.../traj/{actor}` or `.../alive/actor/{id}`.
    pub fn last_chunk(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or(key)
    }
}

/// Checks that `name` can stand as one chunk of a key expression (run and actor names):
/// [`crate::names::name`]'s rule, so that a chunk is also a safe file name.
pub fn validate_chunk(what: &str, name: &str) -> Result<(), String> {
    crate::names::name(what, name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_python_client_names_the_topics_as_this_module_does() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../python/crl/topics.py");
        if std::env::var_os("CRL_WRITE_TOPICS").is_some() {
            std::fs::write(path, python_topics()).unwrap();
        }
        let on_disk = std::fs::read_to_string(path).unwrap_or_default();
        assert_eq!(
            on_disk,
            python_topics(),
            "python/crl/topics.py is out of date: CRL_WRITE_TOPICS=1 cargo test -p crl-proto topics"
        );
    }

    #[test]
    fn keys_live_under_the_run() {
        let k = Keys::new("r1");
        assert_eq!(k.work("a-1"), "crl/r1/work/a-1");
        assert_eq!(k.traj("a-1"), "crl/r1/traj/a-1");
        assert_eq!(k.alive(ROLE_ACTOR, "a-1"), "crl/r1/alive/actor/a-1");
        assert_eq!(Keys::last_chunk(&k.alive(ROLE_ACTOR, "a-1")), "a-1");
        assert_eq!(k.metrics("learner"), "crl/r1/metrics/learner");
    }

    #[test]
    fn chunks_reject_wildcards() {
        assert!(validate_chunk("run", "a/b").is_err());
        assert!(validate_chunk("run", "a*").is_err());
        assert!(validate_chunk("run", "").is_err());
        assert!(validate_chunk("run", "quickstart-1").is_ok());
    }
}
