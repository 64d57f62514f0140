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

use crate::gemm::{multiply, Bias, PanelRow, Panels, Strided};
use crate::Level;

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
    /// Zero-padded copies of the run's four input rows where they are not inside the image.
    padded: [Vec<f32>; 4],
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
    winograd_tiles_at(crate::level(), filters, scratch, image, tile_row, tiles, output);
}

/// `winograd_tiles` with the transforms' vector forms up to `level` (the tests run each).
///
/// # Safety
/// As `winograd_tiles`; `level` at most the CPU's.
unsafe fn winograd_tiles_at(
    level: Level,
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
        if c + INPUT_PREFETCH < filters.c_in {
            prefetch_input(image, c + INPUT_PREFETCH, tile_row, tiles.clone());
        }
        transform_input(level, image, c, tile_row, tiles.clone(), scratch);
    }
    scratch.products.resize(POSITIONS * filters.c_out * n, 0.0);
    for p in 0..POSITIONS {
        let c = scratch.products[p * filters.c_out * n..].as_mut_ptr();
        // SAFETY: [c_out, n] of the products buffer, ours alone.
        multiply(filters.at(p), &scratch.inputs[p], Bias::None, c, [n, 1]);
    }
    for o in 0..filters.c_out {
        transform_output(level, filters, o, tile_row, tiles.clone(), scratch, output);
    }
}

/// Channels ahead whose rows of the run `winograd_tiles` asks the CPU to bring into cache.
/// A run reads a few hundred bytes of each of four rows of every channel, a megabyte apart at
/// full resolution: streams too short for the prefetchers to follow. Asked for two channels
/// ahead, the input transforms of a 64-channel 640×480 image took 53 ms against 66 on one
/// core (Xeon; four or eight ahead were no better).
const INPUT_PREFETCH: usize = 2;

/// Asks the CPU to bring channel c's rows of the run into cache.
fn prefetch_input(image: PaddedImage, c: usize, tile_row: usize, tiles: std::ops::Range<usize>) {
    let channel = &image.data[c * image.h * image.w..][..image.h * image.w];
    let first = (2 * tiles.start).saturating_sub(image.left).min(image.w);
    let last = (2 * tiles.end + 2).saturating_sub(image.left).min(image.w);
    for r in 0..4 {
        let Some(y) = (2 * tile_row + r).checked_sub(image.top).filter(|&y| y < image.h) else { continue };
        let row = &channel[y * image.w..][first..last];
        #[cfg(target_arch = "x86_64")]
        for line in row.chunks(16) {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            // SAFETY: a prefetch reads nothing and the address lies inside the row.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(line.as_ptr().cast()) };
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = row;
    }
}

/// Channel c's input blocks of the run, transformed (Bᵀ d B), into `scratch.inputs`: tile t
/// reads columns 2t .. 2t + 4 of the four input rows 2·tile_row .. + 4 (counted from the
/// padding's first row and column).
fn transform_input(
    level: Level,
    image: PaddedImage,
    c: usize,
    tile_row: usize,
    tiles: std::ops::Range<usize>,
    scratch: &mut WinogradScratch,
) {
    let n = tiles.len();
    let channel = &image.data[c * image.h * image.w..][..image.h * image.w];
    let first = (2 * tiles.start).checked_sub(image.left).filter(|&x| x + 2 * n + 2 <= image.w);
    // The rows' 2n + 2 columns: straight from the image where all of them lie inside it, a
    // zero-padded copy at the edges.
    let WinogradScratch { inputs, padded, .. } = scratch;
    let mut padded = padded.iter_mut();
    let rows: [&[f32]; 4] = std::array::from_fn(|r| {
        let padded = padded.next().expect("four rows");
        let y = (2 * tile_row + r).checked_sub(image.top).filter(|&y| y < image.h);
        let row = y.map(|y| &channel[y * image.w..][..image.w]);
        match (row, first) {
            (Some(row), Some(x)) => &row[x..][..2 * n + 2],
            _ => {
                padded.resize(2 * n + 2, 0.0);
                crate::pad_row(padded, row, 2 * tiles.start, image.left);
                &padded[..]
            }
        }
    });
    let outputs: [PanelRow; POSITIONS] = std::array::from_fn(|p| inputs[p].row_mut(c));
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    {
        if level >= Level::Avx512 {
            done = n / 16 * 16;
            // SAFETY: the CPU has AVX-512F; the rows hold 2n + 2 columns and the panels n.
            unsafe { transform_input_avx512(rows, 0..done, &outputs) };
        }
        if level >= Level::Avx2 {
            // SAFETY: the CPU has AVX2; as above.
            unsafe { transform_input_avx2(rows, done..n / 8 * 8, &outputs) };
            done = n / 8 * 8;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = level;
    for t in done..n {
        let d: [&[f32]; 4] = rows.map(|row| &row[2 * t..][..4]);
        // d B along each row, then Bᵀ (d B) down the columns, in the AVX2 form's order.
        let k: [[f32; 4]; 4] = d.map(|d| [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]]);
        for j in 0..4 {
            let (r0, r1, r2, r3) = (k[0][j], k[1][j], k[2][j], k[3][j]);
            for (i, v) in [r0 - r2, r1 + r2, r2 - r1, r1 - r3].into_iter().enumerate() {
                // SAFETY: tile t < n of the panels' row.
                unsafe { *outputs[i * 4 + j].at(t) = v };
            }
        }
    }
}

/// `transform_input`'s blocks for `tiles` (bounds multiples of 8), 8 at a time: each row's
/// even and odd columns split in registers.
///
/// # Safety
/// The rows must hold 2·tiles.end + 2 columns and the panels' rows `tiles.end` columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transform_input_avx2(rows: [&[f32]; 4], tiles: std::ops::Range<usize>, outputs: &[PanelRow; POSITIONS]) {
    use std::arch::x86_64::*;
    assert!(rows.iter().all(|row| row.len() >= 2 * tiles.end + 2), "rows of the run's columns");
    // Columns 0, 2, … 14 and 1, 3, … 15 of the 16 from `at`.
    let split = |at: *const f32| {
        let (a, b) = (_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8)));
        let order = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(v), 0b11_01_10_00));
        (order(_mm256_shuffle_ps(a, b, 0b10_00_10_00)), order(_mm256_shuffle_ps(a, b, 0b11_01_11_01)))
    };
    for t in tiles.step_by(8) {
        // Tiles t .. t + 8: columns 2t .. 2t + 18 of each row, as d B's four values per tile.
        let k: [[__m256; 4]; 4] = rows.map(|row| {
            let ((e, o), (e1, o1)) = (split(row.as_ptr().add(2 * t)), split(row.as_ptr().add(2 * t + 2)));
            [_mm256_sub_ps(e, e1), _mm256_add_ps(o, e1), _mm256_sub_ps(e1, o), _mm256_sub_ps(o, o1)]
        });
        for j in 0..4 {
            let (r0, r1, r2, r3) = (k[0][j], k[1][j], k[2][j], k[3][j]);
            let values = [_mm256_sub_ps(r0, r2), _mm256_add_ps(r1, r2), _mm256_sub_ps(r2, r1), _mm256_sub_ps(r1, r3)];
            for (i, v) in values.into_iter().enumerate() {
                _mm256_storeu_ps(outputs[i * 4 + j].at(t), v);
            }
        }
    }
}

