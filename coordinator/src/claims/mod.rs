//! `coordinator claims`: `docs/claims.md`, each of the paper's findings against crl's runs of
//! the paper study files (`configs/study/paper-*.toml`, recorded in `results/{study}/`): the
//! paper's figure, crl's (mean ± s.e. over seeds, the run directories), and whether it holds
//! on tabletop. Nothing in the table is typed by hand: a claim whose runs are missing says so.
//!
//! [`verdict`] judges each figure against its claim's bound: its 95 % interval inside the
//! bound is "yes", outside "no", straddling it "cannot tell at this resolution", counting
//! every look at a row whose seeds were added after looking. Fewer than three seeds is always
//! "cannot tell".

mod by_task;
mod list;
mod verdict;

use crate::analysis::{self, Analysis};
use crate::metrics::{mean_stderr, SuccessMatrix};
use crate::report::{aggregate, load_run, MethodRow, States};
use crate::state::RunState;
use anyhow::Result;
use list::CLAIMS;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use verdict::{above, below, figure, Figure, Verdict};

/// Metric columns of a [`MethodRow`].
const AVG: usize = 0;
const D_AVG: usize = 1;
const NBT: usize = 2;
const D_ZS: usize = 5;

/// How many points (of 100) a claim of "about the same" allows: the paper's "< 5 %" gap.
const CLOSE: f64 = 0.05;

/// The finished runs of one study, by row label, on every state and on unseen states.
#[derive(Default)]
struct Study {
    /// Row label → aggregate on every evaluated state.
    all: BTreeMap<String, MethodRow>,
    /// Row label → aggregate on unseen states.
    unseen: BTreeMap<String, MethodRow>,
    /// Row label → aggregate on states neither GRPO nor the base's demonstrations started from.
    never_seen: BTreeMap<String, MethodRow>,
    /// Row label → each seed's success matrix.
    matrices: BTreeMap<String, Vec<SuccessMatrix>>,
    /// Row label → each analysed seed's `coordinator analyze` figures.
    analyses: BTreeMap<String, Vec<Analysis>>,
    /// Run directories.
    dirs: Vec<PathBuf>,
    /// Their wall time in minutes, summed.
    wall_min: f64,
}

/// Every paper study's finished runs under `root`.
struct Runs {
    studies: BTreeMap<String, Study>,
}

impl Runs {
    /// Reads `root/paper-*/*/` (finished runs only).
    fn load(root: &Path) -> Result<Runs> {
        let mut studies = BTreeMap::new();
        let Ok(entries) = std::fs::read_dir(root) else { return Ok(Runs { studies }) };
        let mut names: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        names.sort();
        for dir in
            names.into_iter().filter(|d| d.file_name().is_some_and(|n| n.to_string_lossy().starts_with("paper-")))
        {
            let mut dirs: Vec<PathBuf> = std::fs::read_dir(&dir)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|d| RunState::is_finished(d))
                .collect();
            dirs.sort();
            if dirs.is_empty() {
                continue;
            }
            let (mut matrices, mut wall_min) = (BTreeMap::<String, Vec<SuccessMatrix>>::new(), 0.0);
            for d in &dirs {
                let (m, cfg, wall) = load_run(d)?;
                matrices.entry(cfg.run.label()).or_default().push(m);
                wall_min += wall.unwrap_or(0.0) / 60.0;
            }
            let by = |s| -> Result<BTreeMap<String, MethodRow>> {
                Ok(aggregate(&dirs, s)?.into_iter().map(|r| (r.label.clone(), r)).collect())
            };
            let analysed: Vec<PathBuf> = dirs.iter().filter(|d| d.join("analysis.json").exists()).cloned().collect();
            let name = dir.file_name().unwrap().to_string_lossy().to_string();
            let all = by(States::All)?;
            for (label, row) in &all {
                verdict::looks(&name, label, row.seeds).map_err(anyhow::Error::msg)?;
            }
            let study = Study {
                all,
                unseen: by(States::Unseen)?,
                never_seen: by(States::NeverSeen)?,
                matrices,
                analyses: analysis::by_row(&analysed)?,
                wall_min,
                dirs: dirs.clone(),
            };
            studies.insert(name, study);
        }
        Ok(Runs { studies })
    }

    /// Metric `col` of row `label` of `study` on every state: (mean, s.e., seeds), its
    /// verdict counting every look at its seeds.
    fn get(&self, study: &str, label: &str, col: usize) -> Option<Figure> {
        looked(study, label, figure(self.studies.get(study)?.all.get(label)?, col)?)
    }

    /// The same on unseen states.
    fn unseen(&self, study: &str, label: &str, col: usize) -> Option<Figure> {
        looked(study, label, figure(self.studies.get(study)?.unseen.get(label)?, col)?)
    }

    /// The same on states neither GRPO nor the base's demonstrations started from.
    fn never_seen(&self, study: &str, label: &str, col: usize) -> Option<Figure> {
        looked(study, label, figure(self.studies.get(study)?.never_seen.get(label)?, col)?)
    }

    /// A `coordinator analyze` figure of row `label` of `study`, over its analysed seeds (as
    /// it is: not in points).
    fn analysed(&self, study: &str, label: &str, f: fn(&Analysis) -> Option<f64>) -> Option<Figure> {
        let runs = self.studies.get(study)?.analyses.get(label)?;
        let (mean, se) = mean_stderr(&runs.iter().map(f).collect::<Vec<_>>())?;
        looked(study, label, Figure { mean, se, seeds: runs.len(), scale: 1.0, looks: 1, awaiting: None })
    }
}

