//! 3×3 stride-1 convolutions by Winograd's minimal filtering F(2×2, 3×3) (Lavin and Gray,
//! 2016): each 2×2 block of outputs from a 4×4 block of inputs with 16 products per input and
//! output channel instead of 36. The products become 16 matrix products, one per position of
//! the 4×4 transformed block, [c_out, c_in] · [c_in, tiles], which run on `multiply`. That
//! is 2.25× fewer multiply-adds than the direct form, at the price of the transforms (a few
//! additions per input and output value, as costly as the products at 16 channels: `man`
//! uses this form from 32) and of rounding in a different order (the transforms' sums are
//! exact up to f32's rounding: the tests hold the result to the definition within 1e-5
//! relative).
//!
//! With d a 4×4 input block and g a 3×3 filter, the output block is Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A,
//! the correlation that convolution layers compute, with
//! Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0; 0 1 0 −1], G = [1 0 0; ½ ½ ½; ½ −½ ½; 0 0 1] and
//! Aᵀ = [1 1 1 0; 0 1 −1 −1].

use crate::gemm::{multiply, Bias, Panels, Strided};

/// Positions of a transformed block.
const POSITIONS: usize = 16;

/// The filters of a 3×3 convolution transformed for F(2×2, 3×3): per position, the matrix
/// [c_out, c_in] of (G g Gᵀ) at that position for every filter g, and the bias.
#[derive(Debug, Clone, PartialEq)]
pub struct WinogradFilters {
    /// [16][c_out][c_in].
    transformed: Vec<f32>,
    bias: Vec<f32>,
    c_out: usize,
    c_in: usize,
    /// Outputs as max(x, 0) (a ReLU after the convolution; NaN becomes 0, as f32::max).
    rectified: bool,
}

impl WinogradFilters {
    /// From filters [c_out, c_in, 3, 3] (row-major) and a bias of c_out values or one for all.
    pub fn new(filters: &[f32], bias: &[f32], c_out: usize, c_in: usize) -> Self {
        assert_eq!(filters.len(), c_out * c_in * 9, "filters of [c_out, c_in, 3, 3]");
        assert!(bias.len() == 1 || bias.len() == c_out, "a bias of c_out values or one");
        let mut transformed = vec![0.0; POSITIONS * c_out * c_in];
        for o in 0..c_out {
            for c in 0..c_in {
                let g = &filters[(o * c_in + c) * 9..][..9];
                // G g: 4 rows of 3, then (G g) Gᵀ: 4 × 4.
                let mut gg = [[0.0f32; 3]; 4];
                for x in 0..3 {
                    let column = [g[x], g[3 + x], g[6 + x]];
                    for (i, value) in transform_filter_column(column).into_iter().enumerate() {
                        gg[i][x] = value;
                    }
                }
                for (i, row) in gg.iter().enumerate() {
                    for (k, value) in transform_filter_column(*row).into_iter().enumerate() {
                        transformed[((i * 4 + k) * c_out + o) * c_in + c] = value;
                    }
                }
            }
        }
        let bias = (0..c_out).map(|o| bias[if bias.len() == 1 { 0 } else { o }]).collect();
        Self { transformed, bias, c_out, c_in, rectified: false }
    }

    /// The same filters, with outputs rectified (max(x, 0)) when `rectified`.
    pub fn rectified(self, rectified: bool) -> Self {
        Self { rectified, ..self }
    }

    /// Position p's [c_out, c_in] matrix.
    fn at(&self, p: usize) -> Strided<'_> {
        let size = self.c_out * self.c_in;
        Strided { data: &self.transformed[p * size..][..size], strides: [self.c_in, 1], shape: [self.c_out, self.c_in] }
    }
}

/// G v for a column v of three taps.
fn transform_filter_column([a, b, c]: [f32; 3]) -> [f32; 4] {
    [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c]
}

/// One channel-major input image [c_in, h, w] and the zero padding above and left of it.
#[derive(Debug, Clone, Copy)]
pub struct PaddedImage<'a> {
    pub data: &'a [f32],
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub top: usize,
    pub left: usize,
}

/// Where a run of output blocks writes: channel o's output row y at `out + o * plane + y *
/// out_w`, rows below `out_h` and columns right of `out_w` not written.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    pub out: *mut f32,
    pub plane: usize,
    pub out_h: usize,
    pub out_w: usize,
}

/// Buffers of one thread's runs, kept between them so that their memory is reused.
#[derive(Debug, Default)]
pub struct WinogradScratch {
    /// Per position, the transformed input blocks [c_in, tiles].
    inputs: Vec<Panels>,
    /// Per position, the products [c_out, tiles].
    products: Vec<f32>,
    /// An input row's transform, and the four rows' transformed values [4 rows][4][tiles].
    row: RowTransform,
    rows: Vec<f32>,
}

