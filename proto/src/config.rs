//! The run configuration: the one place that reads a run's TOML.
//!
//! Every key has a default from the paper's tables (appendix, "Shared Hyperparameter" and
//! "Method Hyperparameters"); an unknown key is an error that names the file and the key;
//! `--set section.key=value` overrides any key. The Python side receives the resolved config
//! as JSON ([`RunConfig::to_json`]) and reads nothing itself.

use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// `[run]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run name: the `{run}` of every key and of `runs/{run}/`.
    pub name: String,
    /// Seed of everything the run draws (initial states, sampling, init).
    pub seed: u64,
    /// The continual-learning method.
    pub method: Method,
    /// The ablation or variation this run belongs to (a study's `[study.variants]` name);
    /// `coordinator report` groups runs by it, else by method. Empty for plain runs.
    pub variant: String,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection { name: "crl".into(), seed: 0, method: Method::Seqft, variant: String::new() }
    }
}

impl RunSection {
    /// The row a run belongs to in a study table: its variant, else its method.
    pub fn label(&self) -> String {
        if self.variant.is_empty() {
            self.method.as_str().to_string()
        } else {
            self.variant.clone()
        }
    }
}

/// The continual-learning methods of the paper (appendix, "Evaluation Algorithms").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Sequential fine-tuning: train each task in turn, nothing else.
    Seqft,
    /// Multitask oracle: all training tasks in one stage.
    Multitask,
    /// Elastic weight consolidation.
    Ewc,
    /// Expert replay (behaviour cloning on earlier tasks' demonstrations).
    Er,
    /// Dark experience replay (logit matching on earlier interactions).
    Der,
    /// Dynamic weight expansion: one adapter per task.
    Dwe,
    /// Slow learner with classifier alignment: layerwise learning rates.
    Slca,
    /// RETAIN: discounted merging of each task's delta into the base.
    Retain,
    /// Ablation: supervised fine-tuning on demonstrations instead of RL.
    Sft,
}

/// `[suite]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SuiteSection {
    /// Registered suite name (`actor suites` lists them).
    pub name: String,
    /// Training tasks in stream order; empty = the suite's own training list.
    pub train: Vec<String>,
    /// Held-out tasks; empty = the suite's own held-out list.
    pub held_out: Vec<String>,
    /// Shuffle the training order with this seed (None keeps `train`'s order).
    pub order_seed: Option<u64>,
    /// Camera image side in pixels.
    pub image_size: u32,
    /// Episode horizon; 0 = the suite's default.
    pub horizon: u32,
    /// Per-task perturbations: `{ task = { camera = .., lighting = .., base = .. } }`.
    pub perturbations: toml::Table,
    /// Demonstrations from files instead of the scripted expert (for the base's pretraining,
    /// ER, sft, Fisher energy): a LeRobotDataset v3.0 directory, or LIBERO's HDF5
    /// demonstration files (one file or a directory of them); empty = the scripted expert.
    pub demos: String,
}

impl Default for SuiteSection {
    fn default() -> Self {
        SuiteSection {
            name: "tabletop".into(),
            train: vec![],
            held_out: vec![],
            order_seed: None,
            image_size: 64,
            horizon: 0,
            perturbations: toml::Table::new(),
            demos: String::new(),
        }
    }
}

/// `[policy]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySection {
    /// Factory, `"package.module:function"`, called with the whole resolved config as a dict.
    pub entry: String,
    /// Base checkpoint; empty = the factory's default (built by `learner pretrain`).
    pub base: String,
    /// The base checkpoint's SHA-256, filled in by the coordinator once the base exists: a
    /// process on another machine that lacks the file fetches it from the coordinator by
    /// this hash (`crl/{run}/blob/{sha256}`). Empty: nothing to fetch.
    pub base_sha256: String,
    /// LoRA rank (paper: 32).
    pub lora_rank: u32,
    /// LoRA alpha.
    pub lora_alpha: u32,
    /// Module name patterns LoRA wraps; empty = the policy's default.
    pub lora_targets: Vec<String>,
    /// Ablation: train every weight instead of a LoRA adapter.
    pub full_finetune: bool,
    /// torch device.
    pub device: String,
    /// Options for the factory (width, depth …); the factory rejects keys it does not know.
    pub options: toml::Table,
    /// The small VLA's action head: how a decision is sampled (the paper's three families).
    pub head: Head,
    /// H, actions per decision for the `chunked` and `flow` heads; 0 = the head's default.
    pub chunk: u32,
    /// The `flow` head's sampler.
    pub flow: FlowSection,
}

