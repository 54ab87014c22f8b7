//! The engine: a rule file bound to its allowed worlds and weights, with exact inference.
//!
//! P(y | o) = exp(Σ_soft w_f·[f(y,o)]) / Z(o) over the allowed worlds y that satisfy every hard
//! formula; each formula is one indivisible feature (pracmln semantics, not Alchemy's CNF split).

use std::path::Path;

use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};

use crate::compile::{bit, compile, eval_worlds, set_bit, Op, Slot};
use crate::error::{io_err, MlnError, Warning};
use crate::evidence::Evidence;
use crate::program::Program;
use crate::weights::parse_weights;
use crate::worlds::parse_worlds;

/// Without a worlds file every assignment is a world; beyond this many actions that is too many.
pub const MAX_ENUMERATED_ACTIONS: usize = 20;

/// Name -> value pairs that serialize as a JSON object in declaration order.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedValues(pub Vec<(String, f64)>);

impl NamedValues {
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
    }
}

impl Serialize for NamedValues {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

/// One allowed world and its probability under the evidence (0 when a hard formula removes it).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorldProbability {
    pub world: Vec<String>,
    pub probability: f64,
    pub admissible: bool,
}

/// The result of `mln infer`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Inference {
    pub marginals: NamedValues,
    pub map_world: Vec<String>,
    pub map_probability: f64,
    pub world_probabilities: Vec<WorldProbability>,
    pub log_partition: f64,
}

/// Per-query feature table: for each formula, the bitset of worlds where it is true.
pub(crate) struct Features {
    pub bits: Vec<u64>,
    pub admissible: Vec<u64>,
}

/// Scores and probabilities of the admissible worlds under one evidence.
pub(crate) struct Posterior {
    /// Probability per world (0 for inadmissible ones).
    pub probs: Vec<f64>,
    pub log_z: f64,
    pub map: usize,
    pub scores: Vec<f64>,
}

/// A rule file with its worlds and weights, ready to answer queries. Cheap to share (`Sync`).
#[derive(Debug, Clone)]
pub struct Engine {
    pub(crate) program: Program,
    /// Predicate indices of the actions and of the observed predicates, in declaration order.
    pub(crate) actions: Vec<usize>,
    pub(crate) observed: Vec<usize>,
    /// Worlds as sorted action indices (into `actions`).
    pub(crate) worlds: Vec<Vec<usize>>,
    action_bits: Vec<Vec<u64>>,
    /// Bitset with one bit per allowed world (the admissible set before hard formulas).
    all_worlds: Vec<u64>,
    pub(crate) nwords: usize,
    compiled: Vec<Vec<Op>>,
    /// One weight per formula; ignored (NaN) for hard ones.
    pub(crate) weights: Vec<f64>,
    pub(crate) soft: Vec<usize>,
    hard: Vec<usize>,
    violation_threshold: f64,
}

