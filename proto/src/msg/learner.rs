//! The coordinator and the learner: commands on `learner/control`, and which incarnation a
//! learner serves (`learner/join`).

use super::{Epoch, FileHash};
use serde::{Deserialize, Serialize};

/// What the coordinator tells the learner on `learner/control`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerCommand {
    /// Stage `stage` trains on `tasks` (one task; all of them for multitask).
    BeginStage {
        /// Stage index (1-based).
        stage: u32,
        /// Tasks trained in this stage.
        tasks: Vec<String>,
    },
    /// Stage `stage` is over: save its adapter under the learner's `adapters/stage-{k}` and
    /// its checkpoint under `learner/stage-{k}`, run end-of-task method hooks, and answer with
    /// the files written (the coordinator fetches those it lacks).
    EndStage {
        /// Stage index.
        stage: u32,
    },
    /// The run is over: checkpoint and exit.
    Shutdown,
    /// Liveness and progress question.
    Ping,
}

/// The learner's answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerReply {
    /// Done; the learner's current adapter version and episodes accepted so far.
    Ok {
        /// The incarnation the learner was started in.
        epoch: Epoch,
        /// Current version.
        version: u64,
        /// Unique episodes accepted.
        episodes: u64,
        /// Files the command wrote, relative to the learner's run directory and served by it
        /// as artefacts (EndStage: the stage's adapter and checkpoint; otherwise none).
        files: Vec<FileHash>,
        /// The work ids of every group it has closed in the stage being trained: the
        /// coordinator runs again completed work that is not among them.
        closed: Vec<u64>,
    },
    /// Failed, with why.
    Error {
        /// Why.
        reason: String,
    },
    /// The learner is stopping (signalled) and will not carry the command out: a learner
    /// started again, or another host's, takes over.
    Stopping,
}

/// A learner asks the coordinator on `learner/join` which incarnation it serves; a serving
/// learner asks again now and then to learn whether it still does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerJoin {
    /// Where the learner runs (host name and process id), for the coordinator's log.
    pub host: String,
    /// The incarnation this learner serves, once it was assigned one.
    pub serving: Option<Epoch>,
}

/// The coordinator's answer to a [`LearnerJoin`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LearnerAssignment {
    /// Serve incarnation `epoch` as `id`, starting from the checkpoint of stage
    /// `resume_stage` (0: from the base policy), whose files are `checkpoint`.
    Assigned {
        /// The run's incarnation.
        epoch: Epoch,
        /// The learner id (`learner-{epoch}`).
        id: String,
        /// Stages recorded so far.
        resume_stage: u32,
        /// `learner/stage-{resume_stage}/…`, served by the coordinator.
        checkpoint: Vec<FileHash>,
        /// The incarnation's [`LeaseKey`] bytes, to check trajectories with.
        #[serde(with = "serde_bytes")]
        lease_key: Vec<u8>,
    },
    /// Incarnation `epoch` is being served: by another learner, to one that asks for a turn
    /// (it stands by and asks again; it takes over when that one dies), or by the asker, to a
    /// serving learner that checks.
    Busy {
        /// The incarnation being served.
        epoch: Epoch,
    },
    /// The incarnation this learner serves is over (it was presumed dead, or the coordinator
    /// restarted): it must stop, and may join again.
    Superseded {
        /// The run's current incarnation.
        epoch: Epoch,
    },
    /// This run's coordinator starts its own learner (`learner.remote = false`).
    Local,
}