/// Output rows 2·`tile_row` and 2·`tile_row` + 1, columns 2·`tiles.start` .. 2·`tiles.end`,
/// of the convolution of `image` (padding as it says, on the other sides as the output size
/// needs) with `filters`.
///
/// # Safety
/// Those rows and columns of every output channel must be valid for writes (where below
/// `out_h` and left of `out_w`) and neither read nor written by anyone else during the call.
pub unsafe fn winograd_tiles(
    filters: &WinogradFilters,
    scratch: &mut WinogradScratch,
    image: PaddedImage,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    output: Output,
) {
    assert_eq!(image.c_in, filters.c_in, "the filters' input channels");
    assert!(image.data.len() >= image.c_in * image.h * image.w, "an image of c_in × h × w");
    let n = tiles.len();
    if n == 0 {
        return;
    }
    scratch.inputs.resize_with(POSITIONS, Panels::default);
    for panels in &mut scratch.inputs {
        panels.reshape(filters.c_in, n);
    }
    for c in 0..filters.c_in {
        transform_input(image, c, tile_row, tiles.clone(), scratch);
    }
    scratch.products.resize(POSITIONS * filters.c_out * n, 0.0);
    for p in 0..POSITIONS {
        let c = scratch.products[p * filters.c_out * n..].as_mut_ptr();
        // SAFETY: [c_out, n] of the products buffer, ours alone.
        multiply(filters.at(p), &scratch.inputs[p], Bias::None, c, [n, 1]);
    }
    for o in 0..filters.c_out {
        transform_output(filters, o, tile_row, tiles.clone(), scratch, output);
    }
}

/// Channel c's input blocks of the run, transformed (Bᵀ d B), into `scratch.inputs`.
fn transform_input(
    image: PaddedImage,
    c: usize,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    scratch: &mut WinogradScratch,
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA.
        return unsafe { transform_input_avx2(image, c, tile_row, tiles, scratch) };
    }
    transform_input_portable(image, c, tile_row, tiles, scratch)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_input_avx2(
    image: PaddedImage,
    c: usize,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    scratch: &mut WinogradScratch,
) {
    transform_input_portable(image, c, tile_row, tiles, scratch)
}

/// `transform_input` in plain loops over the tiles, which the compiler vectorises (with AVX2
/// inside `transform_input_avx2`).
#[inline(always)]
fn transform_input_portable(
    image: PaddedImage,
    c: usize,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    scratch: &mut WinogradScratch,
) {
    let n = tiles.len();
    scratch.rows.resize(16 * n, 0.0);
    for r in 0..4 {
        let out = &mut scratch.rows[r * 4 * n..][..4 * n];
        scratch.row.transform(image, c, 2 * tile_row + r, tiles.clone(), out);
    }
    // Bᵀ (d B): the same combinations of the four rows, for each column k, written into the
    // panels where the products read them.
    for k in 0..4 {
        let rows = &scratch.rows;
        let at = |r: usize| &rows[(r * 4 + k) * n..][..n];
        let (r0, r1, r2, r3) = (at(0), at(1), at(2), at(3));
        for i in 0..4 {
            for (p, lanes) in scratch.inputs[i * 4 + k].row_chunks_mut(c).enumerate() {
                let t = p * 16..p * 16 + lanes.len();
                let (r0, r1, r2, r3) = (&r0[t.clone()], &r1[t.clone()], &r2[t.clone()], &r3[t]);
                match i {
                    0 => lanes.iter_mut().zip(r0.iter().zip(r2)).for_each(|(v, (a, b))| *v = a - b),
                    1 => lanes.iter_mut().zip(r1.iter().zip(r2)).for_each(|(v, (a, b))| *v = a + b),
                    2 => lanes.iter_mut().zip(r2.iter().zip(r1)).for_each(|(v, (a, b))| *v = a - b),
                    _ => lanes.iter_mut().zip(r1.iter().zip(r3)).for_each(|(v, (a, b))| *v = a - b),
                }
            }
        }
    }
}

/// One input row transformed along its columns (d B): its buffers, kept between rows.
#[derive(Debug, Default)]
struct RowTransform {
    padded: Vec<f32>,
    even: Vec<f32>,
    odd: Vec<f32>,
}

