//! `report.md` and the plots of a run, and the seeds-aggregated table of `coordinator report`
//! (shaped like the paper's Table 1). Plots are drawn by `crl.plots` (matplotlib) in the
//! project venv.

use crate::metrics::{mean_stderr, Metrics, SuccessMatrix};
use anyhow::{bail, Context, Result};
use proto::config::{Method, RunConfig};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

fn opt(v: Option<f64>) -> String {
    v.map(pct).unwrap_or_else(|| "–".into())
}

/// The markdown report of one run.
pub fn markdown(cfg: &RunConfig, m: &SuccessMatrix) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# crl run `{}`\n", cfg.run.name);
    let _ = writeln!(
        s,
        "Suite `{}`, method `{:?}`, seed {}, policy `{}` (LoRA rank {}).\n",
        cfg.suite.name, cfg.run.method, cfg.run.seed, cfg.policy.entry, cfg.policy.lora_rank
    );
    let _ = writeln!(s, "## Metrics (success, %)\n");
    let cells = |mt: &Metrics| [mt.avg, mt.d_avg, mt.nbt, mt.fwt, mt.zs, mt.d_zs].map(opt).join(" | ");
    let _ = writeln!(s, "| states | AVG | ΔAVG | NBT | FWT | ZS | ΔZS |\n| --- | --- | --- | --- | --- | --- | --- |");
    let evaluated = m.states.as_ref().map(|st| st.trained_states[0] + st.unseen_states[0]);
    let all = evaluated.map(|n| format!("all {n} per task")).unwrap_or_else(|| "all".into());
    let _ = writeln!(s, "| {all} | {} |", cells(&m.metrics));
    if let Some(st) = &m.states {
        let _ = writeln!(s, "| trained on ({}) | {} |", st.trained_states[0], cells(&st.trained.metrics));
        let _ = writeln!(s, "| unseen ({}) | {} |", st.unseen_states[0], cells(&st.unseen.metrics));
        let _ = writeln!(s, "\nUnseen: {UNSEEN}.");
    }
    let _ = writeln!(s);
    let _ = writeln!(s, "## Success matrix (%): row = after training stage, column = task\n");
    let header: Vec<String> = m
        .tasks
        .iter()
        .chain(m.held_out.iter())
        .map(|t| if m.held_out.contains(t) { format!("{t} (held-out)") } else { t.clone() })
        .collect();
    let _ = writeln!(s, "| stage | {} |", header.join(" | "));
    let _ = writeln!(s, "| --- |{}", " --- |".repeat(header.len()));
    let row = |label: String, a: &[f64], b: &[f64]| {
        format!("| {label} | {} |", a.iter().chain(b).map(|v| pct(*v)).collect::<Vec<_>>().join(" | "))
    };
    let _ = writeln!(s, "{}", row("base".into(), &m.s0, &m.h0));
    for (i, (a, b)) in m.s.iter().zip(&m.h).enumerate() {
        let label = format!("{} {}", i + 1, m.stage_labels.get(i).map(String::as_str).unwrap_or(""));
        let _ = writeln!(s, "{}", row(label.trim_end().to_string(), a, b));
    }
    if let Some(st) = &m.states {
        for (name, sub) in [("the states trained on", &st.trained), ("unseen states", &st.unseen)] {
            let _ = writeln!(s, "\n### Training tasks on {name} (%)\n");
            let _ = writeln!(s, "| stage | {} |\n| --- |{}", m.tasks.join(" | "), " --- |".repeat(m.tasks.len()));
            let _ = writeln!(s, "{}", row("base".into(), &sub.s0, &[]));
            for (i, a) in sub.s.iter().enumerate() {
                let label = format!("{} {}", i + 1, m.stage_labels.get(i).map(String::as_str).unwrap_or(""));
                let _ = writeln!(s, "{}", row(label.trim_end().to_string(), a, &[]));
            }
        }
    }
    let _ = writeln!(s, "\n![success matrix](plots/success_matrix.png)\n\n![retention](plots/retention.png)\n");
    if m.states.is_some() {
        let _ = writeln!(s, "![states trained on and unseen](plots/states.png)\n");
    }
    s
}

/// Writes `report.md` and the plots.
pub fn write(dir: &Path, cfg: &RunConfig, m: &SuccessMatrix) -> Result<()> {
    std::fs::write(dir.join("report.md"), markdown(cfg, m))?;
    plots(&[dir.to_path_buf()], None)
}

/// Runs `python -m crl.plots RUN_DIR...` (with `--out DIR` for an aggregate).
pub fn plots(dirs: &[PathBuf], out: Option<&Path>) -> Result<()> {
    let mut args: Vec<PathBuf> = dirs.to_vec();
    if let Some(o) = out {
        args.push("--out".into());
        args.push(o.to_path_buf());
    }
    python_module("crl.plots", &args)
}

