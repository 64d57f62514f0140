//! softmax(q·kᵀ)·v for one attention head, by groups of six queries (twelve with AVX-512): a
//! group's scores are computed, normalised and multiplied by v while they are in cache (six
//! rows of 2048 keys are 48 KB), and the normalisation's division is applied to the group's
//! output rows (width d) rather than to its scores (width N). Twelve queries at a time run
//! heads of 512 to 2048 keys (depth 64) faster than six, 2048 keys too, where their scores
//! (96 KB) leave L1.
//!
//! Its products are `gemm`'s tiles: k and v are packed once per head, and each group's
//! queries are copied side by side.

use crate::gemm::{Panels, Strided, GROUP, PANEL};

/// Queries of the largest group: two of `gemm`'s groups, as its AVX-512 tiles.
const MOST: usize = 2 * GROUP;

/// One head's keys and values, packed for `attend`: kᵀ and v as panels of 16 columns.
#[derive(Debug, Clone, Default)]
pub struct PackedHead {
    keys_t: Panels,
    values: Panels,
}

impl PackedHead {
    /// Packs k ([keys, depth]) and v ([keys, width]) into `self`, reusing its memory.
    pub fn pack(&mut self, k: Strided, v: Strided) {
        assert_eq!(k.shape[0], v.shape[0], "as many values as keys");
        self.keys_t.pack(k.transposed());
        self.values.pack(v);
    }

    fn keys(&self) -> usize {
        self.values.depth()
    }

    fn depth(&self) -> usize {
        self.keys_t.depth()
    }

    fn width(&self) -> usize {
        self.values.columns()
    }

    /// Score columns of a group's rows: the keys, up to a whole panel.
    fn padded_keys(&self) -> usize {
        self.keys().div_ceil(PANEL) * PANEL
    }
}

/// out = softmax(q·kᵀ)·v for the queries of `q` ([queries, depth]), the softmax along the
/// keys; output (i, j) at `out + i * out_strides[0] + j * out_strides[1]` for j < width.
/// `scores` is scratch (a group's scores and queries), grown as needed. With no keys, the rows are NaN (0 / 0, as softmax
/// over nothing).
///
/// # Safety
/// Every output element must be valid for writes and neither read nor written by anyone
/// else during the call.
pub unsafe fn attend(head: &PackedHead, q: Strided, out: *mut f32, out_strides: [usize; 2], scores: &mut Vec<f32>) {
    assert_eq!(q.shape[1], head.depth(), "queries as deep as the keys");
    q.check("q");
    scores.resize(MOST * (head.padded_keys() + head.depth()), 0.0);
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx512 {
        return avx512::attend(head, q, out, out_strides, scores);
    }
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        return avx2::attend(head, q, out, out_strides, scores);
    }
    attend_portable(head, q, out, out_strides, scores);
}

/// `attend` without SIMD intrinsics (other CPUs, and the reference the tests hold the
/// intrinsics to).
///
/// # Safety
/// As `attend`.
pub unsafe fn attend_portable(
    head: &PackedHead,
    q: Strided,
    out: *mut f32,
    out_strides: [usize; 2],
    scores: &mut Vec<f32>,
) {
    assert_eq!(q.shape[1], head.depth(), "queries as deep as the keys");
    q.check("q");
    scores.resize(head.keys(), 0.0);
    for i in 0..q.shape[0] {
        for (n, s) in scores.iter_mut().enumerate() {
            let panel = head.keys_t.panel(n / PANEL);
            *s = (0..head.depth()).map(|c| q.at(i, c) * panel[c * PANEL + n % PANEL]).sum();
        }
        let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for s in scores.iter_mut() {
            *s = (*s - max).exp();
            sum += *s;
        }
        for j in 0..head.width() {
            let panel = head.values.panel(j / PANEL);
            let dot: f32 = scores.iter().enumerate().map(|(n, s)| s * panel[n * PANEL + j % PANEL]).sum();
            *out.add(i * out_strides[0] + j * out_strides[1]) = dot / sum;
        }
    }
}

