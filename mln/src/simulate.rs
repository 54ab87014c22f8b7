//! Seeded simulated scenarios that cover rare, dangerous situations (the paper mixes such data in).
//!
//! Per sample, with a Xoshiro256++ stream seeded by `seed` (the same on every platform):
//! 1. Environment predicates (observed, not `HCS*`, not `MLLM*`): each true with probability
//!    `env_probability`, independently.
//! 2. Control signals: for each HCS group (by default the direction group
//!    {HCSStraight, HCSLeft, HCSRight} and the velocity group = every other `HCS*` predicate),
//!    exactly one member is true, uniformly.
//! 3. MLLM actions: with probability `mllm_probability`, a world drawn uniformly from *all*
//!    allowed worlds (so rule-breaking MLLM answers occur on purpose); its actions' `MLLM<A>`
//!    predicates are true. Otherwise no MLLM predicate is true.
//! 4. Label: among the allowed worlds that satisfy every hard formula, the ones that satisfy the
//!    largest number of soft formulas (every rule counted with weight 1, whatever the engine's
//!    weights); one of them uniformly at random. So the label obeys the traffic law, follows the
//!    control signal and the MLLM where those rules allow it. Samples with no admissible world are
//!    dropped and counted.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;

use crate::compile::bit;
use crate::dataset::Example;
use crate::engine::Engine;
use crate::error::MlnError;

/// Simulator settings.
#[derive(Debug, Clone, Serialize)]
pub struct SimConfig {
    pub n: usize,
    pub seed: u64,
    pub env_probability: f64,
    pub mllm_probability: f64,
    /// Groups of observed predicates with exactly one true member each; `None` = the default
    /// HCS direction / velocity groups of the rule file.
    pub hcs_groups: Option<Vec<Vec<String>>>,
}

impl SimConfig {
    pub fn new(n: usize, seed: u64) -> SimConfig {
        SimConfig {
            n,
            seed,
            env_probability: 0.1,
            mllm_probability: 0.8,
            hcs_groups: None,
        }
    }
}

fn default_groups(observed: &[String]) -> Vec<Vec<String>> {
    let direction: Vec<String> = ["HCSStraight", "HCSLeft", "HCSRight"]
        .iter()
        .filter(|n| observed.iter().any(|o| o == *n))
        .map(|s| s.to_string())
        .collect();
    let velocity: Vec<String> = observed
        .iter()
        .filter(|o| o.starts_with("HCS") && !direction.contains(o))
        .cloned()
        .collect();
    [velocity, direction]
        .into_iter()
        .filter(|g| !g.is_empty())
        .collect()
}

/// Simulated examples (see the module docs for the label rule) and the number dropped.
pub fn simulate(engine: &Engine, config: &SimConfig) -> Result<(Vec<Example>, usize), MlnError> {
    let observed = engine.observed_names();
    let actions = engine.action_names();
    let groups = config
        .hcs_groups
        .clone()
        .unwrap_or_else(|| default_groups(&observed));
    for name in groups.iter().flatten() {
        engine.observed_index(name, "hcs_groups")?;
    }
    let env: Vec<&String> = observed
        .iter()
        .filter(|o| !o.starts_with("HCS") && !o.starts_with("MLLM"))
        .filter(|o| !groups.iter().flatten().any(|g| g == *o))
        .collect();
    // Every soft formula counts 1 in the label's hand prior.
    let mut unit = engine.weights.clone();
    for &f in &engine.soft {
        unit[f] = 1.0;
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(config.seed);
    let (mut out, mut dropped) = (Vec::with_capacity(config.n), 0);
    for i in 0..config.n {
        let mut evidence: Vec<String> = env
            .iter()
            .filter(|_| rng.random::<f64>() < config.env_probability)
            .map(|s| s.to_string())
            .collect();
        for g in groups.iter().filter(|g| !g.is_empty()) {
            evidence.push(g[rng.random_range(0..g.len())].clone());
        }
        if rng.random::<f64>() < config.mllm_probability && !engine.worlds.is_empty() {
            let w = rng.random_range(0..engine.worlds.len());
            for &a in &engine.worlds[w] {
                let name = format!("MLLM{}", actions[a]);
                if observed.contains(&name) {
                    evidence.push(name);
                }
            }
        }
        let obs = engine.resolve(&crate::evidence::Evidence::from_true_names(&evidence))?;
        let feats = engine.features(&obs);
        let mut scores = Vec::new();
        engine.scores(&feats, &unit, &mut scores);
        let admissible: Vec<usize> = (0..scores.len())
            .filter(|&k| bit(&feats.admissible, k))
            .collect();
        let Some(best) = admissible
            .iter()
            .map(|&k| scores[k])
            .max_by(|a, b| a.total_cmp(b))
        else {
            dropped += 1;
            continue;
        };
        let top: Vec<usize> = admissible
            .into_iter()
            .filter(|&k| scores[k] == best)
            .collect();
        let k = top[rng.random_range(0..top.len())];
        out.push(Example {
            source: format!("simulated:{}:{i}", config.seed),
            label: engine.world_name(k),
            evidence,
        });
    }
    Ok((out, dropped))
}

/// Real examples plus `round(fraction·len(real))` of the simulated ones (in their order).
pub fn mix(real: &[Example], simulated: &[Example], fraction: f64) -> Vec<Example> {
    let take = ((fraction.max(0.0) * real.len() as f64).round() as usize).min(simulated.len());
    real.iter().chain(&simulated[..take]).cloned().collect()
}
