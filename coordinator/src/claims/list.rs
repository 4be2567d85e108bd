//! The paper's findings, one [`Claim`] each: the finding, the paper's figure, and how crl's
//! runs answer it (which rows, which metric, which bound).

use super::verdict::PLANNED_SEEDS;
use super::{above, below, Figure, Runs, Verdict, AVG, CLOSE, D_AVG, D_ZS, NBT};
use crate::analysis::Analysis;

/// One line of the claims table.
pub(super) struct Claim {
    /// The finding, in the paper's words where it has them.
    pub(super) claim: &'static str,
    /// The paper's figure and where it is.
    pub(super) paper: &'static str,
    /// crl's figure and the verdict, or what is missing.
    pub(super) check: fn(&Runs) -> (String, Verdict),
}

/// `study`'s `label` row is missing.
fn missing(study: &str, label: &str) -> (String, Verdict) {
    (
        "–".into(),
        Verdict::NotRun(format!("`coordinator study configs/study/{study}.toml --rows {label} --record results`")),
    )
}

/// Table 3's full-fine-tuning rows, one learning rate each.
const FULL_FT: [&str; 3] = ["full-ft-lr1e-4", "full-ft-lr3e-5", "full-ft-lr1e-5"];

/// The full-fine-tuning row with the best AVG, once every rate is recorded (the best of fewer
/// is not the claim's), or what is missing.
fn best_full_ft(r: &Runs) -> Result<&'static str, (String, Verdict)> {
    let avg = |l: &str| r.get("paper-table3", l, AVG);
    let lacking: Vec<&str> = FULL_FT.iter().copied().filter(|l| avg(l).is_none()).collect();
    if !lacking.is_empty() {
        return Err(missing("paper-table3", &lacking.join(",")));
    }
    Ok(FULL_FT.into_iter().max_by(|a, b| avg(a).unwrap().mean.total_cmp(&avg(b).unwrap().mean)).unwrap())
}

/// Whether `of`'s analysis figure `f` is above `than`'s, both rows of paper-table3 (`what` names it).
fn analysed_above(r: &Runs, of: &str, than: &str, what: &str, f: fn(&Analysis) -> Option<f64>) -> (String, Verdict) {
    match (r.analysed("paper-table3", of, f), r.analysed("paper-table3", than, f)) {
        (Some(a), Some(b)) => {
            let d = a.minus(b);
            (format!("{what} {of} {} vs {than} {}: difference {}", a.text(), b.text(), d.text()), above(d, 0.0))
        }
        (None, _) => missing("paper-table3", of),
        (_, None) => missing("paper-table3", than),
    }
}

/// Whether the best full fine-tuning's analysis figure `f` is above LoRA's (seqft, rank 32).
fn full_ft_above_lora(r: &Runs, what: &str, f: fn(&Analysis) -> Option<f64>) -> (String, Verdict) {
    match best_full_ft(r) {
        Ok(best) => analysed_above(r, best, "seqft", what, f),
        Err(m) => m,
    }
}

