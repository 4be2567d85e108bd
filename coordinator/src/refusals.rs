//! What the coordinator refused, or had to do again, counted: each count is in the `status`
//! message and says that something on the network is wrong (a forged frame, a stale peer, a
//! lost result) without stopping the run.

use serde::Serialize;

/// The counts, by what was refused (the names are the `status` message's keys).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Refusals {
    /// Frames that did not decode.
    pub bad_frames: u64,
    /// Answers on `learner/control` that could not be the learner's (another incarnation's,
    /// undecodable, or listing a file their command may not hand over).
    pub refused_replies: u64,
    /// Work requests and evaluation results that speak for another actor than the one whose
    /// key they came on.
    pub impersonations: u64,
    /// Completed work run again because its episodes never arrived.
    pub requeued: u64,
    /// Evaluation results that match no open evaluation episode.
    pub refused_results: u64,
    /// Evaluation results whose actor does not hold that episode's lease.
    pub foreign_results: u64,
    /// Actor events over their budget ([`crate::events::EventBudget`]).
    pub refused_events: u64,
    /// Second results for an evaluation episode that already had one (not counted).
    pub duplicate_results: u64,
    /// Adapters on the topic whose version jumped ahead of the next one.
    pub refused_adapters: u64,
    /// Results, completions and adapters of an older incarnation.
    pub stale: u64,
    /// Evaluation episodes whose simulator raised (counted as failures).
    pub eval_errors: u64,
}

/// One of the counts of [`Refusals`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// [`Refusals::bad_frames`].
    BadFrame,
    /// [`Refusals::refused_replies`].
    Reply,
    /// [`Refusals::impersonations`].
    Impersonation,
    /// [`Refusals::requeued`].
    Requeued,
    /// [`Refusals::refused_results`].
    Result,
    /// [`Refusals::foreign_results`].
    ForeignResult,
    /// [`Refusals::duplicate_results`].
    DuplicateResult,
    /// [`Refusals::refused_adapters`].
    Adapter,
    /// [`Refusals::stale`].
    Stale,
    /// [`Refusals::eval_errors`].
    EvalError,
}

impl Refusals {
    /// Adds `n` to the count of `what`; returns the new count (for the log line).
    pub fn add(&mut self, what: Refused, n: u64) -> u64 {
        let c = match what {
            Refused::BadFrame => &mut self.bad_frames,
            Refused::Reply => &mut self.refused_replies,
            Refused::Impersonation => &mut self.impersonations,
            Refused::Requeued => &mut self.requeued,
            Refused::Result => &mut self.refused_results,
            Refused::ForeignResult => &mut self.foreign_results,
            Refused::DuplicateResult => &mut self.duplicate_results,
            Refused::Adapter => &mut self.refused_adapters,
            Refused::Stale => &mut self.stale,
            Refused::EvalError => &mut self.eval_errors,
        };
        *c += n;
        *c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_refusal_counts_under_its_own_status_key() {
        let mut r = Refusals::default();
        assert_eq!(r.add(Refused::Stale, 1), 1);
        assert_eq!(r.add(Refused::Stale, 2), 3);
        assert_eq!(r.add(Refused::BadFrame, 1), 1);
        let v = serde_json::to_value(&r).unwrap();
        assert_eq!(
            (v["stale"].as_u64(), v["bad_frames"].as_u64(), v["impersonations"].as_u64()),
            (Some(3), Some(1), Some(0))
        );
        assert_eq!(v.as_object().unwrap().len(), 11);
    }
}
