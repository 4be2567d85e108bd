//! A figure over seeds and the verdict on a claim's bound: its 95 % interval (Student's t for
//! the seeds there are) inside the bound is "yes", outside "no", straddling it "cannot tell".
//!
//! Every paper study file plans [`PLANNED_SEEDS`] seeds. A row given more (`coordinator study
//! --seeds`, because three could not tell) was looked at before: [`LOOKS`] lists each look at
//! it, and its verdict counts them all. By Bonferroni, each of k looks is judged at 1/k of the
//! error, its interval widened from t(0.975) to t(1 − 0.025/k). Where that verdict differs from
//! one look's, the claim cannot tell, and the text says what one look alone would have said.

use crate::report::MethodRow;

/// The seeds each paper study file plans (tests/test_study_files.py checks every file).
pub(super) const PLANNED_SEEDS: usize = 3;

/// Every row judged at more than [`PLANNED_SEEDS`] seeds: (study, row, the seed counts it is
/// judged at, in order, the last the one its seeds are being added for). A row recorded with
/// more seeds than its last look is refused until the look is added: a look not counted would
/// make its verdict look surer than it is.
pub(super) const LOOKS: &[(&str, &str, &[usize])] =
    &[("paper-table1", "seqft", &[3, 7, 12]), ("paper-table1", "slca", &[3, 7])];

/// The looks a row's verdict at `seeds` seeds counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Looks {
    /// `seeds` is the k-th listed look (1 for a study file's own seeds).
    At(usize),
    /// Its seeds are on their way to the next listed look, of this many: not judged until then.
    Awaiting(usize),
}

/// The looks row `row` of `study` has at `seeds`; an error past its last listed look.
pub(super) fn looks(study: &str, row: &str, seeds: usize) -> Result<Looks, String> {
    let at = LOOKS.iter().find(|(s, r, _)| *s == study && *r == row).map_or(&[][..], |(_, _, at)| *at);
    if seeds <= PLANNED_SEEDS {
        return Ok(Looks::At(1));
    }
    if let Some(i) = at.iter().position(|&n| n == seeds) {
        return Ok(Looks::At(i + 1));
    }
    match at.iter().find(|&&n| n > seeds) {
        Some(&next) => Ok(Looks::Awaiting(next)),
        None => Err(format!(
            "{study}/{row} has {seeds} seeds, more than the {PLANNED_SEEDS} its study file plans, and no look at \
             {seeds} is listed (looks: {at:?}): add {seeds} to its entry in LOOKS (coordinator/src/claims/verdict.rs), \
             so that its verdict counts every look at its seeds"
        )),
    }
}

/// The scale of a fraction of success shown in points.
pub(super) const POINTS: f64 = 100.0;

/// A metric over seeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Figure {
    pub(super) mean: f64,
    pub(super) se: f64,
    pub(super) seeds: usize,
    /// What it is shown multiplied by: 100 for a fraction of success (points), 1 for a
    /// figure of `coordinator analyze`.
    pub(super) scale: f64,
    /// The looks at its seeds its verdict counts ([`LOOKS`]; 1 for a study file's own seeds).
    pub(super) looks: usize,
    /// The seed count of the look its seeds are being added for, when they are short of it.
    pub(super) awaiting: Option<usize>,
}

/// Metric column `col` of a row over its seeds, judged as one look until [`Figure::looked`].
pub(super) fn figure(r: &MethodRow, col: usize) -> Option<Figure> {
    r.values[col].map(|(mean, se)| Figure { mean, se, seeds: r.seeds, scale: POINTS, looks: 1, awaiting: None })
}

