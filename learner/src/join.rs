//! A learner on a host of its own (`learner --connect tcp/HOST:7447`, `learner.remote =
//! true`): it takes the run's config from the coordinator, asks on `learner/join` which
//! incarnation it serves and from which stage's checkpoint, fetches that checkpoint by hash
//! into its own run directory, and stops once the coordinator says its incarnation is over.

use anyhow::{bail, Context, Result};
use proto::keys::Keys;
use proto::msg::{Epoch, LearnerAssignment, LearnerJoin, LeaseKey};
use proto::{decode, encode};
use runtime::shutdown::Shutdown;
use runtime::{artefact, net};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// What the coordinator assigned: the incarnation, the id and the checkpoint to start from.
#[derive(Debug, Clone)]
pub struct Assignment {
    /// The run's incarnation this learner serves.
    pub epoch: Epoch,
    /// Its id (`learner-{epoch}`).
    pub id: String,
    /// `run_dir/learner/stage-{k}` once fetched; None: start from the base policy.
    pub from_checkpoint: Option<PathBuf>,
    /// The incarnation's lease key.
    pub lease_key: LeaseKey,
}

/// How often a learner asks (while it waits for a turn, and while it serves).
const ASK_EVERY: Duration = Duration::from_secs(2);

/// This host and process, for the coordinator's log.
fn host_label() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    format!("{}/{}", host.trim(), std::process::id())
}

async fn ask(session: &zenoh::Session, keys: &Keys, serving: Option<Epoch>) -> Result<Option<LearnerAssignment>> {
    let req = encode(&LearnerJoin { host: host_label(), serving });
    match net::request(session, &keys.learner_join(), req, Duration::from_secs(5)).await? {
        Some(bytes) => {
            Ok(Some(decode::<LearnerAssignment>(&bytes).context("the coordinator's answer on learner/join")?))
        }
        None => Ok(None),
    }
}

/// Waits for the coordinator to assign this learner an incarnation (standing by while
/// another learner serves), then fetches the checkpoint it names into `run_dir`. None when
/// `shutdown` is raised first.
pub async fn join(
    session: &zenoh::Session,
    keys: &Keys,
    run_dir: &Path,
    shutdown: &Shutdown,
) -> Result<Option<Assignment>> {
    let mut said = String::new();
    let mut say = |what: String| {
        if what != said {
            tracing::info!("{what}");
            said = what;
        }
    };
    loop {
        if shutdown.requested() {
            return Ok(None);
        }
        match ask(session, keys, None).await? {
            Some(LearnerAssignment::Assigned { epoch, id, resume_stage, checkpoint, lease_key }) => {
                let lease_key = LeaseKey::from_bytes(&lease_key)
                    .map_err(anyhow::Error::msg)
                    .context("the coordinator's assignment")?;
                proto::names::name("the learner id the coordinator assigned", &id).map_err(anyhow::Error::msg)?;
                // Only the files of the checkpoint it resumes from are written, by exact name.
                let allowed = |p: &str| proto::names::checkpoint_file(resume_stage, p);
                let fetched =
                    artefact::collect(session, keys, run_dir, &checkpoint, &allowed, Duration::from_secs(600))
                        .await
                        .with_context(|| {
                            format!("fetching the checkpoint of stage {resume_stage} from the coordinator")
                        })?;
                tracing::info!(epoch, id, resume_stage, files = checkpoint.len(), fetched, run_dir = %run_dir.display(), "assigned by the coordinator");
                let from_checkpoint =
                    (resume_stage > 0).then(|| run_dir.join("learner").join(format!("stage-{resume_stage}")));
                return Ok(Some(Assignment { epoch, id, from_checkpoint, lease_key }));
            }
            Some(LearnerAssignment::Busy { epoch }) => {
                say(format!("another learner serves incarnation {epoch} of the run; standing by"))
            }
            Some(LearnerAssignment::Superseded { epoch }) => {
                say(format!("the coordinator is at incarnation {epoch}; asking again"))
            }
            Some(LearnerAssignment::Local) => {
                bail!("this run's coordinator starts its own learner on its host; to run the learner here, set `learner.remote = true` in the run's config")
            }
            None => say("waiting for the coordinator to answer on learner/join".to_string()),
        }
        tokio::select! {
            _ = tokio::time::sleep(ASK_EVERY) => {}
            _ = shutdown.wait() => return Ok(None),
        }
    }
}

/// Asks now and then whether incarnation `epoch` is still the run's; once the coordinator
/// says it is over, records the current one in `superseded` and raises `stop` (the learner
/// stops; its host's supervisor starts it again to join the new incarnation). A coordinator
/// that does not answer (down, link cut) changes nothing.
pub async fn watch(session: zenoh::Session, keys: Keys, epoch: Epoch, superseded: Arc<AtomicU64>, stop: Shutdown) {
    loop {
        tokio::time::sleep(ASK_EVERY).await;
        match ask(&session, &keys, Some(epoch)).await {
            Ok(Some(LearnerAssignment::Superseded { epoch: now })) => {
                tracing::warn!(epoch, current = now, "the coordinator ended this learner's incarnation (presumed dead, or the coordinator restarted); stopping");
                superseded.store(now, Ordering::SeqCst);
                stop.trigger();
                return;
            }
            Ok(_) => {}
            Err(e) => tracing::debug!(error = %format!("{e:#}"), "learner/join check failed"),
        }
    }
}