/// exp(x − max x) for the values of `row`, in place; returns max x and the sum of the
/// exponentials (a softmax's numerators and denominator; the scaling-form Sinkhorn's block
/// start). With no values, (−∞, 0).
pub fn shifted_exp(row: &mut [f32]) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx512 {
        // SAFETY: the CPU has the features.
        return unsafe { avx512::shifted_exp(row) };
    }
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        // SAFETY: the CPU has the features.
        return unsafe { avx2::shifted_exp(row) };
    }
    shifted_exp_portable(row)
}

/// `shifted_exp` without SIMD intrinsics (other CPUs, and the reference the tests hold the
/// intrinsics to).
pub fn shifted_exp_portable(row: &mut [f32]) -> (f32, f32) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in row.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    (max, sum)
}

/// ln 2 in two parts for the exp's reduction x − k·ln 2, the first exact in k's few bits.
#[cfg(target_arch = "x86_64")]
const LN_2_HIGH: f32 = 0.693_359_4;
#[cfg(target_arch = "x86_64")]
const LN_2_LOW: f32 = -2.121_944_4e-4;
/// eʳ's Taylor coefficients to r⁶, highest first (for Horner's rule).
#[cfg(target_arch = "x86_64")]
const TAYLOR: [f32; 7] = [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];

/// `$group::<R>(head, q, first, (out, out_strides), scores)` for the queries of q by groups
/// of the sizes listed, each as long as as many queries are left, the largest first.
#[cfg(target_arch = "x86_64")]
macro_rules! by_groups {
    ($group:ident, [$($r:literal),*], $head:expr, $q:expr, $out:expr, $out_strides:expr, $scores:expr) => {{
        let mut first = 0;
        while first < $q.shape[0] {
            let left = $q.shape[0] - first;
            $(
                if left >= $r {
                    $group::<$r>($head, $q, first, ($out, $out_strides), $scores);
                    first += $r;
                    continue;
                }
            )*
        }
    }};
}

