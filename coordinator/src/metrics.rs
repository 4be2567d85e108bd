//! The success matrix and the paper's metrics (appendix, "Evaluation Metrics").
//!
//! In the paper's 1-based notation, S_{i,j} is the success rate on training task j after
//! training up to task i, S_{0,j} the base model's, and H_{i,h} the same for held-out task h.
//! In the JSON, `S[i-1][j-1]` = S_{i,j} and `S0[j-1]` = S_{0,j}.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `success_matrix.json` (docs/architecture.md, "Run directory").
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SuccessMatrix {
    /// Training tasks in stream order (for multitask: all, trained in one stage).
    pub tasks: Vec<String>,
    /// Held-out tasks.
    pub held_out: Vec<String>,
    /// S_{0,j}: the base policy on each training task.
    #[serde(rename = "S0")]
    pub s0: Vec<f64>,
    /// S_{i,j}: one row per completed stage.
    #[serde(rename = "S")]
    pub s: Vec<Vec<f64>>,
    /// H_{0,h}: the base policy on each held-out task.
    #[serde(rename = "H0")]
    pub h0: Vec<f64>,
    /// H_{i,h}: one row per completed stage.
    #[serde(rename = "H")]
    pub h: Vec<Vec<f64>>,
    /// The metrics of the rows so far.
    pub metrics: Metrics,
    /// What each stage trains, one label per row of `S` (a task, or "all tasks"): how reports,
    /// plots and notebooks name the rows.
    #[serde(default)]
    pub stage_labels: Vec<String>,
    /// The training tasks' rows again on the states GRPO trained on and on the unseen ones;
    /// absent when every evaluated state is a training state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub states: Option<StateSplit>,
}

/// The training tasks' success on two parts of their evaluated initial states: the states
/// GRPO draws its groups from (the first `stage.train_init_states`, "trained states") and the
/// others ("unseen states"), so that success on states trained on and success that carries
/// over to new states of the same task are reported apart.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StateSplit {
    /// Per training task: how many of its evaluated states are training states.
    pub trained_states: Vec<u32>,
    /// Per training task: how many of its evaluated states are not.
    pub unseen_states: Vec<u32>,
    /// S on the training states.
    pub trained: SubMatrix,
    /// S on the unseen states.
    pub unseen: SubMatrix,
}

/// S_{0,j}, S_{i,j} and their metrics on one part of the evaluated states (held-out tasks and
/// ZS are the whole matrix's).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SubMatrix {
    /// S_{0,j} on these states.
    #[serde(rename = "S0")]
    pub s0: Vec<f64>,
    /// S_{i,j} on these states.
    #[serde(rename = "S")]
    pub s: Vec<Vec<f64>>,
    /// AVG, ΔAVG, NBT and FWT on these states (ZS, ΔZS: the held-out tasks').
    pub metrics: Metrics,
}

/// One evaluation's outcome per task: (initial state, success) of each episode.
pub type Outcomes = BTreeMap<String, Vec<(u32, bool)>>;

/// One evaluation's row: success rates per training and held-out task, and the training
/// tasks' rates on their training and unseen states.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// S_{i,j} over every evaluated state.
    pub s: Vec<f64>,
    /// H_{i,h}.
    pub h: Vec<f64>,
    /// Per training task: (training states, rate on them, unseen states, rate on them).
    pub split: Vec<(u32, f64, u32, f64)>,
}

impl Row {
    /// The row of `outcomes`; `pool(task)` is how many of a task's first states training
    /// draws from (states below it are training states).
    pub fn new(train: &[String], held_out: &[String], outcomes: &Outcomes, pool: &dyn Fn(&str) -> u32) -> Row {
        let rate = |v: &[&(u32, bool)]| {
            if v.is_empty() {
                0.0
            } else {
                v.iter().filter(|(_, ok)| *ok).count() as f64 / v.len() as f64
            }
        };
        let all = |t: &String| rate(&outcomes.get(t).map(|v| v.iter().collect::<Vec<_>>()).unwrap_or_default());
        let split = train
            .iter()
            .map(|t| {
                let (seen, unseen): (Vec<_>, Vec<_>) =
                    outcomes.get(t).map(|v| v.iter().partition(|(st, _)| *st < pool(t))).unwrap_or_default();
                (seen.len() as u32, rate(&seen), unseen.len() as u32, rate(&unseen))
            })
            .collect();
        Row { s: train.iter().map(all).collect(), h: held_out.iter().map(all).collect(), split }
    }