/// Runs `python -m crl.videos RUN_DIR --per-task N`: the recorded evaluation episodes as
/// MP4, linked from the run's report.md.
pub fn videos(run: &Path, per_task: u32) -> Result<()> {
    python_module("crl.videos", &[run.to_path_buf(), "--per-task".into(), per_task.to_string().into()])
}

/// Runs `python -m MODULE ARGS...` in the project venv, its output passed through.
pub fn python_module(module: &str, args: &[PathBuf]) -> Result<()> {
    let venv = runtime::venv::resolve(None);
    let status = runtime::venv::python_module(&venv, module)
        .args(args)
        .stdout(std::process::Stdio::inherit())
        .stderr(std::process::Stdio::inherit())
        .status()
        .with_context(|| {
            format!("running python -m {module} in {} (is the venv built? `make setup`)", venv.display())
        })?;
    if !status.success() {
        bail!("python -m {module} failed ({status})");
    }
    Ok(())
}

/// The line `coordinator start` prints when a run completes, with the wall time since this
/// coordinator started it (a resumed run: since the resume).
pub fn summary_line(run: &str, m: &Metrics, dir: &Path, took: std::time::Duration) -> String {
    let fmt = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "null".into());
    let s = took.as_secs();
    format!(
        "run {run} complete in {} min {} s: AVG {} (ΔAVG {}), NBT {}, FWT {}, ZS {} (ΔZS {})\nreport: {}",
        s / 60,
        s % 60,
        fmt(m.avg),
        fmt(m.d_avg),
        fmt(m.nbt),
        fmt(m.fwt),
        fmt(m.zs),
        fmt(m.d_zs),
        dir.join("report.md").display()
    )
}

/// What "unseen" states are, said beside every table of them: unseen by RL, not
/// necessarily by the base's pretraining.
const UNSEEN: &str = "unseen by GRPO, whose groups start from the first `stage.train_init_states`; the base's \
    behaviour cloning may have seen them: its sidecar `.cache/base/*.pt.json` says from how many states of each \
    task (`demos_per_task`: 40 on tabletop)";

/// `coordinator report RUNS... [--out DIR]`: the seeds-aggregated table, printed, and with
/// `out` also written to `DIR/report.md` with the plots.
pub fn aggregate_report(runs: &[PathBuf], out: Option<&Path>) -> Result<String> {
    // A run still going has no metrics yet: its row would read "–" for every seed of it.
    let (runs, going): (Vec<PathBuf>, Vec<PathBuf>) =
        runs.iter().cloned().partition(|d| crate::state::RunState::is_finished(d));
    for d in &going {
        eprintln!("{}: not finished yet: left out of the table", d.display());
    }
    if runs.is_empty() && !going.is_empty() {
        bail!("none of these runs has finished yet: `coordinator report` aggregates finished runs (a run's own report.md shows its rows so far)");
    }
    let runs = &runs[..];
    let table = tables(runs)?;
    let Some(out) = out else { return Ok(table) };
    std::fs::create_dir_all(out.join("plots"))?;
    std::fs::write(
        out.join("report.md"),
        format!("# crl study\n\nMean ± standard error over seeds (success, %; a row of one seed shows its mean alone).\n\n{table}\n![success matrices](plots/success_matrix.png)\n\n![retention](plots/retention.png)\n{}", states_plot(runs)),
    )?;
    plots(runs, Some(out))?;
    Ok(format!("{table}\nreport: {}", out.join("report.md").display()))
}

/// The study tables of `dirs`: every evaluated state, then (where the runs evaluate states
/// they did not train on) the training states and the unseen states apart, and (where the
/// base's demonstrations left some out) the states neither started from.
pub fn tables(dirs: &[PathBuf]) -> Result<String> {
    let mut s = table(&aggregate(dirs, States::All)?);
    let unseen = aggregate(dirs, States::Unseen)?;
    if unseen.iter().any(|r| r.values[0].is_some()) {
        s += &format!("\nOn the initial states trained on:\n\n{}", table(&aggregate(dirs, States::Trained)?));
        s += &format!("\nOn unseen initial states of the same tasks ({UNSEEN}):\n\n{}", table(&unseen));
    }
    let never = aggregate(dirs, States::NeverSeen)?;
    if never.iter().any(|r| r.values[0].is_some()) {
        s += &format!(
            "\nOn initial states neither GRPO nor the base's demonstrations started from ({NEVER_SEEN}):\n\n{}",
            table(&never)
        );
    }
    Ok(s)
}