/// `transform_input`'s blocks for `tiles` (bounds multiples of 16), 16 at a time, a whole
/// panel line per position: the AVX2 form's 8 tiles wrote half lines, 16 streams of them a
/// panel (4 KB at 64 channels) apart.
///
/// # Safety
/// The rows must hold 2·tiles.end + 2 columns and the panels' rows `tiles.end` columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_input_avx512(rows: [&[f32]; 4], tiles: std::ops::Range<usize>, outputs: &[PanelRow; POSITIONS]) {
    use std::arch::x86_64::*;
    assert!(rows.iter().all(|row| row.len() >= 2 * tiles.end + 2), "rows of the run's columns");
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    // Columns 0, 2, … 30 and 1, 3, … 31 of the 32 from `at`.
    let split = |at: *const f32| {
        let (a, b) = (_mm512_loadu_ps(at), _mm512_loadu_ps(at.add(16)));
        (_mm512_permutex2var_ps(a, even, b), _mm512_permutex2var_ps(a, odd, b))
    };
    for t in tiles.step_by(16) {
        // Tiles t .. t + 16: columns 2t .. 2t + 34 of each row, as d B's four values per tile.
        let k: [[__m512; 4]; 4] = rows.map(|row| {
            let ((e, o), (e1, o1)) = (split(row.as_ptr().add(2 * t)), split(row.as_ptr().add(2 * t + 2)));
            [_mm512_sub_ps(e, e1), _mm512_add_ps(o, e1), _mm512_sub_ps(e1, o), _mm512_sub_ps(o, o1)]
        });
        for j in 0..4 {
            let (r0, r1, r2, r3) = (k[0][j], k[1][j], k[2][j], k[3][j]);
            let values = [_mm512_sub_ps(r0, r2), _mm512_add_ps(r1, r2), _mm512_sub_ps(r2, r1), _mm512_sub_ps(r1, r3)];
            for (i, v) in values.into_iter().enumerate() {
                _mm512_storeu_ps(outputs[i * 4 + j].at(t), v);
            }
        }
    }
}

