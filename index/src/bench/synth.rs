//! Seeded synthetic unit vectors shaped like learned embeddings: a low-dimensional latent
//! (`latent` dims) projected to `dim` plus isotropic noise, then L2-normalised. Pure-iid vectors
//! would be the worst case for any ANN (no neighbourhood structure); real embeddings are low-rank.

/// The splitmix64 finaliser: a bijective 64-bit hash (also used to draw HNSW levels per node).
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Small, fast, seedable generator (splitmix64) so the crate needs no RNG dependency.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.0)
    }
    /// Uniform in (0, 1].
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let (u, v) = (self.uniform(), self.uniform());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }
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

/// A synthetic distribution: the projection is fixed by `seed`, samples by `sample_seed`.
pub struct LowRank {
    dim: usize,
    latent: usize,
    noise: f32,
    proj: Vec<f32>,
}

impl LowRank {
    /// `noise` is the noise norm relative to the signal (0.5 = a realistic embedding spread).
    pub fn new(dim: usize, latent: usize, noise: f32, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let proj = (0..latent * dim).map(|_| rng.normal()).collect();
        LowRank {
            dim,
            latent,
            noise,
            proj,
        }
    }

    /// `n` unit rows (n x dim, row-major).
    pub fn sample(&self, n: usize, sample_seed: u64) -> Vec<f32> {
        let mut rng = Rng::new(sample_seed ^ 0xD1B5_4A32_D192_ED03);
        let mut out = vec![0f32; n * self.dim];
        let mut z = vec![0f32; self.latent];
        let noise = self.noise * (self.latent as f32).sqrt() / (self.dim as f32).sqrt();
        for row in out.chunks_exact_mut(self.dim) {
            z.iter_mut().for_each(|x| *x = rng.normal());
            for (j, x) in row.iter_mut().enumerate() {
                let mut s = 0f32;
                for (l, zl) in z.iter().enumerate() {
                    s += zl * self.proj[l * self.dim + j];
                }
                *x = s / (self.latent as f32).sqrt() + noise * rng.normal();
            }
        }
        normalize_rows(&mut out, self.dim);
        out
    }
}
