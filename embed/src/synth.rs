//! A seeded synthetic data set with known latent structure, for tests, examples and benches.
//!
//! Each row draws three independent latent factors: an action class (drives the control profile
//! and two HCS-like predicate bits), a scene (drives environment predicate bits) and a view (drives
//! the video vector, a noisy random projection of all three). The text names all three, so every
//! modality carries information about the text that the others lack.

use std::collections::BTreeSet;

use rand::prelude::*;
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::ProjectorConfig;
use crate::inputs::{Inputs, ModalityInput};

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub n: usize,
    pub actions: usize,
    pub scenes: usize,
    pub views: usize,
    /// Standard deviation of the noise on control and video.
    pub noise: f32,
    /// Seed of the rows drawn.
    pub seed: u64,
    /// Seed of the structure (class control profiles, video projection): keep it equal across a
    /// database and its queries so both follow the same latent-to-input mapping.
    pub world_seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            n: 1024,
            actions: 6,
            scenes: 5,
            views: 4,
            noise: 0.5,
            seed: 7,
            world_seed: 42,
        }
    }
}

pub struct SynthData {
    pub inputs: Inputs,
    /// Texts naming the latents, plus a random filler word.
    pub texts: Vec<String>,
    /// Label set per row: the action class name.
    pub labels: Vec<BTreeSet<String>>,
}

/// Generates `cfg.n` rows shaped like `shape` (video, control, predicate dims).
pub fn generate(cfg: &SynthConfig, shape: &ProjectorConfig) -> SynthData {
    let mut world = Xoshiro256PlusPlus::seed_from_u64(cfg.world_seed);
    let (vd, cd, pd) = (shape.video_dim, shape.control_dim, shape.predicate_dim);
    let latent = cfg.actions + cfg.scenes + cfg.views;
    let profiles: Vec<Vec<f32>> = (0..cfg.actions)
        .map(|_| {
            (0..cd)
                .map(|_| world.sample::<f32, _>(StandardNormal) * 2.0)
                .collect()
        })
        .collect();
    // Video: the view dominates, action and scene leak in weakly.
    let proj: Vec<f32> = (0..vd * latent)
        .map(|_| world.sample::<f32, _>(StandardNormal))
        .collect();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(cfg.seed);
    let weight = |j: usize| {
        if j >= cfg.actions + cfg.scenes {
            1.0
        } else {
            0.3
        }
    };
    let (mut video, mut control, mut preds) = (Vec::new(), Vec::new(), Vec::new());
    let (mut texts, mut labels) = (Vec::new(), Vec::new());
    for _ in 0..cfg.n {
        let a = rng.random_range(0..cfg.actions);
        let s = rng.random_range(0..cfg.scenes);
        let v = rng.random_range(0..cfg.views);
        control.extend(
            profiles[a]
                .iter()
                .map(|&m| m + cfg.noise * rng.sample::<f32, _>(StandardNormal)),
        );
        let mut p = vec![0f32; pd];
        for (bit, on) in [
            ((2 * s) % pd, 0.9),
            ((2 * s + 1) % pd, 0.9),
            ((pd - 1 - a % pd) % pd, 0.6),
        ] {
            if rng.random::<f32>() < on {
                p[bit] = 1.0;
            }
        }
        for b in p.iter_mut() {
            if rng.random::<f32>() < 0.03 {
                *b = 1.0 - *b;
            }
        }
        preds.extend(p);
        let hot = [a, cfg.actions + s, cfg.actions + cfg.scenes + v];
        let mut x: Vec<f32> = (0..vd)
            .map(|i| {
                hot.iter()
                    .map(|&j| weight(j) * proj[i * latent + j])
                    .sum::<f32>()
                    + cfg.noise * 2.0 * rng.sample::<f32, _>(StandardNormal)
            })
            .collect();
        let norm = x.iter().map(|t| t * t).sum::<f32>().sqrt().max(1e-12);
        x.iter_mut().for_each(|t| *t /= norm);
        video.extend(x);
        texts.push(format!(
            "action{a} because scene{s} seen from view{v} filler{}",
            rng.random_range(0..20)
        ));
        labels.push(BTreeSet::from([format!("action{a}")]));
    }
    SynthData {
        inputs: Inputs {
            n: cfg.n,
            video: Some(ModalityInput::dense(video)),
            control: Some(ModalityInput::dense(control)),
            predicates: Some(ModalityInput::dense(preds)),
        },
        texts,
        labels,
    }
}
