//! The inner loops of `man`'s tract kernels that no kernel crate at hand provides. They live in
//! a crate of their own so that they are built at opt-level 3 without debug assertions in every
//! profile (see the workspace's `Cargo.toml`): `man` itself builds at opt-level 1 with debug
//! assertions for the test suite, where these loops are not vectorised and every unaligned
//! load carries a check, 5–8× slower.

mod attention;
mod gemm;
mod winograd;

pub use attention::{attend, attend_portable, shifted_exp, shifted_exp_portable, PackedHead};
pub use gemm::{multiply, multiply_parts, multiply_portable, Bias, Panels, Strided};
pub use winograd::{
    winograd_tiles, Output, PaddedImage, WinogradFilters, WinogradScratch, BLOCK as WINOGRAD_BLOCK,
    POSITIONS as WINOGRAD_POSITIONS,
};

/// The widest vector instructions the kernels use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Portable,
    /// AVX2 and FMA.
    Avx2,
    /// AVX-512F, with AVX2 and FMA.
    Avx512,
}

/// The CPU's level, or a lower one if the environment variable `MAN_SIMD` names it
/// (`avx2` or `portable`): to compare the forms in one build, or to get on this CPU the
/// numbers of one without AVX-512 (their sums are in another order). Read once per process.
pub fn level() -> Level {
    static LEVEL: std::sync::OnceLock<Level> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        let cpu = cpu_level();
        match std::env::var("MAN_SIMD").as_deref() {
            Ok("portable") => Level::Portable,
            Ok("avx2") => cpu.min(Level::Avx2),
            _ => cpu,
        }
    })
}

pub(crate) fn cpu_level() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            return if has!("avx512f") { Level::Avx512 } else { Level::Avx2 };
        }
    }
    Level::Portable
}

/// out = x + y, element by element (over the shortest of the three).
pub fn add(out: &mut [f32], x: &[f32], y: &[f32]) {
    for ((o, a), b) in out.iter_mut().zip(x).zip(y) {
        *o = a + b;
    }
}

/// out = x · y, element by element (over the shortest of the three).
pub fn mul(out: &mut [f32], x: &[f32], y: &[f32]) {
    for ((o, a), b) in out.iter_mut().zip(x).zip(y) {
        *o = a * b;
    }
}

/// out[j] = row[first + j − left] where that column lies in `row`, zero elsewhere (and
/// everywhere without a row): a window of a zero-padded input row, the padding `left` columns
/// wide, from padded column `first` on.
pub fn pad_row(out: &mut [f32], row: Option<&[f32]>, first: usize, left: usize) {
    let Some(row) = row else { return out.fill(0.0) };
    let lead = left.saturating_sub(first).min(out.len());
    let from = (first + lead).saturating_sub(left).min(row.len());
    let inside = (row.len() - from).min(out.len() - lead);
    out[..lead].fill(0.0);
    out[lead..lead + inside].copy_from_slice(&row[from..][..inside]);
    out[lead + inside..].fill(0.0);
}

/// sums += x², element by element (over the shorter of the two): a multiply, then an add, as
/// tract's Square and Sum.
pub fn add_squares(sums: &mut [f32], x: &[f32]) {
    for (s, v) in sums.iter_mut().zip(x) {
        *s += v * v;
    }
}

/// out ·= by, element by element (over the shorter of the two).
pub fn scale(out: &mut [f32], by: &[f32]) {
    for (o, b) in out.iter_mut().zip(by) {
        *o *= b;
    }
}