/// `f` of row `label` of `study`, counting the looks [`verdict::LOOKS`] lists at its seeds
/// (every recorded row's count is checked against them when the runs are loaded).
fn looked(study: &str, label: &str, f: Figure) -> Option<Figure> {
    Some(f.looked(verdict::looks(study, label, f.seeds).ok()?))
}

/// The claims table and the hyperparameters it was run with, from the runs under `root`.
pub fn markdown(root: &Path) -> Result<String> {
    let runs = Runs::load(root)?;
    let mut s = String::from(
        "# The paper's findings on tabletop\n\nGenerated by `target/release/coordinator claims` from the runs of \
         `configs/study/paper-*.toml` (do not edit by hand). Each figure is the mean ± standard error over \
         seeds of the runs' metrics in points of success (each task evaluated on 64 initial states, 16 of \
         them trained on); a verdict compares the 95 % interval (Student's t over the seeds) with the \
         claim's bound. A row given more seeds than its study file's three, after a look at fewer, is \
         judged at every look it had (Bonferroni: each of k looks at 2.5 %/k one-sided).\n\n| claim | the paper | crl on tabletop | holds on tabletop? |\n| --- | --- | --- | --- |\n",
    );
    for c in CLAIMS {
        let (fig, v) = (c.check)(&runs);
        let _ = writeln!(s, "| {} | {} | {} | {} |", c.claim, c.paper, fig, v.text());
    }
    let _ = writeln!(
        s,
        "\n## The runs\n\n| study | runs | wall time on 2 cores (min) | directories |\n| --- | --- | --- | --- |"
    );
    for (name, st) in &runs.studies {
        let _ = writeln!(
            s,
            "| `configs/study/{name}.toml` | {} | {:.0} | `{}` |",
            st.dirs.len(),
            st.wall_min,
            root.join(name).display()
        );
    }
    if runs.studies.is_empty() {
        let _ = writeln!(s, "| (none yet) | 0 | 0 | `{}` |", root.display());
    }
    s.push_str(&by_task::section(&runs));
    s.push_str(&updates(&runs));
    s.push_str(HYPERPARAMETERS);
    Ok(s)
}

