//! Distance kernels. Scores are dot products of unit vectors (= cosine, higher is better).
//!
//! # Public scoring API
//! For exact scans outside the index (the query engine's scan of rows no index generation covers
//! yet, index-less collections), every function here dispatches at run time to the best
//! instruction set of the CPU ([`isa`]): AVX-512F, else AVX2+FMA, else a portable loop. The
//! workspace builds for baseline x86-64, so this is the only way such code gets wide vectors.
//! - [`dot`] / [`dot_fn`]: one pair (resolve [`dot_fn`] once when calling it in a loop);
//! - [`scores_into`]: one query against every row of a row-major matrix;
//! - [`scores_batch_into`]: several queries against every row in one pass over the matrix, so a
//!   memory-bound scan reads each row once for all of them;
//! - [`scores_i8_into`] / [`scores_f16_into`]: the same over quantised copies of the rows.
//!
//! # Internals
//! The portable loop is written with 16 independent accumulators so LLVM can vectorise it without
//! fast-math. On x86-64 the AVX2+FMA and AVX-512 paths are explicit intrinsics: rustc's SLP
//! vectoriser turns the portable loop into 2-wide `vmovsd`/`vmulps xmm` code even inside an AVX2
//! function, 3-4x the work per dot. Generic search and build code takes a `Kern` type parameter so
//! each `#[target_feature]` wrapper instantiates it with the matching kernel, inlined (no call per
//! distance). No closures on hot paths: a closure that is not inlined into the `#[target_feature]`
//! caller is compiled without its features.

use serde::Serialize;

/// A dot-product kernel `(a, b) -> a·b` over equal-length slices.
pub type DotFn = fn(&[f32], &[f32]) -> f32;

/// The instruction set the dispatched kernels use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
}

/// What [`dot`], [`scores_into`] and the other dispatched kernels run on this CPU.
pub fn isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            return Isa::Avx512;
        }
        if has_avx2() {
            return Isa::Avx2;
        }
    }
    Isa::Portable
}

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
    /// `a·b` of i8 codes. `b_bias` must be `128 * sum(b)`: VNNI kernels compute `(a ^ 0x80)·b`
    /// (unsigned x signed bytes) and subtract it.
    fn dot_i8(self, a: &[i8], b: &[i8], b_bias: i32) -> i32;
}

/// [`dot_body`]: baseline x86-64 or any other target.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Kern for Portable {
    #[inline(always)]
    fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        dot_body(a, b)
    }
    #[inline(always)]
    fn dot_i8(self, a: &[i8], b: &[i8], _b_bias: i32) -> i32 {
        dot_i8_body(a, b)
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
    #[inline(always)]
    fn dot_i8(self, a: &[i8], b: &[i8], _b_bias: i32) -> i32 {
        // SAFETY: as above.
        unsafe { simd::dot_i8_avx2(a, b) }
    }
}

/// AVX-512F intrinsics (16 lanes) and AVX-512 VNNI for i8; same construction rule as [`Avx2`].
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Avx512(());

#[cfg(target_arch = "x86_64")]
impl Kern for Avx512 {
    #[inline(always)]
    fn dot(self, a: &[f32], b: &[f32]) -> f32 {
        // SAFETY: an `Avx512` value exists only once AVX-512F/BW/VNNI (+AVX2, FMA) support was
        // detected.
        unsafe { simd::dot_avx512(a, b) }
    }
    #[inline(always)]
    fn dot_i8(self, a: &[i8], b: &[i8], b_bias: i32) -> i32 {
        // SAFETY: as above.
        unsafe { simd::dot_i8_biased_vnni(a, b) - b_bias }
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
        if has_vnni() {
            return BestKern::Avx512(Avx512(()));
        }
        if let Some(k) = Avx2::detected() {
            return BestKern::Avx2(k);
        }
    }
    BestKern::Portable
}

/// Whether the AVX2+FMA code paths may be used on this CPU.
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    // std caches the CPUID result; this is an atomic load.
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// Whether the AVX-512F code paths may be used (they also use AVX2 and FMA instructions).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512() -> bool {
    has_avx2() && std::is_x86_feature_detected!("avx512f")
}

/// Whether the AVX-512 VNNI i8 kernel may be used; the generic walks use AVX-512 only then
/// (CPUs with AVX-512F but no VNNI, Skylake-SP, get the AVX2 walks).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_vnni() -> bool {
    has_avx512()
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512vnni")
}

