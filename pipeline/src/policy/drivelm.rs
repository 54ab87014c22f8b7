//! The learned policy's DriveLM half: it chooses among a behaviour question's options.
//!
//! Inputs: the query's trajectory history (DriveLM's 42 values: 7 (x, y) positions, speeds and
//! orientations) with kinematic summaries (speed, heading change, path length), its observed
//! predicates, and the behaviours its top-`k` retrieved experiences chose (read through their own
//! questions' options), weighted by similarity. Output: a posterior over behaviours, the predicate
//! sets of DriveLM's options ("Straight" + "Fast", ...). An option is worth the probability of its
//! own set, ties broken by its expected overlap with the posterior, so an option whose set training
//! never saw still ranks by its parts. The drive's MLN removes the options the rules rule out and
//! asks again: the policy then chooses among those left.
//!
//! The networks are the BDD-X policy's action networks ([`super::net`]): an ensemble of MLPs with
//! a softmax head over the training behaviours, trained with honest neighbours (each row retrieved
//! with itself and its source excluded), saved to the same kind of file under its own format name.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};

use super::features::{column_stats, raw_rows, standardise};
use super::file::{self, PolicyFileError};
use super::net::{self, Mlp};
use super::{check_config, group_folds, sorted, PolicyConfig, PolicyError, TrainProgress};
use crate::parser::{predicate_overlap, DriveLmOption, DRIVELM_ACTIONS};
use crate::view::{drivelm_channels, DriveLmExperienceView, DriveLmQueryView, ViewError};

/// The file format name of a DriveLM policy (same extension and version as the BDD-X one).
pub const DRIVELM_FORMAT_NAME: &str = "safeauto-drivelm-policy";

/// One training row: the query as the drive sees it, its honest neighbours and the behaviour
/// it chose (the predicates of its chosen option; a training target, never an input).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveLmExample {
    pub query: DriveLmQueryView,
    /// Best first, retrieved with this row and its source excluded.
    pub retrieved: Vec<(DriveLmExperienceView, f32)>,
    pub behaviour: Vec<String>,
    /// The row's source (scene or video): cross-validation folds never split one.
    pub group: Option<String>,
}

/// What training measured (kept in the model file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveLmTrainReport {
    pub rows: usize,
    /// Distinct behaviours (predicate sets) of the training rows.
    pub classes: usize,
    pub feature_dim: usize,
    /// Exact-set accuracy of the ensemble's most probable behaviour on its own training rows.
    pub train_accuracy: f64,
    /// The same on held-out source groups (5 folds), when asked for; the honest estimate.
    pub cv_accuracy: Option<f64>,
}

/// A trained DriveLM policy. Answers DriveLM's questions as an [`crate::Mllm`]
/// (`mllm/learned_drivelm.rs`).
#[derive(Debug, Clone, PartialEq)]
pub struct DriveLmPolicy {
    pub(crate) id: String,
    pub(crate) config: PolicyConfig,
    pub(crate) features: DriveLmFeatures,
    /// Behaviours, sorted names each; index = class of the head.
    pub(crate) classes: Vec<Vec<String>>,
    pub(crate) members: Vec<Mlp>,
    pub(crate) report: DriveLmTrainReport,
}

/// The input layout: `control_len` values, 3 x 4 channel summaries, 3 kinematic summaries, the
/// predicate bits, then the neighbours (share present, top and mean similarity, the
/// similarity-weighted votes for each behaviour predicate, the top neighbour's behaviour bits).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct DriveLmFeatures {
    pub control_len: usize,
    /// Observed predicate vocabulary (sorted) of the training queries; unseen names are ignored.
    pub predicates: Vec<String>,
    /// Behaviour predicates of the votes: DriveLM's 7 and any other the training labels use.
    pub actions: Vec<String>,
    pub k: usize,
    #[serde(skip)]
    pub mean: Vec<f32>,
    #[serde(skip)]
    pub std: Vec<f32>,
}

impl DriveLmFeatures {
    pub fn dim(&self) -> usize {
        self.control_len + 12 + 3 + self.predicates.len() + 3 + 2 * self.actions.len()
    }