/// `policy.head`: one decision of the small VLA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// 7 action tokens decoded in parallel, one env step per decision.
    #[default]
    Parallel,
    /// 7 action tokens decoded one after another, each conditioned on the previous (OpenVLA).
    Ar,
    /// A chunk of H future actions of 7 tokens each, decoded in parallel (OpenVLA-OFT).
    Chunked,
    /// A flow-matching chunk of H continuous actions, sampled by Flow-SDE (π0 with RLinf).
    Flow,
}

impl Head {
    /// The config's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Head::Parallel => "parallel",
            Head::Ar => "ar",
            Head::Chunked => "chunked",
            Head::Flow => "flow",
        }
    }
}

/// `[policy.flow]`: the flow head's denoising (Flow-SDE for rollouts, the ODE for evaluation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowSection {
    /// Denoising steps S (each a Gaussian transition of the sampled chain).
    pub steps: u32,
    /// Flow-SDE's noise level (RLinf `noise_level`): the transitions' standard deviation scale.
    pub noise_level: f64,
}

impl Default for FlowSection {
    fn default() -> Self {
        FlowSection { steps: 4, noise_level: 0.5 }
    }
}

impl Default for PolicySection {
    fn default() -> Self {
        PolicySection {
            entry: "crl.policies.vla:make".into(),
            base: String::new(),
            base_sha256: String::new(),
            lora_rank: 32,
            lora_alpha: 32,
            lora_targets: vec![],
            full_finetune: false,
            device: "cpu".into(),
            options: toml::Table::new(),
            head: Head::Parallel,
            chunk: 0,
            flow: FlowSection::default(),
        }
    }
}

/// `[grpo]`: the paper's Table "Hyperparameters for RL post-training".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GrpoSection {
    /// G: rollouts per group, all from one initial state.
    pub group_size: u32,
    /// Groups per policy update.
    pub groups_per_update: u32,
    /// ε_low of the asymmetric clip.
    pub clip_low: f64,
    /// ε_high of the asymmetric clip.
    pub clip_high: f64,
    /// AdamW learning rate.
    pub lr: f64,
    /// AdamW β1, β2.
    pub betas: [f64; 2],
    /// AdamW ε.
    pub eps: f64,
    /// Weight decay.
    pub weight_decay: f64,
    /// Gradient clip norm.
    pub grad_clip: f64,
    /// Passes over each batch.
    pub epochs: u32,
    /// Decisions per minibatch (one optimiser step each); 0 = the whole batch.
    pub minibatch: u32,
    /// Decisions per forward/backward pass, their gradients accumulated over the minibatch
    /// (memory, not maths: the same update); 0 = the whole minibatch.
    pub micro_batch: u32,
    /// How the loss averages: each episode equally (`episode_mean`) or each token (RLinf's
    /// `token_mean`).
    pub loss_agg: LossAgg,
    /// KL coefficient β.
    pub kl: f64,
    /// Entropy bonus.
    pub entropy: f64,
    /// Sampling temperature of rollouts.
    pub temperature: f64,
    /// How many versions behind the learner a trajectory may be (0 = strictly on-policy).
    pub max_policy_lag: u64,
}

impl Default for GrpoSection {
    fn default() -> Self {
        GrpoSection {
            group_size: 8,
            groups_per_update: 8,
            clip_low: 0.20,
            clip_high: 0.28,
            lr: 2e-5,
            betas: [0.9, 0.999],
            eps: 1e-5,
            weight_decay: 0.0,
            grad_clip: 1.0,
            epochs: 1,
            minibatch: 0,
            micro_batch: 0,
            loss_agg: LossAgg::EpisodeMean,
            kl: 0.0,
            entropy: 0.0,
            temperature: 1.0,
            max_policy_lag: 0,
        }
    }
}