/// Whether the F16C conversions of the AVX2 f16 kernel may be used.
#[cfg(target_arch = "x86_64")]
fn has_f16c() -> bool {
    has_avx2() && std::is_x86_feature_detected!("f16c")
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    /// Safe to call from the AVX2 kernels below: they enable the same features.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn hsum256(v: __m256) -> f32 {
        let x = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let x = _mm_add_ps(x, _mm_movehl_ps(x, x));
        let x = _mm_add_ss(x, _mm_shuffle_ps::<1>(x, x));
        _mm_cvtss_f32(x)
    }

    /// Four independent accumulators (FMA latency 4, two ports), then 8-wide, then scalar tail.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths.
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
        let mut r = hsum256(v);
        while i < n {
            // SAFETY: i < n.
            r += unsafe { *pa.add(i) * *pb.add(i) };
            i += 1;
        }
        r
    }

    /// As [`dot_avx2`] with 16 lanes: a 128-d dot is two iterations of four FMAs; the last
    /// `n % 16` elements are one masked load (masked-off lanes do not fault).
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths; the masked
        // load reads only lanes below n.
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
                s[1] =
                    _mm512_fmadd_ps(_mm512_loadu_ps(pa.add(i)), _mm512_loadu_ps(pb.add(i)), s[1]);
                i += 16;
            }
            if i < n {
                let m: __mmask16 = (1u32 << (n - i)) as u16 - 1;
                s[2] = _mm512_fmadd_ps(
                    _mm512_maskz_loadu_ps(m, pa.add(i)),
                    _mm512_maskz_loadu_ps(m, pb.add(i)),
                    s[2],
                );
            }
        }
        let v = _mm512_add_ps(_mm512_add_ps(s[0], s[1]), _mm512_add_ps(s[2], s[3]));
        _mm512_reduce_add_ps(v)
    }

    /// Dots of one row with four queries, reading the row once: two accumulators per query keep
    /// eight FMA chains in flight. `q` holds four pointers to `n` floats each.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot4_avx512(row: &[f32], q: [&[f32]; 4]) -> [f32; 4] {
        let n = q.iter().fold(row.len(), |m, x| m.min(x.len()));
        let pr = row.as_ptr();
        let pq = q.map(<[f32]>::as_ptr);
        let mut a = [_mm512_setzero_ps(); 4];
        let mut b = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= every length; the masked
        // loads read only lanes below n.
        unsafe {
            while i + 32 <= n {
                let x0 = _mm512_loadu_ps(pr.add(i));
                let x1 = _mm512_loadu_ps(pr.add(i + 16));
                for j in 0..4 {
                    a[j] = _mm512_fmadd_ps(x0, _mm512_loadu_ps(pq[j].add(i)), a[j]);
                    b[j] = _mm512_fmadd_ps(x1, _mm512_loadu_ps(pq[j].add(i + 16)), b[j]);
                }
                i += 32;
            }
            while i < n {
                let m: __mmask16 = if n - i >= 16 {
                    u16::MAX
                } else {
                    (1u32 << (n - i)) as u16 - 1
                };
                let x = _mm512_maskz_loadu_ps(m, pr.add(i));
                for j in 0..4 {
                    a[j] = _mm512_fmadd_ps(x, _mm512_maskz_loadu_ps(m, pq[j].add(i)), a[j]);
                }
                i += 16;
            }
        }
        let mut out = [0f32; 4];
        for j in 0..4 {
            out[j] = _mm512_reduce_add_ps(_mm512_add_ps(a[j], b[j]));
        }
        out
    }

    /// Sum over lanes of `(a ^ 0x80) * b` as u8 x i8 (VPDPBUSD), i.e. `a·b + 128 * sum(b)`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    #[inline]
    pub(crate) unsafe fn dot_i8_biased_vnni(a: &[i8], b: &[i8]) -> i32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let flip = _mm512_set1_epi8(i8::MIN);
        let mut s = [_mm512_setzero_si512(); 2];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths; the masked
        // loads read only lanes below n (masked-off b lanes are 0, so they add nothing).
        unsafe {
            while i + 128 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 64 * j;
                    let x = _mm512_xor_si512(_mm512_loadu_si512(pa.add(o).cast()), flip);
                    *acc = _mm512_dpbusd_epi32(*acc, x, _mm512_loadu_si512(pb.add(o).cast()));
                }
                i += 128;
            }
            while i < n {
                let m: __mmask64 = if n - i >= 64 {
                    u64::MAX
                } else {
                    (1u64 << (n - i)) - 1
                };
                let x = _mm512_xor_si512(_mm512_maskz_loadu_epi8(m, pa.add(i)), flip);
                s[0] = _mm512_dpbusd_epi32(s[0], x, _mm512_maskz_loadu_epi8(m, pb.add(i)));
                i += 64;
            }
        }
        _mm512_reduce_add_epi32(_mm512_add_epi32(s[0], s[1]))
    }

    /// i8 dot via sign extension to i16 and VPMADDWD (pairs of products into i32 lanes).
    #[target_feature(enable = "avx2")]
    #[inline]
    pub(crate) unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm256_setzero_si256(); 2];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths.
        unsafe {
            while i + 32 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 16 * j;
                    let x = _mm256_cvtepi8_epi16(_mm_loadu_si128(pa.add(o).cast()));
                    let y = _mm256_cvtepi8_epi16(_mm_loadu_si128(pb.add(o).cast()));
                    *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(x, y));
                }
                i += 32;
            }
        }
        let v = _mm256_add_epi32(s[0], s[1]);
        let x = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let x = _mm_add_epi32(x, _mm_shuffle_epi32::<0b01_00_11_10>(x));
        let x = _mm_add_epi32(x, _mm_shuffle_epi32::<0b10_11_00_01>(x));
        let mut r = _mm_cvtsi128_si32(x);
        while i < n {
            // SAFETY: i < n.
            r += unsafe { *pa.add(i) as i32 * *pb.add(i) as i32 };
            i += 1;
        }
        r
    }

    /// Dot of f16 bits (converted with VCVTPH2PS) with f32 `b`.
    #[target_feature(enable = "avx512f,avx2,fma")]
    #[inline]
    pub(crate) unsafe fn dot_f16_avx512(a: &[u16], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm512_setzero_ps(); 2];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths.
        unsafe {
            while i + 32 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 16 * j;
                    let x = _mm512_cvtph_ps(_mm256_loadu_si256(pa.add(o).cast()));
                    *acc = _mm512_fmadd_ps(x, _mm512_loadu_ps(pb.add(o)), *acc);
                }
                i += 32;
            }
            while i + 16 <= n {
                let x = _mm512_cvtph_ps(_mm256_loadu_si256(pa.add(i).cast()));
                s[0] = _mm512_fmadd_ps(x, _mm512_loadu_ps(pb.add(i)), s[0]);
                i += 16;
            }
        }
        let mut r = _mm512_reduce_add_ps(_mm512_add_ps(s[0], s[1]));
        while i < n {
            // SAFETY: i < n.
            r += half::f16::from_bits(unsafe { *pa.add(i) }).to_f32() * unsafe { *pb.add(i) };
            i += 1;
        }
        r
    }

    /// As [`dot_f16_avx512`] with 8 lanes and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub(crate) unsafe fn dot_f16_avx2(a: &[u16], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut s = [_mm256_setzero_ps(); 2];
        let mut i = 0;
        // SAFETY: all pointer reads below: every index read is < n <= both lengths.
        unsafe {
            while i + 16 <= n {
                for (j, acc) in s.iter_mut().enumerate() {
                    let o = i + 8 * j;
                    let x = _mm256_cvtph_ps(_mm_loadu_si128(pa.add(o).cast()));
                    *acc = _mm256_fmadd_ps(x, _mm256_loadu_ps(pb.add(o)), *acc);
                }
                i += 16;
            }
        }
        let mut r = hsum256(_mm256_add_ps(s[0], s[1]));
        while i < n {
            // SAFETY: i < n.
            r += half::f16::from_bits(unsafe { *pa.add(i) }).to_f32() * unsafe { *pb.add(i) };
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

fn dot_f16_body(a: &[u16], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let ca = a.chunks_exact(16);
    let cb = b.chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += half::f16::from_bits(x[i]).to_f32() * y[i];
        }
    }
    let tail: f32 = ra
        .iter()
        .zip(rb)
        .map(|(&x, &y)| half::f16::from_bits(x).to_f32() * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

/// Portable dot product (baseline target features): the reference the SIMD kernels are tested
/// against.
pub fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    dot_body(a, b)
}