/// What "never seen" states are, said beside their table.
const NEVER_SEEN: &str = "states from the base's `demos_per_task` on, 40 on tabletop, as its sidecar \
    records; recomputed from each run's `eval/stage-{k}.json`";

/// The link to `plots/states.png` when every run of `runs` has the state split.
fn states_plot(runs: &[PathBuf]) -> String {
    let split = runs.iter().all(|d| load_run(d).is_ok_and(|(m, _, _)| m.states.is_some()));
    if split {
        "\n![states trained on and unseen](plots/states.png)\n".into()
    } else {
        String::new()
    }
}

/// One row of the aggregated table: a method over its seeds.
#[derive(Debug, Clone)]
pub struct MethodRow {
    /// Method (or run name) label.
    pub label: String,
    /// Seeds aggregated.
    pub seeds: usize,
    /// Per metric: mean ± standard error.
    pub values: [Option<(f64, f64)>; 6],
    /// Mean wall time of its runs in minutes (None for runs that did not record it).
    pub wall_min: Option<f64>,
    /// Its runs are the multitask oracle's (every task at once): shown, never the best.
    pub oracle: bool,
}

/// Which of a run's evaluated states a table is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum States {
    /// Every evaluated state.
    All,
    /// The states training draws its groups from.
    Trained,
    /// The evaluated states training never saw.
    Unseen,
    /// The evaluated states neither training nor the base's demonstrations started from
    /// ([`crate::never_seen`]).
    NeverSeen,
}

/// A run's matrix, config and wall time, read from its directory.
pub fn load_run(d: &Path) -> Result<(SuccessMatrix, RunConfig, Option<f64>)> {
    let m: SuccessMatrix =
        serde_json::from_str(&std::fs::read_to_string(d.join("success_matrix.json")).with_context(|| {
            format!(
                "reading {}/success_matrix.json: not a run directory, or a run that has not recorded its base \
                     evaluation yet (leave it out, or wait for its first row)",
                d.display()
            )
        })?)?;
    let cfg = RunConfig::load(&d.join("config.toml"), &[])?;
    let wall = crate::state::RunState::load(d).ok().map(|s| s.wall_s).filter(|w| *w > 0.0);
    Ok((m, cfg, wall))
}

/// The metrics of `m` on `states` (None where the run has no such split).
pub fn metrics_on(m: &SuccessMatrix, states: States) -> Option<Metrics> {
    match (states, &m.states) {
        (States::All, _) => Some(m.metrics.clone()),
        (States::Trained, Some(st)) => Some(st.trained.metrics.clone()),
        (States::Unseen, Some(st)) => Some(st.unseen.metrics.clone()),
        _ => None,
    }
}

/// Groups runs by method and aggregates their metrics on `states`: the paper's Table 1 shape.
pub fn aggregate(dirs: &[PathBuf], states: States) -> Result<Vec<MethodRow>> {
    let mut by: std::collections::BTreeMap<String, Vec<(Metrics, Option<f64>, bool)>> = Default::default();
    for d in dirs {
        let (m, cfg, wall) = load_run(d)?;
        let metrics = if states == States::NeverSeen {
            crate::never_seen::metrics(d, &m, &cfg)?.map(|(mt, _)| mt)
        } else {
            metrics_on(&m, states)
        }
        .unwrap_or_default();
        by.entry(cfg.run.label()).or_default().push((metrics, wall, cfg.run.method == Method::Multitask));
    }
    Ok(by
        .into_iter()
        .map(|(label, runs)| {
            let ms: Vec<&Metrics> = runs.iter().map(|(m, _, _)| m).collect();
            let walls: Option<Vec<f64>> = runs.iter().map(|(_, w, _)| *w).collect();
            let pick = |f: fn(&Metrics) -> Option<f64>| mean_stderr(&ms.iter().map(|m| f(m)).collect::<Vec<_>>());
            MethodRow {
                label,
                seeds: runs.len(),
                wall_min: walls.map(|w| w.iter().sum::<f64>() / w.len() as f64 / 60.0),
                oracle: runs.iter().all(|(_, _, o)| *o),
                values: [
                    pick(|m| m.avg),
                    pick(|m| m.d_avg),
                    pick(|m| m.nbt),
                    pick(|m| m.fwt),
                    pick(|m| m.zs),
                    pick(|m| m.d_zs),
                ],
            }
        })
        .collect())
}