/// `grpo.loss_agg`: the weight of each decision in the GRPO loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LossAgg {
    /// Tokens → decisions → episodes: every episode counts the same whatever its length.
    #[default]
    EpisodeMean,
    /// Every token of the batch counts the same (long episodes weigh more).
    TokenMean,
}

/// `[stage]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageSection {
    /// Training episodes per task (paper, LIBERO: 10240).
    pub episodes_per_task: u32,
    /// Extra episodes for named tasks (the paper's gap-closing experiment).
    pub extra_episodes: toml::Table,
    /// Initial states evaluated per task (a fixed subset, the same at every evaluation); 0 = all.
    pub eval_init_states: u32,
    /// Initial states GRPO groups draw from; 0 = all of the task's.
    pub train_init_states: u32,
    /// Episodes per evaluation work item.
    pub eval_chunk: u32,
}

impl Default for StageSection {
    fn default() -> Self {
        StageSection {
            episodes_per_task: 10240,
            extra_episodes: toml::Table::new(),
            eval_init_states: 0,
            train_init_states: 0,
            eval_chunk: 8,
        }
    }
}

/// `[actors]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorsSection {
    /// Local actors the coordinator spawns; None = one per core.
    pub count: Option<u32>,
    /// Simulator instances per actor (K).
    pub envs_per_actor: u32,
    /// The venv whose interpreter actors embed; empty = the project's `.venv`.
    pub python: String,
    /// Seconds a lease lasts before its work goes back to the queue.
    pub lease_timeout_s: u64,
    /// Leases one actor may hold at once: the item it runs and one that fills its envs'
    /// tail. An actor asking for more is told to wait, so that no actor can take the queue.
    pub max_leases_per_actor: u32,
    /// Record trajectories to `runs/{run}/recordings/*.mcap`.
    pub record: bool,
    /// Evaluation episodes per task and stage that local actors record with their frames
    /// (those of initial states 0..N-1) and the coordinator renders as MP4 under
    /// `runs/{run}/videos/`, linked from `report.md`; 0 = none.
    pub videos_per_eval: u32,
    /// Seconds a run with work to do and no actor alive waits before it fails; 0 = wait
    /// for actors to join however long it takes (the status says it is waiting).
    pub wait_timeout_s: u64,
    /// Torch/OpenMP threads of each local actor; 0 = one per CPU of its share.
    pub threads: u32,
    /// CPU lists ("0-1") that local actor k is pinned to, taken in turn; empty = disjoint
    /// shares of the coordinator's CPUs, as many whole CPUs each as fit.
    pub cpus: Vec<String>,
}

impl Default for ActorsSection {
    fn default() -> Self {
        ActorsSection {
            count: None,
            envs_per_actor: 8,
            python: String::new(),
            lease_timeout_s: 300,
            max_leases_per_actor: 2,
            record: false,
            videos_per_eval: 0,
            wait_timeout_s: 0,
            threads: 0,
            cpus: vec![],
        }
    }
}

impl ActorsSection {
    /// `cpus` read: one CPU list per pinned local actor (empty: none pinned by hand).
    pub fn cpu_lists(&self) -> Result<Vec<Vec<usize>>, String> {
        self.cpus.iter().enumerate().map(|(i, c)| parse_cpus(c).map_err(|e| format!("actors.cpus[{i}]: {e}"))).collect()
    }
}

/// `[learner]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// The learner runs on a host of its own (`learner --connect tcp/HOST:7447` there, kept
    /// alive by that host's supervisor): the coordinator starts none, waits for one to join,
    /// and treats its vanished liveliness token as its death. Default: a local child.
    pub remote: bool,
    /// Torch/OpenMP threads of the local learner; 0 = one per CPU it is pinned to, else one
    /// per CPU of the coordinator (at `grpo.max_policy_lag` 0 the learner's updates and the
    /// actors' rollouts take turns, so it shares the actors' CPUs without fighting them).
    pub threads: u32,
    /// A CPU list ("2-3") the local learner is pinned to; empty = not pinned.
    pub cpus: String,
}

impl LearnerSection {
    /// `cpus` read: the CPUs the local learner is pinned to (None: not pinned).
    pub fn cpu_list(&self) -> Result<Option<Vec<usize>>, String> {
        if self.cpus.is_empty() {
            return Ok(None);
        }
        parse_cpus(&self.cpus).map(Some).map_err(|e| format!("learner.cpus: {e}"))
    }
}

