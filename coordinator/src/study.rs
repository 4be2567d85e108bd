//! `coordinator study STUDY`: (methods + named variants) × seeds over one run config, one run
//! after another on this machine (remote actors may join each run: `actor --follow`), then
//! the seeds-aggregated table shaped like the paper's Table 1 in `runs/{study}/report.md`. A
//! run already complete is not run again, and one interrupted continues from its last
//! completed stage (`coordinator start --continue`), so an interrupted study continues where
//! it stopped.
//! `--rows` runs only the rows named; the report then has every row whose runs are complete.
//! `--seeds` runs other seeds than the file's (more of them where a claim cannot tell).

use crate::options::StartOptions;
use crate::record;
use crate::report;
use crate::run;
use crate::state::RunState;
use anyhow::{Context, Result};
use proto::config::StudyConfig;
use runtime::shutdown::Shutdown;
use std::path::{Path, PathBuf};

/// `coordinator study`'s flags.
#[derive(Debug, Clone, Default)]
pub struct StudyOptions {
    /// Only these rows (all when empty).
    pub rows: Vec<String>,
    /// Local actors per run.
    pub actors: Option<u32>,
    /// Router endpoint.
    pub listen: Option<String>,
    /// Directory of the runs and report.
    pub out: Option<PathBuf>,
    /// One seed, few episodes and states ([`MINIATURE`] + the study's `miniature`).
    pub miniature: bool,
    /// Resolve every run's config and plan, run nothing.
    pub check: bool,
    /// Where runs' records are kept ([`record`]): each finished run saved into
    /// `{record}/{study}/{run}/`, and a run found there restored instead of run again.
    pub record: Option<PathBuf>,
    /// These seeds instead of the study file's (all when empty): more seeds for a row whose
    /// claim cannot tell at three.
    pub seeds: Vec<u64>,
}

/// What `--miniature` sets on every row before the study's own `miniature` overrides: one
/// update of two groups per task, 4 evaluated states (2 trained on), the methods' sample
/// counts cut to match. Enough to run every code path a row runs, in seconds.
pub const MINIATURE: &[&str] = &[
    "stage.episodes_per_task=16",
    "stage.extra_episodes={}",
    "grpo.groups_per_update=2",
    "grpo.minibatch=0",
    "grpo.minibatches=0",
    "stage.eval_init_states=4",
    "stage.train_init_states=2",
    "methods.ewc.fisher_samples=64",
    "methods.er.batch=64",
    "methods.der.batch=64",
    "methods.sft.demos_per_task=2",
    "methods.sft.steps=4",
    "methods.sft.batch=32",
];