/// A group's scratch: its scores ([R][padded keys]), then its queries `first..first + R`
/// side by side ([depth][R]), copied there: the graph's q has a query's depth strided by a
/// whole tensor row, and tens of those lines share one L1 set.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn group_scratch<'s, const R: usize>(
    head: &PackedHead,
    q: Strided,
    first: usize,
    scores: &'s mut [f32],
) -> (&'s mut [f32], &'s mut [f32]) {
    let (scores, group) = scores.split_at_mut(R * head.padded_keys());
    for c in 0..head.depth() {
        for r in 0..R {
            group[c * R + r] = q.at(first + r, c);
        }
    }
    (scores, group)
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{PackedHead, Strided, PANEL};
    use crate::gemm::avx2::{store, tile};
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn attend(
        head: &PackedHead,
        q: Strided,
        out: *mut f32,
        out_strides: [usize; 2],
        scores: &mut [f32],
    ) {
        by_groups!(group, [6, 5, 4, 3, 2, 1], head, q, out, out_strides, scores);
    }

    /// Queries `first..first + R`: their scores, the softmax, their output rows.
    #[inline(always)]
    unsafe fn group<const R: usize>(
        head: &PackedHead,
        q: Strided,
        first: usize,
        (out, [out_rows, out_cols]): (*mut f32, [usize; 2]),
        scores: &mut [f32],
    ) {
        let padded = head.padded_keys();
        let (scores, group) = super::group_scratch::<R>(head, q, first, scores);
        let s = scores.as_mut_ptr();
        for p in 0..padded / PANEL {
            let acc = tile::<R>(group.as_ptr(), [1, R], head.keys_t.panel(p).as_ptr(), head.depth());
            store::<R>(&acc, s.add(p * PANEL), [padded, 1], PANEL);
        }
        let mut inverse_sums = [0.0; R];
        for (r, inverse) in inverse_sums.iter_mut().enumerate() {
            *inverse = 1.0 / softmax_numerators(std::slice::from_raw_parts_mut(s.add(r * padded), head.keys())).1;
        }
        for p in 0..head.width().div_ceil(PANEL) {
            let mut acc = tile::<R>(s, [padded, 1], head.values.panel(p).as_ptr(), head.keys());
            for (acc, &inverse) in acc.iter_mut().zip(&inverse_sums) {
                let scale = _mm256_set1_ps(inverse);
                acc[0] = _mm256_mul_ps(acc[0], scale);
                acc[1] = _mm256_mul_ps(acc[1], scale);
            }
            let columns = PANEL.min(head.width() - p * PANEL);
            store::<R>(&acc, out.add(first * out_rows + p * PANEL * out_cols), [out_rows, out_cols], columns);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn shifted_exp(row: &mut [f32]) -> (f32, f32) {
        softmax_numerators(row)
    }

    /// exp(x − max x) in place; returns max x and their sum.
    #[inline(always)]
    unsafe fn softmax_numerators(row: &mut [f32]) -> (f32, f32) {
        let n = row.len();
        let (body, p) = (n / 8 * 8, row.as_mut_ptr());
        let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
        for i in (0..body).step_by(8) {
            max = _mm256_max_ps(_mm256_loadu_ps(p.add(i)), max);
        }
        let mut max = horizontal_max(max);
        for &x in &row[body..] {
            max = if x > max { x } else { max };
        }
        let shift = _mm256_set1_ps(max);
        let mut sum = _mm256_setzero_ps();
        for i in (0..body).step_by(8) {
            let e = exp(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), shift));
            _mm256_storeu_ps(p.add(i), e);
            sum = _mm256_add_ps(sum, e);
        }
        if body < n {
            // The tail through the same exp, padded with −∞ (exp 0).
            let mut tail = [f32::NEG_INFINITY; 8];
            tail[..n - body].copy_from_slice(&row[body..]);
            let e = exp(_mm256_sub_ps(_mm256_loadu_ps(tail.as_ptr()), shift));
            _mm256_storeu_ps(tail.as_mut_ptr(), e);
            row[body..].copy_from_slice(&tail[..n - body]);
            sum = _mm256_add_ps(sum, e);
        }
        (max, horizontal_sum(sum))
    }

    /// The maximum of the eight lanes (NaN lanes passed over, as in the body's folds).
    #[inline(always)]
    unsafe fn horizontal_max(v: __m256) -> f32 {
        let v = _mm256_max_ps(v, _mm256_permute2f128_ps::<1>(v, v));
        let v = _mm256_max_ps(v, _mm256_permute_ps::<0x4E>(v));
        _mm_cvtss_f32(_mm256_castps256_ps128(_mm256_max_ps(v, _mm256_permute_ps::<0xB1>(v))))
    }

    /// The sum of the eight lanes.
    #[inline(always)]
    unsafe fn horizontal_sum(v: __m256) -> f32 {
        let v = _mm256_add_ps(v, _mm256_permute2f128_ps::<1>(v, v));
        let v = _mm256_add_ps(v, _mm256_permute_ps::<0x4E>(v));
        _mm_cvtss_f32(_mm256_castps256_ps128(_mm256_add_ps(v, _mm256_permute_ps::<0xB1>(v))))
    }

    /// eˣ for x ≤ 0 (and NaN): x = k·ln 2 + r with |r| ≤ ln 2 / 2 (ln 2 in two parts, the
    /// first exact in k's few bits), eʳ by its Taylor series to r⁶ (error below 2e-7 there),
    /// times 2ᵏ built in the exponent field; below −87.3 (where k reaches −126) 0.
    #[inline(always)]
    unsafe fn exp(x: __m256) -> __m256 {
        let x = _mm256_max_ps(_mm256_set1_ps(-88.0), x);
        let k = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
            x,
            _mm256_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(super::LN_2_HIGH), x);
        let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(super::LN_2_LOW), r);
        let mut p = _mm256_set1_ps(super::TAYLOR[0]);
        for c in super::TAYLOR[1..].iter().copied() {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let biased = _mm256_add_epi32(_mm256_cvtps_epi32(k), _mm256_set1_epi32(127));
        // k ≥ −127 after the clamp: the field is 0 (2ᵏ read as 0) at worst, never negative.
        let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_max_epi32(biased, _mm256_setzero_si256())));
        _mm256_mul_ps(p, scale)
    }
}