    /// Whether every training task has both training and unseen states in this row.
    fn splits(&self) -> bool {
        !self.split.is_empty() && self.split.iter().all(|&(k, _, u, _)| k > 0 && u > 0)
    }
}

/// AVG, ΔAVG, NBT, FWT, ZS, ΔZS. NBT and FWT are undefined (null) with fewer than two
/// stages, and while the stream is not complete.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// AVG = (1/T) Σ_j S_{T,j}  (Eq. AVG).
    #[serde(rename = "AVG")]
    pub avg: Option<f64>,
    /// ΔAVG = AVG − (1/T) Σ_j S_{0,j}.
    #[serde(rename = "dAVG")]
    pub d_avg: Option<f64>,
    /// NBT = (1/(T−1)) Σ_{j<T} (S_{j,j} − S_{T,j})  (Eq. NBT): forgetting, lower is better.
    #[serde(rename = "NBT")]
    pub nbt: Option<f64>,
    /// FWT = (1/(T−1)) Σ_{j≥2} (S_{j−1,j} − S_{0,j})  (Eq. FWT).
    #[serde(rename = "FWT")]
    pub fwt: Option<f64>,
    /// ZS = (1/|H|) Σ_h H_{T,h}  (Eq. ZS).
    #[serde(rename = "ZS")]
    pub zs: Option<f64>,
    /// ΔZS = ZS − (1/|H|) Σ_h H_{0,h}.
    #[serde(rename = "dZS")]
    pub d_zs: Option<f64>,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl SuccessMatrix {
    /// The matrix of the base's evaluation (`row`), before any stage.
    pub fn from_base(tasks: Vec<String>, held_out: Vec<String>, stage_labels: Vec<String>, row: Row) -> Self {
        let states = row.splits().then(|| StateSplit {
            trained_states: row.split.iter().map(|r| r.0).collect(),
            unseen_states: row.split.iter().map(|r| r.2).collect(),
            trained: SubMatrix { s0: row.split.iter().map(|r| r.1).collect(), ..Default::default() },
            unseen: SubMatrix { s0: row.split.iter().map(|r| r.3).collect(), ..Default::default() },
        });
        SuccessMatrix { tasks, held_out, s0: row.s, h0: row.h, stage_labels, states, ..Default::default() }
    }

    /// Appends a stage's row.
    pub fn push(&mut self, row: Row) {
        if let Some(st) = &mut self.states {
            st.trained.s.push(row.split.iter().map(|r| r.1).collect());
            st.unseen.s.push(row.split.iter().map(|r| r.3).collect());
        }
        self.s.push(row.s);
        self.h.push(row.h);
    }

    /// Recomputes the metrics of the whole matrix and of its state split.
    pub fn update_metrics(&mut self, sequential: bool) {
        self.metrics = self.compute(sequential);
        let Some(mut st) = self.states.take() else { return };
        for sub in [&mut st.trained, &mut st.unseen] {
            let part = SuccessMatrix { s0: sub.s0.clone(), s: sub.s.clone(), states: None, ..self.clone() };
            sub.metrics = part.compute(sequential);
        }
        self.states = Some(st);
    }

    /// The metrics of a finished matrix. `sequential` is false for the multitask oracle,
    /// whose single stage trains every task: NBT and FWT are then null.
    pub fn compute(&self, sequential: bool) -> Metrics {
        let Some(last) = self.s.last() else { return Metrics::default() };
        let t = self.tasks.len();
        let avg = mean(last);
        let d_avg = avg.zip(mean(&self.s0)).map(|(a, b)| a - b);
        let zs = self.h.last().and_then(|r| mean(r));
        let d_zs = zs.zip(mean(&self.h0)).map(|(a, b)| a - b);
        // S_{i,j} in 1-based notation.
        let s = |i: usize, j: usize| if i == 0 { self.s0[j - 1] } else { self.s[i - 1][j - 1] };
        let complete = sequential && t >= 2 && self.s.len() == t;
        let nbt = complete.then(|| (1..t).map(|j| s(j, j) - s(t, j)).sum::<f64>() / (t - 1) as f64);
        let fwt = complete.then(|| (2..=t).map(|j| s(j - 1, j) - s(0, j)).sum::<f64>() / (t - 1) as f64);
        Metrics { avg, d_avg, nbt, fwt, zs, d_zs }
    }
}

