//! `report.md` and the plots of a run, and the seeds-aggregated table of `coordinator report`
//! (shaped like the paper's Table 1). Plots are drawn by `crl.plots` (matplotlib) in the
//! project venv.

use crate::metrics::{mean_stderr, Metrics, SuccessMatrix};
use anyhow::{bail, Context, Result};
use proto::config::RunConfig;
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
    let mt = &m.metrics;
    let _ = writeln!(s, "| AVG | ΔAVG | NBT | FWT | ZS | ΔZS |\n| --- | --- | --- | --- | --- | --- |");
    let _ = writeln!(
        s,
        "| {} | {} | {} | {} | {} | {} |\n",
        opt(mt.avg),
        opt(mt.d_avg),
        opt(mt.nbt),
        opt(mt.fwt),
        opt(mt.zs),
        opt(mt.d_zs)
    );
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
    let _ = writeln!(s, "\n![success matrix](plots/success_matrix.png)\n\n![retention](plots/retention.png)\n");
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

/// `coordinator report RUNS... [--out DIR]`: the seeds-aggregated table, printed, and with
/// `out` also written to `DIR/report.md` with the plots.
pub fn aggregate_report(runs: &[PathBuf], out: Option<&Path>) -> Result<String> {
    let table = table(&aggregate(runs)?);
    let Some(out) = out else { return Ok(table) };
    std::fs::create_dir_all(out.join("plots"))?;
    std::fs::write(
        out.join("report.md"),
        format!("# crl study\n\nMean ± standard error over seeds (success, %; a row of one seed shows its mean alone).\n\n{table}\n![success matrices](plots/success_matrix.png)\n\n![retention](plots/retention.png)\n"),
    )?;
    plots(runs, Some(out))?;
    Ok(format!("{table}\nreport: {}", out.join("report.md").display()))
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
}

/// Groups runs by method and aggregates their metrics: the paper's Table 1 shape.
pub fn aggregate(dirs: &[PathBuf]) -> Result<Vec<MethodRow>> {
    let mut by: std::collections::BTreeMap<String, Vec<Metrics>> = Default::default();
    for d in dirs {
        let m: SuccessMatrix = serde_json::from_str(
            &std::fs::read_to_string(d.join("success_matrix.json"))
                .with_context(|| format!("{}/success_matrix.json", d.display()))?,
        )?;
        let cfg = RunConfig::load(&d.join("config.toml"), &[])?;
        by.entry(cfg.run.label()).or_default().push(m.metrics);
    }
    Ok(by
        .into_iter()
        .map(|(label, ms)| {
            let pick = |f: fn(&Metrics) -> Option<f64>| mean_stderr(&ms.iter().map(f).collect::<Vec<_>>());
            MethodRow {
                label,
                seeds: ms.len(),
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

/// The row of the multitask oracle (every task at once, no stream): the paper's upper bound,
/// which its tables leave out of "best".
pub const ORACLE: &str = "multitask";

/// The aggregated table in markdown, best per column in bold (lowest NBT, highest others)
/// among the continual methods: the multitask oracle is shown, marked, but never bolded.
pub fn table(rows: &[MethodRow]) -> String {
    let names = ["AVG ↑", "ΔAVG ↑", "NBT ↓", "FWT ↑", "ZS ↑", "ΔZS ↑"];
    let mut best: [Option<f64>; 6] = [None; 6];
    for r in rows.iter().filter(|r| r.label != ORACLE) {
        for (i, v) in r.values.iter().enumerate() {
            if let Some((m, _)) = v {
                let better = |b: f64| if i == 2 { *m < b } else { *m > b };
                if best[i].is_none_or(better) {
                    best[i] = Some(*m);
                }
            }
        }
    }
    let mut s = format!("| method | seeds | {} |\n| --- | --- |{}\n", names.join(" | "), " --- |".repeat(6));
    for r in rows {
        let cells: Vec<String> = r
            .values
            .iter()
            .enumerate()
            .map(|(i, v)| match v {
                Some((m, se)) => {
                    // One seed has no standard error: the mean alone, never "± 0.0".
                    let c = if r.seeds > 1 { format!("{} ± {}", pct(*m), pct(*se)) } else { pct(*m) };
                    if r.label != ORACLE && best[i] == Some(*m) {
                        format!("**{c}**")
                    } else {
                        c
                    }
                }
                None => "–".into(),
            })
            .collect();
        let label = if r.label == ORACLE { format!("{ORACLE} (oracle)") } else { r.label.clone() };
        let _ = writeln!(s, "| {} | {} | {} |", label, r.seeds, cells.join(" | "));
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
            },
        ];
        let t = table(&rows);
        assert!(t.contains("**80.0 ± 1.0**"), "{t}");
        assert!(t.contains("**1.0 ± 0.0**"), "NBT: lower is better\n{t}");
        assert!(t.contains("**60.0 ± 0.0**"), "{t}");
        assert!(t.lines().count() == 4, "{t}");
    }

    #[test]
    fn the_multitask_oracle_is_shown_but_never_the_best() {
        let row = |label: &str, avg: f64, nbt: f64| MethodRow {
            label: label.into(),
            seeds: 3,
            values: [Some((avg, 0.0)), None, Some((nbt, 0.0)), None, None, None],
        };
        let t = table(&[row("seqft", 0.7, 0.05), row(ORACLE, 0.9, 0.0)]);
        assert!(t.contains("| multitask (oracle) | 3 | 90.0 ± 0.0 |"), "shown, not bold\n{t}");
        assert!(t.contains("**70.0 ± 0.0**") && t.contains("**5.0 ± 0.0**"), "the best continual method is\n{t}");
    }

    #[test]
    fn one_seed_shows_its_mean_without_a_standard_error() {
        let one =
            MethodRow { label: "seqft".into(), seeds: 1, values: [Some((0.7, 0.0)), None, None, None, None, None] };
        let t = table(&[one]);
        assert!(t.contains("| seqft | 1 | **70.0** | – |"), "{t}");
        assert!(!t.contains('±'), "{t}");
    }
}