    fn raw(
        &self,
        query: &DriveLmQueryView,
        retrieved: &[(DriveLmExperienceView, f32)],
        out: &mut Vec<f32>,
    ) -> Result<(), PolicyError> {
        let id = query.id.as_deref().unwrap_or("query");
        if query.control.len() != self.control_len {
            return Err(ViewError::ControlLength {
                id: id.to_string(),
                format: "drivelm",
                got: query.control.len(),
                want: format!(
                    "{} (the policy's training rows had that many)",
                    self.control_len
                ),
            }
            .into());
        }
        let [positions, speeds, orientations] = drivelm_channels(id, &query.control)?;
        out.extend_from_slice(&query.control);
        for ch in [&positions, &speeds, &orientations] {
            // drivelm_channels guarantees at least one pair per channel.
            let (first, last) = (ch[0], ch[ch.len() - 1]);
            out.extend_from_slice(&[last.0, last.1, last.0 - first.0, last.1 - first.1]);
        }
        let norm = |(x, y): (f32, f32)| (x * x + y * y).sqrt();
        let heading = |(x, y): (f32, f32)| x.atan2(y);
        let first_o = orientations[0];
        let last_o = orientations[orientations.len() - 1];
        // Wrapped to (-pi, pi]: a turn, not the angle's representation.
        let mut turn = heading(last_o) - heading(first_o);
        if turn > std::f32::consts::PI {
            turn -= 2.0 * std::f32::consts::PI;
        } else if turn <= -std::f32::consts::PI {
            turn += 2.0 * std::f32::consts::PI;
        }
        let path: f32 = positions
            .windows(2)
            .map(|w| norm((w[1].0 - w[0].0, w[1].1 - w[0].1)))
            .sum();
        out.extend_from_slice(&[norm(speeds[speeds.len() - 1]), turn, path]);
        let held: BTreeSet<&str> = query.predicates.iter().map(String::as_str).collect();
        out.extend(
            self.predicates
                .iter()
                .map(|p| f32::from(u8::from(held.contains(p.as_str())))),
        );
        let used = &retrieved[..retrieved.len().min(self.k)];
        let total: f32 = used.iter().map(|(_, s)| s.max(0.0)).sum();
        let sims: Vec<f32> = used.iter().map(|(_, s)| *s).collect();
        out.push(used.len() as f32 / self.k as f32);
        out.push(sims.first().copied().unwrap_or(0.0));
        out.push(sims.iter().sum::<f32>() / sims.len().max(1) as f32);
        let mut votes = vec![0.0f32; self.actions.len()];
        let mut top = vec![0.0f32; self.actions.len()];
        for (rank, (e, s)) in used.iter().enumerate() {
            let w = if total > 0.0 {
                s.max(0.0) / total
            } else {
                1.0 / used.len() as f32
            };
            for a in e.chosen_predicates().unwrap_or_default() {
                if let Some(i) = self.actions.iter().position(|x| *x == a) {
                    votes[i] += w;
                    if rank == 0 {
                        top[i] = 1.0;
                    }
                }
            }
        }
        out.extend_from_slice(&votes);
        out.extend_from_slice(&top);
        Ok(())
    }

    fn raw_matrix(&self, examples: &[&DriveLmExample]) -> Result<Vec<f32>, PolicyError> {
        raw_rows(examples, self.dim(), |e, out| {
            self.raw(&e.query, &e.retrieved, out)
        })
    }
}