/// Student's t at 1 − 0.025/`looks` for `n` seeds (n − 1 degrees of freedom): the 95 %
/// interval's at one look, Bonferroni's at 2 to 4.
fn t(looks: usize, n: usize) -> f64 {
    const T: [[f64; 30]; 4] = [
        [
            12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
            2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
        ],
        [
            25.452, 6.205, 4.177, 3.495, 3.163, 2.969, 2.841, 2.752, 2.685, 2.634, 2.593, 2.560, 2.533, 2.510, 2.490,
            2.473, 2.458, 2.445, 2.433, 2.423, 2.414, 2.405, 2.398, 2.391, 2.385, 2.379, 2.373, 2.368, 2.364, 2.360,
        ],
        [
            38.188, 7.649, 4.857, 3.961, 3.534, 3.287, 3.128, 3.016, 2.933, 2.870, 2.820, 2.779, 2.746, 2.718, 2.694,
            2.673, 2.655, 2.639, 2.625, 2.613, 2.601, 2.591, 2.582, 2.574, 2.566, 2.559, 2.552, 2.546, 2.541, 2.536,
        ],
        [
            50.923, 8.860, 5.392, 4.315, 3.810, 3.521, 3.335, 3.206, 3.111, 3.038, 2.981, 2.934, 2.896, 2.864, 2.837,
            2.813, 2.793, 2.775, 2.759, 2.744, 2.732, 2.720, 2.710, 2.700, 2.692, 2.684, 2.676, 2.669, 2.663, 2.657,
        ],
    ];
    const NORMAL: [f64; 4] = [1.960, 2.241, 2.394, 2.498];
    let k = looks.clamp(1, 4) - 1;
    match n {
        0 | 1 => f64::INFINITY,
        n if n - 2 < T[k].len() => T[k][n - 2],
        _ => NORMAL[k],
    }
}

impl Figure {
    /// The difference of two independent figures (s.e. added in quadrature).
    pub(super) fn minus(self, o: Figure) -> Figure {
        Figure {
            mean: self.mean - o.mean,
            se: (self.se.powi(2) + o.se.powi(2)).sqrt(),
            seeds: self.seeds.min(o.seeds),
            scale: self.scale,
            looks: self.looks.max(o.looks),
            awaiting: self.awaiting.or(o.awaiting),
        }
    }

    /// The same figure, its verdict counting `looks`.
    pub(super) fn looked(self, looks: Looks) -> Figure {
        match looks {
            Looks::At(k) => Figure { looks: k, awaiting: None, ..self },
            Looks::Awaiting(n) => Figure { awaiting: Some(n), ..self },
        }
    }

    /// `v` as this figure shows it: points of success to one decimal, an analysis figure to three.
    fn show(self, v: f64) -> String {
        if self.scale == POINTS {
            format!("{:.1}", POINTS * v)
        } else {
            format!("{v:.3}")
        }
    }

    /// Why it is not judged yet, when its seeds are on their way to their next look.
    pub(super) fn pending(self) -> Option<String> {
        self.awaiting.map(|n| format!("{} of the {n} seeds of its next look recorded: judged when all are", self.seeds))
    }

    /// Half the width of its interval at every look it had: t(1 − 0.025/looks, seeds − 1) · s.e.
    pub(super) fn half_width(self) -> f64 {
        t(self.looks, self.seeds) * self.se
    }

    /// The fewest seeds (up to 30) whose interval would clear `bound` judged at `looks` looks,
    /// if the seeds' spread stayed what it is; None when even 30 would not.
    fn seeds_to_tell(self, bound: f64, looks: usize) -> Option<usize> {
        let sd = self.se * (self.seeds as f64).sqrt();
        let gap = (self.mean - bound).abs();
        (3..=30).find(|&n| t(looks, n) * sd / (n as f64).sqrt() < gap)
    }

    pub(super) fn text(self) -> String {
        let seeds = if self.seeds == 1 { "1 seed".to_string() } else { format!("{} seeds", self.seeds) };
        format!("{} ± {} ({seeds})", self.show(self.mean), self.show(self.se))
    }
}

/// Whether a claim holds.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Verdict {
    Yes,
    No,
    CannotTell(String),
    NotRun(String),
}

impl Verdict {
    pub(super) fn text(&self) -> String {
        match self {
            Verdict::Yes => "**yes**".into(),
            Verdict::No => "**no**".into(),
            Verdict::CannotTell(why) => format!("cannot tell at this resolution ({why})"),
            Verdict::NotRun(what) => format!("not run yet ({what})"),
        }
    }
}

