//! `coordinator study STUDY`: methods × seeds over one run config, one run after another on
//! this machine (remote actors may join each run), then the seeds-aggregated table shaped like
//! the paper's Table 1 in `runs/{study}/report.md`. A run already complete is not run again,
//! so an interrupted study continues where it stopped.

use crate::report;
use crate::run::{self, StartOptions};
use anyhow::{Context, Result};
use proto::config::StudyConfig;
use std::path::{Path, PathBuf};

/// Runs the study and writes its report; returns the report's path.
pub async fn run(path: &Path, actors: Option<u32>, listen: Option<String>, out: Option<PathBuf>) -> Result<PathBuf> {
    let s = StudyConfig::load(path)?.study;
    let base = path.parent().unwrap_or(Path::new(".")).join(&s.config);
    let root = out.unwrap_or_else(|| PathBuf::from("runs").join(&s.name));
    let total = s.methods.len() * s.seeds.len();
    let mut dirs = vec![];
    let mut k = 0;
    for &method in &s.methods {
        for &seed in &s.seeds {
            k += 1;
            let dir = root.join(format!("{}-s{seed}", method.as_str()));
            dirs.push(dir.clone());
            let done = std::fs::read_to_string(dir.join("state.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<run::RunState>(&t).ok())
                .is_some_and(|st| st.finished);
            if done {
                tracing::info!("study {}: run {k}/{total} ({}, seed {seed}) already complete", s.name, method.as_str());
                continue;
            }
            tracing::info!("study {}: run {k}/{total} ({}, seed {seed})", s.name, method.as_str());
            let mut overrides = s.set.clone();
            overrides.push(format!("run.method=\"{}\"", method.as_str()));
            overrides.push(format!("run.seed={seed}"));
            overrides.push(format!("run.name=\"{}-{}-s{seed}\"", s.name, method.as_str()));
            run::start(StartOptions { config: Some(base.clone()), overrides, actors, listen: listen.clone(), run_dir: Some(dir), ..Default::default() })
                .await
                .with_context(|| format!("study run {} seed {seed}", method.as_str()))?;
        }
    }
    let rows = report::aggregate(&dirs)?;
    let table = report::table(&rows);
    std::fs::create_dir_all(root.join("plots"))?;
    let md = format!(
        "# crl study `{}`\n\nRun config `{}`; methods × seeds {:?} × {:?}. Mean ± standard error over seeds (success, %); best per metric in bold.\n\n{table}\n",
        s.name, base.display(), s.methods.iter().map(|m| m.as_str()).collect::<Vec<_>>(), s.seeds
    );
    std::fs::write(root.join("report.md"), &md)?;
    println!("{table}\nreport: {}", root.join("report.md").display());
    Ok(root.join("report.md"))
}
