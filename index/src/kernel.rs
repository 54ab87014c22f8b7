//! Distance kernels. Scores are dot products of unit vectors (= cosine, higher is better).
//!
//! The portable loop is written with 16 independent accumulators so LLVM can vectorise it without
//! fast-math. On x86-64 the AVX2+FMA and AVX-512 paths are explicit intrinsics, picked at run time
//! (the workspace builds for baseline x86-64): rustc 1.95's SLP vectoriser turns the portable loop
//! into 2-wide `vmovsd`/`vmulps xmm` code even inside an AVX2 function, 3-4x the work per dot.
//! Generic search and build code takes a `Kern` type parameter so each `#[target_feature]`
//! wrapper instantiates it with the matching kernel, inlined (no call per distance).
//! No closures on hot paths: a closure that is not inlined into the `#[target_feature]` caller is
//! compiled without its features (research note §5).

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

/// A dot-product kernel chosen at compile time: zero-sized, so generic code monomorphises per
/// kernel. Values of the SIMD kinds are only created after the CPU check (see [`best_kern`]).
pub(crate) trait Kern: Copy {
    fn dot(self, a: &[f32], b: &[f32]) -> f32;
}

/// [`dot_body`]: baseline x86-64 or any other target.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Kern for Portable {
    #[inline(always)]
    fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        dot_body(a, b)
    }
}

/// AVX2+FMA intrinsics. The private field keeps it from being built without the CPU check.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx2(());

#[cfg(target_arch = "x86_64")]
impl Avx2 {
    /// `Some` where the CPU has AVX2 and FMA.
    pub(crate) fn detected() -> Option<Avx2> {
        has_avx2().then_some(Avx2(()))
    }
}

#[cfg(target_arch = "x86_64")]
impl Kern for Avx2 {
    #[inline(always)]
    fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        // SAFETY: an `Avx2` value exists only once AVX2+FMA support was detected.
        unsafe { simd::dot_avx2(a, b) }
    }
}

/// AVX-512F intrinsics (16 lanes); same construction rule as [`Avx2`].
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx512(());

#[cfg(target_arch = "x86_64")]
impl Kern for Avx512 {
    #[inline(always)]
    fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        // SAFETY: an `Avx512` value exists only once AVX-512F (+AVX2, FMA) support was detected.
        unsafe { simd::dot_avx512(a, b) }
    }
}

/// The SIMD kernel this CPU supports, for dispatching generic code once per call.
#[derive(Clone, Copy)]
pub(crate) enum BestKern {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2(Avx2),
    #[cfg(target_arch = "x86_64")]
    Avx512(Avx512),
}

pub(crate) fn best_kern() -> BestKern {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2() && std::is_x86_feature_detected!("avx512f") {
            return BestKern::Avx512(Avx512(()));
        }
        if let Some(k) = Avx2::detected() {
            return BestKern::Avx2(k);
        }
    }
    BestKern::Portable
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    /// Four independent accumulators (FMA latency 4, two ports), then 8-wide, then scalar tail.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY (all pointer reads below): every index read is < n <= both lengths.
        unsafe {
            while i + 32 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 8 * j;
                    *acc = _mm256_fmadd_ps(
                        _mm256_loadu_ps(pa.add(o)),
                        _mm256_loadu_ps(pb.add(o)),
                        *acc,
                    );
                }
                i += 32;
            }
            while i + 8 <= n {
                s[0] =
                    _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), s[0]);
                i += 8;
            }
        }
        let v = _mm256_add_ps(_mm256_add_ps(s[0], s[1]), _mm256_add_ps(s[2], s[3]));
        let x = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let x = _mm_add_ps(x, _mm_movehl_ps(x, x));
        let x = _mm_add_ss(x, _mm_shuffle_ps::<1>(x, x));
        let mut r = _mm_cvtss_f32(x);
        while i < n {
            // SAFETY: i < n.
            r += unsafe { *pa.add(i) * *pb.add(i) };
            i += 1;
        }
        r
    }

    /// As [`dot_avx2`] with 16 lanes: a 128-d dot is two iterations of four FMAs.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY (all pointer reads below): every index read is < n <= both lengths.
        unsafe {
            while i + 64 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 16 * j;
                    *acc = _mm512_fmadd_ps(
                        _mm512_loadu_ps(pa.add(o)),
                        _mm512_loadu_ps(pb.add(o)),
                        *acc,
                    );
                }
                i += 64;
            }
            while i + 16 <= n {
                s[0] =
                    _mm512_fmadd_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)), s[0]);
                i += 16;
            }
        }
        let v = _mm512_add_ps(_mm512_add_ps(s[0], s[1]), _mm512_add_ps(s[2], s[3]));
        let mut r = _mm512_reduce_add_ps(v);
        while i < n {
            // SAFETY: i < n.
            r += unsafe { *pa.add(i) * *pb.add(i) };
            i += 1;
        }
        r
    }
}

/// Prefetch every cache line of `v` into L1 (a hint: never faults, no-op off x86-64).
#[inline(always)]
pub(crate) fn prefetch_lines<T>(v: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let p = v.as_ptr().cast::<i8>();
        for line in (0..std::mem::size_of_val(v)).step_by(64) {
            // SAFETY: prefetch is a hint; the address is inside `v`.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.add(line)) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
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
        // SAFETY: same features as this function's.
        unsafe { super::simd::dot_avx2(a, b) }
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scores(m: &[f32], dim: usize, q: &[f32], out: &mut [f32]) {
        for (row, o) in m.chunks_exact(dim).zip(out.iter_mut()) {
            // SAFETY: same features as this function's.
            *o = unsafe { super::simd::dot_avx2(row, q) };
        }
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

    /// Every `Kern` this CPU can run, on lengths that hit each loop and tail of the SIMD kernels.
    #[test]
    fn every_kern_matches_naive() {
        fn check<K: Kern>(k: K, name: &str) {
            for n in [
                0usize, 1, 7, 8, 15, 16, 31, 32, 33, 63, 64, 65, 100, 128, 200, 768,
            ] {
                let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
                let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
                let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
                let got = k.dot(&a, &b);
                assert!((got - naive).abs() < 1e-3, "{name} n={n}: {got} vs {naive}");
            }
        }
        check(Portable, "portable");
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx2() {
                check(Avx2(()), "avx2");
            }
            if has_avx2() && std::is_x86_feature_detected!("avx512f") {
                check(Avx512(()), "avx512");
            }
        }
        match best_kern() {
            BestKern::Portable => check(Portable, "best"),
            #[cfg(target_arch = "x86_64")]
            BestKern::Avx2(k) => check(k, "best"),
            #[cfg(target_arch = "x86_64")]
            BestKern::Avx512(k) => check(k, "best"),
        }
    }
}
