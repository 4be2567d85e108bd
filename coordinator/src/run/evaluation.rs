//! A stage's evaluation: every task on its fixed initial states, counted into the stage's
//! row of the success matrix (every state, the states trained on, the unseen ones), which is
//! saved, streamed on the metrics topics and shown.

use super::{work_plan, Run, UNHEARD_GRACE};
use crate::metrics::{Outcomes, Row};
use crate::progress;
use anyhow::Result;
use proto::config::Method;
use proto::msg::{EvalResult, WorkKind};
use std::time::{Duration, Instant};
use zenoh::Wait;

impl Run {
    /// Evaluates every training and held-out task on its fixed initial states.
    pub(super) async fn evaluate(&mut self, stage: u32) -> Result<Row> {
        // The learner's answer to EndStage (0 for the base): the adapter the stage ended on.
        let version = self.ledger().learner_version();
        let tasks: Vec<String> = self.plan.train.iter().chain(self.plan.held_out.iter()).cloned().collect();
        self.ledger().begin_phase();
        let (cfg, plan, epoch) = (self.cfg.clone(), self.plan.clone(), self.state.epoch);
        let items = work_plan::evaluation(&cfg, &plan, epoch, stage, version, &mut |n| self.next_ids(n))?;
        let expected = self.ledger().open_evaluation(stage, version, items);
        let total: usize = expected.values().map(Vec::len).sum();
        let started = Instant::now();
        let mut looked = Instant::now();
        loop {
            self.check_processes()?;
            self.check_actors()?;
            self.interrupted()?;
            let got = {
                let ledger = self.ledger();
                expected.values().flatten().filter(|&&id| ledger.result(id).is_some()).count()
            };
            if got == total {
                break;
            }
            if looked.elapsed() > UNHEARD_GRACE {
                self.ledger().requeue_unheard(UNHEARD_GRACE, &|ledger, item| {
                    item.kind != WorkKind::Eval || item.episodes.iter().all(|e| ledger.result(e.episode_id).is_some())
                });
                looked = Instant::now();
            }
            let eta = progress::eta(started.elapsed(), got as u64, total as u64);
            self.status("eval", stage, "all tasks", got as u64, total as u64);
            self.progress.show_eval(stage, got, total, &self.service.ledger.lock().unwrap(), eta);
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut ledger = self.ledger();
        let outcomes: Outcomes = expected
            .iter()
            .map(|(t, ids)| {
                let got = ids.iter().filter_map(|&id| ledger.result(id));
                (t.clone(), got.map(|r| (r.init_state, r.success)).collect())
            })
            .collect();
        let row =
            Row::new(&self.plan.train, &self.plan.held_out, &outcomes, &|t| work_plan::training_pool(&cfg, &plan, t));
        let counted: Vec<&EvalResult> =
            tasks.iter().flat_map(|t| &expected[t]).filter_map(|&id| ledger.result(id)).collect();
        self.dir.save_evaluation(stage, &counted)?;
        // The stage's results are in its row now: a late duplicate of one is refused.
        ledger.close_evaluation();
        Ok(row)
    }

    /// Records stage `stage`'s row: matrix file, metrics stream, state.
    pub(super) fn record_row(&mut self, stage: u32) -> Result<()> {
        let sequential = self.cfg.run.method != Method::Multitask;
        self.state.matrix.update_metrics(sequential);
        let m = &self.state.matrix;
        self.dir.save_matrix(m)?;
        let (row, held) =
            if stage == 0 { (&m.s0, &m.h0) } else { (&m.s[stage as usize - 1], &m.h[stage as usize - 1]) };
        let mut event = serde_json::json!({
            "event": "row", "stage": stage, "tasks": m.tasks, "held_out": m.held_out,
            "success": row, "held_out_success": held, "metrics": m.metrics, "time_ms": runtime::now_ms(),
        });
        if let Some(st) = &m.states {
            let at = |sub: &crate::metrics::SubMatrix| {
                if stage == 0 {
                    sub.s0.clone()
                } else {
                    sub.s[stage as usize - 1].clone()
                }
            };
            event["trained_states_success"] = serde_json::json!(at(&st.trained));
            event["unseen_states_success"] = serde_json::json!(at(&st.unseen));
            event["trained_states_metrics"] = serde_json::json!(st.trained.metrics);
            event["unseen_states_metrics"] = serde_json::json!(st.unseen.metrics);
        }
        self.metrics.append(&event);
        let _ = self.session.put(self.keys.metrics(proto::keys::METRICS_ROW), event.to_string()).wait();
        let _ = self.session.put(self.keys.metrics(proto::keys::METRICS_MATRIX), serde_json::to_string(m)?).wait();
        self.progress.row(stage, row, held);
        self.state.wall_s = self.wall_before + self.began.elapsed().as_secs_f64();
        self.dir.save_state(&self.state)
    }
}