/// The `#[target_feature]` entry points behind the dispatched public functions: each loop is
/// compiled with the features of the kernel it inlines.
#[cfg(target_arch = "x86_64")]
mod wide {
    use super::simd;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
        // SAFETY: same features as this function's.
        unsafe { simd::dot_avx2(a, b) }
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
        // SAFETY: same features as this function's.
        unsafe { simd::dot_avx512(a, b) }
    }

    /// `out[r] = $kernel(row r, q)` over the rows of `m`, compiled with `$features`.
    macro_rules! row_scores {
        ($name:ident, $features:literal, $kernel:path, $elem:ty, $q:ty, $out:ty) => {
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $name(m: &[$elem], dim: usize, q: &[$q], out: &mut [$out]) {
                for (row, o) in m.chunks_exact(dim).zip(out.iter_mut()) {
                    // SAFETY: same features as this function's.
                    *o = unsafe { $kernel(row, q) };
                }
            }
        };
    }
    row_scores!(scores_avx2, "avx2,fma", simd::dot_avx2, f32, f32, f32);
    row_scores!(
        scores_avx512,
        "avx512f,avx2,fma",
        simd::dot_avx512,
        f32,
        f32,
        f32
    );
    row_scores!(scores_i8_avx2, "avx2", simd::dot_i8_avx2, i8, i8, i32);
    row_scores!(
        scores_f16_avx512,
        "avx512f,avx2,fma",
        simd::dot_f16_avx512,
        u16,
        f32,
        f32
    );
    row_scores!(
        scores_f16_avx2,
        "avx2,fma,f16c",
        simd::dot_f16_avx2,
        u16,
        f32,
        f32
    );

    /// Row-outer loop: each row is read from memory once and scored against groups of four
    /// queries (from L1 after the first group).
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn scores_batch_avx512(
        m: &[f32],
        dim: usize,
        qs: &[f32],
        rows: usize,
        out: &mut [f32],
    ) {
        let nq = qs.len() / dim;
        let q: Vec<&[f32]> = qs.chunks_exact(dim).collect();
        for (r, row) in m.chunks_exact(dim).take(rows).enumerate() {
            let mut j = 0;
            while j + 4 <= nq {
                // SAFETY: same features as this function's.
                let s = unsafe { simd::dot4_avx512(row, [q[j], q[j + 1], q[j + 2], q[j + 3]]) };
                for (t, &x) in s.iter().enumerate() {
                    out[(j + t) * rows + r] = x;
                }
                j += 4;
            }
            while j < nq {
                // SAFETY: same features as this function's.
                out[j * rows + r] = unsafe { simd::dot_avx512(row, q[j]) };
                j += 1;
            }
        }
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
        // SAFETY: same features as this function's.
        unsafe { simd::dot_i8_avx2(a, b) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn scores_i8_vnni(m: &[i8], dim: usize, q: &[i8], out: &mut [i32]) {
        let bias = 128 * q[..dim.min(q.len())].iter().map(|&x| x as i32).sum::<i32>();
        for (row, o) in m.chunks_exact(dim).zip(out.iter_mut()) {
            // SAFETY: same features as this function's.
            *o = unsafe { simd::dot_i8_biased_vnni(row, q) } - bias;
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    // SAFETY: only handed out by `dot_fn` after `has_avx2()` returned true.
    unsafe { wide::dot_avx2(a, b) }
}

#[cfg(target_arch = "x86_64")]
fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
    // SAFETY: only handed out by `dot_fn` after `has_avx512()` returned true.
    unsafe { wide::dot_avx512(a, b) }
}

/// The fastest dot kernel this CPU supports; resolve once, call many times.
pub fn dot_fn() -> DotFn {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            return dot_avx512;
        }
        if has_avx2() {
            return dot_avx2;
        }
    }
    dot_portable
}