/// "yes" when the whole interval of `f` is below `bound`, "no" when it is all above.
pub(super) fn below(f: Figure, bound: f64) -> Verdict {
    judge(f, bound, 1.0)
}

/// "yes" when the whole interval of `f` is above `bound`, "no" when it is all below.
pub(super) fn above(f: Figure, bound: f64) -> Verdict {
    judge(f, bound, -1.0)
}

/// The verdict on `f` against `bound`, `side` 1 for a claim that it is below, −1 above, at
/// every look its seeds had.
fn judge(f: Figure, bound: f64, side: f64) -> Verdict {
    if f.seeds < PLANNED_SEEDS {
        return Verdict::CannotTell(format!("{} seed(s); three needed", f.seeds));
    }
    if let Some(why) = f.pending() {
        return Verdict::CannotTell(why);
    }
    let at = |looks: usize| {
        let h = t(looks, f.seeds) * f.se;
        if side * (f.mean - bound) + h < 0.0 {
            Verdict::Yes
        } else if side * (f.mean - bound) - h > 0.0 {
            Verdict::No
        } else {
            Verdict::CannotTell(spans(f, bound, looks))
        }
    };
    let (one, all) = (at(1), at(f.looks));
    match (&one, all) {
        (_, all) if f.looks == 1 || all == one => all,
        (Verdict::Yes | Verdict::No, Verdict::CannotTell(why)) => Verdict::CannotTell(format!(
            "{} as one look, {}; but its seeds past {PLANNED_SEEDS} were added after looking at fewer, and counting \
             all {} looks the {why}",
            if one == Verdict::Yes { "yes" } else { "no" },
            interval(f, 1),
            f.looks
        )),
        (_, all) => all,
    }
}

/// "95 % interval a to b", or the interval at `looks` looks.
fn interval(f: Figure, looks: usize) -> String {
    let h = t(looks, f.seeds) * f.se;
    let name = if looks == 1 {
        "95 % interval".to_string()
    } else {
        format!("{looks}-look interval ({:.2} % at each look)", 100.0 - 5.0 / looks as f64)
    };
    format!("{name} {} to {}", f.show(f.mean - h), f.show(f.mean + h))
}