/// out += a · x, element by element (over the shorter of the two): a multiply, then an add, as
/// tract's resampling adds each tap.
pub fn axpy(out: &mut [f32], a: f32, x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// One row resampled along itself: out[i] = Σ_k weights[i·w + k] · row[indices[i·w + k]] for
/// w = `window`, the taps added in order from zero, skipping zero weights (tract's resampling,
/// term for term); 0 where `extrapolated[i]`.
pub fn resample_row(
    out: &mut [f32],
    row: &[f32],
    window: usize,
    indices: &[usize],
    weights: &[f32],
    extrapolated: &[bool],
) {
    for (i, o) in out.iter_mut().enumerate() {
        let mut sum = 0.0;
        if !extrapolated[i] {
            for (&at, &w) in indices[i * window..][..window].iter().zip(&weights[i * window..][..window]) {
                if w != 0.0 {
                    sum += w * row[at];
                }
            }
        }
        *o = sum;
    }
}

/// One input row of a max pooling whose windows of `k` tile the row: each output takes the
/// larger of itself and its window's values, by tract's comparison (`out < v`), so NaN inputs
/// are passed over as in tract.
pub fn max_pool_row(out: &mut [f32], row: &[f32], k: usize) {
    // The backbones' windows, with their sizes known to the compiler so that it vectorises
    // the folds (and with AVX2 where the CPU has it). An AVX-512 form of the fold of 2 (each
    // window's columns split in registers) was no faster: 16 planes of 640×480 on one core
    // 1.16–1.74 ms with AVX2, 1.26–1.39 with it (the pool is bound by memory).
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        // SAFETY: the CPU has the feature the function is compiled for.
        return unsafe { max_pool_row_avx2(out, row, k) };
    }
    max_pool_row_by_size(out, row, k)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn max_pool_row_avx2(out: &mut [f32], row: &[f32], k: usize) {
    max_pool_row_by_size(out, row, k)
}

#[inline(always)]
fn max_pool_row_by_size(out: &mut [f32], row: &[f32], k: usize) {
    #[inline(always)]
    fn fold<const K: usize>(out: &mut [f32], row: &[f32]) {
        for (o, window) in out.iter_mut().zip(row.chunks_exact(K)) {
            let mut best = *o;
            for &v in window {
                best = if best < v { v } else { best };
            }
            *o = best;
        }
    }
    match k {
        2 => fold::<2>(out, row),
        4 => fold::<4>(out, row),
        _ => {
            for (o, window) in out.iter_mut().zip(row.chunks_exact(k)) {
                for &v in window {
                    if *o < v {
                        *o = v;
                    }
                }
            }
        }
    }
}

/// out[i] = values[at[i]] (over the shorter of `out` and `at`).
///
/// # Panics
/// If an index is outside `values`.
pub fn gather(out: &mut [f32], values: &[f32], at: &[usize]) {
    for (o, &i) in out.iter_mut().zip(at) {
        *o = values[i];
    }
}

/// One row of a column-wise argmax taken row by row: where `row` (row `index` of the matrix)
/// is above the best so far of a column, it becomes the best and `index` its argmax. Strictly
/// above, so the first of equal maxima stays, as in tract's ArgMax; NaN never wins.
pub fn argmax_update(row: &[f32], best: &mut [f32], argmax: &mut [i64], index: i64) {
    for ((x, b), i) in row.iter().zip(best.iter_mut()).zip(argmax.iter_mut()) {
        if *x > *b {
            *b = *x;
            *i = index;
        }
    }
}

/// The argmax of `row` by `argmax_update`'s comparison, as if its values were rows of one
/// column: the first index of the maximum, strictly above a best that starts at f32::MIN (so
/// NaN never wins, and a row with nothing above f32::MIN gives 0).
pub fn row_argmax(row: &[f32]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        // SAFETY: the CPU has the feature the function is compiled for.
        return unsafe { row_argmax_avx2(row) };
    }
    row_argmax_portable(row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row_argmax_avx2(row: &[f32]) -> usize {
    row_argmax_portable(row)
}

/// `row_argmax` in two passes the compiler vectorises: the maximum by sixteen lanes, then
/// where it first is.
#[inline(always)]
fn row_argmax_portable(row: &[f32]) -> usize {
    let mut lanes = [f32::MIN; 16];
    let chunks = row.chunks_exact(16);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (best, &x) in lanes.iter_mut().zip(chunk) {
            *best = if x > *best { x } else { *best };
        }
    }
    let max = lanes.iter().chain(tail).fold(f32::MIN, |best, &x| if x > best { x } else { best });
    if max == f32::MIN {
        return 0;
    }
    row.iter().position(|&x| x == max).unwrap_or(0)
}

/// Rows of a Sinkhorn iteration's sweep over its kernel K: `(rows, b, part, μ, a)`, with
/// `a.len()` rows of `b.len()` columns one after the other → for each row r, a[r] = μ[r] ·
/// recip(row·b), then part += a[r] · row. The numbers are those of a dot product followed by
/// tract's Recip and Mul.
pub type RowSweep = fn(&[f32], &[f32], &mut [f32], &[f32], &mut [f32]);

/// The rows kernel for this CPU, chosen once per sweep rather than per task.
pub fn row_sweep_kernel() -> RowSweep {
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx512 {
        // SAFETY: the CPU has the features the kernel is compiled for.
        return |rows, b, part, mu, a| unsafe { row_sweep_avx512(rows, b, part, mu, a) };
    }
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        // SAFETY: the CPU has the features the kernel is compiled for.
        return |rows, b, part, mu, a| unsafe { row_sweep_avx2(rows, b, part, mu, a) };
    }
    row_sweep_portable
}

/// The rows kernel without SIMD intrinsics (other CPUs; also the reference the tests hold the
/// intrinsics to).
pub fn row_sweep_portable(rows: &[f32], b: &[f32], part: &mut [f32], mu: &[f32], a: &mut [f32]) {
    let n = b.len().min(part.len());
    for ((row, a), &mu) in rows.chunks(b.len()).zip(a.iter_mut()).zip(mu) {
        // Eight partial sums, so that the compiler vectorises the dot product.
        let mut sums = [0f32; 8];
        let (row_body, b_body) = (row[..n].chunks_exact(8), b[..n].chunks_exact(8));
        let tail: f32 = row_body.remainder().iter().zip(b_body.remainder()).map(|(x, y)| x * y).sum();
        for (x, y) in row_body.zip(b_body) {
            for lane in 0..8 {
                sums[lane] += x[lane] * y[lane];
            }
        }
        *a = mu * (sums.iter().sum::<f32>() + tail).recip();
        for (p, x) in part[..n].iter_mut().zip(&row[..n]) {
            *p += *a * x;
        }
    }
}

