//! Seeded synthetic unit vectors for tests, benches and examples. Pure-iid vectors would be the
//! worst case for any ANN (no neighbourhood structure); real embeddings are low-rank and clustered,
//! so the generators here are:
//!
//! - [`LowRank`]: a low-dimensional Gaussian latent projected to `dim` plus isotropic noise.
//! - [`Clusters`]: many overlapping anisotropic Gaussian clusters (each spread along a few
//!   directions of its own), a harder set on which every HNSW needs a wide beam for high recall.
//!
//! Every generator draws from `rand_xoshiro::Xoshiro256PlusPlus`, whose output is fixed by its
//! seed across versions, so a seeded set is the same on every machine and every run.

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The generator every seeded draw of this crate uses.
pub fn rng(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

fn normal(rng: &mut Xoshiro256PlusPlus) -> f32 {
    rng.sample(StandardNormal)
}

/// L2-normalise every row in place (zero rows stay zero).
pub fn normalize_rows(m: &mut [f32], dim: usize) {
    for row in m.chunks_exact_mut(dim) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 0.0 {
            row.iter_mut().for_each(|x| *x /= n);
        }
    }
}

/// Low-rank distribution: the projection is fixed by `seed`, samples by `sample_seed`.
pub struct LowRank {
    dim: usize,
    latent: usize,
    noise: f32,
    proj: Vec<f32>,
}

impl LowRank {
    /// `noise` is the noise norm relative to the signal (0.5 = a realistic embedding spread).
    pub fn new(dim: usize, latent: usize, noise: f32, seed: u64) -> Self {
        let mut r = rng(seed);
        let proj = (0..latent * dim).map(|_| normal(&mut r)).collect();
        LowRank {
            dim,
            latent,
            noise,
            proj,
        }
    }

    /// `n` unit rows (n x dim, row-major).
    pub fn sample(&self, n: usize, sample_seed: u64) -> Vec<f32> {
        let mut r = rng(sample_seed);
        let mut out = vec![0f32; n * self.dim];
        let mut z = vec![0f32; self.latent];
        let noise = self.noise * (self.latent as f32).sqrt() / (self.dim as f32).sqrt();
        let norm = (self.latent as f32).sqrt();
        for row in out.chunks_exact_mut(self.dim) {
            z.iter_mut().for_each(|x| *x = normal(&mut r));
            for (zl, p) in z.iter().zip(self.proj.chunks_exact(self.dim)) {
                for (x, w) in row.iter_mut().zip(p) {
                    *x += zl * w;
                }
            }
            for x in row.iter_mut() {
                *x = *x / norm + noise * normal(&mut r);
            }
        }
        normalize_rows(&mut out, self.dim);
        out
    }
}

/// Shape of a [`Clusters`] distribution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClustersConfig {
    pub dim: usize,
    /// Number of cluster centres (random unit directions).
    pub clusters: usize,
    /// Directions each cluster spreads along (its own random basis).
    pub rank: usize,
    /// Standard deviation along a cluster's leading direction; direction `i` gets
    /// `spread / sqrt(1 + i)`, so every cluster is elongated (anisotropic).
    pub spread: f32,
    /// Isotropic noise standard deviation per coordinate, times `1 / sqrt(dim)`.
    pub noise: f32,
}

impl ClustersConfig {
    /// The bench's overlapping-clusters set: 1,000 clusters, each elongated along 8 directions of
    /// its own, under isotropic noise larger than the centres (norm 1.7 against 1), so clusters
    /// overlap heavily and neighbourhoods are high-dimensional. Tuned so that at 100k x 128
    /// hnswlib (M 16, ef_construction 200) needs ef 384 for recall@10 0.95.
    pub fn overlapping(dim: usize) -> Self {
        ClustersConfig {
            dim,
            clusters: 1000,
            rank: 8,
            spread: 0.6,
            noise: 1.7,
        }
    }
}

