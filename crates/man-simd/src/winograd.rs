//! 3×3 stride-1 convolutions by Winograd's minimal filtering F(4×4, 3×3) (Lavin and Gray,
//! 2016): each 4×4 block of outputs from a 6×6 block of inputs with 36 products per input and
//! output channel instead of 144. The products become 36 matrix products, one per position of
//! the 6×6 transformed block, [c_out, c_in] · [c_in, tiles], which run on `multiply`. That is
//! 4× fewer multiply-adds than the direct form (F(2×2, 3×3) saves 2.25×, and runs slower than
//! this form at VGG's and ALIKE's shapes), at the price of the transforms (their work grows as
//! c_in + c_out, the products' as c_in · c_out: `conv` uses this form from c_in · c_out ≥ 10
//! (c_in + c_out)) and of rounding in a different order, with coefficients up to 8 and 1/24
//! (the tests hold the result to the definition within 1e-5 of the terms' magnitudes).
//!
//! With d a 6×6 input block and g a 3×3 filter, the output block is Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A,
//! the correlation that convolution layers compute, with the points 0, ±1, ±2 and ∞:
//! Bᵀ = [4 0 −5 0 1 0; 0 −4 −4 1 1 0; 0 4 −4 −1 1 0; 0 −2 −1 2 1 0; 0 2 −1 −2 1 0; 0 4 0 −5 0 1],
//! G = [¼ 0 0; −⅙ −⅙ −⅙; −⅙ ⅙ −⅙; 1⁄24 1⁄12 ⅙; 1⁄24 −1⁄12 ⅙; 0 0 1] and
//! Aᵀ = [1 1 1 1 1 0; 0 1 −1 2 −2 0; 0 1 1 4 4 0; 0 1 −1 8 −8 1].

use crate::gemm::{multiply, Bias, PanelRow, Panels, Strided};
use crate::Level;

/// Outputs of a block along each side.
pub const BLOCK: usize = 4;
/// Inputs of a block along each side.
const SIDE: usize = BLOCK + 2;
/// Positions of a transformed block.
pub const POSITIONS: usize = SIDE * SIDE;