impl Engine {
    /// Loads a rule file, optionally a worlds file (else all 2^n action assignments) and a weights
    /// file (else the weights written in the rule file).
    pub fn from_files(
        rules: &Path,
        worlds: Option<&Path>,
        weights: Option<&Path>,
        strict: bool,
    ) -> Result<(Engine, Vec<Warning>), MlnError> {
        let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| io_err(p, e));
        let rules_text = read(rules)?;
        let worlds_text = worlds.map(read).transpose()?;
        let weights_text = weights.map(read).transpose()?;
        let (rn, wn, gn) = (
            rules.display().to_string(),
            worlds.map(|p| p.display().to_string()).unwrap_or_default(),
            weights.map(|p| p.display().to_string()).unwrap_or_default(),
        );
        Engine::from_sources(
            &rules_text,
            &rn,
            worlds_text.as_deref().map(|t| (t, wn.as_str())),
            weights_text.as_deref().map(|t| (t, gn.as_str())),
            strict,
        )
    }

    /// Like [`Engine::from_files`] from in-memory texts, each `(text, name used in messages)`.
    pub fn from_sources(
        rules: &str,
        rules_name: &str,
        worlds: Option<(&str, &str)>,
        weights: Option<(&str, &str)>,
        strict: bool,
    ) -> Result<(Engine, Vec<Warning>), MlnError> {
        let (program, warnings) = Program::parse(rules, rules_name, strict)?;
        let worlds = match worlds {
            Some((text, name)) => Some(parse_worlds(text, name, &program)?),
            None => None,
        };
        let mut engine = Engine::build(program, worlds)?;
        if let Some((text, name)) = weights {
            let w = parse_weights(text, name, &engine.program)?;
            engine.set_soft_weights(&w)?;
        }
        Ok((engine, warnings))
    }

    /// Binds `program` to `worlds` (predicate indices), or to all 2^n assignments when `None`.
    pub fn build(program: Program, worlds: Option<Vec<Vec<usize>>>) -> Result<Engine, MlnError> {
        let actions: Vec<usize> = (0..program.predicates.len())
            .filter(|&i| !program.predicates[i].observed)
            .collect();
        let observed: Vec<usize> = (0..program.predicates.len())
            .filter(|&i| program.predicates[i].observed)
            .collect();
        let worlds: Vec<Vec<usize>> = match worlds {
            Some(ws) => ws
                .into_iter()
                .map(|w| {
                    let mut v: Vec<usize> = w
                        .iter()
                        .filter_map(|p| actions.iter().position(|a| a == p))
                        .collect();
                    v.sort_unstable();
                    v
                })
                .collect(),
            None => {
                if actions.len() > MAX_ENUMERATED_ACTIONS {
                    return Err(MlnError::Invalid {
                        file: program.name.clone(),
                        message: format!(
                            "{} actions without a worlds file would be 2^{} worlds; give a worlds file (limit {})",
                            actions.len(),
                            actions.len(),
                            MAX_ENUMERATED_ACTIONS
                        ),
                    });
                }
                (0..1usize << actions.len())
                    .map(|k| (0..actions.len()).filter(|a| k >> a & 1 == 1).collect())
                    .collect()
            }
        };
        let nwords = worlds.len().div_ceil(64);
        let mut action_bits = vec![vec![0u64; nwords]; actions.len()];
        let mut all_worlds = vec![0u64; nwords];
        for (k, w) in worlds.iter().enumerate() {
            set_bit(&mut all_worlds, k);
            for &a in w {
                set_bit(&mut action_bits[a], k);
            }
        }
        let slot = |name: &str| {
            let idx = program.predicate_index(name).unwrap_or(0);
            match actions.iter().position(|&a| a == idx) {
                Some(a) => Slot::Action(a),
                None => Slot::Observed(observed.iter().position(|&o| o == idx).unwrap_or(0)),
            }
        };
        let compiled = program
            .formulas
            .iter()
            .map(|f| {
                let mut ops = Vec::new();
                compile(&f.formula, &slot, &mut ops);
                ops
            })
            .collect();
        let weights = program
            .formulas
            .iter()
            .map(|f| f.weight.unwrap_or(f64::NAN))
            .collect();
        let soft = (0..program.formulas.len())
            .filter(|&i| !program.formulas[i].is_hard())
            .collect();
        let hard = (0..program.formulas.len())
            .filter(|&i| program.formulas[i].is_hard())
            .collect();
        Ok(Engine {
            program,
            actions,
            observed,
            worlds,
            action_bits,
            all_worlds,
            nwords,
            compiled,
            weights,
            soft,
            hard,
            violation_threshold: 0.5,
        })
    }

    /// A copy whose allowed worlds are `worlds` (lists of action names).
    pub fn with_worlds(&self, worlds: &[Vec<String>]) -> Result<Engine, MlnError> {
        let mut ws = Vec::with_capacity(worlds.len());
        for w in worlds {
            let mut v = Vec::new();
            for name in w {
                v.push(self.action_pred(name, "worlds")?);
            }
            ws.push(v);
        }
        let mut e = Engine::build(self.program.clone(), Some(ws))?;
        e.weights.clone_from(&self.weights);
        e.violation_threshold = self.violation_threshold;
        Ok(e)
    }

    /// A copy in which every hard formula is soft with weight `weight` (for comparisons with
    /// implementations that have no hard rules, such as SafeAuto's numpy code). Weights of the
    /// already-soft formulas are kept.
    pub fn with_hard_as_soft(&self, weight: f64) -> Result<Engine, MlnError> {
        let mut program = self.program.clone();
        for (f, w) in program.formulas.iter_mut().zip(&self.weights) {
            f.weight = Some(if f.is_hard() { weight } else { *w });
        }
        let worlds = self
            .worlds
            .iter()
            .map(|w| w.iter().map(|&a| self.actions[a]).collect())
            .collect();
        let mut e = Engine::build(program, Some(worlds))?;
        e.violation_threshold = self.violation_threshold;
        Ok(e)
    }

    /// A copy restricted to the one-hot worlds (one action true), as in SafeAuto's released code.
    pub fn one_hot(&self) -> Result<Engine, MlnError> {
        let ws: Vec<Vec<String>> = self.action_names().into_iter().map(|a| vec![a]).collect();
        self.with_worlds(&ws)
    }

    /// Replaces the soft formulas' weights (in rule-file order of the soft formulas).
    pub fn set_soft_weights(&mut self, w: &[f64]) -> Result<(), MlnError> {
        if w.len() != self.soft.len() {
            return Err(MlnError::BadInput {
                field: "weights".into(),
                message: format!("{} weights for {} soft formulas", w.len(), self.soft.len()),
            });
        }
        if let Some(i) = w.iter().position(|v| !v.is_finite()) {
            return Err(MlnError::BadInput {
                field: "weights".into(),
                message: format!("weight {} of soft formula {} is not finite", w[i], i + 1),
            });
        }
        for (&f, &v) in self.soft.iter().zip(w) {
            self.weights[f] = v;
        }
        Ok(())
    }

    /// Soft formulas' weights, in rule-file order.
    pub fn soft_weights(&self) -> Vec<f64> {
        self.soft.iter().map(|&f| self.weights[f]).collect()
    }

    /// Soft violated rules with at least this weight are listed by `verify` (hard ones always).
    pub fn set_violation_threshold(&mut self, t: f64) {
        self.violation_threshold = t;
    }

    pub fn violation_threshold(&self) -> f64 {
        self.violation_threshold
    }

    pub fn program(&self) -> &Program {
        &self.program
    }

    /// Action (unobserved) predicate names, in declaration order.
    pub fn action_names(&self) -> Vec<String> {
        self.actions
            .iter()
            .map(|&i| self.program.predicates[i].name.clone())
            .collect()
    }

    /// Observed predicate names, in declaration order.
    pub fn observed_names(&self) -> Vec<String> {
        self.observed
            .iter()
            .map(|&i| self.program.predicates[i].name.clone())
            .collect()
    }

    /// The allowed worlds as lists of action names, in file order.
    pub fn world_names(&self) -> Vec<Vec<String>> {
        (0..self.worlds.len()).map(|k| self.world_name(k)).collect()
    }

    pub(crate) fn world_name(&self, k: usize) -> Vec<String> {
        self.worlds[k]
            .iter()
            .map(|&a| self.program.predicates[self.actions[a]].name.clone())
            .collect()
    }

    pub(crate) fn action_pred(&self, name: &str, field: &str) -> Result<usize, MlnError> {
        match self.program.predicate_index(name) {
            Some(i) if !self.program.predicates[i].observed => Ok(i),
            _ => Err(MlnError::UnknownName {
                field: field.into(),
                kind: "action",
                value: name.into(),
            }),
        }
    }

    /// Index (into `actions`) of an action name.
    pub(crate) fn action_index(&self, name: &str, field: &str) -> Result<usize, MlnError> {
        let p = self.action_pred(name, field)?;
        Ok(self.actions.iter().position(|&a| a == p).unwrap_or(0))
    }

    /// Index (into `observed`) of an observed predicate name.
    pub(crate) fn observed_index(&self, name: &str, field: &str) -> Result<usize, MlnError> {
        self.observed
            .iter()
            .position(|&o| self.program.predicates[o].name == name)
            .ok_or_else(|| MlnError::UnknownName {
                field: field.into(),
                kind: if self.program.predicate_index(name).is_some() {
                    "observed predicate (it is an action predicate)"
                } else {
                    "observed predicate"
                },
                value: name.into(),
            })
    }

    /// The world index whose action set equals `actions` (indices into `actions`), if allowed.
    pub(crate) fn world_index(&self, actions: &[usize]) -> Option<usize> {
        let mut v = actions.to_vec();
        v.sort_unstable();
        v.dedup();
        self.worlds.iter().position(|w| *w == v)
    }

    /// Resolves evidence to one truth value per observed predicate (unnamed ones are false).
    pub fn resolve(&self, evidence: &Evidence) -> Result<Vec<bool>, MlnError> {
        let mut obs = vec![false; self.observed.len()];
        let mut seen = vec![None; self.observed.len()];
        for (name, value) in evidence.values() {
            let i = self.observed_index(name, evidence.field())?;
            if seen[i].is_some_and(|v| v != *value) {
                return Err(MlnError::BadInput {
                    field: evidence.field().into(),
                    message: format!("`{name}` is given both true and false"),
                });
            }
            seen[i] = Some(*value);
            obs[i] = *value;
        }
        Ok(obs)
    }

    pub(crate) fn features(&self, obs: &[bool]) -> Features {
        let n = self.nwords;
        let mut bits = vec![0u64; self.compiled.len() * n];
        let mut stack = Vec::with_capacity(8 * n);
        for (f, ops) in self.compiled.iter().enumerate() {
            eval_worlds(
                ops,
                &self.action_bits,
                obs,
                n,
                &mut stack,
                &mut bits[f * n..(f + 1) * n],
            );
        }
        let mut admissible = self.all_worlds.clone();
        for &h in &self.hard {
            for i in 0..n {
                admissible[i] &= bits[h * n + i];
            }
        }
        Features { bits, admissible }
    }

    /// Score of every world: the sum of the weights of the soft formulas it satisfies.
    /// Summed in formula order, so worlds with equal feature sets get bit-identical scores and MAP
    /// ties fall to file order.
    pub(crate) fn scores(&self, feats: &Features, weights: &[f64], out: &mut Vec<f64>) {
        out.clear();
        out.resize(self.worlds.len(), 0.0);
        let n = self.nwords;
        for &f in &self.soft {
            let w = weights[f];
            for i in 0..n {
                let mut word = feats.bits[f * n + i];
                while word != 0 {
                    let k = i * 64 + word.trailing_zeros() as usize;
                    if k < out.len() {
                        out[k] += w;
                    }
                    word &= word - 1;
                }
            }
        }
    }

    pub(crate) fn posterior(&self, feats: &Features, weights: &[f64]) -> Option<Posterior> {
        let mut scores = Vec::new();
        self.scores(feats, weights, &mut scores);
        let mut map = None;
        let mut best = f64::NEG_INFINITY;
        for (k, &s) in scores.iter().enumerate() {
            if bit(&feats.admissible, k) && (map.is_none() || s > best) {
                best = s;
                map = Some(k);
            }
        }
        let map = map?;
        let mut probs = vec![0.0; scores.len()];
        let mut sum = 0.0;
        for (k, &s) in scores.iter().enumerate() {
            if bit(&feats.admissible, k) {
                probs[k] = (s - best).exp();
                sum += probs[k];
            }
        }
        probs.iter_mut().for_each(|p| *p /= sum);
        Some(Posterior {
            probs,
            log_z: best + sum.ln(),
            map,
            scores,
        })
    }

    pub(crate) fn posterior_for(&self, obs: &[bool]) -> Result<(Features, Posterior), MlnError> {
        let feats = self.features(obs);
        match self.posterior(&feats, &self.weights) {
            Some(p) => Ok((feats, p)),
            None => Err(MlnError::Unsatisfiable {
                evidence: self.true_observed(obs),
            }),
        }
    }

    pub(crate) fn true_observed(&self, obs: &[bool]) -> Vec<String> {
        self.observed
            .iter()
            .zip(obs)
            .filter(|(_, &v)| v)
            .map(|(&i, _)| self.program.predicates[i].name.clone())
            .collect()
    }

    pub(crate) fn marginals(&self, post: &Posterior) -> NamedValues {
        let mut m = vec![0.0; self.actions.len()];
        for (k, w) in self.worlds.iter().enumerate() {
            for &a in w {
                m[a] += post.probs[k];
            }
        }
        NamedValues(self.action_names().into_iter().zip(m).collect())
    }

    /// Exact posterior over the allowed worlds given the evidence.
    pub fn infer(&self, evidence: &Evidence) -> Result<Inference, MlnError> {
        let obs = self.resolve(evidence)?;
        let (feats, post) = self.posterior_for(&obs)?;
        Ok(Inference {
            marginals: self.marginals(&post),
            map_world: self.world_name(post.map),
            map_probability: post.probs[post.map],
            world_probabilities: (0..self.worlds.len())
                .map(|k| WorldProbability {
                    world: self.world_name(k),
                    probability: post.probs[k],
                    admissible: bit(&feats.admissible, k),
                })
                .collect(),
            log_partition: post.log_z,
        })
    }

    /// (formula index, is hard) of the formulas false in one full assignment: the compiled ops
    /// run on a one-world "set" whose action bits are the given actions.
    pub(crate) fn violated(&self, actions: &[usize], obs: &[bool]) -> Vec<(usize, bool)> {
        let bits: Vec<[u64; 1]> = (0..self.actions.len())
            .map(|a| [u64::from(actions.contains(&a))])
            .collect();
        let mut stack = Vec::with_capacity(8);
        let mut out = [0u64];
        self.compiled
            .iter()
            .enumerate()
            .filter_map(|(i, ops)| {
                eval_worlds(ops, &bits, obs, 1, &mut stack, &mut out);
                (out[0] & 1 == 0).then(|| (i, self.program.formulas[i].is_hard()))
            })
            .collect()
    }

    /// The hard formulas (their text) that the action set `actions` breaks given the observed
    /// `predicates`: the pipeline counts an action world with any as a traffic-rule violation.
    pub fn hard_violations(
        &self,
        actions: &[String],
        predicates: &[String],
    ) -> Result<Vec<String>, MlnError> {
        let acts = actions
            .iter()
            .map(|a| self.action_index(a, "actions"))
            .collect::<Result<Vec<_>, _>>()?;
        let obs = self.resolve(&Evidence::from_true_names(predicates).with_field("predicates"))?;
        Ok(self
            .violated(&acts, &obs)
            .into_iter()
            .filter(|(_, hard)| *hard)
            .map(|(i, _)| self.program.formulas[i].text.clone())
            .collect())
    }

    /// True when `actions` break a hard formula given `predicates`.
    pub fn is_hard_violation(
        &self,
        actions: &[String],
        predicates: &[String],
    ) -> Result<bool, MlnError> {
        Ok(!self.hard_violations(actions, predicates)?.is_empty())
    }
}
