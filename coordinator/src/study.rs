//! `coordinator study STUDY`: (methods + named variants) × seeds over one run config, one run
//! after another on this machine (remote actors may join each run: `actor --follow`), then
//! the seeds-aggregated table shaped like the paper's Table 1 in `runs/{study}/report.md`. A
//! run already complete is not run again, so an interrupted study continues where it stopped.

use crate::report;
use crate::options::StartOptions;
use crate::run;
use crate::state::RunState;
use runtime::shutdown::Shutdown;
use anyhow::{Context, Result};
use proto::config::StudyConfig;
use std::path::{Path, PathBuf};

/// Runs the study and writes its report; returns the report's path. `shutdown` stops the
/// run in progress (it can be resumed by running the study again).
pub async fn run(path: &Path, actors: Option<u32>, listen: Option<String>, out: Option<PathBuf>, shutdown: Shutdown) -> Result<PathBuf> {
    let s = StudyConfig::load(path)?.study;
    let base = path.parent().unwrap_or(Path::new(".")).join(&s.config);
    let root = out.unwrap_or_else(|| PathBuf::from("runs").join(&s.name));
    // One row per method, then one per named variant (its overrides on top of `set`).
    let mut rows: Vec<(String, Vec<String>)> =
        s.methods.iter().map(|m| (m.as_str().to_string(), vec![format!("run.method=\"{}\"", m.as_str())])).collect();
    for (name, sets) in &s.variants {
        let mut o = sets.clone();
        o.push(format!("run.variant=\"{name}\""));
        rows.push((name.clone(), o));
    }
    let total = rows.len() * s.seeds.len();
    let mut dirs = vec![];
    let mut k = 0;
    for (label, row_sets) in &rows {
        for &seed in &s.seeds {
            k += 1;
            let dir = root.join(format!("{label}-s{seed}"));
            dirs.push(dir.clone());
            if RunState::is_finished(&dir) {
                tracing::info!("study {}: run {k}/{total} ({label}, seed {seed}) already complete", s.name);
                continue;
            }
            tracing::info!("study {}: run {k}/{total} ({label}, seed {seed})", s.name);
            let mut overrides = s.set.clone();
            overrides.extend(row_sets.iter().cloned());
            overrides.push(format!("run.seed={seed}"));
            overrides.push(format!("run.name=\"{}-{label}-s{seed}\"", s.name));
            run::start(StartOptions { config: Some(base.clone()), overrides, actors, listen: listen.clone(), run_dir: Some(dir), ..Default::default() }, shutdown.clone())
                .await
                .with_context(|| format!("study run {label} seed {seed}"))?;
        }
    }
    let table = report::table(&report::aggregate(&dirs)?);
    std::fs::create_dir_all(root.join("plots"))?;
    // What each row changes in the run config, so that a reader knows which is which.
    let what: String = rows
        .iter()
        .map(|(label, sets)| {
            let own: Vec<&str> = sets.iter().map(String::as_str).filter(|o| !o.starts_with("run.variant=")).collect();
            format!("- `{label}`: {}\n", own.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", "))
        })
        .collect();
    let common = if s.set.is_empty() { String::new() } else { format!(" (every row on top of {})", s.set.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", ")) };
    let md = format!(
        "# crl study `{}`\n\nRun config `{}`; rows × seeds {:?} × {:?}. Mean ± standard error over seeds (success, %); best per metric in bold.\n\n{table}\n\nRows{common}:\n\n{what}",
        s.name, base.display(), rows.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>(), s.seeds
    );
    std::fs::write(root.join("report.md"), &md)?;
    println!("{table}\nreport: {}", root.join("report.md").display());
    Ok(root.join("report.md"))
}