/// `[zenoh]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSection {
    /// Where the coordinator's embedded router listens.
    pub listen: Vec<String>,
    /// A standalone router (zenohd, `coordinator router`) that the coordinator and its
    /// learner and local actors join instead of the embedded one; empty: embedded.
    pub connect: Vec<String>,
    /// Multicast scouting (off: processes meet through the router).
    pub multicast_scouting: bool,
    /// The largest message any process of the run accepts, in MiB: a larger frame is refused
    /// unread (counted as a bad frame). Sized for the largest legitimate message.
    pub max_frame_mb: u32,
    /// "none" (plain TCP, for loopback or a network only the run's machines reach) or "tls":
    /// mutual TLS on every link, only `tls/` endpoints, and the router's access control
    /// ([`crate::acl`]) granting each certificate its role's keys.
    pub security: Security,
    /// With `security = "tls"`: the directory of the run's CA and certificates
    /// (`coordinator gen-certs DIR`); the coordinator makes what is missing there for itself,
    /// the learner and its local actors.
    pub certs: String,
    /// Adapter frames of at least this many KiB are put from shared memory: one copy for
    /// every actor on the learner's host (0: every adapter frame).
    pub shm_min_kb: u32,
    /// With `security = "none"`: serve other hosts over plain TCP all the same (`coordinator
    /// start --insecure`), on a network only the run's machines reach. Off (protected mode),
    /// a plain run listens and connects on loopback only.
    pub insecure: bool,
    /// With `security = "tls"`: actor ids (`join-1` …) the router's access control reserves
    /// for machines that join later with a token (`actor --join TOKEN`), without a restart.
    pub join_slots: u32,
}

impl Default for ZenohSection {
    fn default() -> Self {
        ZenohSection {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast_scouting: false,
            max_frame_mb: (crate::frame::DEFAULT_MAX_FRAME_BYTES >> 20) as u32,
            security: Security::None,
            certs: "certs".into(),
            shm_min_kb: 1024,
            insecure: false,
            join_slots: 16,
        }
    }
}

/// Whether endpoint `e` (`tcp/HOST:PORT`, `tls/…`) names this host's loopback: an IPv4
/// address in 127.0.0.0/8, `[::1]` or `localhost`, exactly (`127.0.0.1.example.org` is not).
pub fn is_loopback_endpoint(e: &str) -> bool {
    let rest = e.split_once('/').map_or(e, |(_, r)| r);
    let rest = rest.split('#').next().unwrap_or(rest);
    let host = match rest.rsplit_once(':') {
        Some((h, port)) if port.bytes().all(|b| b.is_ascii_digit()) => h,
        _ => return false,
    };
    match host {
        "localhost" | "[::1]" => true,
        h => h.parse::<std::net::Ipv4Addr>().is_ok_and(|ip| ip.is_loopback()),
    }
}

/// How the run's links are secured (`zenoh.security`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Security {
    /// Plain TCP, no authentication: loopback, or a network only the run's machines reach.
    None,
    /// Mutual TLS with the run's CA, and per-role access control at the router.
    Tls,
}

impl ZenohSection {
    /// Checks that the endpoints fit the security profile: once the command line's
    /// `--listen`/`--connect` are applied (a config may say `security = "tls"` and leave the
    /// endpoint to the command line).
    pub fn check_security(&self) -> Result<(), String> {
        match self.security {
            Security::Tls => {
                if let Some(e) = self.listen.iter().find(|e| !e.starts_with("tls/")) {
                    return Err(format!("zenoh.listen has {e:?} with zenoh.security = \"tls\": listen on tls/HOST:PORT (e.g. --listen tls/0.0.0.0:7447)"));
                }
                if !self.connect.is_empty() {
                    return Err("zenoh.security = \"tls\" with zenoh.connect: the access control lives in the coordinator's own router; leave zenoh.connect empty".into());
                }
                if self.certs.is_empty() {
                    return Err(
                        "zenoh.security = \"tls\" needs zenoh.certs, the directory of `coordinator gen-certs DIR`"
                            .into(),
                    );
                }
            }
            Security::None => {
                if let Some(e) = self.listen.iter().chain(&self.connect).find(|e| e.starts_with("tls/")) {
                    return Err(format!("zenoh endpoint {e:?} needs zenoh.security = \"tls\" (and zenoh.certs)"));
                }
                if self.multicast_scouting && !self.insecure {
                    return Err("zenoh.multicast_scouting = true with zenoh.security = \"none\": the run's peers would connect in plain TCP to any Zenoh peer on the network. Secure the run (zenoh.security = \"tls\") or say the network is the run's own with --insecure".into());
                }
                if let Some(e) = self.listen.iter().chain(&self.connect).find(|e| !is_loopback_endpoint(e)) {
                    if !self.insecure {
                        return Err(format!("{e:?} is plain TCP on an address other hosts reach: anyone who reaches it can read, forge and steer the run. Secure it with `--listen {}` (certificates are made when missing), or, on a network only the run's machines reach, say so with --insecure (zenoh.insecure = true)", e.replacen("tcp/", "tls/", 1)));
                    }
                }
            }
        }
        Ok(())
    }

