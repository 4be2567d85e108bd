//! Where the forgetting is: each sequential row of the paper studies task by task, so that a
//! claim about NBT that cannot tell (or does not hold) shows which tasks it is made of. Per
//! training task j, mean ± s.e. over seeds: the base's success S_{0,j}, success right after
//! its own stage S_{j,j}, at the stream's end S_{T,j}, and S_{j,j} − S_{T,j}, the term of
//! NBT (Eq. NBT: NBT = (1/(T−1)) Σ_{j<T} (S_{j,j} − S_{T,j})) that task contributes.

use super::Runs;
use crate::metrics::{mean_stderr, SuccessMatrix};
use std::fmt::Write as _;

/// The sequential rows the claims rest on, in the order of the claims table.
const ROWS: &[(&str, &str)] = &[
    ("paper-table1", "seqft"),
    ("paper-order", "reorder-1"),
    ("paper-order", "reorder-2"),
    ("paper-extra", "extra-weakest"),
    ("paper-long", "seqft"),
];

/// The section, with one table per recorded row of [`ROWS`] (none when no row is recorded).
pub(super) fn section(runs: &Runs) -> String {
    let mut s = String::new();
    for (study, label) in ROWS {
        let Some(ms) = runs.studies.get(*study).and_then(|st| st.matrices.get(*label)) else { continue };
        if let Some(t) = table(ms) {
            let _ = write!(s, "\n`{study}` · `{label}` ({}):\n\n{t}", seeds(ms.len()));
        }
    }
    if s.is_empty() {
        return s;
    }
    format!(
        "\n## Where the forgetting is\n\nSequential fine-tuning task by task (mean ± s.e. over seeds, points of \
         success on every evaluated state): the base's success, right after the task's own stage, at the \
         stream's end, and what was lost between the two, the task's term of NBT.\n{s}"
    )
}

fn seeds(n: usize) -> String {
    if n == 1 {
        "1 seed".into()
    } else {
        format!("{n} seeds")
    }
}

/// The task-by-task table of one row's seeds; None when they are not one finished stream of
/// the same tasks.
fn table(ms: &[SuccessMatrix]) -> Option<String> {
    let first = ms.first()?;
    let t = first.tasks.len();
    if t < 2 || ms.iter().any(|m| m.tasks != first.tasks || m.s.len() != t || m.s0.len() != t) {
        return None;
    }
    let cell = |f: &dyn Fn(&SuccessMatrix) -> f64| match mean_stderr(&ms.iter().map(|m| Some(f(m))).collect::<Vec<_>>())
    {
        Some((mean, se)) => format!("{:.1} ± {:.1}", 100.0 * mean, 100.0 * se),
        None => "–".into(),
    };
    let mut s = String::from(
        "| task (stream order) | base S₀,ⱼ | after its stage Sⱼ,ⱼ | at the end S_T,ⱼ | lost Sⱼ,ⱼ − S_T,ⱼ |\n| --- | --- | --- | --- | --- |\n",
    );
    for (j, task) in first.tasks.iter().enumerate() {
        let lost = if j + 1 < t { cell(&|m| m.s[j][j] - m.s[t - 1][j]) } else { "– (the last task)".into() };
        let _ = writeln!(
            s,
            "| {task} | {} | {} | {} | {lost} |",
            cell(&|m| m.s0[j]),
            cell(&|m| m.s[j][j]),
            cell(&|m| m.s[t - 1][j])
        );
    }
    let nbt: Vec<String> =
        ms.iter().map(|m| m.compute(true).nbt.map_or("–".into(), |v| format!("{:.1}", 100.0 * v))).collect();
    let _ = writeln!(s, "\nNBT of each seed: {}.", nbt.join(", "));
    Some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(s0: [f64; 2], s: [[f64; 2]; 2]) -> SuccessMatrix {
        SuccessMatrix {
            tasks: vec!["a".into(), "b".into()],
            s0: s0.to_vec(),
            s: s.iter().map(|r| r.to_vec()).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn each_task_shows_what_it_lost_between_its_stage_and_the_end() {
        // Task a: 0.5 after its stage, 0.25 / 0.375 at the end (lost 0.25 / 0.125); b is last.
        let ms = [run([0.1, 0.2], [[0.5, 0.3], [0.25, 0.9]]), run([0.1, 0.2], [[0.5, 0.3], [0.375, 0.8]])];
        let t = table(&ms).unwrap();
        assert!(t.contains("| a | 10.0 ± 0.0 | 50.0 ± 0.0 | 31.2 ± 6.2 | 18.8 ± 6.2 |"), "{t}");
        assert!(t.contains("| b | 20.0 ± 0.0 | 85.0 ± 5.0 | 85.0 ± 5.0 | – (the last task) |"), "{t}");
        assert!(t.contains("NBT of each seed: 25.0, 12.5."), "{t}");
        // Seeds of another stream, or an unfinished one, are not averaged cell by cell.
        let mut other = ms[1].clone();
        other.tasks.reverse();
        assert!(table(&[ms[0].clone(), other]).is_none());
        let mut short = ms[1].clone();
        short.s.pop();
        assert!(table(&[short]).is_none());
    }
}
