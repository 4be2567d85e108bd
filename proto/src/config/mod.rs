//! The run configuration: the one place that reads a run's TOML.
//!
//! Every key has a default from the paper's tables (appendix, "Shared Hyperparameter" and
//! "Method Hyperparameters"); an unknown key is an error that names the file and the key;
//! `--set section.key=value` overrides any key. The Python side receives the resolved config
//! as JSON ([`RunConfig::to_json`]) and reads nothing itself.

use serde::{Deserialize, Serialize};
use std::path::Path;

mod logging;
mod methods;
mod policy;
mod processes;
mod run;
mod study;
mod suite;
mod training;
mod zenoh;

pub use logging::*;
pub use methods::*;
pub use policy::*;
pub use processes::*;
pub use run::*;
pub use study::*;
pub use suite::*;
pub use training::*;
pub use zenoh::*;

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Name, seed and method.
    pub run: RunSection,
    /// Which suite and tasks.
    pub suite: SuiteSection,
    /// The policy and its adapters.
    pub policy: PolicySection,
    /// GRPO hyperparameters.
    pub grpo: GrpoSection,
    /// Budgets of a stage.
    pub stage: StageSection,
    /// Local actors.
    pub actors: ActorsSection,
    /// Network endpoints.
    pub zenoh: ZenohSection,
    /// Where the learner runs.
    pub learner: LearnerSection,
    /// Each continual-learning method's own hyperparameters.
    pub methods: MethodsSection,
    /// Where metrics go beside the run's own files (TensorBoard, W&B).
    pub logging: LoggingSection,
}

/// A config that could not be read, with what to fix.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// File.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax, an unknown key, or a value of the wrong type.
    #[error("config {path}: {message}")]
    Invalid {
        /// File (or `--set`).
        path: String,
        /// toml's message: it names the key, the line and what was expected.
        message: String,
    },
    /// A `--set` that is not `key.path=value`.
    #[error("--set {0:?}: expected section.key=value, e.g. --set grpo.lr=1e-4")]
    BadOverride(String),
    /// A value that parses but makes no sense.
    #[error("config {path}: {message}")]
    Value {
        /// File.
        path: String,
        /// What is wrong and how to fix it.
        message: String,
    },
}