/// Why an interval cannot tell, and how many seeds would at the spread seen: judged at a look
/// more than it had, the look that adding them makes.
fn spans(f: Figure, bound: f64, looks: usize) -> String {
    let more = match f.seeds_to_tell(bound, looks + 1) {
        Some(n) => format!("; about {n} seeds would tell at this spread, at a look more"),
        None => "; more than 30 seeds would be needed at this spread".into(),
    };
    format!("{} spans {}{more}", interval(f, looks), f.show(bound))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(mean: f64, se: f64, seeds: usize) -> Figure {
        Figure { mean, se, seeds, scale: POINTS, looks: 1, awaiting: None }
    }

    #[test]
    fn a_verdict_needs_three_seeds_and_an_interval_clear_of_the_bound() {
        assert_eq!(below(f(0.01, 0.005, 3), 0.05), Verdict::Yes, "0.01 + 4.303 × 0.005 < 0.05");
        assert_eq!(below(f(0.20, 0.01, 3), 0.05), Verdict::No);
        assert!(matches!(below(f(0.04, 0.01, 3), 0.05), Verdict::CannotTell(ref w) if w.contains("spans 5.0")));
        // At the spread seen (sd = 0.01·√3), the first n whose interval clears the 0.01 gap at
        // two looks: the three seeds' and the one that adds the others.
        let n = f(0.04, 0.01, 3).seeds_to_tell(0.05, 2).unwrap();
        let sd = 0.01 * 3f64.sqrt();
        assert!(t(2, n) * sd / (n as f64).sqrt() < 0.01 && t(2, n - 1) * sd / ((n - 1) as f64).sqrt() >= 0.01, "{n}");
        assert!(n > f(0.04, 0.01, 3).seeds_to_tell(0.05, 1).unwrap(), "a look more asks more seeds");
        assert!(
            matches!(below(f(0.04, 0.01, 3), 0.05), Verdict::CannotTell(ref w) if w.contains(&format!("about {n} seeds")))
        );
        assert_eq!(f(0.0499, 0.05, 3).seeds_to_tell(0.05, 1), None, "a mean on the bound: no count of seeds tells");
        assert!(matches!(below(f(0.0, 0.0, 1), 0.05), Verdict::CannotTell(ref w) if w.contains("three needed")));
        assert_eq!(above(f(0.20, 0.01, 3), 0.05), Verdict::Yes);
        assert_eq!(above(f(0.01, 0.005, 3), 0.05), Verdict::No);
        assert!(
            matches!(above(f(0.06, 0.01, 3), 0.05), Verdict::CannotTell(ref w) if w.contains("interval 1.7 to 10.3"))
        );
        // A difference of two rows: its s.e. adds in quadrature, and it counts the more looked-at's looks.
        let d = f(0.8, 0.03, 3).minus(f(0.7, 0.04, 7).looked(Looks::At(2)));
        assert!((d.mean - 0.1).abs() < 1e-12 && (d.se - 0.05).abs() < 1e-12 && d.seeds == 3 && d.looks == 2);
    }

    #[test]
    fn seeds_added_after_a_look_are_judged_at_every_look() {
        // 7 seeds, NBT −1.1 ± 2.4, looked at at 3 and 7: below 5 at t(0.975) = 2.447 (upper end
        // 4.8), not at two looks' t(0.9875) = 2.969 (upper end 6.0).
        let v = below(f(-0.011, 0.024, 7).looked(Looks::At(2)), 0.05);
        let Verdict::CannotTell(why) = &v else { panic!("{v:?}") };
        assert!(why.starts_with("yes as one look, 95 % interval -7.0 to 4.8; but its seeds past 3"), "{why}");
        assert!(why.contains("all 2 looks the 2-look interval (97.50 % at each look) -8.2 to 6.0 spans 5.0"), "{why}");
        // The seeds that would tell at a third look (t(0.99167)).
        let n: usize = why.split("about ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
        let sd = 0.024 * 7f64.sqrt();
        assert!(t(3, n) * sd / (n as f64).sqrt() < 0.061 && t(3, n - 1) * sd / ((n - 1) as f64).sqrt() >= 0.061, "{n}");
        assert!(why.ends_with("at a look more"), "{why}");
        // Clear at every look: the verdict stands.
        assert_eq!(below(f(-0.011, 0.010, 7).looked(Looks::At(2)), 0.05), Verdict::Yes);
        assert_eq!(above(f(0.20, 0.01, 7).looked(Looks::At(3)), 0.05), Verdict::Yes);
        assert!(t(2, 7) > t(1, 7) && t(3, 7) > t(2, 7) && t(4, 100) == 2.498 && t(9, 5) == t(4, 5));
    }

    #[test]
    fn a_row_with_more_seeds_than_planned_needs_its_looks_listed() {
        assert_eq!(looks("paper-table1", "ewc", 3), Ok(Looks::At(1)), "a study file's own seeds: one look");
        assert_eq!(looks("paper-table1", "seqft", 7), Ok(Looks::At(2)));
        // On the way to the next look: shown, not judged.
        assert_eq!(looks("paper-table1", "seqft", 5), Ok(Looks::Awaiting(7)));
        let v = below(f(-0.011, 0.010, 5).looked(Looks::Awaiting(7)), 0.05);
        assert_eq!(v, Verdict::CannotTell("5 of the 7 seeds of its next look recorded: judged when all are".into()));
        assert_eq!(looks("paper-table1", "seqft", 9), Ok(Looks::Awaiting(12)));
        let e = looks("paper-table1", "seqft", 13).unwrap_err();
        assert!(e.contains("paper-table1/seqft has 13 seeds") && e.contains("add 13 to its entry in LOOKS"), "{e}");
        assert!(looks("paper-table3", "sft", 4).unwrap_err().contains("looks: []"));
        for (study, row, at) in LOOKS {
            assert!(at[0] == PLANNED_SEEDS && at.windows(2).all(|w| w[0] < w[1]), "{study}/{row}: {at:?}");
        }
    }
}