/// Channel o's products of the run, transformed back (Aᵀ M A), with the bias and the ReLU,
/// into the output.
unsafe fn transform_output(
    level: Level,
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
    {
        // Tiles whose two output columns are both inside.
        let whole = (output.out_w / 2).saturating_sub(tiles.start).min(n);
        if level >= Level::Avx512 {
            done = whole / 16 * 16;
            transform_output_avx512(&products, (bias, rectified), rows, 2 * tiles.start, 0..done);
        }
        if level >= Level::Avx2 {
            transform_output_avx2(&products, (bias, rectified), rows, 2 * tiles.start, done..whole / 8 * 8);
            done = whole / 8 * 8;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = level;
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

/// `output_block` for `tiles` (bounds multiples of 8), 8 at a time, stored as pairs of
/// columns from column `x0` of each row there is.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transform_output_avx2(
    m: &[&[f32]; POSITIONS],
    (bias, rectified): (f32, bool),
    rows: [Option<*mut f32>; 2],
    x0: usize,
    tiles: std::ops::Range<usize>,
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
    for t in tiles.step_by(8) {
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

/// `transform_output_avx2` 16 tiles at a time (bounds multiples of 16).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transform_output_avx512(
    m: &[&[f32]; POSITIONS],
    (bias, rectified): (f32, bool),
    rows: [Option<*mut f32>; 2],
    x0: usize,
    tiles: std::ops::Range<usize>,
) {
    use std::arch::x86_64::*;
    let (bias, zero) = (_mm512_set1_ps(bias), _mm512_setzero_ps());
    let finish = |v: __m512| {
        let v = _mm512_add_ps(v, bias);
        if rectified {
            _mm512_max_ps(v, zero)
        } else {
            v
        }
    };
    // left[0], right[0], … left[7], right[7], then the same from 8.
    let low = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let high = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    for t in tiles.step_by(16) {
        let at = |p: usize| _mm512_loadu_ps(m[p].as_ptr().add(t));
        let s0: [__m512; 4] = std::array::from_fn(|k| _mm512_add_ps(_mm512_add_ps(at(k), at(4 + k)), at(8 + k)));
        let s1: [__m512; 4] = std::array::from_fn(|k| _mm512_sub_ps(_mm512_sub_ps(at(4 + k), at(8 + k)), at(12 + k)));
        let pairs = [
            (_mm512_add_ps(_mm512_add_ps(s0[0], s0[1]), s0[2]), _mm512_sub_ps(_mm512_sub_ps(s0[1], s0[2]), s0[3])),
            (_mm512_add_ps(_mm512_add_ps(s1[0], s1[1]), s1[2]), _mm512_sub_ps(_mm512_sub_ps(s1[1], s1[2]), s1[3])),
        ];
        for (row, (left, right)) in rows.iter().zip(pairs) {
            let Some(row) = row else { continue };
            let (left, right) = (finish(left), finish(right));
            let at = row.add(x0 + 2 * t);
            _mm512_storeu_ps(at, _mm512_permutex2var_ps(left, low, right));
            _mm512_storeu_ps(at.add(16), _mm512_permutex2var_ps(left, high, right));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every level of transforms the CPU has.
    fn levels() -> impl Iterator<Item = Level> {
        [Level::Portable, Level::Avx2, Level::Avx512].into_iter().filter(|&l| l <= crate::cpu_level())
    }

    /// Against the convolution's definition in f64, at odd and even sizes (runs of tiles on
    /// and off the vector forms' 8 and 16), with the padding of 1 all round and none, plain and
    /// rectified, the run of tiles whole and split, at every level of transforms.
    #[test]
    fn winograd_is_the_convolution() {
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        for (c_in, c_out, h, w, pad) in [
            (3, 5, 7, 9, 1),
            (16, 7, 6, 21, 1),
            (4, 3, 5, 40, 1),
            (2, 3, 9, 8, 0),
            (1, 1, 3, 3, 0),
            (5, 6, 5, 58, 1),
            (3, 4, 4, 75, 0),
        ] {
            let image: Vec<f32> = (0..c_in * h * w).map(|i| value(i, 1)).collect();
            let filters: Vec<f32> = (0..c_out * c_in * 9).map(|i| value(i, 2)).collect();
            let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
            let (out_h, out_w) = (h + 2 * pad - 2, w + 2 * pad - 2);
            for rectified in [false, true] {
                let packed = WinogradFilters::new(&filters, &bias, c_out, c_in).rectified(rectified);
                let tiles = out_w.div_ceil(2);
                for (level, split) in levels().flat_map(|l| [tiles, 1, tiles.div_ceil(2)].map(|s| (l, s))) {
                    let mut out = vec![f32::NAN; c_out * out_h * out_w];
                    let mut scratch = WinogradScratch::default();
                    let image = PaddedImage { data: &image, c_in, h, w, top: pad, left: pad };
                    let output = Output { out: out.as_mut_ptr(), plane: out_h * out_w, out_h, out_w };
                    for tile_row in 0..out_h.div_ceil(2) {
                        for start in (0..tiles).step_by(split) {
                            // SAFETY: one thread, the whole output ours.
                            unsafe {
                                winograd_tiles_at(
                                    level,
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
                            "{level:?} {c_in}→{c_out} {h}×{w} pad {pad} split {split} ({o}, {y}, {x}): {got} against {want}"
                        );
                    }
                }
            }
        }
    }
}