/// Runs the study and writes its report; returns the report's path. `shutdown` stops the
/// run in progress (running the study again continues it from its last completed stage).
pub async fn run(path: &Path, o: StudyOptions, shutdown: Shutdown) -> Result<PathBuf> {
    let StudyOptions { rows: only, actors, listen, out, miniature, check, record: records, seeds } = o;
    let only = &only;
    let mut s = StudyConfig::load(path)?.study;
    s.seeds = chosen_seeds(&s.seeds, &seeds)?;
    // What every run sets after its row's own overrides: the miniature's budgets.
    let mut last: Vec<String> = vec![];
    if miniature {
        s.seeds.truncate(1);
        last.extend(MINIATURE.iter().map(|o| o.to_string()));
        last.extend(s.miniature.iter().cloned());
        s.name = format!("{}-miniature", s.name);
    }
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
    let chosen = chosen_rows(&rows.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>(), only, path)?;
    let total = chosen.iter().filter(|c| **c).count() * s.seeds.len();
    let mut dirs = vec![];
    let mut skipped = vec![];
    let mut k = 0;
    // Wall times of the runs this invocation ran, for the ETA of the rest.
    let mut took: Vec<std::time::Duration> = vec![];
    for ((label, row_sets), chosen) in rows.iter().zip(chosen) {
        let row_dirs: Vec<PathBuf> = s.seeds.iter().map(|seed| root.join(format!("{label}-s{seed}"))).collect();
        if let Some(records) = records.as_ref().filter(|_| !check) {
            for dir in &row_dirs {
                let rec = records.join(&s.name).join(dir.file_name().unwrap());
                if record::restore(&rec, dir)? {
                    tracing::info!("study {}: {} restored from its record {}", s.name, dir.display(), rec.display());
                }
            }
        }
        // Keeps the record of a finished run (no-op without --record).
        let keep = |dir: &Path| -> Result<()> {
            if let Some(records) = &records {
                record::save(dir, &records.join(&s.name).join(dir.file_name().unwrap()))?;
            }
            Ok(())
        };
        if !chosen {
            // Not asked for: in the report when its runs are complete, else named as not run.
            if row_dirs.iter().all(|d| RunState::is_finished(d)) {
                dirs.extend(row_dirs);
            } else {
                skipped.push(label.clone());
            }
            continue;
        }
        for (&seed, dir) in s.seeds.iter().zip(row_dirs) {
            k += 1;
            dirs.push(dir.clone());
            let mut overrides = s.set.clone();
            overrides.extend(row_sets.iter().cloned());
            overrides.extend(last.iter().cloned());
            overrides.push(format!("run.seed={seed}"));
            overrides.push(format!("run.name=\"{}-{label}-s{seed}\"", s.name));
            if check {
                run::check(&base, &overrides)
                    .with_context(|| format!("{}: row {label}, seed {seed}", path.display()))?;
                continue;
            }
            if RunState::is_finished(&dir) {
                tracing::info!("study {}: run {k}/{total} ({label}, seed {seed}) already complete", s.name);
                if s.analyze && !dir.join("analysis.json").exists() {
                    report::python_module("crl.analysis", std::slice::from_ref(&dir))?;
                }
                keep(&dir)?;
                continue;
            }
            let eta = study_eta(&took, total - k + 1);
            tracing::info!("study {}: run {k}/{total} ({label}, seed {seed}){eta}", s.name);
            let began = std::time::Instant::now();
            run::start(
                StartOptions {
                    config: Some(base.clone()),
                    overrides,
                    actors,
                    listen: listen.clone(),
                    run_dir: Some(dir.clone()),
                    continue_run: true,
                    ..Default::default()
                },
                shutdown.clone(),
            )
            .await
            .with_context(|| {
                format!(
                    "study run {label} seed {seed} (the same study command continues it from its last completed stage)"
                )
            })?;
            if s.analyze {
                report::python_module("crl.analysis", std::slice::from_ref(&dir))?;
            }
            keep(&dir)?;
            took.push(began.elapsed());
        }
    }
    if check {
        let line = format!(
            "{}: ok — {total} runs ({} rows × {} seeds) resolve",
            path.display(),
            total / s.seeds.len().max(1),
            s.seeds.len()
        );
        println!("{line}");
        return Ok(path.to_path_buf());
    }
    let mut table = report::tables(&dirs)?;
    if s.analyze {
        table += &format!(
            "\nThe final adapter's update, `coordinator analyze` (the paper's Table 4; mean ± s.e. over seeds):\n\n{}",
            crate::analysis::table(&crate::analysis::by_row(&dirs)?)
        );
    }
    let plots = row_plots(&root, &rows, &s.seeds)?;
    // What each row changes in the run config, so that a reader knows which is which.
    let what: String = rows
        .iter()
        .map(|(label, sets)| {
            let own: Vec<&str> = sets.iter().map(String::as_str).filter(|o| !o.starts_with("run.variant=")).collect();
            format!("- `{label}`: {}\n", own.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", "))
        })
        .collect();
    let common = if s.set.is_empty() { String::new() } else { format!(" (every row on top of {})", code_list(&s.set)) };
    let not_run = if skipped.is_empty() {
        String::new()
    } else {
        format!("\nNot run yet (not in `--rows`, runs incomplete): {}.\n", code_list(&skipped))
    };
    let mini = if last.is_empty() {
        String::new()
    } else {
        format!("\nA miniature (`--miniature`): every run also sets {}.\n", code_list(&last))
    };
    let md = format!(
        "# crl study `{}`\n\nRun config `{}`; rows × seeds {:?} × {:?}. Mean ± standard error over seeds (success, %; a row of one seed shows its mean alone); best per metric in bold.\n\n{table}\n\nRows{common}:\n\n{what}{not_run}{mini}{plots}",
        s.name, base.display(), rows.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>(), s.seeds
    );
    std::fs::write(root.join("report.md"), &md)?;
    println!("{table}\nreport: {}", root.join("report.md").display());
    Ok(root.join("report.md"))
}