/// The same with AVX-512: `gemm`'s wide tiles, two panels of keys or values at a time, and
/// the exp sixteen lanes at a time.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{PackedHead, Strided, PANEL};
    use crate::gemm::avx512::{store, tile, WIDE};
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn attend(
        head: &PackedHead,
        q: Strided,
        out: *mut f32,
        out_strides: [usize; 2],
        scores: &mut [f32],
    ) {
        by_groups!(group, [12, 6, 5, 4, 3, 2, 1], head, q, out, out_strides, scores);
    }

    /// Queries `first..first + R`, as in the AVX2 group.
    #[inline(always)]
    unsafe fn group<const R: usize>(
        head: &PackedHead,
        q: Strided,
        first: usize,
        (out, [out_rows, out_cols]): (*mut f32, [usize; 2]),
        scores: &mut [f32],
    ) {
        let padded = head.padded_keys();
        let (scores, group) = super::group_scratch::<R>(head, q, first, scores);
        let s = scores.as_mut_ptr();
        for_panels(padded / PANEL, |p, wide| {
            let panels = |w: usize| head.keys_t.panel(p + w).as_ptr();
            if wide == WIDE {
                let acc = tile::<R, WIDE>(group.as_ptr(), [1, R], std::array::from_fn(panels), head.depth());
                store::<R, WIDE>(&acc, s.add(p * PANEL), [padded, 1], WIDE * PANEL);
            } else {
                let acc = tile::<R, 1>(group.as_ptr(), [1, R], [panels(0)], head.depth());
                store::<R, 1>(&acc, s.add(p * PANEL), [padded, 1], PANEL);
            }
        });
        let mut inverse_sums = [0.0; R];
        for (r, inverse) in inverse_sums.iter_mut().enumerate() {
            let row = std::slice::from_raw_parts_mut(s.add(r * padded), head.keys());
            *inverse = 1.0 / softmax_numerators(row).1;
        }
        let out = |p: usize| out.add(first * out_rows + p * PANEL * out_cols);
        let width_panels = head.width().div_ceil(PANEL);
        for_panels(width_panels, |p, wide| {
            let panels = |w: usize| head.values.panel(p + w).as_ptr();
            let columns = head.width() - p * PANEL;
            if wide == WIDE {
                let mut acc = tile::<R, WIDE>(s, [padded, 1], std::array::from_fn(panels), head.keys());
                scaled(&mut acc, &inverse_sums);
                store::<R, WIDE>(&acc, out(p), [out_rows, out_cols], columns);
            } else {
                let mut acc = tile::<R, 1>(s, [padded, 1], [panels(0)], head.keys());
                scaled(&mut acc, &inverse_sums);
                store::<R, 1>(&acc, out(p), [out_rows, out_cols], columns);
            }
        });
    }

    /// `each(p, wide)` for panels p.. p + wide of `panels`, WIDE at a time, the last alone.
    #[inline(always)]
    unsafe fn for_panels(panels: usize, mut each: impl FnMut(usize, usize)) {
        let mut p = 0;
        while p < panels {
            let wide = WIDE.min(panels - p);
            each(p, wide);
            p += wide;
        }
    }

    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn shifted_exp(row: &mut [f32]) -> (f32, f32) {
        softmax_numerators(row)
    }

    /// exp(x − max x) in place; returns max x and their sum. The tail goes through the body's
    /// loops under a mask, read as −∞ where it is not (exp 0).
    #[inline(always)]
    unsafe fn softmax_numerators(row: &mut [f32]) -> (f32, f32) {
        let (n, p) = (row.len(), row.as_mut_ptr());
        let lanes = |i: usize| (((1u32 << (n - i).min(16)) - 1) & 0xffff) as __mmask16;
        let minus_infinity = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut max = minus_infinity;
        for i in (0..n).step_by(16) {
            max = _mm512_max_ps(_mm512_mask_loadu_ps(minus_infinity, lanes(i), p.add(i)), max);
        }
        let max = _mm512_reduce_max_ps(max);
        let shift = _mm512_set1_ps(max);
        let mut sum = _mm512_setzero_ps();
        for i in (0..n).step_by(16) {
            let x = _mm512_mask_loadu_ps(minus_infinity, lanes(i), p.add(i));
            let e = exp(_mm512_sub_ps(x, shift));
            _mm512_mask_storeu_ps(p.add(i), lanes(i), e);
            sum = _mm512_add_ps(sum, e);
        }
        (max, _mm512_reduce_add_ps(sum))
    }

    /// The AVX2 exp, sixteen lanes at a time.
    #[inline(always)]
    unsafe fn exp(x: __m512) -> __m512 {
        let x = _mm512_max_ps(_mm512_set1_ps(-88.0), x);
        let k = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(super::LN_2_HIGH), x);
        let r = _mm512_fnmadd_ps(k, _mm512_set1_ps(super::LN_2_LOW), r);
        let mut p = _mm512_set1_ps(super::TAYLOR[0]);
        for c in super::TAYLOR[1..].iter().copied() {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let biased = _mm512_add_epi32(_mm512_cvtps_epi32(k), _mm512_set1_epi32(127));
        let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_max_epi32(biased, _mm512_setzero_si512())));
        _mm512_mul_ps(p, scale)
    }

    /// Row r of the tile times `by[r]`.
    #[inline(always)]
    unsafe fn scaled<const R: usize, const W: usize>(acc: &mut [[__m512; W]; R], by: &[f32; R]) {
        for (acc, &by) in acc.iter_mut().zip(by) {
            acc.iter_mut().for_each(|acc| *acc = _mm512_mul_ps(*acc, _mm512_set1_ps(by)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type ShiftedExp = fn(&mut [f32]) -> (f32, f32);

    /// Every form of `shifted_exp` this CPU runs, by name.
    fn exp_kernels() -> Vec<(&'static str, ShiftedExp)> {
        let mut kernels: Vec<(&'static str, ShiftedExp)> = vec![("portable", shifted_exp_portable)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                kernels.push(("avx2", |row| unsafe { avx2::shifted_exp(row) }));
            }
            if has!("avx512f") && has!("fma") {
                kernels.push(("avx512", |row| unsafe { avx512::shifted_exp(row) }));
            }
        }
        kernels
    }

    /// Every form against the definition in f64: rows on and off the 8- and 16-lane vectors, empty,
    /// and spread far enough that exp underflows to 0.
    #[test]
    fn shifted_exp_is_exp_minus_the_max() {
        for (n, spread) in [(0, 1.0), (1, 1.0), (7, 3.0), (8, 1.0), (16, 2.0), (37, 60.0), (513, 10.0)] {
            let row: Vec<f32> = (0..n).map(|i| spread * (((i * 7919) % 1009) as f32 / 1009.0 - 0.5)).collect();
            let max = row.iter().copied().fold(f64::NEG_INFINITY, |m, v| m.max(v as f64));
            let want: Vec<f64> = row.iter().map(|&v| (v as f64 - max).exp()).collect();
            for (kernel, shifted_exp) in exp_kernels() {
                let mut got = row.clone();
                let (got_max, got_sum) = shifted_exp(&mut got);
                assert_eq!(got_max as f64, max, "{n} {kernel}: the max");
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    // x − max rounded to f32 is off by up to half an ulp of it, which e^x keeps
                    // as a relative error.
                    let x = row[i] as f64 - max;
                    let tolerance = w * (x.abs() * f32::EPSILON as f64 / 2.0 + 3e-7);
                    assert!((g as f64 - w).abs() <= tolerance, "{n} {kernel}: at {i}, {g} against {w}");
                }
                let sum: f64 = want.iter().sum();
                assert!((got_sum as f64 - sum).abs() <= 1e-6 * sum.max(1.0), "{n} {kernel}: the sum");
            }
        }
    }

    type Kernel = unsafe fn(&PackedHead, Strided, *mut f32, [usize; 2], &mut Vec<f32>);

    /// Every kernel this CPU runs, by name.
    fn kernels() -> Vec<(&'static str, Kernel)> {
        let mut kernels: Vec<(&'static str, Kernel)> = vec![("portable", attend_portable)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            fn scratch(head: &PackedHead, scores: &mut Vec<f32>) {
                scores.resize(MOST * (head.padded_keys() + head.depth()), 0.0);
            }
            if has!("avx2") && has!("fma") {
                kernels.push(("avx2", |head, q, out, strides, scores| unsafe {
                    scratch(head, scores);
                    avx2::attend(head, q, out, strides, scores)
                }));
            }
            if has!("avx512f") && has!("fma") {
                kernels.push(("avx512", |head, q, out, strides, scores| unsafe {
                    scratch(head, scores);
                    avx512::attend(head, q, out, strides, scores)
                }));
            }
        }
        kernels
    }

    /// Every kernel against the definition in f64: query groups whole and partial, keys and
    /// widths on and off the 16-column panels and the 8-lane vectors, depths of 1 to 64,
    /// transposed inputs and outputs, and scores spread far enough that exp underflows.
    #[test]
    fn attend_is_softmax_of_scores_times_values() {
        let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 - 0.5;
        for (queries, keys, depth, width, spread) in [
            (1, 1, 1, 1, 1.0),
            (7, 13, 5, 4, 1.0),
            (12, 16, 32, 32, 3.0),
            (13, 100, 64, 17, 8.0),
            (6, 33, 3, 40, 60.0),
            (5, 50, 8, 64, 2.0),
            (31, 40, 16, 24, 2.0),
        ] {
            // q transposed ([depth, queries] in memory), k and v row-major, out transposed
            // when the width is odd.
            let q: Vec<f32> = (0..queries * depth).map(|i| spread * value(i, 1)).collect();
            let k: Vec<f32> = (0..keys * depth).map(|i| value(i, 2)).collect();
            let v: Vec<f32> = (0..keys * width).map(|i| value(i, 3)).collect();
            let mut head = PackedHead::default();
            head.pack(
                Strided { data: &k, strides: [depth, 1], shape: [keys, depth] },
                Strided { data: &v, strides: [width, 1], shape: [keys, width] },
            );
            let q_view = Strided { data: &q, strides: [1, queries], shape: [queries, depth] };
            let out_strides = if width % 2 == 1 { [1, queries] } else { [width, 1] };
            for (kernel, attend) in kernels() {
                let mut out = vec![f32::NAN; queries * width];
                let mut scratch = Vec::new();
                unsafe { attend(&head, q_view, out.as_mut_ptr(), out_strides, &mut scratch) };
                for i in 0..queries {
                    let s: Vec<f64> = (0..keys)
                        .map(|n| (0..depth).map(|c| q[c * queries + i] as f64 * k[n * depth + c] as f64).sum())
                        .collect();
                    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let total: f64 = s.iter().map(|x| (x - max).exp()).sum();
                    for j in 0..width {
                        let want: f64 = (0..keys).map(|n| (s[n] - max).exp() / total * v[n * width + j] as f64).sum();
                        let got = out[i * out_strides[0] + j * out_strides[1]] as f64;
                        assert!(
                            (got - want).abs() < 2e-6,
                            "{queries}×{keys}×{depth}→{width} {kernel}: ({i}, {j}) {got} against {want}"
                        );
                    }
                }
            }
        }
    }
}