/// Overlapping anisotropic Gaussian clusters on the unit sphere: the centres and each cluster's
/// basis are fixed by `seed`, samples by `sample_seed`. Each sample picks a cluster uniformly.
pub struct Clusters {
    cfg: ClustersConfig,
    centres: Vec<f32>,
    /// Per cluster `rank` directions (dim each), already scaled by their standard deviation.
    axes: Vec<f32>,
}

impl Clusters {
    pub fn new(cfg: ClustersConfig, seed: u64) -> Self {
        let mut r = rng(seed);
        let d = cfg.dim;
        let mut centres: Vec<f32> = (0..cfg.clusters * d).map(|_| normal(&mut r)).collect();
        normalize_rows(&mut centres, d);
        let mut axes: Vec<f32> = (0..cfg.clusters * cfg.rank * d)
            .map(|_| normal(&mut r))
            .collect();
        normalize_rows(&mut axes, d);
        for (i, axis) in axes.chunks_exact_mut(d).enumerate() {
            let s = cfg.spread / ((1 + i % cfg.rank.max(1)) as f32).sqrt();
            axis.iter_mut().for_each(|x| *x *= s);
        }
        Clusters { cfg, centres, axes }
    }

    /// `n` unit rows (n x dim, row-major).
    pub fn sample(&self, n: usize, sample_seed: u64) -> Vec<f32> {
        let mut r = rng(sample_seed);
        let (d, k) = (self.cfg.dim, self.cfg.rank);
        let noise = self.cfg.noise / (d as f32).sqrt();
        let mut out = vec![0f32; n * d];
        for row in out.chunks_exact_mut(d) {
            let c = r.random_range(0..self.cfg.clusters.max(1));
            row.copy_from_slice(&self.centres[c * d..(c + 1) * d]);
            for axis in self.axes[c * k * d..(c + 1) * k * d].chunks_exact(d) {
                let z = normal(&mut r);
                for (x, a) in row.iter_mut().zip(axis) {
                    *x += z * a;
                }
            }
            for x in row.iter_mut() {
                *x += noise * normal(&mut r);
            }
        }
        normalize_rows(&mut out, d);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32], dim: usize) -> bool {
        v.chunks_exact(dim)
            .all(|r| (r.iter().map(|x| x * x).sum::<f32>().sqrt() - 1.0).abs() < 1e-4)
    }

    #[test]
    fn seeded_samples_are_unit_and_reproducible() {
        let lr = LowRank::new(16, 4, 0.5, 3);
        let a = lr.sample(50, 7);
        assert!(unit(&a, 16));
        assert_eq!(a, LowRank::new(16, 4, 0.5, 3).sample(50, 7));
        assert_ne!(a, lr.sample(50, 8));
        let cfg = ClustersConfig {
            clusters: 10,
            ..ClustersConfig::overlapping(16)
        };
        let c = Clusters::new(cfg, 1).sample(50, 2);
        assert!(unit(&c, 16));
        assert_eq!(c, Clusters::new(cfg, 1).sample(50, 2));
    }

    /// Samples sit nearer their own cluster's centre than a random centre, on average: the set
    /// is clustered, not iid.
    #[test]
    fn cluster_samples_are_closer_to_some_centre_than_to_random_ones() {
        let cfg = ClustersConfig {
            clusters: 20,
            ..ClustersConfig::overlapping(32)
        };
        let cl = Clusters::new(cfg, 5);
        let s = cl.sample(400, 6);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        let (mut best, mut mean) = (0f32, 0f32);
        for row in s.chunks_exact(32) {
            let dots: Vec<f32> = cl.centres.chunks_exact(32).map(|c| dot(row, c)).collect();
            best += dots.iter().fold(f32::MIN, |m, &x| m.max(x));
            mean += dots.iter().sum::<f32>() / dots.len() as f32;
        }
        assert!(best > mean + 0.2 * 400.0, "best {best} mean {mean}");
    }
}
