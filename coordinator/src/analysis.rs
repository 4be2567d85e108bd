//! The figures of `coordinator analyze` read back from each run's `analysis.json` (written by
//! `crl.analysis`), grouped by row: the paper's Table 4. Per run, of the final update ΔW: the
//! layers' mean effective rank and its standard deviation across layers, the mean nuclear
//! norm ‖ΔW‖* and ‖ΔW‖* / ‖W0‖*, the mean Fisher energy E_F of the tasks' gradients (Sec.
//! Analysis: E_F(g) = gᵀFg / gᵀg, F the pre-training tasks' diagonal Fisher normalised by its
//! maximum), and the run's NBT beside them, as the paper's Table 4 puts it.

use crate::metrics::mean_stderr;
use crate::report::load_run;
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One run's analysis.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Analysis {
    /// What was trained: "LoRA rank 32", "full fine-tuning", …
    pub mode: String,
    /// Mean over layers of ΔW's effective rank.
    pub effective_rank_mean: Option<f64>,
    /// Its standard deviation across layers: the paper's sign of an uneven update.
    pub effective_rank_std: Option<f64>,
    /// Mean over layers of ‖ΔW‖*.
    pub nuclear_norm_mean: Option<f64>,
    /// Mean over layers of ‖ΔW‖* / ‖W0‖*.
    pub nuclear_norm_rel_mean: Option<f64>,
    /// Mean over the tasks of E_F.
    pub fisher_energy: Option<f64>,
    /// The run's NBT (fraction of success).
    pub nbt: Option<f64>,
}

impl Analysis {
    /// Reads `dir/analysis.json` and the run's NBT, with the run's row label; a missing file
    /// names the command that writes it.
    pub fn load(dir: &Path) -> Result<(String, Analysis)> {
        let text = std::fs::read_to_string(dir.join("analysis.json")).with_context(|| {
            format!("{}/analysis.json (run `coordinator analyze {}`)", dir.display(), dir.display())
        })?;
        let a: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}/analysis.json is not JSON", dir.display()))?;
        let (m, cfg, _) = load_run(dir)?;
        let g = &a["geometry"];
        let analysis = Analysis {
            mode: a["mode"].as_str().unwrap_or("?").to_string(),
            effective_rank_mean: g["effective_rank_mean"].as_f64(),
            effective_rank_std: g["effective_rank_std"].as_f64(),
            nuclear_norm_mean: g["nuclear_norm_mean"].as_f64(),
            nuclear_norm_rel_mean: g["nuclear_norm_rel_mean"].as_f64(),
            fisher_energy: a["fisher_energy"]["mean"].as_f64(),
            nbt: m.metrics.nbt,
        };
        Ok((cfg.run.label(), analysis))
    }
}

/// The analyses of `dirs` by row label (every directory must have been analysed).
pub fn by_row(dirs: &[PathBuf]) -> Result<BTreeMap<String, Vec<Analysis>>> {
    let mut by: BTreeMap<String, Vec<Analysis>> = BTreeMap::new();
    for d in dirs {
        let (label, a) = Analysis::load(d)?;
        by.entry(label).or_default().push(a);
    }
    Ok(by)
}

/// The Table 4 of `rows`: each figure mean ± s.e. over the row's seeds, NBT in points.
pub fn table(rows: &BTreeMap<String, Vec<Analysis>>) -> String {
    let mut s = String::from(
        "| method | seeds | update | effective rank (mean) | effective rank (std across layers) | nuclear norm | \
         nuclear norm / ‖W0‖* | Fisher energy | NBT |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (label, runs) in rows {
        let cell = |f: fn(&Analysis) -> Option<f64>, scale: f64, digits: usize| match mean_stderr(
            &runs.iter().map(f).collect::<Vec<_>>(),
        ) {
            Some((m, se)) if runs.len() > 1 => format!("{:.digits$} ± {:.digits$}", scale * m, scale * se),
            Some((m, _)) => format!("{:.digits$}", scale * m),
            None => "–".into(),
        };
        let _ = writeln!(
            s,
            "| {label} | {} | {} | {} | {} | {} | {} | {} | {} |",
            runs.len(),
            runs[0].mode,
            cell(|a| a.effective_rank_mean, 1.0, 2),
            cell(|a| a.effective_rank_std, 1.0, 2),
            cell(|a| a.nuclear_norm_mean, 1.0, 3),
            cell(|a| a.nuclear_norm_rel_mean, 1.0, 3),
            cell(|a| a.fisher_energy, 1.0, 3),
            cell(|a| a.nbt, 100.0, 1),
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a(er_std: f64, fisher: f64, nbt: Option<f64>) -> Analysis {
        Analysis {
            mode: "LoRA rank 32".into(),
            effective_rank_mean: Some(16.0),
            effective_rank_std: Some(er_std),
            nuclear_norm_mean: Some(2.0),
            nuclear_norm_rel_mean: Some(0.1),
            fisher_energy: Some(fisher),
            nbt,
        }
    }

    #[test]
    fn the_table_gives_each_row_over_its_seeds_with_its_nbt_in_points() {
        let rows = BTreeMap::from([
            ("seqft".to_string(), vec![a(3.0, 0.10, Some(0.01)), a(5.0, 0.14, Some(0.03))]),
            ("sft".to_string(), vec![a(4.0, 0.2, None)]),
        ]);
        let t = table(&rows);
        assert!(t.contains("| seqft | 2 | LoRA rank 32 | 16.00 ± 0.00 | 4.00 ± 1.00 | 2.000 ± 0.000 | 0.100 ± 0.000 | 0.120 ± 0.020 | 2.0 ± 1.0 |"), "{t}");
        assert!(t.contains("| sft | 1 | LoRA rank 32 | 16.00 | 4.00 | 2.000 | 0.100 | 0.200 | – |"), "{t}");
    }

    #[test]
    fn a_run_not_analysed_names_the_command_that_analyses_it() {
        let dir = std::env::temp_dir().join(format!("crl-analysis-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = format!("{:#}", Analysis::load(&dir).unwrap_err());
        assert!(e.contains("analysis.json") && e.contains("coordinator analyze"), "{e}");
        std::fs::write(dir.join("analysis.json"), "{ not json").unwrap();
        let e = format!("{:#}", Analysis::load(&dir).unwrap_err());
        assert!(e.contains("is not JSON"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