/// Dot product with run-time dispatch (for callers that do not keep a [`DotFn`]).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_fn()(a, b)
}

/// `out[r] = matrix[r]·query` for every row of the row-major `matrix` (n x `dim`), for the first
/// `min(n, out.len())` rows. Dispatched once per call, so pass blocks of rows, not single rows.
pub fn scores_into(matrix: &[f32], dim: usize, query: &[f32], out: &mut [f32]) {
    if dim == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
            unsafe { wide::scores_avx512(matrix, dim, query, out) };
            return;
        }
        if has_avx2() {
            // SAFETY: the CPU supports AVX2+FMA (checked just above).
            unsafe { wide::scores_avx2(matrix, dim, query, out) };
            return;
        }
    }
    scores_portable_into(matrix, dim, query, out)
}

/// [`scores_into`] with the portable loop only (the reference the dispatched one is tested and
/// benchmarked against).
pub fn scores_portable_into(matrix: &[f32], dim: usize, query: &[f32], out: &mut [f32]) {
    if dim == 0 {
        return;
    }
    for (row, o) in matrix.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_body(row, query);
    }
}

/// Several queries in one pass over `matrix`: with `nq = queries.len() / dim` and
/// `rows = min(matrix rows, out.len() / nq)`, sets `out[j * rows + r] = matrix[r]·queries[j]`
/// (query-major, each query's scores contiguous). A scan too large for the cache is bound by
/// memory bandwidth, so scoring several queries per row read costs little more than one.
pub fn scores_batch_into(matrix: &[f32], dim: usize, queries: &[f32], out: &mut [f32]) {
    if dim == 0 {
        return;
    }
    let nq = queries.len() / dim;
    if nq == 0 {
        return;
    }
    let rows = (matrix.len() / dim).min(out.len() / nq);
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
        unsafe { wide::scores_batch_avx512(matrix, dim, queries, rows, out) };
        return;
    }
    // Without 16-lane registers there is no room for several queries' accumulators: block the
    // rows so each block stays in cache across the queries.
    const BLOCK: usize = 256;
    let m = &matrix[..rows * dim];
    for (b, block) in m.chunks(BLOCK * dim).enumerate() {
        let n = block.len() / dim;
        for (j, q) in queries.chunks_exact(dim).enumerate() {
            let at = j * rows + b * BLOCK;
            scores_into(block, dim, q, &mut out[at..at + n]);
        }
    }
}