    /// Makes this process refuse frames above `max_frame_mb`.
    pub fn apply_frame_limit(&self) {
        crate::frame::set_max_frame_bytes((self.max_frame_mb as usize) << 20);
    }
}

/// `[logging]`: the tools a run's metrics are also written for. The coordinator runs
/// `python -m crl.loggers` beside the run, which follows `metrics.jsonl` (the learner's
/// updates, the stages' rows) into each backend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingSection {
    /// "tensorboard" (event files under `runs/{run}/tb/`) and/or "wandb" (under
    /// `runs/{run}/wandb/`; offline unless `WANDB_API_KEY` is set, `wandb sync` uploads later).
    /// Default: none beyond the run's own files.
    pub backends: Vec<LogBackend>,
    /// The W&B project the run is logged to.
    pub wandb_project: String,
}

impl Default for LoggingSection {
    fn default() -> Self {
        LoggingSection { backends: vec![], wandb_project: "crl".into() }
    }
}

/// One `logging.backends` entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogBackend {
    /// TensorBoard event files.
    Tensorboard,
    /// Weights & Biases.
    Wandb,
}

/// `[methods.*]`: the paper's Table "Algorithm-specific hyperparameters".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MethodsSection {
    /// EWC.
    pub ewc: EwcConfig,
    /// Expert replay.
    pub er: ReplayConfig,
    /// Dark experience replay.
    pub der: ReplayConfig,
    /// SLCA.
    pub slca: SlcaConfig,
    /// RETAIN.
    pub retain: RetainConfig,
    /// The `sft` ablation.
    pub sft: SftConfig,
}

/// `[methods.sft]`: the paper's ablation setup table (432 demos, 600 steps, batch 256 for
/// five libero-spatial tasks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SftConfig {
    /// Expert demonstrations per task (432 / 5 tasks).
    pub demos_per_task: u32,
    /// Behaviour-cloning steps per task, spread over the stage's rounds.
    pub steps: u32,
    /// Demonstration steps per behaviour-cloning step.
    pub batch: u32,
    /// Std of the noise added to the executed expert actions (as in pretraining).
    pub noise: f64,
}
impl Default for SftConfig {
    fn default() -> Self {
        SftConfig { demos_per_task: 86, steps: 600, batch: 256, noise: 0.1 }
    }
}

/// `[methods.ewc]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EwcConfig {
    /// Regularisation coefficient λ.
    pub lambda: f64,
    /// Samples for the diagonal Fisher estimate.
    pub fisher_samples: u32,
}
impl Default for EwcConfig {
    fn default() -> Self {
        EwcConfig { lambda: 1e6, fisher_samples: 65536 }
    }
}

/// `[methods.er]` and `[methods.der]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Replay loss weight λ_replay.
    pub weight: f64,
    /// Trajectories kept per task.
    pub trajectories: u32,
    /// Replay batch size (steps).
    pub batch: u32,
}
impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig { weight: 0.03, trajectories: 10, batch: 8192 }
    }
}

/// `[methods.slca]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlcaConfig {
    /// Learning rate of the trunk.
    pub slow_lr: f64,
    /// Learning rate of the action head.
    pub fast_lr: f64,
}
impl Default for SlcaConfig {
    fn default() -> Self {
        SlcaConfig { slow_lr: 4e-6, fast_lr: 4e-5 }
    }
}