impl RunConfig {
    /// Reads `path`, applies `overrides` (`section.key=value`, value in TOML syntax or a bare
    /// string), and checks the result.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Io { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    /// [`RunConfig::load`] from text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid { path: origin.to_string(), message };
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| invalid(e.to_string()))?;
        for o in overrides {
            apply_override(&mut table, o)?;
        }
        let cfg: RunConfig = RunConfig::deserialize(toml::Value::Table(table)).map_err(|e| invalid(e.to_string()))?;
        cfg.check().map_err(|message| ConfigError::Value { path: origin.to_string(), message })?;
        Ok(cfg)
    }

    /// Sanity checks that serde cannot express.
    fn check(&self) -> Result<(), String> {
        crate::keys::validate_chunk("run.name", &self.run.name)?;
        // The names a config carries become keys and paths on every host that takes it from
        // the network (an actor joins with only --connect): each is checked here, where any
        // config enters.
        if !self.policy.base_sha256.is_empty() {
            crate::names::sha256("policy.base_sha256", &self.policy.base_sha256)?;
        }
        for task in self.suite.train.iter().chain(&self.suite.held_out).chain(self.stage.extra_episodes.keys()) {
            crate::names::name("a task name of suite.train, suite.held_out or stage.extra_episodes", task)?;
        }
        if self.grpo.group_size < 2 {
            return Err(format!(
                "grpo.group_size = {}: GRPO needs at least 2 rollouts per group (paper: 8)",
                self.grpo.group_size
            ));
        }
        if self.grpo.groups_per_update == 0 {
            return Err("grpo.groups_per_update must be at least 1".into());
        }
        if self.grpo.minibatch > 0 && self.grpo.minibatches > 0 {
            return Err(format!(
                "grpo.minibatch = {} and grpo.minibatches = {}: set one (decisions per optimiser step, or steps per pass)",
                self.grpo.minibatch, self.grpo.minibatches
            ));
        }
        if self.policy.head == Head::Flow && self.policy.flow.steps == 0 {
            return Err("policy.flow.steps = 0: the flow head needs at least 1 denoising step (π0: 10; RLinf's Flow-SDE rollouts: 4)".into());
        }
        if !(self.policy.flow.noise_level.is_finite() && self.policy.flow.noise_level >= 0.0) {
            return Err(format!(
                "policy.flow.noise_level = {}: must be a finite number ≥ 0",
                self.policy.flow.noise_level
            ));
        }
        if self.policy.chunk > 1 && matches!(self.policy.head, Head::Parallel | Head::Ar) {
            return Err(format!(
                "policy.chunk = {} with policy.head = \"{}\": only the chunked and flow heads act in chunks",
                self.policy.chunk,
                self.policy.head.name()
            ));
        }
        if !(self.grpo.clip_low > 0.0 && self.grpo.clip_high > 0.0) {
            return Err("grpo.clip_low and grpo.clip_high must be positive (paper: 0.20 / 0.28)".into());
        }
        if self.actors.max_leases_per_actor == 0 {
            return Err("actors.max_leases_per_actor must be at least 1 (default 2)".into());
        }
        if self.actors.envs_per_actor == 0 {
            return Err("actors.envs_per_actor must be at least 1".into());
        }
        self.actors.cpu_lists()?;
        self.learner.cpu_list()?;
        if self.learner.inbox_mb == 0 {
            return Err("learner.inbox_mb must be at least 1 (MiB; default 512)".into());
        }
        if self.stage.eval_chunk == 0 {
            return Err("stage.eval_chunk must be at least 1".into());
        }
        if !(1..=4096).contains(&self.zenoh.max_frame_mb) {
            return Err(format!(
                "zenoh.max_frame_mb = {}: expected 1 to 4096 (MiB; default {})",
                self.zenoh.max_frame_mb,
                crate::frame::DEFAULT_MAX_FRAME_BYTES >> 20
            ));
        }
        for (task, v) in &self.stage.extra_episodes {
            if v.as_integer().filter(|n| *n >= 0).is_none() {
                return Err(format!("stage.extra_episodes.{task} = {v}: expected a non-negative integer"));
            }
        }
        Ok(())
    }

    /// What this config would have a process run or read beyond the checkout's own policies
    /// and suites, as the keys that say so: a venv to embed (`actors.python`), a
    /// `policy.entry` other than a `make` factory of a `crl.policies` module, a suite named by
    /// entry point (`suite.name = "module:function"`), or a base checkpoint named by path
    /// alone (`policy.base` without `policy.base_sha256`). A process that takes its config from
    /// the network refuses these unless started with `--trust-run-code`: a peer that answers
    /// the config first must not choose its code or its files.
    pub fn foreign_code(&self) -> Vec<String> {
        let mut keys = vec![];
        if !self.actors.python.is_empty() {
            keys.push(format!("actors.python = {:?}", self.actors.python));
        }
        let factory =
            self.policy.entry.strip_prefix("crl.policies.").and_then(|rest| rest.strip_suffix(":make")).is_some_and(
                |m| !m.is_empty() && m.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_'),
            );
        if !factory {
            keys.push(format!("policy.entry = {:?}", self.policy.entry));
        }
        if !self.policy.base.is_empty() && self.policy.base_sha256.is_empty() {
            keys.push(format!("policy.base = {:?} without policy.base_sha256", self.policy.base));
        }
        if self.suite.name.contains(':') {
            keys.push(format!("suite.name = {:?}", self.suite.name));
        }
        keys
    }

    /// Training episodes of `task` in its stage: the stage budget plus any extra.
    pub fn episodes_for(&self, task: &str) -> u32 {
        let extra = self.stage.extra_episodes.get(task).and_then(|v| v.as_integer()).unwrap_or(0);
        self.stage.episodes_per_task + extra as u32
    }

    /// The resolved config as TOML (written to `runs/{run}/config.toml`).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a RunConfig always serialises")
    }

    /// The resolved config as JSON, for the Python side.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a RunConfig always serialises")
    }
}