/// The aggregated table in markdown, best per column in bold (lowest NBT, highest others)
/// among the continual methods: the multitask oracle is shown, marked, but never bolded.
pub fn table(rows: &[MethodRow]) -> String {
    let names = ["AVG ↑", "ΔAVG ↑", "NBT ↓", "FWT ↑", "ZS ↑", "ΔZS ↑"];
    let mut best: [Option<f64>; 6] = [None; 6];
    for r in rows.iter().filter(|r| !r.oracle) {
        for (i, v) in r.values.iter().enumerate() {
            if let Some((m, _)) = v {
                let better = |b: f64| if i == 2 { *m < b } else { *m > b };
                if best[i].is_none_or(better) {
                    best[i] = Some(*m);
                }
            }
        }
    }
    let mut s =
        format!("| method | seeds | {} | wall (min) |\n| --- | --- |{}\n", names.join(" | "), " --- |".repeat(7));
    for r in rows {
        let cells: Vec<String> = r
            .values
            .iter()
            .enumerate()
            .map(|(i, v)| match v {
                Some((m, se)) => {
                    // One seed has no standard error: the mean alone, never "± 0.0".
                    let c = if r.seeds > 1 { format!("{} ± {}", pct(*m), pct(*se)) } else { pct(*m) };
                    if !r.oracle && best[i] == Some(*m) {
                        format!("**{c}**")
                    } else {
                        c
                    }
                }
                None => "–".into(),
            })
            .collect();
        let label = if r.oracle { format!("{} (oracle)", r.label) } else { r.label.clone() };
        let wall = r.wall_min.map(|w| format!("{w:.1}")).unwrap_or_else(|| "–".into());
        let _ = writeln!(s, "| {} | {} | {} | {wall} |", label, r.seeds, cells.join(" | "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_bolds_the_best_and_lowest_nbt() {
        let rows = vec![
            MethodRow {
                label: "seqft".into(),
                seeds: 3,
                values: [
                    Some((0.8, 0.01)),
                    Some((0.3, 0.0)),
                    Some((0.02, 0.0)),
                    None,
                    Some((0.5, 0.0)),
                    Some((0.1, 0.0)),
                ],
                wall_min: None,
                oracle: false,
            },
            MethodRow {
                label: "ewc".into(),
                seeds: 3,
                values: [
                    Some((0.7, 0.02)),
                    Some((0.2, 0.0)),
                    Some((0.01, 0.0)),
                    None,
                    Some((0.6, 0.0)),
                    Some((0.2, 0.0)),
                ],
                wall_min: Some(2.5),
                oracle: false,
            },
        ];
        let t = table(&rows);
        assert!(t.contains("**80.0 ± 1.0**"), "{t}");
        assert!(t.contains("**1.0 ± 0.0**"), "NBT: lower is better\n{t}");
        assert!(t.contains("**60.0 ± 0.0**"), "{t}");
        assert!(t.lines().count() == 4, "{t}");
        assert!(t.contains("| **20.0 ± 0.0** | 2.5 |"), "the row's mean wall time in minutes\n{t}");
    }

    #[test]
    fn the_multitask_oracle_is_shown_but_never_the_best() {
        let row = |label: &str, avg: f64, nbt: f64| MethodRow {
            label: label.into(),
            seeds: 3,
            values: [Some((avg, 0.0)), None, Some((nbt, 0.0)), None, None, None],
            wall_min: None,
            oracle: label.contains("multitask"),
        };
        let t = table(&[row("seqft", 0.7, 0.05), row("multitask", 0.9, 0.0), row("camera-multitask", 0.95, 0.0)]);
        assert!(t.contains("| multitask (oracle) | 3 | 90.0 ± 0.0 |"), "shown, not bold\n{t}");
        assert!(t.contains("| camera-multitask (oracle) | 3 | 95.0 ± 0.0 |"), "a variant of the oracle too\n{t}");
        assert!(t.contains("**70.0 ± 0.0**") && t.contains("**5.0 ± 0.0**"), "the best continual method is\n{t}");
    }

    #[test]
    fn runs_not_finished_are_left_out_and_none_finished_is_an_error() {
        let dir = std::env::temp_dir().join(format!("crl-report-going-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = aggregate_report(&[dir.clone()], None).unwrap_err().to_string();
        assert!(e.contains("none of these runs has finished"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn one_seed_shows_its_mean_without_a_standard_error() {
        let one = MethodRow {
            label: "seqft".into(),
            seeds: 1,
            values: [Some((0.7, 0.0)), None, None, None, None, None],
            wall_min: None,
            oracle: false,
        };
        let t = table(&[one]);
        assert!(t.contains("| seqft | 1 | **70.0** | – |"), "{t}");
        assert!(t.trim_end().ends_with("| – | – |"), "no wall time recorded: a dash\n{t}");
        assert!(!t.contains('±'), "{t}");
    }
}