/// The paper's findings, in the order of its sections.
pub(super) const CLAIMS: &[Claim] = &[
    Claim {
        claim: "Sequential fine-tuning with GRPO on LoRA barely forgets (NBT below 5 points)",
        paper: "Seq. FT NBT 0.3 ± 0.5 / 1.0 / −2.4 (LIBERO spatial / object / long, Table 1)",
        check: |r| match r.get("paper-table1", "seqft", NBT) {
            Some(f) => (f.text(), below(f, CLOSE)),
            None => missing("paper-table1", "seqft"),
        },
    },
    Claim {
        claim: "… and that holds on initial states GRPO never trained on (the base's demonstrations may have seen them: tabletop's came from states 0–39)",
        paper: "not measured in the paper (it evaluates the states it trains on)",
        check: |r| match r.unseen("paper-table1", "seqft", NBT) {
            Some(f) => (format!("{} on unseen states", f.text()), below(f, CLOSE)),
            None => missing("paper-table1", "seqft"),
        },
    },
    Claim {
        claim: "… and on initial states nothing before it started from: neither GRPO nor the base's demonstrations (tabletop: states 40–63)",
        paper: "not measured in the paper",
        check: |r| match r.never_seen("paper-table1", "seqft", NBT) {
            Some(f) => (format!("{} on never-seen states", f.text()), below(f, CLOSE)),
            None => missing("paper-table1", "seqft"),
        },
    },
    Claim {
        claim: "Sequential fine-tuning comes within 5 points of the multitask oracle's AVG",
        paper: "81.2 vs 85.8 (LIBERO spatial, Table 1; gap < 5 in every domain of Table 2)",
        check: |r| match (r.get("paper-table1", "seqft", AVG), r.get("paper-table1", "multitask", AVG)) {
            (Some(s), Some(m)) => {
                let d = s.minus(m);
                (format!("AVG {} vs {}: difference {}", s.text(), m.text(), d.text()), above(d, -CLOSE))
            }
            _ => missing("paper-table1", "seqft,multitask"),
        },
    },
    Claim {
        claim: "Sequential fine-tuning gains over the base (ΔAVG > 0)",
        paper: "ΔAVG +24.3 (LIBERO spatial, Table 1)",
        check: |r| match r.get("paper-table1", "seqft", D_AVG) {
            Some(f) => (f.text(), above(f, 0.0)),
            None => missing("paper-table1", "seqft"),
        },
    },
    Claim {
        claim: "Sequential fine-tuning keeps the base's zero-shot success on held-out tasks (ΔZS ≥ −5)",
        paper: "ΔZS +5.6 (LIBERO spatial, Table 1)",
        check: |r| match r.get("paper-table1", "seqft", D_ZS) {
            Some(f) => (f.text(), above(f, -CLOSE)),
            None => missing("paper-table1", "seqft"),
        },
    },
    Claim {
        claim: "No continual-learning method beats sequential fine-tuning's AVG by more than 5 points",
        paper: "Seq. FT's AVG is within the best methods' in Table 1",
        check: |r| {
            let Some(s) = r.get("paper-table1", "seqft", AVG) else { return missing("paper-table1", "seqft") };
            let others = ["ewc", "er", "der", "dwe", "slca", "retain"];
            let run: Vec<(&str, Figure)> = others.iter().filter_map(|m| Some((*m, r.get("paper-table1", m, AVG)?))).collect();
            // A row still short of three seeds is not the best yet: its mean is too loose to rank.
            let (got, short): (Vec<_>, Vec<_>) = run.into_iter().partition(|(_, f)| f.seeds >= PLANNED_SEEDS);
            let Some((best, b)) = got.iter().copied().max_by(|a, b| a.1.mean.total_cmp(&b.1.mean)) else {
                return missing("paper-table1", "ewc,er,der,dwe,slca,retain");
            };
            let d = b.minus(s);
            let mut ran = if got.len() < others.len() { format!(" (of {} method{} run)", got.len(), if got.len() == 1 { "" } else { "s" }) } else { String::new() };
            for (m, f) in short {
                ran += &format!("; {m} not counted yet: AVG {}", f.text());
            }
            (format!("best other: {best} {}; its lead {}{ran}", b.text(), d.text()), below(d, CLOSE))
        },
    },
    Claim {
        claim: "Supervised fine-tuning instead of RL forgets (NBT above 5 points)",
        paper: "SFT NBT 78.7 ± 1.9, AVG 29.9 (Table 3)",
        check: |r| match r.get("paper-table3", "sft", NBT) {
            Some(f) => (f.text(), above(f, CLOSE)),
            None => missing("paper-table3", "sft"),
        },
    },
    Claim {
        claim: "A small policy trained from scratch forgets (NBT above 5 points)",
        paper: "Smaller policy NBT 11.4 ± 3.7, AVG 13.1 (Table 3)",
        check: |r| match r.get("paper-table3", "small-policy", NBT) {
            Some(f) => (f.text(), above(f, CLOSE)),
            None => missing("paper-table3", "small-policy"),
        },
    },
    Claim {
        claim: "Without LoRA (every weight trained, the best of three learning rates) forgets more than with it",
        paper: "Without LoRA NBT 40.9 ± 11.8, AVG 7.3 (Table 3)",
        check: |r| {
            let best = match best_full_ft(r) {
                Ok(b) => b,
                Err(m) => return m,
            };
            match (r.get("paper-table3", best, NBT), r.get("paper-table3", "seqft", NBT)) {
                (Some(f), Some(l)) => {
                    let d = f.minus(l);
                    (format!("{best} (best AVG) NBT {} vs LoRA {}: difference {}", f.text(), l.text(), d.text()), above(d, 0.0))
                }
                _ => missing("paper-table3", "seqft"),
            }
        },
    },
    Claim {
        claim: "Without LoRA the update is uneven across layers: its effective rank varies more from layer to layer than LoRA's (std across layers)",
        paper: "effective rank std 465.0 full fine-tuning vs 5.7 LoRA rank 32 (89.3 at rank 512, Table 4)",
        check: |r| full_ft_above_lora(r, "effective rank std", |a| a.effective_rank_std),
    },
    Claim {
        claim: "… and larger: its nuclear norm is above LoRA's",
        paper: "nuclear norm 4.31 full fine-tuning vs 0.48 LoRA rank 32 (Table 4)",
        check: |r| full_ft_above_lora(r, "nuclear norm", |a| a.nuclear_norm_mean),
    },
    Claim {
        claim: "The small policy's task gradients meet more of what it was pretrained on than the VLA's (Fisher energy E_F)",
        paper: "E_F 0.16 small policy vs 0.02 OpenVLA-OFT (Sec. Analysis)",
        check: |r| analysed_above(r, "small-policy", "seqft", "E_F", |a| a.fisher_energy),
    },
    Claim {
        claim: "The task order changes sequential fine-tuning's AVG by less than 5 points",
        paper: "AVG 79.8 / 81.2 / 80.2 over three orders (Table 2)",
        check: |r| {
            let orders = [("paper-table1", "seqft"), ("paper-order", "reorder-1"), ("paper-order", "reorder-2")];
            let got: Vec<Figure> = orders.iter().filter_map(|(s, l)| r.get(s, l, AVG)).collect();
            if got.len() < 3 {
                return missing("paper-order", "reorder-1,reorder-2");
            }
            let (lo, hi) = got.iter().fold((f64::MAX, f64::MIN), |(a, b), f| (a.min(f.mean), b.max(f.mean)));
            let text = format!("AVG {} (orders 0, 1, 2); spread {:.1}", got.iter().map(|f| f.text()).collect::<Vec<_>>().join(" / "), 100.0 * (hi - lo));
            // The spread of the means, give or take the widest of their intervals.
            let widest = got.iter().map(|f| f.half_width()).fold(0.0, f64::max);
            let v = if got.iter().any(|f| f.seeds < 3) {
                Verdict::CannotTell("fewer than three seeds in an order".into())
            } else if let Some(why) = got.iter().find_map(|f| f.pending()) {
                Verdict::CannotTell(why)
            } else if hi - lo + widest < CLOSE {
                Verdict::Yes
            } else if hi - lo - widest > CLOSE {
                Verdict::No
            } else {
                Verdict::CannotTell(format!("spread {:.1} ± {:.1} spans 5.0", 100.0 * (hi - lo), 100.0 * widest))
            };
            (text, v)
        },
    },
    Claim {
        claim: "Under camera, lighting and robot-base perturbations sequential fine-tuning stays within 5 points of the multitask oracle",
        paper: "AVG gaps +0.3 / −4.6 / −4.9 (camera / lighting / robot state, Table 2)",
        check: |r| {
            let mut parts = vec![];
            let mut verdicts = vec![];
            for p in ["camera", "lighting", "base"] {
                let (Some(s), Some(m)) = (r.get("paper-perturbations", &format!("{p}-seqft"), AVG), r.get("paper-perturbations", &format!("{p}-multitask"), AVG)) else {
                    return missing("paper-perturbations", &format!("{p}-seqft,{p}-multitask"));
                };
                let d = s.minus(m);
                parts.push(format!("{p} {}", d.text()));
                verdicts.push(above(d, -CLOSE));
            }
            let v = if verdicts.iter().all(|v| *v == Verdict::Yes) {
                Verdict::Yes
            } else if verdicts.contains(&Verdict::No) {
                Verdict::No
            } else {
                verdicts.into_iter().find(|v| *v != Verdict::Yes).unwrap()
            };
            (format!("seqft − multitask AVG: {}", parts.join("; ")), v)
        },
    },
    Claim {
        claim: "More episodes for the weakest task close the gap to the oracle",
        paper: "the gap \"can be bridged\" (Sec. on the gap)",
        check: |r| match (r.get("paper-extra", "extra-weakest", AVG), r.get("paper-table1", "seqft", AVG)) {
            (Some(e), Some(s)) => {
                let d = e.minus(s);
                (format!("AVG {} vs seqft {}: gain {}", e.text(), s.text(), d.text()), above(d, 0.0))
            }
            _ => missing("paper-extra", "extra-weakest"),
        },
    },
    Claim {
        claim: "Forgetting stays small over a stream of 8 tasks",
        paper: "not in the paper (its streams have 5 tasks)",
        check: |r| match r.get("paper-long", "seqft", NBT) {
            Some(f) => (f.text(), below(f, CLOSE)),
            None => missing("paper-long", "seqft"),
        },
    },
    Claim {
        claim: "Forgetting falls as the pretrained model grows",
        paper: "the paper's explanation (E_F 0.02 on OpenVLA-OFT vs 0.16 on the small policy, Sec. Analysis)",
        check: |r| match (r.get("paper-scale", "w96", NBT), r.get("paper-scale", "w288", NBT)) {
            (Some(s), Some(l)) => {
                let d = s.minus(l);
                let mut text = format!("NBT 0.86 M {} vs 3.8 M {}: difference {}", s.text(), l.text(), d.text());
                let e_f = |w| r.analysed("paper-scale", w, |a| a.fisher_energy);
                if let (Some(es), Some(el)) = (e_f("w96"), e_f("w288")) {
                    text += &format!("; E_F {} vs {}", es.text(), el.text());
                }
                (text, above(d, 0.0))
            }
            _ => missing("paper-scale", "w96,w288"),
        },
    },
];