impl RowTransform {
    /// Channel c's input row `padded_row` (counted from the top padding's first row), columns
    /// 2·tiles.start − left .. + 2n + 2 (zero outside the image), as the four values of each
    /// tile t's d B: `out` [4][n].
    #[inline(always)]
    fn transform(
        &mut self,
        image: PaddedImage,
        c: usize,
        padded_row: usize,
        tiles: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let n = tiles.len();
        let channel = &image.data[c * image.h * image.w..][..image.h * image.w];
        self.even.resize(n + 1, 0.0);
        self.odd.resize(n + 1, 0.0);
        // The even and odd columns: straight from the image where all of them lie inside it,
        // through a zero-padded copy at the edges.
        let (even, odd) = (&mut self.even[..n + 1], &mut self.odd[..n + 1]);
        let y = padded_row.checked_sub(image.top).filter(|&y| y < image.h);
        let first = (2 * tiles.start).checked_sub(image.left).filter(|&x| x + 2 * n + 2 <= image.w);
        let row = y.map(|y| &channel[y * image.w..][..image.w]);
        match (row, first) {
            (Some(row), Some(x)) => split_columns(&row[x..][..2 * n + 2], even, odd),
            _ => {
                self.padded.resize(2 * n + 2, 0.0);
                crate::pad_row(&mut self.padded[..2 * n + 2], row, 2 * tiles.start, image.left);
                split_columns(&self.padded[..2 * n + 2], even, odd);
            }
        }
        // Columns 2t .. 2t + 4 are even[t], odd[t], even[t+1], odd[t+1].
        let (e, o) = (&self.even[..n + 1], &self.odd[..n + 1]);
        let (k0, rest) = out[..4 * n].split_at_mut(n);
        let (k1, rest) = rest.split_at_mut(n);
        let (k2, k3) = rest.split_at_mut(n);
        for t in 0..n {
            k0[t] = e[t] - e[t + 1];
            k1[t] = o[t] + e[t + 1];
            k2[t] = e[t + 1] - o[t];
            k3[t] = o[t] - o[t + 1];
        }
    }
}

/// A row's even and odd columns.
#[inline(always)]
fn split_columns(row: &[f32], even: &mut [f32], odd: &mut [f32]) {
    for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(row.chunks_exact(2)) {
        (*e, *o) = (pair[0], pair[1]);
    }
}

/// Channel o's products of the run, transformed back (Aᵀ M A), with the bias and the ReLU,
/// into the output.
unsafe fn transform_output(
    filters: &WinogradFilters,
    o: usize,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    scratch: &WinogradScratch,
    output: Output,
) {
    let n = tiles.len();
    let products: [&[f32]; POSITIONS] = std::array::from_fn(|p| &scratch.products[(p * filters.c_out + o) * n..][..n]);
    let (bias, rectified) = (filters.bias[o], filters.rectified);
    let rows = [2 * tile_row, 2 * tile_row + 1]
        .map(|y| (y < output.out_h).then(|| output.out.add(o * output.plane + y * output.out_w)));
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // Runs of 8 tiles whose 16 output columns are all inside.
        let whole = (output.out_w / 2).saturating_sub(tiles.start).min(n) / 8 * 8;
        transform_output_avx2(&products, (bias, rectified), rows, 2 * tiles.start, whole);
        done = whole;
    }
    for t in done..n {
        let block = output_block(&products, t);
        for (dy, row) in rows.iter().enumerate() {
            let Some(row) = row else { continue };
            for dx in 0..2 {
                let x = 2 * (tiles.start + t) + dx;
                if x < output.out_w {
                    let v = block[dy * 2 + dx] + bias;
                    *row.add(x) = if rectified { v.max(0.0) } else { v };
                }
            }
        }
    }
}

/// Tile t's 2×2 outputs [y00, y01, y10, y11] from its 16 products m (position i·4 + k):
/// Aᵀ M gives the rows s0 = m0k + m1k + m2k and s1 = m1k − m2k − m3k, and · A the same along
/// the columns.
fn output_block(m: &[&[f32]; POSITIONS], t: usize) -> [f32; 4] {
    let s0: [f32; 4] = std::array::from_fn(|k| m[k][t] + m[4 + k][t] + m[8 + k][t]);
    let s1: [f32; 4] = std::array::from_fn(|k| m[4 + k][t] - m[8 + k][t] - m[12 + k][t]);
    [s0[0] + s0[1] + s0[2], s0[1] - s0[2] - s0[3], s1[0] + s1[1] + s1[2], s1[1] - s1[2] - s1[3]]
}