/// `[methods.retain]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetainConfig {
    /// Merge coefficient λ.
    pub merge: f64,
}
impl Default for RetainConfig {
    fn default() -> Self {
        RetainConfig { merge: 0.5 }
    }
}

/// A study: methods × seeds over one run config (`coordinator study STUDY`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    /// `[study]`
    pub study: StudySection,
}

/// `[study]`
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySection {
    /// Study name: runs go to `runs/{name}/{method}-s{seed}/`.
    pub name: String,
    /// The run config every run starts from, relative to the study file.
    pub config: String,
    /// Methods compared.
    pub methods: Vec<Method>,
    /// Seeds per method.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// `section.key=value` overrides applied to every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// Named variations, one table row each (the paper's ablations and study variations):
    /// `name = ["section.key=value", ...]` applied on top of `set` (they may set
    /// `run.method`). Each runs with every seed, after the `methods` rows.
    #[serde(default)]
    pub variants: std::collections::BTreeMap<String, Vec<String>>,
}

fn default_seeds() -> Vec<u64> {
    vec![0]
}

impl StudyConfig {
    /// Reads a study file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: origin.clone(), source })?;
        let s: StudyConfig =
            toml::from_str(&text).map_err(|e| ConfigError::Invalid { path: origin.clone(), message: e.to_string() })?;
        crate::keys::validate_chunk("study.name", &s.study.name)
            .map_err(|message| ConfigError::Value { path: origin.clone(), message })?;
        if (s.study.methods.is_empty() && s.study.variants.is_empty()) || s.study.seeds.is_empty() {
            return Err(ConfigError::Value {
                path: origin,
                message: "a study needs study.seeds and study.methods or study.variants".into(),
            });
        }
        for name in s.study.variants.keys() {
            crate::keys::validate_chunk("study.variants", name)
                .map_err(|message| ConfigError::Value { path: origin.clone(), message })?;
            if s.study.methods.iter().any(|m| m.as_str() == name) {
                return Err(ConfigError::Value {
                    path: origin,
                    message: format!(
                        "study.variants.{name} has the name of a method in study.methods; rename the variant"
                    ),
                });
            }
        }
        Ok(s)
    }
}

impl Method {
    /// The config spelling (`seqft`, `ewc`, …).
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Seqft => "seqft",
            Method::Multitask => "multitask",
            Method::Ewc => "ewc",
            Method::Er => "er",
            Method::Der => "der",
            Method::Dwe => "dwe",
            Method::Slca => "slca",
            Method::Retain => "retain",
            Method::Sft => "sft",
        }
    }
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

/// CPUs a CPU list may name (the kernel's `CPU_SETSIZE`).
pub const MAX_CPUS: usize = 1024;

/// Parses a CPU list as `taskset -c` and /proc write them: `"0-3,6"`.
pub fn parse_cpus(s: &str) -> Result<Vec<usize>, String> {
    let bad = || format!("CPU list {s:?}: expected numbers and ranges such as \"0-3,6\"");
    let mut out = vec![];
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => {
                (a.trim().parse::<usize>().map_err(|_| bad())?, b.trim().parse::<usize>().map_err(|_| bad())?)
            }
            None => {
                let a = part.parse::<usize>().map_err(|_| bad())?;
                (a, a)
            }
        };
        if a > b || b >= MAX_CPUS {
            return Err(bad());
        }
        out.extend(a..=b);
    }
    out.sort_unstable();
    out.dedup();
    if out.is_empty() {
        return Err(bad());
    }
    Ok(out)
}

/// A CPU list in the form [`parse_cpus`] reads (`[0, 1, 2, 5]` → `"0-2,5"`).
pub fn format_cpus(cpus: &[usize]) -> String {
    let mut parts: Vec<String> = vec![];
    let mut i = 0;
    while i < cpus.len() {
        let mut j = i;
        while j + 1 < cpus.len() && cpus[j + 1] == cpus[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { cpus[i].to_string() } else { format!("{}-{}", cpus[i], cpus[j]) });
        i = j + 1;
    }
    parts.join(",")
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
