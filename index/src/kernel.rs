//! Distance kernels. Scores are dot products of unit vectors (= cosine, higher is better).
//!
//! The loops are written with 16 independent accumulators so LLVM vectorises them without
//! fast-math; a second copy is compiled with AVX2 and picked at run time, because the workspace
//! builds for baseline x86-64 (SSE2) and the graph search is compute-bound on 128-d vectors.
//! The bodies are `#[inline(always)]` plain functions (no closures): a generic closure inside a
//! `#[target_feature]` function is not inlined and turns the scan 10x slower (research note §5).

/// A dot-product kernel `(a, b) -> a·b` over equal-length slices.
pub type DotFn = fn(&[f32], &[f32]) -> f32;

/// The dot loop itself, for callers compiled inside their own `#[target_feature]` function.
#[inline(always)]
pub(crate) fn dot_body(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 16];
    let ca = a.chunks_exact(16);
    let cb = b.chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    for w in [8, 4, 2, 1] {
        for i in 0..w {
            acc[i] += acc[i + w];
        }
    }
    acc[0] + tail
}

#[inline(always)]
fn scores_body(matrix: &[f32], dim: usize, query: &[f32], out: &mut [f32]) {
    for (row, o) in matrix.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_body(row, query);
    }
}

#[inline(always)]
fn dot_i8_body(a: &[i8], b: &[i8]) -> i32 {
    let mut acc = [0i32; 16];
    let ca = a.chunks_exact(16);
    let cb = b.chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] as i32 * y[i] as i32;
        }
    }
    let tail: i32 = ra.iter().zip(rb).map(|(&x, &y)| x as i32 * y as i32).sum();
    acc.iter().sum::<i32>() + tail
}

/// Portable dot product (baseline target features).
pub fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    dot_body(a, b)
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
        super::dot_body(a, b)
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scores(m: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
        super::scores_body(m, dim, q, out)
    }
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
        super::dot_i8_body(a, b)
    }
}

/// Whether the AVX2+FMA code paths may be used on this CPU.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    // std caches the CPUID result; this is an atomic load.
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    // SAFETY: only handed out by `dot_fn` after `has_avx2()` returned true.
    unsafe { avx2::dot(a, b) }
}

/// The fastest dot kernel this CPU supports; resolve once, call many times.
pub fn dot_fn() -> DotFn {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        return dot_avx2;
    }
    dot_portable
}

/// Dot product with run-time dispatch (for callers that do not keep a [`DotFn`]).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_fn()(a, b)
}

/// `out[r] = matrix[r]·query` for every row of the row-major `matrix` (`out.len()` rows).
pub fn scores_into(matrix: &[f32], dim: usize, query: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2+FMA (checked just above).
        unsafe { avx2::scores(matrix, dim, query, out) };
        return;
    }
    scores_body(matrix, dim, query, out)
}

/// Integer dot product of two i8 codes (for the quantised scan).
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { avx2::dot_i8(a, b) };
    }
    dot_i8_body(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_match_naive() {
        for n in [1usize, 7, 16, 33, 128, 130] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - naive).abs() < 1e-4, "n={n}");
            assert!((dot_portable(&a, &b) - naive).abs() < 1e-4, "n={n}");
            let ai: Vec<i8> = (0..n).map(|i| (i % 200) as i8).collect();
            let bi: Vec<i8> = (0..n).map(|i| -((i % 100) as i8)).collect();
            let ni: i32 = ai.iter().zip(&bi).map(|(&x, &y)| x as i32 * y as i32).sum();
            assert_eq!(dot_i8(&ai, &bi), ni);
        }
        let m: Vec<f32> = (0..3 * 20).map(|i| i as f32).collect();
        let q: Vec<f32> = (0..20).map(|i| 1.0 / (i as f32 + 1.0)).collect();
        let mut out = vec![0.0; 3];
        scores_into(&m, 20, &q, &mut out);
        for r in 0..3 {
            assert!((out[r] - dot_portable(&m[r * 20..(r + 1) * 20], &q)).abs() < 1e-3);
        }
    }
}