/// Checks the shapes of a rows kernel's operands: `a.len()` rows of b's columns, and a part
/// and a μ to match.
fn check_sweep(rows: &[f32], b: &[f32], part: &[f32], mu: &[f32], a: &[f32]) {
    assert!(rows.len() == a.len() * b.len() && part.len() == b.len() && mu.len() >= a.len(), "a sweep's shapes");
}

/// Rows the vector forms of the sweep take at a time.
const SWEEP_ROWS: usize = 4;

/// A sweep's rows by blocks of `SWEEP_ROWS`, then the rows after the last block one at a
/// time: `block(rows, μ, a)` sweeps the rows of one block (or one row) into part.
#[inline(always)]
fn by_blocks(rows: &[f32], n: usize, mu: &[f32], a: &mut [f32], mut block: impl FnMut(&[f32], &[f32], &mut [f32])) {
    if n == 0 {
        return;
    }
    let blocked = a.len() / SWEEP_ROWS * SWEEP_ROWS;
    let mut first = 0;
    while first < a.len() {
        let at = first..first + if first < blocked { SWEEP_ROWS } else { 1 };
        first = at.end;
        block(&rows[at.start * n..], &mu[at.clone()], &mut a[at]);
    }
}

/// `row_sweep_portable` in vectors, `SWEEP_ROWS` rows at a time: their dot products share
/// each load of b, and their shares one load and store of part. One row at a time, with its
/// share added in the loop of the next row's dot product, the loads and stores of b and
/// part held the loop back: on an AMD EPYC (Zen 3), AVX2, 2049 rows of 2049 swept on one
/// core, 16–27 GB/s one row at a time, 26–48 four at a time; on both cores, each on half the
/// rows, 39–42 against 47–55. Each dot product keeps its own four accumulators, so the sums
/// are those of one row at a time, to the bit. `$sweep` is the kernel, `$block` its loop over
/// a block of `R` rows: their dot products, then their shares, added to part in row order.
macro_rules! row_sweep {
    ($sweep:ident, $block:ident, $features:literal, $width:literal, $zero:ident, $set1:ident,
     $loadu:ident, $storeu:ident, $add:ident, $fmadd:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $sweep(rows: &[f32], b: &[f32], part: &mut [f32], mu: &[f32], a: &mut [f32]) {
            check_sweep(rows, b, part, mu, a);
            by_blocks(rows, b.len(), mu, a, |rows, mu, a| match a.len() {
                SWEEP_ROWS => $block::<SWEEP_ROWS>(rows, b, part, mu, a),
                _ => $block::<1>(rows, b, part, mu, a),
            });
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[inline]
        unsafe fn $block<const R: usize>(rows: &[f32], b: &[f32], part: &mut [f32], mu: &[f32], a: &mut [f32]) {
            use std::arch::x86_64::*;
            let n = b.len();
            assert!(rows.len() >= R * n && part.len() == n && mu.len() == R && a.len() == R, "a block's shapes");
            let (wide, narrow) = (n / (4 * $width) * (4 * $width), n / $width * $width);
            let (k, bp, p) = (rows.as_ptr(), b.as_ptr(), part.as_mut_ptr());
            // Four accumulators per row hide the FMA latency.
            let mut sums = [[$zero(); 4]; R];
            for i in (0..wide).step_by(4 * $width) {
                for lane in 0..4 {
                    let at = i + $width * lane;
                    let y = $loadu(bp.add(at));
                    for (q, row) in sums.iter_mut().enumerate() {
                        row[lane] = $fmadd($loadu(k.add(q * n + at)), y, row[lane]);
                    }
                }
            }
            let mut scales = [$zero(); R];
            for q in 0..R {
                let [s0, s1, s2, s3] = sums[q];
                let mut lanes = [0f32; $width];
                $storeu(lanes.as_mut_ptr(), $add($add(s0, s1), $add(s2, s3)));
                let row = &rows[q * n..][..n];
                let dot =
                    lanes.iter().sum::<f32>() + row[wide..].iter().zip(&b[wide..]).map(|(x, y)| x * y).sum::<f32>();
                a[q] = mu[q] * dot.recip();
                scales[q] = $set1(a[q]);
            }
            for i in (0..narrow).step_by($width) {
                let mut share = $loadu(p.add(i));
                for (q, scale) in scales.iter().enumerate() {
                    share = $fmadd(*scale, $loadu(k.add(q * n + i)), share);
                }
                $storeu(p.add(i), share);
            }
            for (j, out) in part.iter_mut().enumerate().skip(narrow) {
                for (q, scale) in a.iter().enumerate() {
                    *out += scale * rows[q * n + j];
                }
            }
        }
    };
}

row_sweep!(
    row_sweep_avx2,
    sweep_rows_avx2,
    "avx2,fma",
    8,
    _mm256_setzero_ps,
    _mm256_set1_ps,
    _mm256_loadu_ps,
    _mm256_storeu_ps,
    _mm256_add_ps,
    _mm256_fmadd_ps
);
// The AVX-512 form is timed on no machine yet: none of the sessions since the blocks were
// measured has had AVX-512. Its tests run on an emulated one (`tests/avx512-emulated.sh`).
row_sweep!(
    row_sweep_avx512,
    sweep_rows_avx512,
    "avx512f",
    16,
    _mm512_setzero_ps,
    _mm512_set1_ps,
    _mm512_loadu_ps,
    _mm512_storeu_ps,
    _mm512_add_ps,
    _mm512_fmadd_ps
);

/// Output channels a direct convolution computes together: each input value loaded once
/// serves four of them.
pub const CONV_CHANNELS: usize = 4;

/// The filters and bias of a stride-1 convolution packed for `conv_row`: output channels in
/// groups of `CONV_CHANNELS` (the last group filled with zeros), each group's taps
/// [c_in][kh][kw][CONV_CHANNELS], so a tap's four weights lie side by side.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedFilters {
    taps: Vec<f32>,
    bias: Vec<f32>,
    c_out: usize,
    c_in: usize,
    kernel: [usize; 2],
    /// Outputs as max(x, 0) (a ReLU after the convolution; NaN becomes 0, as f32::max).
    rectified: bool,
}