/// Each complete row's plots over its seeds (`rows/{label}/plots/`: the mean matrix, and the
/// states trained on against unseen ones), and the report's section that shows them.
fn row_plots(root: &Path, rows: &[(String, Vec<String>)], seeds: &[u64]) -> Result<String> {
    let mut md = String::from("\n## Plots (mean over seeds)\n\n| row | success matrix | states trained on (solid) and unseen (dashed) |\n| --- | --- | --- |\n");
    let mut any = false;
    for (label, _) in rows {
        let dirs: Vec<PathBuf> = seeds.iter().map(|seed| root.join(format!("{label}-s{seed}"))).collect();
        if !dirs.iter().all(|d| RunState::is_finished(d)) {
            continue;
        }
        let out = root.join("rows").join(label);
        report::plots(&dirs, Some(&out))?;
        let states = out.join("plots").join("states.png");
        let cell = if states.exists() { format!("![{label}](rows/{label}/plots/states.png)") } else { "–".into() };
        md += &format!("| `{label}` | ![{label}](rows/{label}/plots/success_matrix.png) | {cell} |\n");
        any = true;
    }
    Ok(if any { md } else { String::new() })
}

/// `items` as a comma-separated list of `code` spans (the report's lists of overrides and rows).
fn code_list(items: &[String]) -> String {
    items.iter().map(|o| format!("`{o}`")).collect::<Vec<_>>().join(", ")
}

/// ", about M min left" for `left` runs at the mean of the runs in `took` (nothing before
/// the first run has finished).
fn study_eta(took: &[std::time::Duration], left: usize) -> String {
    if took.is_empty() {
        return String::new();
    }
    let mean = took.iter().map(|d| d.as_secs_f64()).sum::<f64>() / took.len() as f64;
    format!(", {:.0} min a run so far, about {:.0} min left", mean / 60.0, mean * left as f64 / 60.0)
}

/// Which of `labels` to run: all of them, or those `only` names (each must be a row).
fn chosen_rows(labels: &[&str], only: &[String], path: &Path) -> Result<Vec<bool>> {
    if let Some(bad) = only.iter().find(|o| !labels.contains(&o.as_str())) {
        anyhow::bail!("--rows {bad}: {} has no such row (its rows: {})", path.display(), labels.join(", "));
    }
    Ok(labels.iter().map(|l| only.is_empty() || only.iter().any(|o| o == l)).collect())
}

/// The seeds to run: `given` (`--seeds`) when there are any, else the study file's.
fn chosen_seeds(file: &[u64], given: &[u64]) -> Result<Vec<u64>> {
    if let Some(seed) = given.iter().enumerate().find_map(|(i, s)| given[..i].contains(s).then_some(s)) {
        anyhow::bail!(
            "--seeds: seed {seed} is given twice; name each seed once (its run directory is {{row}}-s{seed})"
        );
    }
    Ok(if given.is_empty() { file.to_vec() } else { given.to_vec() })
}

#[cfg(test)]
mod tests {
    use super::{chosen_rows, chosen_seeds, study_eta};
    use std::time::Duration;

    #[test]
    fn the_eta_is_the_mean_run_times_the_runs_left() {
        assert_eq!(study_eta(&[], 5), "");
        let took = [Duration::from_secs(240), Duration::from_secs(360)];
        assert_eq!(study_eta(&took, 4), ", 5 min a run so far, about 20 min left");
    }

    use std::path::Path;

    #[test]
    fn rows_are_all_or_the_named_ones() {
        let labels = ["seqft", "ar", "flow"];
        let p = Path::new("heads.toml");
        assert_eq!(chosen_rows(&labels, &[], p).unwrap(), vec![true, true, true]);
        assert_eq!(chosen_rows(&labels, &["ar".into()], p).unwrap(), vec![false, true, false]);
        let e = chosen_rows(&labels, &["oft".into()], p).unwrap_err().to_string();
        assert!(e.contains("--rows oft") && e.contains("seqft, ar, flow"), "{e}");
    }

    #[test]
    fn seeds_are_the_files_unless_given_each_once() {
        assert_eq!(chosen_seeds(&[0, 1, 2], &[]).unwrap(), vec![0, 1, 2]);
        assert_eq!(chosen_seeds(&[0, 1, 2], &[0, 1, 2, 3, 4]).unwrap(), vec![0, 1, 2, 3, 4]);
        let e = chosen_seeds(&[0, 1, 2], &[3, 4, 3]).unwrap_err().to_string();
        assert!(e.contains("seed 3 is given twice"), "{e}");
    }
}