/// The filters of a 3×3 convolution transformed for F(4×4, 3×3): per position, the matrix
/// [c_out, c_in] of (G g Gᵀ) at that position for every filter g, and the bias.
#[derive(Debug, Clone, PartialEq)]
pub struct WinogradFilters {
    /// [36][c_out][c_in].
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
                // G g: 6 rows of 3, then (G g) Gᵀ: 6 × 6, in f64 (the thirds and sixths).
                let mut gg = [[0.0f64; 3]; SIDE];
                for x in 0..3 {
                    let column = [g[x], g[3 + x], g[6 + x]].map(f64::from);
                    for (i, value) in transform_filter_column(column).into_iter().enumerate() {
                        gg[i][x] = value;
                    }
                }
                for (i, row) in gg.iter().enumerate() {
                    for (k, value) in transform_filter_column(*row).into_iter().enumerate() {
                        transformed[((i * SIDE + k) * c_out + o) * c_in + c] = value as f32;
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
fn transform_filter_column([a, b, c]: [f64; 3]) -> [f64; SIDE] {
    [a / 4.0, -(a + b + c) / 6.0, -(a - b + c) / 6.0, (a + 2.0 * b + 4.0 * c) / 24.0, (a - 2.0 * b + 4.0 * c) / 24.0, c]
}

/// The transforms' arithmetic, loads and stores on one value or on a vector of them, so that
/// they are written once for every level.
trait Lanes: Copy {
    /// Tiles at a time: the values in a vector.
    const WIDTH: usize;
    fn splat(value: f32) -> Self;
    /// # Safety
    /// WIDTH values from `at` must be readable.
    unsafe fn load(at: *const f32) -> Self;
    /// # Safety
    /// WIDTH values from `at` must be writable.
    unsafe fn store(self, at: *mut f32);
    fn add(self, other: Self) -> Self;
    fn sub(self, other: Self) -> Self;
    /// self · k + other.
    fn mul_add(self, k: f32, other: Self) -> Self;
    /// max(self, 0).
    fn rectify(self) -> Self;
}

impl Lanes for f32 {
    const WIDTH: usize = 1;
    fn splat(value: f32) -> Self {
        value
    }
    unsafe fn load(at: *const f32) -> Self {
        *at
    }
    unsafe fn store(self, at: *mut f32) {
        *at = self;
    }
    fn add(self, other: Self) -> Self {
        self + other
    }
    fn sub(self, other: Self) -> Self {
        self - other
    }
    fn mul_add(self, k: f32, other: Self) -> Self {
        self * k + other
    }
    fn rectify(self) -> Self {
        self.max(0.0)
    }
}

/// Bᵀ v for a column v of six inputs.
#[inline(always)]
fn transform_input_column<V: Lanes>([d0, d1, d2, d3, d4, d5]: [V; SIDE]) -> [V; SIDE] {
    let (p, q) = (d2.mul_add(-4.0, d4), d1.mul_add(-4.0, d3));
    let (r, s) = (d4.sub(d2), d3.sub(d1));
    [
        d0.mul_add(4.0, d2.mul_add(-5.0, d4)),
        p.add(q),
        p.sub(q),
        s.mul_add(2.0, r),
        s.mul_add(-2.0, r),
        d1.mul_add(4.0, d3.mul_add(-5.0, d5)),
    ]
}

/// Bᵀ d B for a block d of rows of six inputs, as [row][column] of the transformed block.
/// (Loops, not `map` and `from_fn`: their closures were not inlined, and the intrinsics in
/// them, outside the vector forms' target features, became calls.)
#[inline(always)]
fn transform_input_block<V: Lanes>(d: [[V; SIDE]; SIDE]) -> [[V; SIDE]; SIDE] {
    // d B along each row, then Bᵀ (d B) down the columns.
    let mut k = d;
    for r in 0..SIDE {
        k[r] = transform_input_column(d[r]);
    }
    let mut block = d;
    for j in 0..SIDE {
        let column = transform_input_column([k[0][j], k[1][j], k[2][j], k[3][j], k[4][j], k[5][j]]);
        for i in 0..SIDE {
            block[i][j] = column[i];
        }
    }
    block
}

/// Aᵀ v for a column v of six products.
#[inline(always)]
fn transform_output_column<V: Lanes>([m0, m1, m2, m3, m4, m5]: [V; SIDE]) -> [V; BLOCK] {
    let (a, b) = (m1.add(m2), m1.sub(m2));
    let (c, e) = (m3.add(m4), m3.sub(m4));
    [m0.add(a).add(c), e.mul_add(2.0, b), c.mul_add(4.0, a), e.mul_add(8.0, b).add(m5)]
}

/// Aᵀ m A for a block m of products, with the bias and the ReLU: [row][column] of the output.
#[inline(always)]
fn transform_output_block<V: Lanes>(m: [[V; SIDE]; SIDE], (bias, rectified): (f32, bool)) -> [[V; BLOCK]; BLOCK] {
    let mut columns = [[m[0][0]; BLOCK]; SIDE];
    for k in 0..SIDE {
        columns[k] = transform_output_column([m[0][k], m[1][k], m[2][k], m[3][k], m[4][k], m[5][k]]);
    }
    let mut block = [[m[0][0]; BLOCK]; BLOCK];
    for i in 0..BLOCK {
        let c = &columns;
        block[i] = transform_output_column([c[0][i], c[1][i], c[2][i], c[3][i], c[4][i], c[5][i]]);
        for v in &mut block[i] {
            *v = v.add(V::splat(bias));
            if rectified {
                *v = v.rectify();
            }
        }
    }
    block
}

/// `transform_input`'s blocks for `tiles` (bounds multiples of V::WIDTH), V::WIDTH tiles at
/// a time: `columns(at)` gives columns 4t + j, j = 0 .. 6, of those tiles t from a row's
/// column `at` (the first tile's first).
///
/// # Safety
/// The rows must hold 4·tiles.end + 2 columns and the panels' rows `tiles.end` columns, and
/// the CPU V's instructions.
#[inline(always)]
unsafe fn transform_inputs<V: Lanes>(
    rows: [&[f32]; SIDE],
    tiles: std::ops::Range<usize>,
    outputs: &[PanelRow; POSITIONS],
    columns: impl Fn(*const f32) -> [V; SIDE],
) {
    assert!(rows.iter().all(|row| row.len() >= BLOCK * tiles.end + 2), "rows of the run's columns");
    for t in tiles.step_by(V::WIDTH) {
        let mut d = [[V::splat(0.0); SIDE]; SIDE];
        for r in 0..SIDE {
            d[r] = columns(rows[r].as_ptr().add(BLOCK * t));
        }
        for (i, row) in transform_input_block(d).into_iter().enumerate() {
            for (j, value) in row.into_iter().enumerate() {
                value.store(outputs[i * SIDE + j].at(t));
            }
        }
    }
}

/// `transform_output`'s blocks for `tiles` (bounds multiples of V::WIDTH), V::WIDTH tiles at
/// a time: `store(row, x, values)` writes each output row there is its four columns of those
/// tiles, values[j] column 4t + j, from column x (the first tile's first).
///
/// # Safety
/// As `transform_output`, and the CPU V's instructions.
#[inline(always)]
unsafe fn transform_outputs<V: Lanes>(
    m: &[&[f32]; POSITIONS],
    finish: (f32, bool),
    rows: [Option<*mut f32>; BLOCK],
    x0: usize,
    tiles: std::ops::Range<usize>,
    store: impl Fn(*mut f32, usize, [V; BLOCK]),
) {
    for t in tiles.step_by(V::WIDTH) {
        let mut products = [[V::splat(0.0); SIDE]; SIDE];
        for (p, &m) in m.iter().enumerate() {
            products[p / SIDE][p % SIDE] = V::load(m.as_ptr().add(t));
        }
        for (row, values) in rows.iter().zip(transform_output_block(products, finish)) {
            let Some(row) = row else { continue };
            store(*row, x0 + BLOCK * t, values);
        }
    }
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
    /// Zero-padded copies of the run's six input rows where they are not inside the image.
    padded: [Vec<f32>; SIDE],
}

/// Output rows 4·`tile_row` .. 4·`tile_row` + 4, columns 4·`tiles.start` .. 4·`tiles.end`,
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
/// A run reads a few hundred bytes of each of six rows of every channel, a megabyte apart at
/// full resolution: streams too short for the prefetchers to follow. Two channels ahead speed
/// the input transforms up; four or eight ahead are no better.
const INPUT_PREFETCH: usize = 2;

/// Columns of the input rows that a run of `tiles` reads, counted from the padding's first.
fn run_columns(tiles: &std::ops::Range<usize>) -> std::ops::Range<usize> {
    BLOCK * tiles.start..BLOCK * tiles.end + 2
}

/// Asks the CPU to bring channel c's rows of the run into cache.
fn prefetch_input(image: PaddedImage, c: usize, tile_row: usize, tiles: std::ops::Range<usize>) {
    let channel = &image.data[c * image.h * image.w..][..image.h * image.w];
    let columns = run_columns(&tiles);
    let first = columns.start.saturating_sub(image.left).min(image.w);
    let last = columns.end.saturating_sub(image.left).min(image.w);
    for r in 0..SIDE {
        let Some(y) = (BLOCK * tile_row + r).checked_sub(image.top).filter(|&y| y < image.h) else { continue };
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
/// reads columns 4t .. 4t + 6 of the six input rows 4·tile_row .. + 6 (counted from the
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
    let columns = run_columns(&tiles);
    let channel = &image.data[c * image.h * image.w..][..image.h * image.w];
    let first = columns.start.checked_sub(image.left).filter(|&x| x + columns.len() <= image.w);
    // The rows' 4n + 2 columns: straight from the image where all of them lie inside it, a
    // zero-padded copy at the edges.
    let WinogradScratch { inputs, padded, .. } = scratch;
    let mut padded = padded.iter_mut();
    let rows: [&[f32]; SIDE] = std::array::from_fn(|r| {
        let padded = padded.next().expect("six rows");
        let y = (BLOCK * tile_row + r).checked_sub(image.top).filter(|&y| y < image.h);
        let row = y.map(|y| &channel[y * image.w..][..image.w]);
        match (row, first) {
            (Some(row), Some(x)) => &row[x..][..columns.len()],
            _ => {
                padded.resize(columns.len(), 0.0);
                crate::pad_row(padded, row, columns.start, image.left);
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
            // SAFETY: the CPU has AVX-512F; the rows hold 4n + 2 columns and the panels n.
            unsafe { x86::transform_input_avx512(rows, 0..done, &outputs) };
        }
        if level >= Level::Avx2 {
            // SAFETY: the CPU has AVX2; as above.
            unsafe { x86::transform_input_avx2(rows, done..n / 8 * 8, &outputs) };
            done = n / 8 * 8;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = level;
    // SAFETY: as above, with no vector instructions.
    unsafe { transform_inputs::<f32>(rows, done..n, &outputs, |at| std::array::from_fn(|x| *at.add(x))) };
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
    let finish = (filters.bias[o], filters.rectified);
    let rows: [Option<*mut f32>; BLOCK] = std::array::from_fn(|dy| {
        let y = BLOCK * tile_row + dy;
        (y < output.out_h).then(|| output.out.add(o * output.plane + y * output.out_w))
    });
    let x0 = BLOCK * tiles.start;
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    {
        // Tiles whose four output columns are all inside.
        let whole = (output.out_w / BLOCK).saturating_sub(tiles.start).min(n);
        if level >= Level::Avx512 {
            done = whole / 16 * 16;
            x86::transform_output_avx512(&products, finish, rows, x0, 0..done);
        }
        if level >= Level::Avx2 {
            x86::transform_output_avx2(&products, finish, rows, x0, done..whole / 8 * 8);
            done = whole / 8 * 8;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = level;
    // The rest, and the columns of the last tile that are inside.
    transform_outputs::<f32>(&products, finish, rows, x0, done..n, |row, x, values| {
        for (dx, value) in values.into_iter().enumerate() {
            if x + dx < output.out_w {
                *row.add(x + dx) = value;
            }
        }
    });
}

/// The transforms' vector forms: 8 tiles at a time with AVX2, 16 with AVX-512.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{transform_inputs, transform_outputs, Lanes, PanelRow, BLOCK, POSITIONS, SIDE};
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    struct Avx2(__m256);

    #[derive(Clone, Copy)]
    struct Avx512(__m512);

    /// `Lanes` for a vector type by its intrinsics.
    macro_rules! lanes {
        ($lanes:ident: $width:literal,
         $set1:ident, $loadu:ident, $storeu:ident, $add:ident,
         $sub:ident, $fmadd:ident, $max:ident, $zero:ident) => {
            // SAFETY: the type's values exist only inside the functions below, which run where
            // the CPU has the instructions.
            impl Lanes for $lanes {
                const WIDTH: usize = $width;
                #[inline(always)]
                fn splat(value: f32) -> Self {
                    Self(unsafe { $set1(value) })
                }
                #[inline(always)]
                unsafe fn load(at: *const f32) -> Self {
                    Self($loadu(at))
                }
                #[inline(always)]
                unsafe fn store(self, at: *mut f32) {
                    $storeu(at, self.0)
                }
                #[inline(always)]
                fn add(self, other: Self) -> Self {
                    Self(unsafe { $add(self.0, other.0) })
                }
                #[inline(always)]
                fn sub(self, other: Self) -> Self {
                    Self(unsafe { $sub(self.0, other.0) })
                }
                #[inline(always)]
                fn mul_add(self, k: f32, other: Self) -> Self {
                    Self(unsafe { $fmadd(self.0, $set1(k), other.0) })
                }
                #[inline(always)]
                fn rectify(self) -> Self {
                    Self(unsafe { $max(self.0, $zero()) })
                }
            }
        };
    }

    lanes!(Avx2: 8,
        _mm256_set1_ps, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps,
        _mm256_sub_ps, _mm256_fmadd_ps, _mm256_max_ps, _mm256_setzero_ps
    );
    lanes!(Avx512: 16,
        _mm512_set1_ps, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps,
        _mm512_sub_ps, _mm512_fmadd_ps, _mm512_max_ps, _mm512_setzero_ps
    );

    /// Columns 4t + j of a row's 32 values from `at` for the 8 tiles t, j = 0 .. 6 (the last
    /// two are columns 0 and 1 one tile on).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn columns_avx2(at: *const f32) -> [Avx2; SIDE] {
        // Tiles t and t + 4 in the two halves, then a 4 × 4 transpose in each half.
        let v =
            [_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8)), _mm256_loadu_ps(at.add(16)), _mm256_loadu_ps(at.add(24))];
        let e = [
            _mm256_permute2f128_ps(v[0], v[2], 0x20),
            _mm256_permute2f128_ps(v[0], v[2], 0x31),
            _mm256_permute2f128_ps(v[1], v[3], 0x20),
            _mm256_permute2f128_ps(v[1], v[3], 0x31),
        ];
        let (t0, t1) = (_mm256_unpacklo_ps(e[0], e[1]), _mm256_unpackhi_ps(e[0], e[1]));
        let (t2, t3) = (_mm256_unpacklo_ps(e[2], e[3]), _mm256_unpackhi_ps(e[2], e[3]));
        let c0 = _mm256_shuffle_ps(t0, t2, 0b01_00_01_00);
        let c1 = _mm256_shuffle_ps(t0, t2, 0b11_10_11_10);
        let c2 = _mm256_shuffle_ps(t1, t3, 0b01_00_01_00);
        let c3 = _mm256_shuffle_ps(t1, t3, 0b11_10_11_10);
        // Columns 4 and 5: 0 and 1 moved down a tile, the next tile's in the last lane.
        let down = _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 7);
        let c4 = _mm256_blend_ps(_mm256_permutevar8x32_ps(c0, down), _mm256_set1_ps(*at.add(32)), 0x80);
        let c5 = _mm256_blend_ps(_mm256_permutevar8x32_ps(c1, down), _mm256_set1_ps(*at.add(33)), 0x80);
        [Avx2(c0), Avx2(c1), Avx2(c2), Avx2(c3), Avx2(c4), Avx2(c5)]
    }

    /// `transform_inputs` 8 tiles at a time.
    ///
    /// # Safety
    /// As `transform_inputs`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn transform_input_avx2(
        rows: [&[f32]; SIDE],
        tiles: std::ops::Range<usize>,
        outputs: &[PanelRow; POSITIONS],
    ) {
        transform_inputs(rows, tiles, outputs, |at| columns_avx2(at));
    }

    /// Columns 4t + j of a row's 64 values from `at` for the 16 tiles t, j = 0 .. 6.
    #[target_feature(enable = "avx512f")]
    unsafe fn columns_avx512(at: *const f32) -> [Avx512; SIDE] {
        let v = [
            _mm512_loadu_ps(at),
            _mm512_loadu_ps(at.add(16)),
            _mm512_loadu_ps(at.add(32)),
            _mm512_loadu_ps(at.add(48)),
        ];
        // Columns 0 and 1 (2 and 3) of 8 tiles from each pair of vectors, then of all 16.
        let low = _mm512_setr_epi32(0, 4, 8, 12, 16, 20, 24, 28, 1, 5, 9, 13, 17, 21, 25, 29);
        let high = _mm512_setr_epi32(2, 6, 10, 14, 18, 22, 26, 30, 3, 7, 11, 15, 19, 23, 27, 31);
        let (a01, a23) = (_mm512_permutex2var_ps(v[0], low, v[1]), _mm512_permutex2var_ps(v[0], high, v[1]));
        let (b01, b23) = (_mm512_permutex2var_ps(v[2], low, v[3]), _mm512_permutex2var_ps(v[2], high, v[3]));
        let first = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23);
        let second = _mm512_setr_epi32(8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31);
        let c0 = _mm512_permutex2var_ps(a01, first, b01);
        let c1 = _mm512_permutex2var_ps(a01, second, b01);
        let c2 = _mm512_permutex2var_ps(a23, first, b23);
        let c3 = _mm512_permutex2var_ps(a23, second, b23);
        let down = _mm512_setr_epi32(1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16);
        let c4 = _mm512_permutex2var_ps(c0, down, _mm512_set1_ps(*at.add(64)));
        let c5 = _mm512_permutex2var_ps(c1, down, _mm512_set1_ps(*at.add(65)));
        [Avx512(c0), Avx512(c1), Avx512(c2), Avx512(c3), Avx512(c4), Avx512(c5)]
    }

    /// `transform_inputs` 16 tiles at a time, a whole panel line per position.
    ///
    /// # Safety
    /// As `transform_inputs`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transform_input_avx512(
        rows: [&[f32]; SIDE],
        tiles: std::ops::Range<usize>,
        outputs: &[PanelRow; POSITIONS],
    ) {
        transform_inputs(rows, tiles, outputs, |at| columns_avx512(at));
    }

    /// `transform_outputs` 8 tiles at a time.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn transform_output_avx2(
        m: &[&[f32]; POSITIONS],
        finish: (f32, bool),
        rows: [Option<*mut f32>; BLOCK],
        x0: usize,
        tiles: std::ops::Range<usize>,
    ) {
        transform_outputs(m, finish, rows, x0, tiles, |row, x, [c0, c1, c2, c3]: [Avx2; BLOCK]| {
            // `columns_avx2`'s transpose backwards.
            let (t0, t1) = (_mm256_unpacklo_ps(c0.0, c1.0), _mm256_unpackhi_ps(c0.0, c1.0));
            let (t2, t3) = (_mm256_unpacklo_ps(c2.0, c3.0), _mm256_unpackhi_ps(c2.0, c3.0));
            let e0 = _mm256_shuffle_ps(t0, t2, 0b01_00_01_00);
            let e1 = _mm256_shuffle_ps(t0, t2, 0b11_10_11_10);
            let e2 = _mm256_shuffle_ps(t1, t3, 0b01_00_01_00);
            let e3 = _mm256_shuffle_ps(t1, t3, 0b11_10_11_10);
            let at = row.add(x);
            _mm256_storeu_ps(at, _mm256_permute2f128_ps(e0, e1, 0x20));
            _mm256_storeu_ps(at.add(8), _mm256_permute2f128_ps(e2, e3, 0x20));
            _mm256_storeu_ps(at.add(16), _mm256_permute2f128_ps(e0, e1, 0x31));
            _mm256_storeu_ps(at.add(24), _mm256_permute2f128_ps(e2, e3, 0x31));
        });
    }

    /// `transform_outputs` 16 tiles at a time.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transform_output_avx512(
        m: &[&[f32]; POSITIONS],
        finish: (f32, bool),
        rows: [Option<*mut f32>; BLOCK],
        x0: usize,
        tiles: std::ops::Range<usize>,
    ) {
        // Pairs (a[t], b[t]) for the tiles 0 .. 8 and 8 .. 16, then the pairs of columns 0, 1
        // and 2, 3 side by side, four tiles to a vector.
        let pairs = [
            _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23),
            _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31),
        ];
        let quads = [
            _mm512_setr_epi32(0, 1, 16, 17, 2, 3, 18, 19, 4, 5, 20, 21, 6, 7, 22, 23),
            _mm512_setr_epi32(8, 9, 24, 25, 10, 11, 26, 27, 12, 13, 28, 29, 14, 15, 30, 31),
        ];
        transform_outputs(m, finish, rows, x0, tiles, |row, x, [c0, c1, c2, c3]: [Avx512; BLOCK]| {
            let at = row.add(x);
            for (half, pair) in pairs.iter().enumerate() {
                let (p01, p23) = (_mm512_permutex2var_ps(c0.0, *pair, c1.0), _mm512_permutex2var_ps(c2.0, *pair, c3.0));
                for (quarter, quad) in quads.iter().enumerate() {
                    _mm512_storeu_ps(at.add(32 * half + 16 * quarter), _mm512_permutex2var_ps(p01, *quad, p23));
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every level of transforms the CPU has.
    fn levels() -> impl Iterator<Item = Level> {
        [Level::Portable, Level::Avx2, Level::Avx512].into_iter().filter(|&l| l <= crate::dispatch::cpu_level())
    }

    /// Against the convolution's definition in f64, at odd and even sizes (runs of tiles on
    /// and off the vector forms' 8 and 16, and of 16 + 8 + 4), with the padding of 1 all round and none, plain and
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
            (2, 3, 11, 111, 1),
        ] {
            let image: Vec<f32> = (0..c_in * h * w).map(|i| value(i, 1)).collect();
            let filters: Vec<f32> = (0..c_out * c_in * 9).map(|i| value(i, 2)).collect();
            let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
            let (out_h, out_w) = (h + 2 * pad - 2, w + 2 * pad - 2);
            for rectified in [false, true] {
                let packed = WinogradFilters::new(&filters, &bias, c_out, c_in).rectified(rectified);
                let tiles = out_w.div_ceil(BLOCK);
                for (level, split) in levels().flat_map(|l| [tiles, 1, tiles.div_ceil(2)].map(|s| (l, s))) {
                    let mut out = vec![f32::NAN; c_out * out_h * out_w];
                    let mut scratch = WinogradScratch::default();
                    let image = PaddedImage { data: &image, c_in, h, w, top: pad, left: pad };
                    let output = Output { out: out.as_mut_ptr(), plane: out_h * out_w, out_h, out_w };
                    for tile_row in 0..out_h.div_ceil(BLOCK) {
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