impl PackedFilters {
    /// From filters [c_out, c_in, kh, kw] (row-major) and a bias of c_out values or one for
    /// all.
    pub fn new(filters: &[f32], bias: &[f32], c_out: usize, c_in: usize, kernel: [usize; 2]) -> Self {
        let taps_per_channel = c_in * kernel[0] * kernel[1];
        assert_eq!(filters.len(), c_out * taps_per_channel, "filters of [c_out, c_in, kh, kw]");
        assert!(bias.len() == 1 || bias.len() == c_out, "a bias of c_out values or one");
        let groups = c_out.div_ceil(CONV_CHANNELS);
        let mut taps = vec![0.0; groups * CONV_CHANNELS * taps_per_channel];
        let mut padded_bias = vec![0.0; groups * CONV_CHANNELS];
        for o in 0..c_out {
            let (group, lane) = (o / CONV_CHANNELS, o % CONV_CHANNELS);
            for t in 0..taps_per_channel {
                taps[(group * taps_per_channel + t) * CONV_CHANNELS + lane] = filters[o * taps_per_channel + t];
            }
            padded_bias[o] = bias[if bias.len() == 1 { 0 } else { o }];
        }
        Self { taps, bias: padded_bias, c_out, c_in, kernel, rectified: false }
    }

    /// The same filters, with outputs rectified (max(x, 0)) when `rectified`.
    pub fn rectified(self, rectified: bool) -> Self {
        Self { rectified, ..self }
    }
}

/// The padded input rows one output row reads: input channel `c`, kernel row `dy`, column `x`
/// (the padding's columns included) at `data[c * channel_stride + dy * row_stride + x]`.
#[derive(Debug, Clone, Copy)]
pub struct Window<'a> {
    pub data: &'a [f32],
    pub channel_stride: usize,
    pub row_stride: usize,
}

/// One output row of a stride-1 convolution, computed directly rather than through a patch
/// matrix (for few output channels a GEMM spends more on packing patches than on products):
/// out[o][x] = bias[o] + Σ_c Σ_dy Σ_dx filters[o][c][dy][dx] · window[c][dy][x + dx] for x <
/// `out_w`, channel o's row at `out + o * out_stride`.
///
/// # Safety
/// For every o < c_out, `out + o * out_stride .. + out_w` must be valid for writes and neither
/// read nor written by anyone else during the call.
pub unsafe fn conv_row(filters: &PackedFilters, window: Window, out: *mut f32, out_stride: usize, out_w: usize) {
    let [kh, kw] = filters.kernel;
    if filters.c_in == 0 || out_w == 0 {
        for o in 0..filters.c_out {
            let bias = if filters.rectified { filters.bias[o].max(0.0) } else { filters.bias[o] };
            std::slice::from_raw_parts_mut(out.add(o * out_stride), out_w).fill(bias);
        }
        return;
    }
    let last = (filters.c_in - 1) * window.channel_stride + (kh - 1) * window.row_stride + out_w + kw - 1;
    assert!(window.data.len() >= last, "the window holds every row and column the output reads");
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx512 {
        return conv_row_avx512(filters, window, out, out_stride, out_w);
    }
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        return conv_row_avx2(filters, window, out, out_stride, out_w);
    }
    conv_row_portable(filters, window, out, out_stride, out_w);
}