/// Integer dot product of two i8 codes (for the quantised scan).
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { wide::dot_i8_avx2(a, b) };
    }
    dot_i8_body(a, b)
}

/// `out[r] = codes[r]·query` (exact integer dots) for every row of the row-major i8 `codes`
/// (n x `dim`), for the first `min(n, out.len())` rows. AVX-512 VNNI where the CPU has it.
pub fn scores_i8_into(codes: &[i8], dim: usize, query: &[i8], out: &mut [i32]) {
    if dim == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if has_vnni() {
            // SAFETY: the CPU supports AVX-512F/BW/VNNI (checked just above).
            unsafe { wide::scores_i8_vnni(codes, dim, query, out) };
            return;
        }
        if has_avx2() {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { wide::scores_i8_avx2(codes, dim, query, out) };
            return;
        }
    }
    for (row, o) in codes.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_i8_body(row, query);
    }
}

/// `out[r] = f32(bits[r])·query` for every row of the row-major IEEE half-precision `bits`
/// (n x `dim`), for the first `min(n, out.len())` rows.
pub fn scores_f16_into(bits: &[u16], dim: usize, query: &[f32], out: &mut [f32]) {
    if dim == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
            unsafe { wide::scores_f16_avx512(bits, dim, query, out) };
            return;
        }
        if has_f16c() {
            // SAFETY: the CPU supports AVX2, FMA and F16C (checked just above).
            unsafe { wide::scores_f16_avx2(bits, dim, query, out) };
            return;
        }
    }
    for (row, o) in bits.chunks_exact(dim).zip(out.iter_mut()) {
        *o = dot_f16_body(row, query);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lengths that hit every main loop, unrolled loop and tail of the SIMD kernels.
    const LENS: [usize; 20] = [
        0, 1, 7, 8, 15, 16, 17, 31, 32, 33, 63, 64, 65, 100, 127, 128, 130, 200, 768, 1072,
    ];

    fn vecs(n: usize) -> (Vec<f32>, Vec<f32>) {
        let a = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
        let b = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
        (a, b)
    }

    fn naive(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| *x as f64 * *y as f64)
            .sum::<f64>() as f32
    }

    /// f32 tolerance: 1e-5 relative to the sum of |products| (the rounding bound of any order).
    fn close(got: f32, a: &[f32], b: &[f32]) -> bool {
        let scale: f32 = a.iter().zip(b).map(|(x, y)| (x * y).abs()).sum();
        (got - naive(a, b)).abs() <= 1e-5 * scale.max(1.0)
    }

    #[test]
    fn dispatched_kernels_match_naive() {
        for n in LENS {
            let (a, b) = vecs(n);
            assert!(close(dot(&a, &b), &a, &b), "dot n={n}");
            assert!(close(dot_portable(&a, &b), &a, &b), "portable n={n}");
            let ai: Vec<i8> = (0..n).map(|i| (i % 255) as u8 as i8).collect();
            let bi: Vec<i8> = (0..n).map(|i| -((i % 128) as i8)).collect();
            let ni: i32 = ai.iter().zip(&bi).map(|(&x, &y)| x as i32 * y as i32).sum();
            assert_eq!(dot_i8(&ai, &bi), ni, "n={n}");
            assert_eq!(dot_i8_body(&ai, &bi), ni, "n={n}");
        }
    }

    /// Every `Kern` this CPU can run.
    #[test]
    fn every_kern_matches_naive() {
        fn check<K: Kern>(k: K, name: &str) {
            for n in LENS {
                let (a, b) = vecs(n);
                let got = k.dot(&a, &b);
                assert!(
                    close(got, &a, &b),
                    "{name} n={n}: {got} vs {}",
                    naive(&a, &b)
                );
            }
        }
        check(Portable, "portable");
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx2() {
                check(Avx2(()), "avx2");
            }
            if has_vnni() {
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

    fn matrix(rows: usize, dim: usize, seed: u64) -> Vec<f32> {
        use rand::Rng;
        let mut r = safeauto_datagen::vectors::rng(seed);
        (0..rows * dim)
            .map(|_| r.random_range(-1.0f32..1.0))
            .collect()
    }

    /// The block scans (single, batched, portable) against per-row naive dots, for dims that hit
    /// each tail and query counts that hit the 4-query groups and the remainder.
    #[test]
    fn scans_match_per_row_dots() {
        for dim in [1usize, 5, 16, 33, 128, 1072] {
            let rows = 37;
            let m = matrix(rows, dim, dim as u64);
            for nq in [1usize, 3, 4, 6, 9] {
                let qs = matrix(nq, dim, 100 + nq as u64);
                let mut batch = vec![f32::NAN; nq * rows];
                scores_batch_into(&m, dim, &qs, &mut batch);
                for (j, q) in qs.chunks_exact(dim).enumerate() {
                    let mut one = vec![f32::NAN; rows];
                    let mut portable = vec![f32::NAN; rows];
                    scores_into(&m, dim, q, &mut one);
                    scores_portable_into(&m, dim, q, &mut portable);
                    for (r, row) in m.chunks_exact(dim).enumerate() {
                        let ctx = format!("dim {dim} nq {nq} q {j} row {r}");
                        assert!(close(one[r], row, q), "single {ctx}");
                        assert!(close(portable[r], row, q), "portable {ctx}");
                        assert!(close(batch[j * rows + r], row, q), "batch {ctx}");
                    }
                }
            }
        }
        // Fewer out slots than rows: only that many rows are scored, nothing written beyond.
        let m = matrix(10, 8, 1);
        let mut out = vec![0f32; 4];
        scores_into(&m, 8, &m[..8], &mut out);
        assert!(close(out[3], &m[24..32], &m[..8]));
    }

    #[test]
    fn quantised_scans_match_their_references() {
        use rand::Rng;
        let mut r = safeauto_datagen::vectors::rng(3);
        for dim in [1usize, 15, 64, 65, 128, 200, 1072] {
            let rows = 23;
            let codes: Vec<i8> = (0..rows * dim)
                .map(|_| r.random_range(-127i8..=127))
                .collect();
            let q: Vec<i8> = (0..dim).map(|_| r.random_range(-127i8..=127)).collect();
            let mut out = vec![0i32; rows];
            scores_i8_into(&codes, dim, &q, &mut out);
            for (row, got) in codes.chunks_exact(dim).zip(&out) {
                assert_eq!(*got, dot_i8_body(row, &q), "i8 dim {dim}");
            }
            let f: Vec<f32> = (0..rows * dim).map(|_| r.random_range(-1.0..1.0)).collect();
            let bits: Vec<u16> = f
                .iter()
                .map(|&x| half::f16::from_f32(x).to_bits())
                .collect();
            let qf: Vec<f32> = (0..dim).map(|_| r.random_range(-1.0..1.0)).collect();
            let mut outf = vec![0f32; rows];
            scores_f16_into(&bits, dim, &qf, &mut outf);
            for (row, got) in bits.chunks_exact(dim).zip(&outf) {
                let want = dot_f16_body(row, &qf);
                let decoded: Vec<f32> = row
                    .iter()
                    .map(|&b| half::f16::from_bits(b).to_f32())
                    .collect();
                // The conversion is exact; only the summation order differs.
                assert!(close(*got, &decoded, &qf), "f16 dim {dim}: {got} vs {want}");
                assert!(close(want, &decoded, &qf), "f16 ref dim {dim}");
            }
        }
    }
}