/// The paper's Table 4 for every study whose runs were analysed (none when none was).
fn updates(runs: &Runs) -> String {
    let mut s = String::new();
    for (name, st) in runs.studies.iter().filter(|(_, st)| !st.analyses.is_empty()) {
        let _ = write!(
            s,
            "
`{name}`:

{}",
            analysis::table(&st.analyses)
        );
    }
    if s.is_empty() {
        return s;
    }
    format!(
        "
## The updates (the paper's Table 4)

`coordinator analyze` on each run's final update ΔW (mean ± s.e. \
         over the analysed seeds): effective rank of each layer's ΔW, its mean and its spread across layers, the \
         mean nuclear norm, absolute and relative to W0's, the tasks' Fisher energy E_F, and the run's NBT in \
         points. The paper's, for OpenVLA-OFT on LIBERO spatial (effective rank mean / std / nuclear norm / \
         NBT): LoRA rank 32 27.5 / 5.7 / 0.48 / 0.3, full fine-tuning 324.7 / 465.0 / 4.31 / 40.9, LoRA rank \
         512 303.4 / 89.3 / 0.42 / 0.6; E_F 0.02, and 0.16 for its small policy.\n{s}"
    )
}

/// What the paper's GRPO settings mean and what crl runs (docs/paper-hyperparameters.md has
/// the sources line by line).
const HYPERPARAMETERS: &str = "
## Hyperparameters

What the paper's Table \"Hyperparameters for RL post-training\" means, read from the paper, from \
RLinf's LIBERO GRPO configs for OpenVLA-OFT and from the paper's own code (sources and quotes: \
`docs/paper-hyperparameters.md`), and what crl's configs say:

| the paper says | what it means (RLinf, the paper's code) | `configs/paper/*.toml` | the tabletop studies |
| --- | --- | --- | --- |
| rollout epochs 16 | rollout passes per update: 16 × 64 envs = 1024 episodes = 128 groups of 8 per update; not passes over a batch (one pass, no update-epoch loop) | `grpo.groups_per_update = 128`, `grpo.epochs = 1` | 8 groups per update, 2 passes (`configs/quickstart.toml`: a 0.86 M policy and 384 episodes per task) |
| global batch size 8192 | decisions per optimiser step: each 1024-episode batch is cut into 8 steps | `grpo.minibatches = 8` | minibatches of 256 decisions |
| (not in the paper) training temperature | rollouts and their log-probabilities at T = 1.6 | `grpo.temperature = 1.6` | T = 0.3: this small policy's token distributions are wide, at T = 1 its rollouts leave the greedy path that is evaluated |
| (not in the paper) evaluation | sampled at T = 1.6, ≥ 320 episodes per task with replacement | greedy, every state once (`stage.eval_init_states = 50`) | greedy, 64 states per task |
| learning rate 2e-5 | AdamW, for a 7 B model | `grpo.lr = 2e-5` | 1e-3 (a policy 8,000× smaller; 2e-3 collapsed once) |
";

#[cfg(test)]
mod tests {
    use super::*;

    /// A recorded row: `avg` and `nbt` as fractions, over three seeds.
    fn row(label: &str, avg: f64, nbt: f64) -> (String, MethodRow) {
        let mut values = [None; 6];
        (values[AVG], values[NBT]) = (Some((avg, 0.002)), Some((nbt, 0.002)));
        (label.into(), MethodRow { label: label.into(), seeds: 3, values, wall_min: None, oracle: false })
    }

    /// Three analysed seeds of a row with these effective-rank spreads and Fisher energies.
    fn analysed(er_std: [f64; 3], fisher: [f64; 3]) -> Vec<Analysis> {
        (0..3)
            .map(|i| Analysis {
                mode: "m".into(),
                effective_rank_std: Some(er_std[i]),
                nuclear_norm_mean: Some(1.0 + i as f64),
                fisher_energy: Some(fisher[i]),
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn the_update_claims_compare_the_best_full_fine_tuning_and_the_small_policy_with_lora() {
        let claim = |runs: &Runs, starts: &str| {
            let c = CLAIMS.iter().find(|c| c.claim.starts_with(starts)).unwrap();
            (c.check)(runs)
        };
        let mut st = Study::default();
        st.all.extend([row("seqft", 0.6, 0.0), row("full-ft-lr1e-4", 0.2, 0.4), row("full-ft-lr3e-5", 0.5, 0.1)]);
        st.analyses.insert("seqft".into(), analysed([3.0, 4.0, 5.0], [0.10, 0.11, 0.12]));
        // full-ft-lr3e-5 has the best AVG: its spread is compared, not lr1e-4's.
        st.analyses.insert("full-ft-lr3e-5".into(), analysed([30.0, 40.0, 50.0], [0.1, 0.1, 0.1]));
        st.analyses.insert("full-ft-lr1e-4".into(), analysed([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]));
        st.analyses.insert("small-policy".into(), analysed([3.0, 3.0, 3.0], [0.30, 0.31, 0.29]));
        let mut runs = Runs { studies: BTreeMap::from([("paper-table3".to_string(), st)]) };

        // One rate short: the best of two is not the claim's.
        let (_, v) = claim(&runs, "Without LoRA the update is uneven");
        assert!(matches!(v, Verdict::NotRun(ref w) if w.contains("--rows full-ft-lr1e-5")), "{v:?}");
        runs.studies.get_mut("paper-table3").unwrap().all.extend([row("full-ft-lr1e-5", 0.1, 0.5)]);
        let (text, v) = claim(&runs, "Without LoRA the update is uneven");
        assert_eq!(v, Verdict::Yes, "{text}");
        assert!(
            text.starts_with("effective rank std full-ft-lr3e-5 40.000 ± 5.774 (3 seeds) vs seqft 4.000"),
            "{text}"
        );
        // Equal nuclear norms (1, 2, 3 in both): no difference to tell.
        let (text, v) = claim(&runs, "… and larger: its nuclear norm");
        assert!(matches!(v, Verdict::CannotTell(ref w) if w.contains("spans 0.000")), "{text}: {v:?}");
        let (text, v) = claim(&runs, "The small policy's task gradients");
        assert_eq!(v, Verdict::Yes, "{text}");
        assert!(text.contains("E_F small-policy 0.300 ± 0.006 (3 seeds) vs seqft 0.110 ± 0.006"), "{text}");
        // The section shows each analysed row with its NBT.
        let md = updates(&runs);
        assert!(md.contains("## The updates (the paper's Table 4)") && md.contains("`paper-table3`:"), "{md}");
        assert!(md.contains("| small-policy | 3 | m |"), "{md}");
        // Without the small policy's analysis the claim names the row to run.
        runs.studies.get_mut("paper-table3").unwrap().analyses.remove("small-policy");
        let (_, v) = claim(&runs, "The small policy's task gradients");
        assert!(matches!(v, Verdict::NotRun(ref w) if w.contains("--rows small-policy")), "{v:?}");
    }

    #[test]
    fn a_method_short_of_three_seeds_is_shown_but_not_ranked_best() {
        let mut st = Study::default();
        st.all.extend([row("seqft", 0.60, 0.0), row("der", 0.62, 0.0), row("slca", 0.70, 0.0)]);
        st.all.get_mut("slca").unwrap().seeds = 1;
        let runs = Runs { studies: BTreeMap::from([("paper-table1".to_string(), st)]) };
        let c = CLAIMS.iter().find(|c| c.claim.starts_with("No continual-learning method")).unwrap();
        let (text, v) = (c.check)(&runs);
        assert!(
            text.starts_with("best other: der 62.0 ± 0.2 (3 seeds); its lead 2.0 ± 0.3 (3 seeds) (of 1 method run)"),
            "{text}"
        );
        assert!(text.contains("slca not counted yet: AVG 70.0 ± 0.2 (1 seed)"), "{text}");
        assert_eq!(v, Verdict::Yes, "{text}");
    }

    #[test]
    fn without_runs_every_claim_says_which_command_would_answer_it() {
        let dir = std::env::temp_dir().join(format!("crl-claims-{}", std::process::id()));
        let md = markdown(&dir).unwrap();
        assert_eq!(md.matches("not run yet").count(), CLAIMS.len(), "{md}");
        assert!(
            md.contains("`coordinator study configs/study/paper-table1.toml --rows seqft --record results`"),
            "{md}"
        );
        assert!(!md.contains("**yes**") && !md.contains("**no**"), "{md}");
    }
}