/// `conv_row` without SIMD intrinsics (other CPUs, and the reference the tests hold the
/// intrinsics to).
///
/// # Safety
/// As `conv_row`; the window as `conv_row` asserts.
pub unsafe fn conv_row_portable(
    filters: &PackedFilters,
    window: Window,
    out: *mut f32,
    out_stride: usize,
    out_w: usize,
) {
    let [kh, kw] = filters.kernel;
    let taps = filters.c_in * kh * kw;
    for o in 0..filters.c_out {
        let (group, lane) = (o / CONV_CHANNELS, o % CONV_CHANNELS);
        let weights = &filters.taps[group * taps * CONV_CHANNELS..][..taps * CONV_CHANNELS];
        for x in 0..out_w {
            let mut sum = filters.bias[o];
            for c in 0..filters.c_in {
                for dy in 0..kh {
                    let row = &window.data[c * window.channel_stride + dy * window.row_stride + x..];
                    for dx in 0..kw {
                        sum += weights[((c * kh + dy) * kw + dx) * CONV_CHANNELS + lane] * row[dx];
                    }
                }
            }
            *out.add(o * out_stride + x) = if filters.rectified { sum.max(0.0) } else { sum };
        }
    }
}

/// `conv_row` on AVX2: four output channels by 16 columns in eight accumulators (each tap: two
/// loads of input, four broadcasts of weights, eight FMAs; twelve accumulators leave the
/// compiler too few registers and it spills), then by 8 columns, then the last columns with
/// masked loads and stores.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn conv_row_avx2(filters: &PackedFilters, window: Window, out: *mut f32, out_stride: usize, out_w: usize) {
    use std::arch::x86_64::*;
    /// One block of `V` vectors of 8 columns from column x for the output channels of
    /// `group`; with `MASKED`, the last vector's columns only where `mask` is set.
    #[inline(always)]
    unsafe fn block<const V: usize, const MASKED: bool>(
        filters: &PackedFilters,
        window: Window,
        (group, x): (usize, usize),
        (out, out_stride): (*mut f32, usize),
        mask: __m256i,
    ) {
        let [kh, kw] = filters.kernel;
        let taps = filters.c_in * kh * kw;
        let mut tap = filters.taps.as_ptr().add(group * taps * CONV_CHANNELS);
        let input = window.data.as_ptr();
        let load = |at: *const f32, v: usize| {
            if MASKED && v == V - 1 {
                _mm256_maskload_ps(at, mask)
            } else {
                _mm256_loadu_ps(at)
            }
        };
        let mut acc: [[__m256; V]; CONV_CHANNELS] =
            std::array::from_fn(|lane| [_mm256_set1_ps(filters.bias[group * CONV_CHANNELS + lane]); V]);
        for c in 0..filters.c_in {
            for dy in 0..kh {
                let row = input.add(c * window.channel_stride + dy * window.row_stride + x);
                for dx in 0..kw {
                    let values: [__m256; V] = std::array::from_fn(|v| load(row.add(dx + 8 * v), v));
                    for (lane, acc) in acc.iter_mut().enumerate() {
                        let w = _mm256_broadcast_ss(&*tap.add(lane));
                        for v in 0..V {
                            acc[v] = _mm256_fmadd_ps(w, values[v], acc[v]);
                        }
                    }
                    tap = tap.add(CONV_CHANNELS);
                }
            }
        }
        for (lane, acc) in acc.iter().enumerate() {
            let o = group * CONV_CHANNELS + lane;
            if o < filters.c_out {
                for (v, &sum) in acc.iter().enumerate() {
                    // max(sum, 0) gives 0 for NaN, as f32::max in the portable form.
                    let sum = if filters.rectified { _mm256_max_ps(sum, _mm256_setzero_ps()) } else { sum };
                    let at = out.add(o * out_stride + x + 8 * v);
                    if MASKED && v == V - 1 {
                        _mm256_maskstore_ps(at, mask, sum);
                    } else {
                        _mm256_storeu_ps(at, sum);
                    }
                }
            }
        }
    }
    let full = _mm256_set1_epi32(-1);
    let rest = out_w % 8;
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let rest_mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rest as i32), lanes);
    for group in 0..filters.c_out.div_ceil(CONV_CHANNELS) {
        let mut x = 0;
        while x + 16 <= out_w {
            block::<2, false>(filters, window, (group, x), (out, out_stride), full);
            x += 16;
        }
        if x + 8 <= out_w {
            block::<1, false>(filters, window, (group, x), (out, out_stride), full);
            x += 8;
        }
        if rest > 0 {
            block::<1, true>(filters, window, (group, x), (out, out_stride), rest_mask);
        }
    }
}

