//! Writes cross-check cases for pracmln (benches/pracmln/crosscheck.py): the DriveLM rules with
//! seeded random weights, random full evidence, and this engine's marginals, in two semantics:
//! all 2^7 action assignments (pracmln's own), and the 12 allowed worlds (given to pracmln as one
//! hard DNF formula).
//!
//! With `bddx` as third argument: the BDD-X rules with the shipped learned weights instead
//! (2^16 assignments per query on pracmln's side: slow, use few cases).
//!
//! `cargo run --release -p safeauto-mln --example pracmln_cases -- OUT.json [CASES] [drivelm|bddx]`

use std::path::PathBuf;

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use safeauto_mln::{Engine, Evidence, MlnError};
use serde_json::json;

fn run() -> Result<(), MlnError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(
        args.first()
            .map(String::as_str)
            .unwrap_or("pracmln_cases.json"),
    );
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let bddx = args.get(2).is_some_and(|a| a == "bddx");
    let schemas = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas");
    let name = if bddx { "bddx" } else { "drivelm" };
    let rules = schemas.join(format!("{name}.mln"));
    let worlds = schemas.join(format!("{name}.worlds"));
    let (all, _) = Engine::from_files(&rules, None, None, true)?;
    let (listed, _) = Engine::from_files(&rules, Some(&worlds), None, true)?;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2025);
    let weights: Vec<f64> = if bddx {
        let shipped = schemas.join("bddx.weights");
        Engine::from_files(&rules, Some(&worlds), Some(&shipped), true)?
            .0
            .soft_weights()
    } else {
        all.soft_weights()
            .iter()
            .map(|_| rng.random_range(-2.0..2.0))
            .collect()
    };
    let mut engines = [all, listed];
    for e in &mut engines {
        e.set_soft_weights(&weights)?;
    }
    let actions = engines[0].action_names();
    // The pracmln MLN: plain declarations, fully parenthesised formulas (pracmln's
    // StandardGrammar binds `v` tighter than `^`).
    let mut mln = String::new();
    for p in &engines[0].program().predicates {
        mln.push_str(&format!("{}(scenario)\n", p.name));
    }
    let mut soft = weights.iter();
    for f in &engines[0].program().formulas {
        match f.weight {
            None => mln.push_str(&format!("{}.\n", f.formula.to_parenthesised())),
            Some(_) => mln.push_str(&format!(
                "{}  {}\n",
                soft.next().copied().unwrap_or(0.0),
                f.formula.to_parenthesised()
            )),
        }
    }
    let dnf: Vec<String> = engines[1]
        .world_names()
        .iter()
        .map(|w| {
            let lits: Vec<String> = actions
                .iter()
                .map(|a| {
                    if w.contains(a) {
                        format!("{a}(x)")
                    } else {
                        format!("!{a}(x)")
                    }
                })
                .collect();
            format!("({})", lits.join(" ^ "))
        })
        .collect();
    let worlds_formula = format!("{}.\n", dnf.join(" v "));
    let observed = engines[0].observed_names();
    let mut cases = Vec::new();
    for _ in 0..n {
        let truths: Vec<(String, bool)> = observed
            .iter()
            .map(|o| (o.clone(), rng.random_bool(0.2)))
            .collect();
        let mut ev = Evidence::default();
        truths.iter().for_each(|(k, v)| ev.push(k, *v));
        let a = engines[0].infer(&ev)?;
        let b = engines[1].infer(&ev)?;
        cases.push(json!({
            "evidence": truths.iter().map(|(k, v)| (k.clone(), json!(v))).collect::<serde_json::Map<_, _>>(),
            "all_worlds": a.marginals,
            "listed_worlds": b.marginals,
        }));
    }
    let doc =
        json!({"mln": mln, "worlds_formula": worlds_formula, "actions": actions, "cases": cases});
    std::fs::write(&out, doc.to_string()).map_err(|e| MlnError::Io {
        path: out.display().to_string(),
        source: e,
    })?;
    eprintln!("wrote {} cases to {}", n, out.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