/// `output_block` for the first `tiles` tiles (a multiple of 8), 8 at a time, stored as
/// pairs of columns from column `x0` of each row there is.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_output_avx2(
    m: &[&[f32]; POSITIONS],
    (bias, rectified): (f32, bool),
    rows: [Option<*mut f32>; 2],
    x0: usize,
    tiles: usize,
) {
    use std::arch::x86_64::*;
    let (bias, zero) = (_mm256_set1_ps(bias), _mm256_setzero_ps());
    let finish = |v: __m256| {
        let v = _mm256_add_ps(v, bias);
        if rectified {
            _mm256_max_ps(v, zero)
        } else {
            v
        }
    };
    for t in (0..tiles).step_by(8) {
        let at = |p: usize| _mm256_loadu_ps(m[p].as_ptr().add(t));
        let s0: [__m256; 4] = std::array::from_fn(|k| _mm256_add_ps(_mm256_add_ps(at(k), at(4 + k)), at(8 + k)));
        let s1: [__m256; 4] = std::array::from_fn(|k| _mm256_sub_ps(_mm256_sub_ps(at(4 + k), at(8 + k)), at(12 + k)));
        let pairs = [
            (_mm256_add_ps(_mm256_add_ps(s0[0], s0[1]), s0[2]), _mm256_sub_ps(_mm256_sub_ps(s0[1], s0[2]), s0[3])),
            (_mm256_add_ps(_mm256_add_ps(s1[0], s1[1]), s1[2]), _mm256_sub_ps(_mm256_sub_ps(s1[1], s1[2]), s1[3])),
        ];
        for (row, (left, right)) in rows.iter().zip(pairs) {
            let Some(row) = row else { continue };
            store_interleaved(row.add(x0 + 2 * t), finish(left), finish(right));
        }
    }
}

/// left[0], right[0], left[1], right[1], … at `at` (16 values).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn store_interleaved(at: *mut f32, left: std::arch::x86_64::__m256, right: std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    let (low, high) = (_mm256_unpacklo_ps(left, right), _mm256_unpackhi_ps(left, right));
    _mm256_storeu_ps(at, _mm256_permute2f128_ps(low, high, 0x20));
    _mm256_storeu_ps(at.add(8), _mm256_permute2f128_ps(low, high, 0x31));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the convolution's definition in f64, at odd and even sizes, with the padding
    /// of 1 all round and none, plain and rectified, the run of tiles whole and split.
    #[test]
    fn winograd_is_the_convolution() {
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        for (c_in, c_out, h, w, pad) in
            [(3, 5, 7, 9, 1), (16, 7, 6, 21, 1), (4, 3, 5, 40, 1), (2, 3, 9, 8, 0), (1, 1, 3, 3, 0)]
        {
            let image: Vec<f32> = (0..c_in * h * w).map(|i| value(i, 1)).collect();
            let filters: Vec<f32> = (0..c_out * c_in * 9).map(|i| value(i, 2)).collect();
            let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
            let (out_h, out_w) = (h + 2 * pad - 2, w + 2 * pad - 2);
            for rectified in [false, true] {
                let packed = WinogradFilters::new(&filters, &bias, c_out, c_in).rectified(rectified);
                let tiles = out_w.div_ceil(2);
                for split in [tiles, 1, tiles.div_ceil(2)] {
                    let mut out = vec![f32::NAN; c_out * out_h * out_w];
                    let mut scratch = WinogradScratch::default();
                    let image = PaddedImage { data: &image, c_in, h, w, top: pad, left: pad };
                    let output = Output { out: out.as_mut_ptr(), plane: out_h * out_w, out_h, out_w };
                    for tile_row in 0..out_h.div_ceil(2) {
                        for start in (0..tiles).step_by(split) {
                            // SAFETY: one thread, the whole output ours.
                            unsafe {
                                winograd_tiles(
                                    &packed,
                                    &mut scratch,
                                    image,
                                    tile_row,
                                    start..(start + split).min(tiles),
                                    output,
                                )
                            };
                        }
                    }
                    for (o, y, x) in
                        (0..c_out).flat_map(|o| (0..out_h).flat_map(move |y| (0..out_w).map(move |x| (o, y, x))))
                    {
                        let mut sum = bias[o] as f64;
                        let mut scale = bias[o].abs() as f64;
                        for c in 0..c_in {
                            for dy in 0..3 {
                                for dx in 0..3 {
                                    let (iy, ix) = ((y + dy) as i64 - pad as i64, (x + dx) as i64 - pad as i64);
                                    if (0..h as i64).contains(&iy) && (0..w as i64).contains(&ix) {
                                        let term = filters[((o * c_in + c) * 3 + dy) * 3 + dx] as f64
                                            * image.data[(c * h + iy as usize) * w + ix as usize] as f64;
                                        sum += term;
                                        scale += term.abs();
                                    }
                                }
                            }
                        }
                        let want = if rectified { sum.max(0.0) } else { sum };
                        let got = out[(o * out_h + y) * out_w + x] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * scale.max(1.0),
                            "{c_in}→{c_out} {h}×{w} pad {pad} split {split} ({o}, {y}, {x}): {got} against {want}"
                        );
                    }
                }
            }
        }
    }
}