/// `conv_row` on AVX-512: as on AVX2, with vectors of 16 columns and the last columns under
/// a mask.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn conv_row_avx512(filters: &PackedFilters, window: Window, out: *mut f32, out_stride: usize, out_w: usize) {
    use std::arch::x86_64::*;
    /// One block of `V` vectors of 16 columns from column x for the output channels of
    /// `group`, the last vector's columns only where `mask` is set.
    #[inline(always)]
    unsafe fn block<const V: usize>(
        filters: &PackedFilters,
        window: Window,
        (group, x): (usize, usize),
        (out, out_stride): (*mut f32, usize),
        mask: __mmask16,
    ) {
        let [kh, kw] = filters.kernel;
        let taps = filters.c_in * kh * kw;
        let mut tap = filters.taps.as_ptr().add(group * taps * CONV_CHANNELS);
        let input = window.data.as_ptr();
        let lanes = |v: usize| if v == V - 1 { mask } else { !0 };
        let mut acc: [[__m512; V]; CONV_CHANNELS] =
            std::array::from_fn(|lane| [_mm512_set1_ps(filters.bias[group * CONV_CHANNELS + lane]); V]);
        for c in 0..filters.c_in {
            for dy in 0..kh {
                let row = input.add(c * window.channel_stride + dy * window.row_stride + x);
                for dx in 0..kw {
                    let values: [__m512; V] =
                        std::array::from_fn(|v| _mm512_maskz_loadu_ps(lanes(v), row.add(dx + 16 * v)));
                    for (lane, acc) in acc.iter_mut().enumerate() {
                        let w = _mm512_set1_ps(*tap.add(lane));
                        for v in 0..V {
                            acc[v] = _mm512_fmadd_ps(w, values[v], acc[v]);
                        }
                    }
                    tap = tap.add(CONV_CHANNELS);
                }
            }
        }
        for (lane, acc) in acc.iter().enumerate() {
            let o = group * CONV_CHANNELS + lane;
            if o < filters.c_out {
                for (v, &sum) in acc.iter().enumerate() {
                    // max(sum, 0) gives 0 for NaN, as f32::max in the portable form.
                    let sum = if filters.rectified { _mm512_max_ps(sum, _mm512_setzero_ps()) } else { sum };
                    _mm512_mask_storeu_ps(out.add(o * out_stride + x + 16 * v), lanes(v), sum);
                }
            }
        }
    }
    let rest = out_w % 16;
    let rest_mask = ((1u32 << rest) - 1) as __mmask16;
    for group in 0..filters.c_out.div_ceil(CONV_CHANNELS) {
        let mut x = 0;
        while x + 32 <= out_w {
            block::<2>(filters, window, (group, x), (out, out_stride), !0);
            x += 32;
        }
        if x + 16 <= out_w {
            block::<1>(filters, window, (group, x), (out, out_stride), !0);
            x += 16;
        }
        if rest > 0 {
            block::<1>(filters, window, (group, x), (out, out_stride), rest_mask);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against `argmax_update` over the row's values as one column (the comparison both
    /// kernels share): ties, NaN, −∞, f32::MIN, an empty row and lengths on and off 16.
    #[test]
    fn row_argmax_is_argmax_update_down_a_column() {
        let rows: Vec<Vec<f32>> = vec![
            vec![],
            vec![f32::NAN, 2.0, 5.0, 5.0],
            vec![f32::NEG_INFINITY; 3],
            vec![f32::MIN, f32::MIN, -1.0e38],
            vec![f32::NAN; 17],
            (0..37).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect(),
            (0..1025).map(|i| ((i * 104_729) % 1009) as f32).collect(),
        ];
        for row in rows {
            let (mut best, mut argmax) = ([f32::MIN], [0i64]);
            for (i, &x) in row.iter().enumerate() {
                argmax_update(&[x], &mut best, &mut argmax, i as i64);
            }
            assert_eq!(row_argmax(&row) as i64, argmax[0], "{row:?}");
            assert_eq!(row_argmax_portable(&row) as i64, argmax[0], "{row:?}");
        }
    }

    /// Every rows kernel this CPU runs, by name.
    fn sweep_kernels() -> Vec<(&'static str, RowSweep)> {
        let mut kernels: Vec<(&'static str, RowSweep)> = vec![("portable", row_sweep_portable)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                kernels.push(("avx2", |rows, b, part, mu, a| unsafe { row_sweep_avx2(rows, b, part, mu, a) }));
            }
            if has!("avx512f") {
                kernels.push(("avx512", |rows, b, part, mu, a| unsafe { row_sweep_avx512(rows, b, part, mu, a) }));
            }
        }
        kernels
    }

    /// Every rows kernel against the definition in f64, at lengths on and off the vector
    /// widths (8, 16, 32, 64) and shorter than one vector, for one row, two, four, five, six
    /// and nine (whole blocks of rows and the rows after them); and the same to the bit as the
    /// rows swept one at a time.
    #[test]
    fn row_sweep_is_a_dot_product_then_an_axpy() {
        for (count, n) in [1, 7, 8, 15, 16, 31, 32, 33, 64, 79, 95, 128, 2049]
            .into_iter()
            .flat_map(|n| [1, 2, 4, 5, 6, 9].map(|c| (c, n)))
        {
            let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 + 0.1;
            let rows: Vec<f32> = (0..count * n).map(|i| value(i, 1)).collect();
            let b: Vec<f32> = (0..n).map(|i| value(i, 2)).collect();
            let start: Vec<f32> = (0..n).map(|i| value(i, 3)).collect();
            let mu: Vec<f32> = (0..count).map(|r| 0.7 + 0.1 * r as f32).collect();
            let want_a: Vec<f64> = (0..count)
                .map(|r| {
                    let dot: f64 = rows[r * n..][..n].iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
                    mu[r] as f64 / dot
                })
                .collect();
            for (name, kernel) in sweep_kernels() {
                let (mut part, mut a) = (start.clone(), vec![f32::NAN; count]);
                kernel(&rows, &b, &mut part, &mu, &mut a);
                for r in 0..count {
                    let (got, want) = (a[r] as f64, want_a[r]);
                    assert!((got - want).abs() <= 1e-6 * want, "{count} × {n} {name}: a[{r}] {got} against {want}");
                }
                for j in 0..n {
                    let want = start[j] as f64 + (0..count).map(|r| want_a[r] * rows[r * n + j] as f64).sum::<f64>();
                    assert!((part[j] as f64 - want).abs() <= 1e-6 * want, "{count} × {n} {name}: part[{j}]");
                }
                let (mut alone_part, mut alone_a) = (start.clone(), vec![f32::NAN; count]);
                for r in 0..count {
                    kernel(&rows[r * n..][..n], &b, &mut alone_part, &mu[r..=r], &mut alone_a[r..=r]);
                }
                assert_eq!((&a, &part), (&alone_a, &alone_part), "{count} × {n} {name}: row by row");
            }
        }
    }

    type ConvRow = unsafe fn(&PackedFilters, Window, *mut f32, usize, usize);

    /// Every row kernel this CPU runs, by name.
    fn conv_kernels() -> Vec<(&'static str, ConvRow)> {
        let mut kernels: Vec<(&'static str, ConvRow)> = vec![("portable", conv_row_portable)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                kernels.push(("avx2", |f, w, out, stride, out_w| unsafe { conv_row_avx2(f, w, out, stride, out_w) }));
            }
            if has!("avx512f") {
                kernels
                    .push(("avx512", |f, w, out, stride, out_w| unsafe { conv_row_avx512(f, w, out, stride, out_w) }));
            }
        }
        kernels
    }

    /// Every row kernel against the convolution's definition in f64, plain and rectified:
    /// output channels on and off the group of four, a non-square kernel, rows on and off the
    /// 8-, 16- and 32-column blocks, and a window whose strides exceed its rows.
    #[test]
    fn conv_row_is_the_convolution() {
        let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 504.5 - 1.0;
        for (c_out, c_in, kernel) in [(5, 3, [3, 3]), (1, 2, [3, 2]), (8, 4, [1, 1]), (16, 16, [3, 3])] {
            for out_w in [1, 7, 8, 16, 23, 24, 25, 32, 47, 57] {
                let [kh, kw] = kernel;
                let (row_stride, channel_stride) = (out_w + kw + 3, (out_w + kw + 3) * (kh + 1));
                let data: Vec<f32> = (0..c_in * channel_stride).map(|i| value(i, 1)).collect();
                let filters: Vec<f32> = (0..c_out * c_in * kh * kw).map(|i| value(i, 2)).collect();
                let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
                let window = Window { data: &data, channel_stride, row_stride };
                let out_stride = out_w + 2;
                for ((kernel_name, conv_row), rectified) in
                    conv_kernels().into_iter().flat_map(|k| [false, true].map(move |r| (k, r)))
                {
                    let packed = PackedFilters::new(&filters, &bias, c_out, c_in, kernel).rectified(rectified);
                    let mut out = vec![f32::NAN; c_out * out_stride];
                    unsafe { conv_row(&packed, window, out.as_mut_ptr(), out_stride, out_w) };
                    for o in 0..c_out {
                        for x in 0..out_w {
                            let mut want = bias[o] as f64;
                            for c in 0..c_in {
                                for dy in 0..kh {
                                    for dx in 0..kw {
                                        let w = filters[((o * c_in + c) * kh + dy) * kw + dx] as f64;
                                        want += w * data[c * channel_stride + dy * row_stride + x + dx] as f64;
                                    }
                                }
                            }
                            if rectified {
                                want = want.max(0.0);
                            }
                            let got = out[o * out_stride + x] as f64;
                            assert!(
                                (got - want).abs() <= 1e-4,
                                "{c_out}x{c_in} {kernel:?} w {out_w} {kernel_name} ({o}, {x}): {got} against {want}"
                            );
                        }
                        assert!(out[o * out_stride + out_w].is_nan(), "nothing written past the row");
                    }
                }
            }
        }
    }

    /// Windows of 2 and 4 (the folds the compiler is given the size of) and of 3, against the
    /// comparison written out: NaN passed over, the running maximum kept, rows long enough for
    /// vectors and an odd tail.
    #[test]
    fn max_pool_row_folds_windows_by_tracts_comparison() {
        type Pool = fn(&mut [f32], &[f32], usize);
        let mut forms: Vec<(&str, Pool)> = vec![("portable", max_pool_row_by_size)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") {
                forms.push(("avx2", |out, row, k| unsafe { max_pool_row_avx2(out, row, k) }));
            }
        }
        // Signed zeros too: the first of equal values stays.
        let value = |i: usize| match i % 11 {
            3 => f32::NAN,
            4 => -0.0,
            5 => 0.0,
            _ => ((i * 7919) % 23) as f32 - 11.0,
        };
        for (name, pool) in forms {
            for (k, n) in [(2, 37), (2, 48), (2, 5), (3, 37), (4, 37)] {
                let row: Vec<f32> = (0..n * k).map(value).collect();
                let start: Vec<f32> = (0..n).map(|i| if i % 5 == 0 { 20.0 } else { f32::MIN }).collect();
                let mut out = start.clone();
                pool(&mut out, &row, k);
                for i in 0..n {
                    let mut want = start[i];
                    for &v in &row[i * k..(i + 1) * k] {
                        if want < v {
                            want = v;
                        }
                    }
                    assert_eq!(out[i].to_bits(), want.to_bits(), "{name}: k {k}, output {i}");
                }
            }
        }
    }

    #[test]
    fn argmax_update_keeps_the_first_of_equal_maxima() {
        let rows = [[1.0, 5.0, f32::NAN, -1.0], [3.0, 5.0, 2.0, f32::NAN], [3.0, 4.0, f32::NAN, -2.0]];
        let (mut best, mut argmax) = ([f32::MIN; 4], [0i64; 4]);
        for (r, row) in rows.iter().enumerate() {
            argmax_update(row, &mut best, &mut argmax, r as i64);
        }
        assert_eq!(argmax, [1, 0, 1, 0]);
        assert_eq!(best, [3.0, 5.0, 2.0, -1.0]);
    }

    #[test]
    fn resampling_adds_the_weighted_taps() {
        let mut out = [1.0; 3];
        axpy(&mut out, 2.0, &[1.0, -1.0, 0.5]);
        assert_eq!(out, [3.0, -1.0, 2.0]);
        let row = [10.0, 20.0, 30.0];
        resample_row(&mut out, &row, 2, &[0, 1, 1, 2, 2, 2], &[0.5, 0.5, 0.25, 0.75, 1.0, 0.0], &[false, false, true]);
        assert_eq!(out, [15.0, 27.5, 0.0]);
    }

    #[test]
    fn gather_reads_each_index() {
        let mut out = [0.0; 3];
        gather(&mut out, &[1.0, 2.0, 3.0, 4.0], &[3, 0, 3]);
        assert_eq!(out, [4.0, 1.0, 4.0]);
    }

    /// Windows inside the row, over its left and right padding, past it, and without a row.
    #[test]
    fn pad_row_is_the_zero_padded_window() {
        let row = [1.0, 2.0, 3.0, 4.0];
        let window = |first: usize, len: usize, row: Option<&[f32]>| {
            let mut out = vec![f32::NAN; len];
            pad_row(&mut out, row, first, 2);
            out
        };
        assert_eq!(window(3, 2, Some(&row)), [2.0, 3.0]);
        assert_eq!(window(0, 8, Some(&row)), [0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 0.0, 0.0]);
        assert_eq!(window(1, 3, Some(&row)), [0.0, 1.0, 2.0]);
        assert_eq!(window(7, 3, Some(&row)), [0.0, 0.0, 0.0]);
        assert_eq!(window(2, 2, None), [0.0, 0.0]);
    }

    #[test]
    fn elementwise_kernels_go_element_by_element() {
        let (x, y) = ([1.0, 2.0, 3.5], [0.5, -2.0, 4.0]);
        let mut out = [0.0; 3];
        add(&mut out, &x, &y);
        assert_eq!(out, [1.5, 0.0, 7.5]);
        mul(&mut out, &x, &y);
        assert_eq!(out, [0.5, -4.0, 14.0]);
        add_squares(&mut out, &y);
        assert_eq!(out, [0.75, 0.0, 30.0]);
        scale(&mut out, &x);
        assert_eq!(out, [0.75, 0.0, 105.0]);
    }
}