/// Mean and standard error of the mean over seeds (None where a seed has no value).
pub fn mean_stderr(values: &[Option<f64>]) -> Option<(f64, f64)> {
    let v: Vec<f64> = values.iter().copied().collect::<Option<Vec<_>>>()?;
    let m = mean(&v)?;
    if v.len() < 2 {
        return Some((m, 0.0));
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
    Some((m, (var / v.len() as f64).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    fn matrix() -> SuccessMatrix {
        // T = 3 training tasks, 2 held-out tasks.
        SuccessMatrix {
            tasks: vec!["a".into(), "b".into(), "c".into()],
            held_out: vec!["x".into(), "y".into()],
            s0: vec![0.2, 0.4, 0.1],
            s: vec![vec![0.8, 0.5, 0.2], vec![0.7, 0.9, 0.3], vec![0.6, 0.8, 0.9]],
            h0: vec![0.3, 0.1],
            h: vec![vec![0.3, 0.2], vec![0.4, 0.2], vec![0.5, 0.3]],
            metrics: Metrics::default(),
            stage_labels: vec![],
            states: None,
        }
    }

    #[test]
    fn metrics_match_the_papers_definitions_by_hand() {
        let m = matrix().compute(true);
        // AVG = (0.6 + 0.8 + 0.9) / 3
        assert!(close(m.avg, 2.3 / 3.0));
        // ΔAVG = AVG − (0.2 + 0.4 + 0.1) / 3
        assert!(close(m.d_avg, 2.3 / 3.0 - 0.7 / 3.0));
        // NBT = ((S11 − S31) + (S22 − S32)) / 2 = ((0.8 − 0.6) + (0.9 − 0.8)) / 2 = 0.15
        assert!(close(m.nbt, 0.15));
        // FWT = ((S12 − S02) + (S23 − S03)) / 2 = ((0.5 − 0.4) + (0.3 − 0.1)) / 2 = 0.15
        assert!(close(m.fwt, 0.15));
        // ZS = (0.5 + 0.3) / 2 = 0.4; ΔZS = 0.4 − 0.2 = 0.2
        assert!(close(m.zs, 0.4));
        assert!(close(m.d_zs, 0.2));
    }

    #[test]
    fn one_stage_leaves_nbt_and_fwt_null() {
        let mut m = matrix();
        m.tasks.truncate(1);
        m.s0.truncate(1);
        m.s = vec![vec![0.9]];
        m.h = vec![vec![0.1, 0.2]];
        let r = m.compute(true);
        assert!(close(r.avg, 0.9));
        assert_eq!((r.nbt, r.fwt), (None, None));
        // The multitask oracle: one stage over every task.
        let mut mt = matrix();
        mt.s = vec![vec![0.9, 0.8, 0.7]];
        mt.h = vec![vec![0.4, 0.4]];
        let r = mt.compute(false);
        assert!(close(r.avg, 0.8));
        assert_eq!((r.nbt, r.fwt), (None, None));
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["NBT"].is_null() && json["FWT"].is_null());
    }

    #[test]
    fn a_task_never_learned_counts_as_zero_gain() {
        // Task b never improves over its base and is forgotten by nobody: NBT only sees a.
        let m = SuccessMatrix {
            tasks: vec!["a".into(), "b".into()],
            held_out: vec![],
            s0: vec![0.0, 0.0],
            s: vec![vec![1.0, 0.0], vec![0.5, 0.0]],
            h0: vec![],
            h: vec![vec![], vec![]],
            metrics: Metrics::default(),
            stage_labels: vec![],
            states: None,
        };
        let r = m.compute(true);
        assert!(close(r.avg, 0.25));
        assert!(close(r.nbt, 0.5));
        assert!(close(r.fwt, 0.0));
        assert_eq!(r.zs, None);
    }

    #[test]
    fn an_incomplete_stream_has_no_nbt_yet() {
        let mut m = matrix();
        m.s.truncate(2);
        let r = m.compute(true);
        assert!(close(r.avg, 1.9 / 3.0));
        assert_eq!(r.nbt, None);
    }

    #[test]
    fn schema_uses_the_design_names() {
        let v = serde_json::to_value(matrix()).unwrap();
        for k in ["tasks", "held_out", "S0", "S", "H0", "H", "metrics"] {
            assert!(v.get(k).is_some(), "{k}");
        }
    }

    /// Outcomes of `n` states per task, state k succeeding where `ok(task, k)`.
    fn outcomes(tasks: &[&str], n: u32, ok: impl Fn(&str, u32) -> bool) -> Outcomes {
        tasks.iter().map(|t| (t.to_string(), (0..n).map(|k| (k, ok(t, k))).collect())).collect()
    }

    #[test]
    fn a_row_splits_success_on_training_states_from_unseen_states() {
        let (train, held) = (vec!["a".to_string(), "b".to_string()], vec!["h".to_string()]);
        // a: the 4 training states solved, 2 of the 12 unseen; b: none of either.
        let o = outcomes(&["a", "b", "h"], 16, |t, k| t == "a" && (k < 4 || k == 9 || k == 15));
        let row = Row::new(&train, &held, &o, &|_| 4);
        assert_eq!(row.s, vec![6.0 / 16.0, 0.0]);
        assert_eq!(row.h, vec![0.0]);
        assert_eq!(row.split, vec![(4, 1.0, 12, 2.0 / 12.0), (4, 0.0, 12, 0.0)]);
        // Every state a training state: no unseen states, no split in the matrix.
        let all = Row::new(&train, &held, &o, &|_| 16);
        assert!(SuccessMatrix::from_base(train.clone(), held.clone(), vec![], all).states.is_none());
    }

    #[test]
    fn the_split_matrices_have_their_own_metrics() {
        let (train, held) = (vec!["a".to_string(), "b".to_string()], vec!["h".to_string()]);
        let pool = |_: &str| 4;
        // Base: nothing solved. Stage 1 learns a on every state; stage 2 learns b on its
        // training states only and forgets a's unseen states.
        let base = outcomes(&["a", "b", "h"], 8, |_, _| false);
        let s1 = outcomes(&["a", "b", "h"], 8, |t, _| t == "a");
        let s2 = outcomes(&["a", "b", "h"], 8, |t, k| (t == "a" || t == "b") && k < 4);
        let mut m =
            SuccessMatrix::from_base(train.clone(), held.clone(), vec![], Row::new(&train, &held, &base, &pool));
        m.push(Row::new(&train, &held, &s1, &pool));
        m.push(Row::new(&train, &held, &s2, &pool));
        m.update_metrics(true);
        let st = m.states.as_ref().unwrap();
        assert_eq!((st.trained_states.clone(), st.unseen_states.clone()), (vec![4, 4], vec![4, 4]));
        assert_eq!(st.trained.s, vec![vec![1.0, 0.0], vec![1.0, 1.0]]);
        assert_eq!(st.unseen.s, vec![vec![1.0, 0.0], vec![0.0, 0.0]]);
        // NBT = S_{1,1} − S_{2,1}: 0 on the training states, 1 on the unseen ones, 0.5 on all.
        assert!(close(st.trained.metrics.nbt, 0.0));
        assert!(close(st.unseen.metrics.nbt, 1.0));
        assert!(close(m.metrics.nbt, 0.5));
        assert!(close(st.trained.metrics.avg, 1.0) && close(st.unseen.metrics.avg, 0.0));
        // The split survives the round trip through success_matrix.json.
        let back: SuccessMatrix = serde_json::from_str(&serde_json::to_string(&m).unwrap()).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn seeds_aggregate_to_mean_and_standard_error() {
        let (m, se) = mean_stderr(&[Some(0.2), Some(0.4), Some(0.6)]).unwrap();
        assert!((m - 0.4).abs() < 1e-12);
        // sample sd = 0.2, se = 0.2 / √3
        assert!((se - 0.2 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(mean_stderr(&[Some(1.0), None]), None);
        assert_eq!(mean_stderr(&[Some(0.5)]), Some((0.5, 0.0)));
        // Two seeds already have a standard error: |a − b| / 2.
        let (m, se) = mean_stderr(&[Some(0.2), Some(0.4)]).unwrap();
        assert!((m - 0.3).abs() < 1e-12 && (se - 0.1).abs() < 1e-12, "{m} ± {se}");
    }
}
