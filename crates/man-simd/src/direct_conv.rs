//! Stride-1 convolutions computed directly, one output row at a time (`conv_row`), from a
//! window of zero-padded input rows (`pad_row` copies them in), `CONV_CHANNELS` output
//! channels at a time.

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
}