/// Sets `a.b.c = value` in a TOML table, creating sections as needed.
fn apply_override(table: &mut toml::Table, o: &str) -> Result<(), ConfigError> {
    let (path, raw) = o.split_once('=').ok_or_else(|| ConfigError::BadOverride(o.into()))?;
    let keys: Vec<&str> = path.trim().split('.').collect();
    if keys.iter().any(|k| k.is_empty()) {
        return Err(ConfigError::BadOverride(o.into()));
    }
    // The value in TOML syntax (numbers, booleans, arrays, quoted strings), else a bare string.
    let value = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let mut node = table;
    for k in &keys[..keys.len() - 1] {
        let entry = node.entry(k.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = entry.as_table_mut().ok_or_else(|| ConfigError::BadOverride(o.into()))?;
    }
    node.insert(keys[keys.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn cpu_lists_read_and_write_as_taskset_does() {
        assert_eq!(super::parse_cpus("0-3,6").unwrap(), vec![0, 1, 2, 3, 6]);
        assert_eq!(super::parse_cpus(" 2 , 0-1 ,1").unwrap(), vec![0, 1, 2]);
        for bad in ["", "a", "3-1", "1-", "-2", "99999"] {
            let e = super::parse_cpus(bad).unwrap_err();
            assert!(e.contains("0-3,6"), "{bad}: {e}");
        }
        assert_eq!(super::format_cpus(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
        assert_eq!(super::parse_cpus(&super::format_cpus(&[0, 1, 2, 5, 7, 8])).unwrap(), vec![0, 1, 2, 5, 7, 8]);
    }

    use super::*;
    use proptest::prelude::*;

    /// Every run config the repository ships loads: no unknown key, no value `check` refuses
    /// (study files, `[study]`, are the coordinator's to read).
    #[test]
    fn the_shipped_run_configs_load() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut loaded = 0;
        for dir in [root.clone(), root.join("paper"), root.join("study")] {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                let text = std::fs::read_to_string(&path).unwrap_or_default();
                if path.extension().is_some_and(|e| e == "toml") && !text.contains("[study]") {
                    RunConfig::load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                    loaded += 1;
                }
            }
        }
        assert!(loaded >= 6, "{loaded} configs");
    }

    proptest! {
        /// The loader meets text from anywhere (a file, `--set`, the coordinator's config
        /// over the wire): arbitrary text and arbitrary keys and values in real sections
        /// give a config or an error, never a panic.
        #[test]
        fn arbitrary_configs_and_overrides_never_panic(text in "\\PC{0,200}", section in "(run|suite|policy|grpo|stage|actors|zenoh|learner|methods\\.ewc|x)", key in "(name|seed|method|train|held_out|image_size|horizon|lora_rank|group_size|lr|betas|epochs|episodes_per_task|eval_chunk|count|envs_per_actor|listen|connect|remote|lambda|[a-z_]{1,12})", value in "(-?[0-9]{1,25}|\"[^\"]{0,8}\"|true|\\[1, 2\\]|\\{a = 1\\}|1e999|nan)") {
            let _ = RunConfig::parse(&text, "fuzz.toml", &[]);
            let _ = RunConfig::parse(&format!("[{section}]\n{key} = {value}\n"), "fuzz.toml", &[]);
            let _ = RunConfig::parse("", "fuzz.toml", &[format!("{section}.{key}={value}"), text.clone()]);
        }
    }

    #[test]
    fn empty_config_has_the_papers_defaults() {
        let c = RunConfig::parse("", "t.toml", &[]).unwrap();
        assert_eq!(c.grpo.group_size, 8);
        assert_eq!((c.grpo.clip_low, c.grpo.clip_high), (0.20, 0.28));
        assert_eq!(c.grpo.lr, 2e-5);
        assert_eq!(c.grpo.betas, [0.9, 0.999]);
        assert_eq!(c.grpo.eps, 1e-5);
        assert_eq!(c.policy.lora_rank, 32);
        assert_eq!(c.methods.ewc.lambda, 1e6);
        assert_eq!(c.methods.er.weight, 0.03);
        assert_eq!(c.methods.slca.slow_lr, 4e-6);
        assert_eq!(c.methods.retain.merge, 0.5);
        assert_eq!(c.run.method, Method::Seqft);
        assert_eq!((c.policy.head, c.policy.chunk, c.grpo.loss_agg), (Head::Parallel, 0, LossAgg::EpisodeMean));
    }

    #[test]
    fn heads_and_their_samplers_are_checked() {
        let both =
            RunConfig::parse("[grpo]\nminibatch = 256\nminibatches = 8\n", "m.toml", &[]).unwrap_err().to_string();
        assert!(both.contains("grpo.minibatch = 256 and grpo.minibatches = 8: set one"), "{both}");
        let c = RunConfig::parse("[policy]\nhead = \"flow\"\nchunk = 4\n[policy.flow]\nsteps = 8\n[grpo]\nloss_agg = \"token_mean\"\nmicro_batch = 64\n", "h.toml", &[]).unwrap();
        assert_eq!(
            (c.policy.head, c.policy.chunk, c.policy.flow.steps, c.grpo.loss_agg, c.grpo.micro_batch),
            (Head::Flow, 4, 8, LossAgg::TokenMean, 64)
        );
        let err = RunConfig::parse("[policy]\nhead = \"diffusion\"\n", "h.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("diffusion") && err.contains("chunked"), "names the heads there are: {err}");
        let err = RunConfig::parse("[policy]\nhead = \"ar\"\nchunk = 8\n", "h.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("policy.chunk = 8") && err.contains("\"ar\""), "{err}");
        let err = RunConfig::parse("[policy]\nhead = \"flow\"\n[policy.flow]\nsteps = 0\n", "h.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("policy.flow.steps"), "{err}");
    }

    #[test]
    fn a_config_names_its_foreign_code_and_the_checkout_s_own_is_not() {
        let c = RunConfig::default();
        assert!(c.foreign_code().is_empty(), "{:?}", c.foreign_code());
        let pi0 = RunConfig::parse("[policy]\nentry = \"crl.policies.pi0:make\"\n", "x", &[]).unwrap();
        assert!(pi0.foreign_code().is_empty());
        for (text, key) in [
            ("[actors]\npython = \"/tmp/evil\"\n", "actors.python"),
            ("[policy]\nentry = \"os:system\"\n", "policy.entry"),
            ("[policy]\nentry = \"crlx.m:make\"\n", "policy.entry"),
            ("[policy]\nentry = \"crl..x:make\"\n", "policy.entry"),
            ("[policy]\nentry = \"crl.pretrain:ensure_base\"\n", "policy.entry"),
            ("[policy]\nentry = \"crl.policies.vla:load\"\n", "policy.entry"),
            ("[policy]\nbase = \"/etc/shadow\"\n", "policy.base"),
            ("[suite]\nname = \"evil.mod:suite\"\n", "suite.name"),
        ] {
            let got = RunConfig::parse(text, "x", &[]).unwrap().foreign_code();
            assert!(got.len() == 1 && got[0].starts_with(key), "{text}: {got:?}");
        }
    }

    #[test]
    fn a_plain_run_stays_on_loopback_unless_it_says_insecure() {
        for lo in ["tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:7447", "tcp/127.3.2.1:9"] {
            assert!(is_loopback_endpoint(lo), "{lo}");
        }
        for far in
            ["tcp/0.0.0.0:7447", "tcp/127.0.0.1.nip.io:7447", "tcp/10.0.0.1:7447", "tcp/host:7447", "tcp/127.0.0.1"]
        {
            assert!(!is_loopback_endpoint(far), "{far}");
        }
        let open = RunConfig::parse("[zenoh]\nlisten = [\"tcp/0.0.0.0:7447\"]\n", "x", &[]).unwrap();
        let e = open.zenoh.check_security().unwrap_err();
        assert!(e.contains("--insecure") && e.contains("tls/0.0.0.0:7447"), "{e}");
        let said = RunConfig::parse("[zenoh]\nlisten = [\"tcp/0.0.0.0:7447\"]\ninsecure = true\n", "x", &[]).unwrap();
        assert_eq!(said.zenoh.check_security(), Ok(()));
        assert_eq!(RunConfig::default().zenoh.check_security(), Ok(()), "the quickstart's loopback needs nothing");
    }

    #[test]
    fn a_base_hash_that_is_a_path_or_a_task_name_that_is_a_path_is_refused() {
        let e = RunConfig::parse("[policy]\nbase_sha256 = \"/etc/hostname\"\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("policy.base_sha256") && e.contains("SHA-256"), "{e}");
        let e = RunConfig::parse("[suite]\ntrain = [\"../../x\"]\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("task name") && e.contains("'/'"), "{e}");
    }

    #[test]
    fn unknown_key_names_file_and_key() {
        let err = RunConfig::parse("[grpo]\ngroup_sise = 4\n", "runs.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("runs.toml"), "{err}");
        assert!(err.contains("group_sise"), "{err}");
        assert!(err.contains("group_size"), "lists what is expected: {err}");
        let err = RunConfig::parse("[grpoo]\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("grpoo"), "{err}");
    }

    #[test]
    fn wrong_type_says_what_was_expected() {
        let err = RunConfig::parse("[grpo]\nlr = \"fast\"\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("lr") || err.contains("float"), "{err}");
        let err = RunConfig::parse("[run]\nmethod = \"magic\"\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(err.contains("magic") && err.contains("seqft"), "{err}");
    }

    #[test]
    fn overrides_set_any_key() {
        let c = RunConfig::parse(
            "[grpo]\nlr = 1e-3\n",
            "x.toml",
            &[
                "grpo.lr=3e-4".into(),
                "run.name=abc".into(),
                "suite.train=[\"a\",\"b\"]".into(),
                "actors.count=0".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.grpo.lr, 3e-4);
        assert_eq!(c.run.name, "abc");
        assert_eq!(c.suite.train, vec!["a", "b"]);
        assert_eq!(c.actors.count, Some(0));
        let err = RunConfig::parse("", "x.toml", &["grpo.nope=1".into()]).unwrap_err().to_string();
        assert!(err.contains("nope"), "{err}");
        assert!(matches!(RunConfig::parse("", "x", &["novalue".into()]), Err(ConfigError::BadOverride(_))));
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = RunConfig::parse("[stage]\nextra_episodes = { a = 64 }\n", "x", &[]).unwrap();
        assert_eq!(c.episodes_for("a"), c.stage.episodes_per_task + 64);
        let again = RunConfig::parse(&c.to_toml(), "resolved", &[]).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn nonsense_values_are_rejected_with_the_fix() {
        let err = RunConfig::parse("[grpo]\ngroup_size = 1\n", "x", &[]).unwrap_err().to_string();
        assert!(err.contains("group_size") && err.contains("8"), "{err}");
        let err = RunConfig::parse("[run]\nname = \"a/b\"\n", "x", &[]).unwrap_err().to_string();
        assert!(err.contains("run.name"), "{err}");
        let err = RunConfig::parse("[actors]\ncpus = [\"0\", \"1-\"]\n", "x", &[]).unwrap_err().to_string();
        assert!(err.contains("actors.cpus[1]") && err.contains("0-3,6"), "{err}");
        let err = RunConfig::parse("[learner]\ncpus = \"x\"\n", "x", &[]).unwrap_err().to_string();
        assert!(err.contains("learner.cpus"), "{err}");
        let err = RunConfig::parse("[learner]\ninbox_mb = 0\n", "x", &[]).unwrap_err().to_string();
        assert!(err.contains("learner.inbox_mb") && err.contains("512"), "{err}");
        assert_eq!(RunConfig::parse("", "x", &[]).unwrap().learner.inbox_mb, 512);
    }

    #[test]
    fn study_variants_are_rows_and_may_not_shadow_a_method() {
        let dir = std::env::temp_dir().join(format!("crl-study-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("s.toml");
        std::fs::write(&f, "[study]\nname = \"a\"\nconfig = \"q.toml\"\nmethods = [\"seqft\"]\n[study.variants]\nsmall = ['policy.options.trunk=\"mlp\"']\n").unwrap();
        let s = StudyConfig::load(&f).unwrap().study;
        assert_eq!(s.variants["small"], vec!["policy.options.trunk=\"mlp\"".to_string()]);
        std::fs::write(
            &f,
            "[study]\nname = \"a\"\nconfig = \"q.toml\"\nmethods = [\"sft\"]\n[study.variants]\nsft = []\n",
        )
        .unwrap();
        let err = StudyConfig::load(&f).unwrap_err().to_string();
        assert!(err.contains("study.variants.sft") && err.contains("rename"), "{err}");
        let c = RunConfig::parse("[run]\nmethod = \"sft\"\nvariant = \"x\"\n", "x", &[]).unwrap();
        assert_eq!((c.run.method, c.run.label().as_str(), c.methods.sft.steps), (Method::Sft, "x", 600));
        std::fs::remove_dir_all(&dir).ok();
    }
}