/// Trains a DriveLM policy (the action networks' settings of `config`; its speed and course
/// settings do not apply). With `cross_validate`, also measures held-out accuracy on 5 folds of
/// the source groups (5 more fits). `progress` is called after each epoch of each network.
pub fn train_drivelm(
    examples: &[DriveLmExample],
    config: &PolicyConfig,
    cross_validate: bool,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<DriveLmPolicy, PolicyError> {
    let mut policy = fit(examples, config, 0, progress)?;
    if cross_validate {
        let groups: Vec<String> = examples
            .iter()
            .enumerate()
            .map(|(i, e)| e.group.clone().unwrap_or_else(|| format!("#{i}")))
            .collect();
        let fold = group_folds(&groups, super::FOLDS, config.seed);
        let folds = fold.iter().copied().max().map_or(0, |m| m + 1);
        let (mut hits, mut seen) = (0usize, 0usize);
        for f in 0..folds {
            let train_rows: Vec<DriveLmExample> = examples
                .iter()
                .zip(&fold)
                .filter(|(_, &g)| g != f)
                .map(|(e, _)| e.clone())
                .collect();
            let p = fit(&train_rows, config, config.ensemble * (f + 1), progress)?;
            for (e, _) in examples.iter().zip(&fold).filter(|(_, &g)| g == f) {
                let best = p.posterior(&e.query, &e.retrieved)?;
                hits += usize::from(best.first().map(|b| &b.0) == Some(&sorted(&e.behaviour)));
                seen += 1;
            }
        }
        policy.report.cv_accuracy = Some(hits as f64 / seen.max(1) as f64);
    }
    policy.id = content_id(&policy);
    Ok(policy)
}

/// One fit; its networks are numbered from `first_member` in the progress reports.
fn fit(
    examples: &[DriveLmExample],
    config: &PolicyConfig,
    first_member: usize,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<DriveLmPolicy, PolicyError> {
    check_config(config)?;
    let labelled: Vec<&DriveLmExample> = examples
        .iter()
        .filter(|e| !e.behaviour.is_empty())
        .collect();
    if labelled.len() < super::MIN_EXAMPLES {
        return Err(PolicyError::TooFewExamples {
            min: super::MIN_EXAMPLES,
            got: labelled.len(),
        });
    }
    let control_len = labelled[0].query.control.len();
    let mut actions: Vec<String> = DRIVELM_ACTIONS.iter().map(|s| s.to_string()).collect();
    let extra: BTreeSet<String> = labelled
        .iter()
        .flat_map(|e| e.behaviour.iter().cloned())
        .filter(|a| !actions.contains(a))
        .collect();
    actions.extend(extra);
    let mut features = DriveLmFeatures {
        control_len,
        predicates: labelled
            .iter()
            .flat_map(|e| e.query.predicates.iter().cloned())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect(),
        actions,
        k: config.k.max(1),
        mean: Vec::new(),
        std: Vec::new(),
    };
    let dim = features.dim();
    let raw = features.raw_matrix(&labelled)?;
    (features.mean, features.std) = column_stats(&raw, dim);
    let x = standardise(&raw, &features.mean, &features.std);
    let classes: Vec<Vec<String>> = labelled
        .iter()
        .map(|e| sorted(&e.behaviour))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let y: Vec<Option<u32>> = labelled
        .iter()
        .map(|e| {
            classes
                .binary_search(&sorted(&e.behaviour))
                .ok()
                .map(|i| i as u32)
        })
        .collect();
    let mut members = Vec::with_capacity(config.ensemble);
    for m in 0..config.ensemble {
        let member = first_member + m;
        let mut on_epoch = |epoch| {
            progress(TrainProgress::Epoch {
                member,
                epoch,
                epochs: config.epochs,
            })
        };
        let task = net::Task::Action {
            classes: &y,
            n_classes: classes.len(),
        };
        let seed = config.seed.wrapping_add(m as u64);
        members.push(net::train(
            &x,
            dim,
            task,
            config.dropout,
            config,
            seed,
            &mut on_epoch,
        )?);
    }
    let mut policy = DriveLmPolicy {
        id: String::new(),
        config: config.clone(),
        features,
        report: DriveLmTrainReport {
            rows: labelled.len(),
            classes: classes.len(),
            feature_dim: dim,
            train_accuracy: 0.0,
            cv_accuracy: None,
        },
        classes,
        members,
    };
    let hits = x
        .chunks_exact(dim)
        .zip(&y)
        .filter(|(row, y)| {
            let p = policy.probabilities(row);
            let best = p
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map(|(i, _)| i as u32);
            best == **y
        })
        .count();
    policy.report.train_accuracy = hits as f64 / labelled.len() as f64;
    Ok(policy)
}

impl DriveLmPolicy {
    /// Content-derived: the same training gives the same id.
    pub fn id(&self) -> &str {
        &self.id
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    pub fn report(&self) -> &DriveLmTrainReport {
        &self.report
    }

    /// The behaviours the policy knows (sorted names each).
    pub fn classes(&self) -> &[Vec<String>] {
        &self.classes
    }

    fn probabilities(&self, x: &[f32]) -> Vec<f64> {
        let mut probs = vec![0.0f64; self.classes.len()];
        let n = self.members.len() as f64;
        for m in &self.members {
            for (a, b) in probs.iter_mut().zip(m.probabilities(x)) {
                *a += f64::from(b) / n;
            }
        }
        probs
    }

    /// Behaviours (sorted names) with their probability, most probable first, for a query and
    /// its retrieved experiences (best first; the first `k` are read).
    pub fn posterior(
        &self,
        query: &DriveLmQueryView,
        retrieved: &[(DriveLmExperienceView, f32)],
    ) -> Result<Vec<(Vec<String>, f64)>, PolicyError> {
        let mut raw = Vec::with_capacity(self.features.dim());
        self.features.raw(query, retrieved, &mut raw)?;
        let x = standardise(&raw, &self.features.mean, &self.features.std);
        let mut posterior: Vec<(Vec<String>, f64)> = self
            .classes
            .iter()
            .cloned()
            .zip(self.probabilities(&x))
            .collect();
        // Stable: ties keep the class order, so answers are reproducible.
        posterior.sort_by(|a, b| b.1.total_cmp(&a.1));
        Ok(posterior)
    }

    /// The option of `options` the posterior favours: the probability of its own behaviour, ties
    /// broken by its expected overlap with the posterior's behaviours, then by the earlier letter.
    pub fn choose<'o>(
        options: &'o [DriveLmOption],
        posterior: &[(Vec<String>, f64)],
    ) -> Option<&'o DriveLmOption> {
        let score = |o: &DriveLmOption| {
            let set = sorted(&o.predicates);
            let exact: f64 = posterior
                .iter()
                .filter(|(b, _)| *b == set)
                .map(|(_, p)| p)
                .sum();
            let overlap: f64 = posterior
                .iter()
                .map(|(b, p)| p * predicate_overlap(&set, b))
                .sum();
            (exact, overlap)
        };
        let mut best: Option<(&DriveLmOption, (f64, f64))> = None;
        for o in options {
            let s = score(o);
            let better = best.is_none_or(|(_, b)| match s.0.total_cmp(&b.0) {
                std::cmp::Ordering::Equal => s.1 > b.1,
                ord => ord.is_gt(),
            });
            if better {
                best = Some((o, s));
            }
        }
        best.map(|(o, _)| o)
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, PolicyFileError> {
        file::serialize(&tensors(self), DRIVELM_FORMAT_NAME, &header(self, &self.id))
    }

    pub fn from_bytes(buf: &[u8]) -> Result<DriveLmPolicy, PolicyFileError> {
        let (f, h): (_, Header) = file::open(buf, DRIVELM_FORMAT_NAME)?;
        let mut features = h.features;
        let dim = features.dim();
        features.mean = f.get("features.mean", &[dim])?;
        features.std = f.get("features.std", &[dim])?;
        let shape = (dim, h.config.hidden, h.hidden_layers);
        let members = (0..h.ensemble)
            .map(|m| f.mlp("action", m, shape, h.classes.len()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(DriveLmPolicy {
            id: h.id,
            config: h.config,
            features,
            classes: h.classes,
            members,
            report: h.report,
        })
    }
}

#[derive(Serialize, Deserialize)]
struct Header {
    id: String,
    config: PolicyConfig,
    features: DriveLmFeatures,
    classes: Vec<Vec<String>>,
    ensemble: usize,
    hidden_layers: usize,
    report: DriveLmTrainReport,
}

fn header(p: &DriveLmPolicy, id: &str) -> Header {
    Header {
        id: id.to_string(),
        config: p.config.clone(),
        features: p.features.clone(),
        classes: p.classes.clone(),
        ensemble: p.members.len(),
        hidden_layers: p.members.first().map_or(0, |m| m.hidden.len()),
        report: p.report.clone(),
    }
}

fn tensors(p: &DriveLmPolicy) -> Vec<file::Owned> {
    let mut out = Vec::new();
    let dim = p.features.mean.len();
    file::put(
        &mut out,
        "features.mean".into(),
        vec![dim],
        &p.features.mean,
    );
    file::put(&mut out, "features.std".into(), vec![dim], &p.features.std);
    for (m, mlp) in p.members.iter().enumerate() {
        file::put_mlp(&mut out, "action", m, mlp);
    }
    out
}

/// `drivelm-policy-` and 8 hex digits of a CRC-32 over the header (without id) and the tensors.
fn content_id(p: &DriveLmPolicy) -> String {
    format!(
        "drivelm-policy-{:08x}",
        file::crc(&header(p, ""), &tensors(p))
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parser::drivelm_options;

    const SPEEDS: [(&str, f32); 4] = [
        ("Stop", 0.0),
        ("Slow", 2.0),
        ("Normal", 5.0),
        ("Fast", 10.0),
    ];
    const STEERS: [(&str, f32); 3] = [("Straight", 0.0), ("Left", 0.15), ("Right", -0.15)];

    /// A small deterministic generator (no dependency on the store's `synth`).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
        fn below(&mut self, n: usize) -> usize {
            ((self.next() * n as f32) as usize).min(n - 1)
        }
    }

    /// 7 positions, speeds and orientations of a constant-speed, constant-yaw-rate past.
    fn control(v: f32, yaw: f32, rng: &mut Lcg) -> Vec<f32> {
        let v = v * (0.8 + 0.4 * rng.next());
        let states: Vec<(f32, f32, f32)> = (-6i32..=0)
            .map(|k| {
                let t = k as f32 * 0.5;
                let h = yaw * t;
                let (x, y) = if yaw == 0.0 {
                    (0.0, v * t)
                } else {
                    ((v / yaw) * (1.0 - h.cos()), (v / yaw) * h.sin())
                };
                (x, y, h)
            })
            .collect();
        let pos = states.iter().flat_map(|s| [s.0, s.1]);
        let spd = states.iter().flat_map(|s| [-v * s.2.sin(), v * s.2.cos()]);
        let ori = states.iter().flat_map(|s| [-s.2.sin(), s.2.cos()]);
        pos.chain(spd).chain(ori).collect()
    }

    fn sentence(sp: usize, st: usize) -> String {
        let steer = [
            "going straight",
            "steering to the left",
            "steering to the right",
        ][st];
        let speed = [
            "not moving",
            "driving slowly",
            "driving with normal speed",
            "driving fast",
        ][sp];
        format!("The ego vehicle is {steer}. The ego vehicle is {speed}.")
    }

    /// A behaviour question listing the true behaviour and two others, and its answer letter.
    fn question(sp: usize, st: usize, rng: &mut Lcg) -> (String, char) {
        let mut opts = vec![(sp, st)];
        while opts.len() < 3 {
            let o = (rng.below(4), rng.below(3));
            if !opts.contains(&o) {
                opts.push(o);
            }
        }
        let at = rng.below(3);
        opts.swap(0, at);
        let listed: Vec<String> = opts
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| format!("{}. {}", (b'A' + i as u8) as char, sentence(a, b)))
            .collect();
        let q = format!("Predict the behavior of the ego vehicle. Please select the correct answer from the following options: {}", listed.join(" "));
        (q, (b'A' + at as u8) as char)
    }

    fn examples(n: usize, seed: u64) -> Vec<DriveLmExample> {
        let mut rng = Lcg(seed);
        (0..n)
            .map(|i| {
                let sp = rng.below(4);
                let st = if sp == 0 { 0 } else { rng.below(3) };
                let (q, _) = question(sp, st, &mut rng);
                let c = control(SPEEDS[sp].1, STEERS[st].1, &mut rng);
                DriveLmExample {
                    query: DriveLmQueryView {
                        id: Some(format!("q{i}")),
                        images: vec![],
                        behavior_question: q,
                        control: c,
                        predicates: vec![],
                    },
                    retrieved: vec![],
                    behaviour: vec![STEERS[st].0.to_string(), SPEEDS[sp].0.to_string()],
                    group: Some(format!("scene{}", i / 4)),
                }
            })
            .collect()
    }

    fn config() -> PolicyConfig {
        PolicyConfig {
            epochs: 40,
            ensemble: 2,
            hidden: 64,
            ..PolicyConfig::default()
        }
    }

    #[test]
    fn learns_the_behaviour_from_the_trajectory_and_chooses_its_option() {
        let train = examples(240, 1);
        let policy = train_drivelm(&train, &config(), true, &mut |_| {}).unwrap();
        assert!(policy.id().starts_with("drivelm-policy-"));
        assert!(
            policy.report().cv_accuracy.unwrap() > 0.8,
            "{:?}",
            policy.report()
        );
        let held_out = examples(100, 99);
        let right = held_out
            .iter()
            .filter(|e| {
                let post = policy.posterior(&e.query, &e.retrieved).unwrap();
                let options = drivelm_options(&e.query.behavior_question);
                let chosen = DriveLmPolicy::choose(&options, &post).unwrap();
                sorted(&chosen.predicates) == sorted(&e.behaviour)
            })
            .count();
        assert!(
            right >= 85,
            "{right} of 100 held-out questions answered right"
        );
    }

    #[test]
    fn choose_ranks_by_the_options_own_behaviour_then_by_overlap() {
        let q = "options: A. The ego vehicle is steering to the left. The ego vehicle is driving fast. B. The ego vehicle is going straight. The ego vehicle is driving slowly. C. The ego vehicle is steering to the right. The ego vehicle is driving slowly.";
        let options = drivelm_options(q);
        let s = |a: &str, b: &str| sorted(&[a.to_string(), b.to_string()]);
        let post = vec![
            (s("Right", "Slow"), 0.5),
            (s("Straight", "Slow"), 0.3),
            (s("Left", "Fast"), 0.2),
        ];
        assert_eq!(DriveLmPolicy::choose(&options, &post).unwrap().letter, 'C');
        // C removed by the MLN: the re-ask's options are A and B; B has the higher probability.
        assert_eq!(
            DriveLmPolicy::choose(&options[..2], &post).unwrap().letter,
            'B'
        );
        // No option's own behaviour was ever seen: the one sharing most with the posterior wins.
        let unseen = vec![(s("Straight", "Normal"), 0.9), (s("Left", "Stop"), 0.1)];
        assert_eq!(
            DriveLmPolicy::choose(&options, &unseen).unwrap().letter,
            'B'
        );
        assert!(DriveLmPolicy::choose(&[], &post).is_none());
    }

    #[test]
    fn the_file_round_trip_answers_identically_and_each_loader_knows_its_kind() {
        let train = examples(60, 3);
        let cfg = PolicyConfig {
            epochs: 3,
            ensemble: 2,
            hidden: 16,
            ..PolicyConfig::default()
        };
        let policy = train_drivelm(&train, &cfg, false, &mut |_| {}).unwrap();
        let buf = policy.to_bytes().unwrap();
        let back = DriveLmPolicy::from_bytes(&buf).unwrap();
        assert_eq!(back, policy);
        let e = &train[7];
        assert_eq!(
            back.posterior(&e.query, &e.retrieved).unwrap(),
            policy.posterior(&e.query, &e.retrieved).unwrap()
        );
        match super::super::LearnedPolicy::from_bytes(&buf) {
            Err(PolicyFileError::NotAPolicy { found, .. }) => {
                assert_eq!(found.as_deref(), Some(DRIVELM_FORMAT_NAME))
            }
            other => panic!("a DriveLM file read as a BDD-X policy: {other:?}"),
        }
        match super::super::TrainedPolicy::from_bytes(&buf).unwrap() {
            super::super::TrainedPolicy::DriveLm(p) => assert_eq!(p, policy),
            other => panic!("read as {}", other.dataset()),
        }
        // A query whose control has another length is an error, not a guess.
        let mut short = e.query.clone();
        short.control.truncate(36);
        assert!(policy.posterior(&short, &[]).is_err());
    }
}
