//! c = a·b + bias with b packed in panels of 16 columns, by tiles of six rows by one panel in
//! registers (12 AVX2 accumulators; two loads of b and six broadcasts of a per step of the
//! sum), or with AVX-512 twelve rows by two panels. The 1×1 convolutions of the backbones, the
//! Winograd convolutions' products and the attention's two products use it.
//!
//! Why not faer's GEMM: with a channel-major image as b (a 1×1 convolution's pixels), faer
//! packs the pixels on every call, and at the attention's depths (32, 64) its per-call
//! packing and dispatch weigh on every product. Here b is packed by the caller, once for as
//! many rows as it has.

/// Columns of a panel: two AVX2 vectors.
pub(crate) const PANEL: usize = 16;
/// Rows of a tile.
pub(crate) const GROUP: usize = 6;

/// A matrix read with strides: element (i, j) at `data[i * strides[0] + j * strides[1]]`.
#[derive(Debug, Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub strides: [usize; 2],
    pub shape: [usize; 2],
}

impl Strided<'_> {
    pub(crate) fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.strides[0] + j * self.strides[1]]
    }

    /// The same elements as the transposed matrix.
    pub fn transposed(self) -> Self {
        let ([r, c], [sr, sc]) = (self.shape, self.strides);
        Self { data: self.data, strides: [sc, sr], shape: [c, r] }
    }

    /// Asserts that every element lies inside `data`.
    pub(crate) fn check(&self, what: &str) {
        let last =
            self.shape.iter().zip(&self.strides).map(|(&n, &s)| n.checked_sub(1).map(|n| n * s)).sum::<Option<usize>>();
        if let Some(last) = last {
            assert!(last < self.data.len(), "{what}: the strides reach past the data");
        }
    }
}

/// One row of `Panels`, written in place: column t at panel t / 16, lane t % 16.
pub(crate) struct PanelRow {
    start: *mut f32,
    panel_stride: usize,
    columns: usize,
}

impl PanelRow {
    /// Column t, and the 15 after it in its panel.
    ///
    /// # Safety
    /// t must be below the matrix's columns; nothing else may write the row meanwhile.
    pub(crate) unsafe fn at(&self, t: usize) -> *mut f32 {
        debug_assert!(t < self.columns, "a column of the matrix");
        self.start.add(t / PANEL * self.panel_stride + t % PANEL)
    }
}

/// A matrix [depth, columns] as panels [depth][16 columns], the last filled with zeros.
#[derive(Debug, Clone, Default)]
pub struct Panels {
    data: Vec<f32>,
    depth: usize,
    columns: usize,
}

impl Panels {
    /// Packs `b` into `self`, reusing its memory.
    pub fn pack(&mut self, b: Strided) {
        self.pack_stacked(&[b]);
    }

    /// Packs the matrix whose rows are those of `parts`, one after the other (a product with
    /// a concatenation, without writing the concatenation), into `self`, reusing its memory.
    ///
    /// # Panics
    /// If the parts differ in columns.
    pub fn pack_stacked(&mut self, parts: &[Strided]) {
        let columns = parts.first().map_or(0, |b| b.shape[1]);
        for b in parts {
            b.check("b");
            assert_eq!(b.shape[1], columns, "stacked parts of as many columns");
        }
        let depth = parts.iter().map(|b| b.shape[0]).sum::<usize>();
        let panels = columns.div_ceil(PANEL);
        self.data.clear();
        self.data.resize(panels * depth * PANEL, 0.0);
        let mut first = 0;
        for b in parts {
            if b.strides[1] == 1 {
                // Row by row, each row's columns to their panels: the rows are read in order.
                // Panel by panel down the rows would read one line of every row in turn, as
                // many streams as rows, more than the prefetchers follow.
                for r in 0..b.shape[0] {
                    let row = &b.data[r * b.strides[0]..][..columns];
                    for (p, lanes) in row.chunks(PANEL).enumerate() {
                        self.data[(p * depth + first + r) * PANEL..][..lanes.len()].copy_from_slice(lanes);
                    }
                }
            } else {
                for p in 0..panels {
                    let part = &mut self.data[(p * depth + first) * PANEL..][..b.shape[0] * PANEL];
                    pack_panel(part, b, p * PANEL..columns.min((p + 1) * PANEL));
                }
            }
            first += b.shape[0];
        }
        (self.depth, self.columns) = (depth, columns);
    }

    /// The packed matrix whose rows are those of `parts` one after the other, from their
    /// packed forms.
    ///
    /// # Panics
    /// If the parts differ in columns.
    pub fn stacked(parts: &[&Panels]) -> Panels {
        let columns = parts.first().map_or(0, |b| b.columns);
        assert!(parts.iter().all(|b| b.columns == columns), "stacked parts of as many columns");
        let depth = parts.iter().map(|b| b.depth).sum::<usize>();
        let mut data = Vec::with_capacity(columns.div_ceil(PANEL) * depth * PANEL);
        for p in 0..columns.div_ceil(PANEL) {
            parts.iter().for_each(|b| data.extend_from_slice(b.panel(p)));
        }
        Panels { data, depth, columns }
    }

    /// `self` as a [depth, columns] matrix, reusing its memory, with whatever values it held
    /// (for a caller that writes every row, `row_chunks_mut`): the padding columns of the last
    /// panel are never stored by `multiply`, and each column of its products depends on that
    /// column alone.
    pub(crate) fn reshape(&mut self, depth: usize, columns: usize) {
        self.data.resize(columns.div_ceil(PANEL) * depth * PANEL, 0.0);
        (self.depth, self.columns) = (depth, columns);
    }

    /// Row k, for a caller that writes its columns where they lie in the panels.
    pub(crate) fn row_mut(&mut self, k: usize) -> PanelRow {
        assert!(k < self.depth, "a row of the matrix");
        let start = self.data[k * PANEL..].as_mut_ptr();
        PanelRow { start, panel_stride: self.depth * PANEL, columns: self.columns }
    }

    pub fn depth(&self) -> usize {
        self.depth
    }

    pub fn columns(&self) -> usize {
        self.columns
    }

    pub(crate) fn panels(&self) -> usize {
        self.columns.div_ceil(PANEL)
    }

    /// Panel p's [depth][16] values.
    pub(crate) fn panel(&self, p: usize) -> &[f32] {
        &self.data[p * self.depth * PANEL..][..self.depth * PANEL]
    }
}

/// Columns `lanes` of `b` into `panel` ([b's rows][16]), along b's smaller stride innermost
/// (and as slices where it is 1).
fn pack_panel(panel: &mut [f32], b: &Strided, lanes: std::ops::Range<usize>) {
    let (first, depth) = (lanes.start / PANEL * PANEL, b.shape[0]);
    if b.strides[1] == 1 {
        let n = lanes.len();
        for r in 0..depth {
            let at = r * b.strides[0] + lanes.start;
            panel[r * PANEL..][..n].copy_from_slice(&b.data[at..at + n]);
        }
    } else if b.strides[1] <= b.strides[0] {
        for r in 0..depth {
            for j in lanes.clone() {
                panel[r * PANEL + j - first] = b.at(r, j);
            }
        }
    } else {
        for j in lanes {
            for r in 0..depth {
                panel[r * PANEL + j - first] = b.at(r, j);
            }
        }
    }
}

/// What is added to the product: nothing, a value per row of c, or a value per column (one
/// value, for either, is added everywhere).
#[derive(Debug, Clone, Copy)]
pub enum Bias<'a> {
    None,
    Rows(&'a [f32]),
    Columns(&'a [f32]),
}

impl Bias<'_> {
    fn at(&self, i: usize, j: usize) -> f32 {
        let of = |values: &[f32], at: usize| values[if values.len() == 1 { 0 } else { at }];
        match *self {
            Bias::None => 0.0,
            Bias::Rows(values) => of(values, i),
            Bias::Columns(values) => of(values, j),
        }
    }

    fn check(&self, rows: usize, columns: usize) {
        let (values, n) = match *self {
            Bias::None => return,
            Bias::Rows(values) => (values, rows),
            Bias::Columns(values) => (values, columns),
        };
        assert!(values.len() == 1 || values.len() == n, "a bias of {} values for {n}", values.len());
    }
}

/// c = a·b + bias for a [rows, depth] and b [depth, columns]; element (i, j) of c at
/// `c + i * c_strides[0] + j * c_strides[1]`.
///
/// # Safety
/// Every element of c must be valid for writes and neither read nor written by anyone else
/// during the call.
pub unsafe fn multiply(a: Strided, b: &Panels, bias: Bias, c: *mut f32, c_strides: [usize; 2]) {
    multiply_parts(&[a], b, bias, c, c_strides)
}

/// `multiply` for an a given as parts side by side along the depth (a product with a
/// concatenation, without writing the concatenation): a = [a₀ a₁ …], each [rows, depthᵢ].
///
/// # Safety
/// As `multiply`.
pub unsafe fn multiply_parts(a: &[Strided], b: &Panels, bias: Bias, c: *mut f32, c_strides: [usize; 2]) {
    let rows = check_parts(a, b, bias);
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx512 {
        return avx512::multiply(a, rows, b, bias, c, c_strides);
    }
    #[cfg(target_arch = "x86_64")]
    if crate::level() >= crate::Level::Avx2 {
        return avx2::multiply(a, rows, b, bias, c, c_strides);
    }
    multiply_portable(a, b, bias, c, c_strides);
}

/// The rows of the parts, checked against each other, b and the bias.
fn check_parts(a: &[Strided], b: &Panels, bias: Bias) -> usize {
    let rows = a.first().map_or(0, |part| part.shape[0]);
    assert!(a.iter().all(|part| part.shape[0] == rows), "parts of as many rows");
    assert_eq!(a.iter().map(|part| part.shape[1]).sum::<usize>(), b.depth, "a as deep as b");
    a.iter().for_each(|part| part.check("a"));
    bias.check(rows, b.columns);
    rows
}

/// `multiply_parts` without SIMD intrinsics (other CPUs, and the reference the tests hold
/// the intrinsics to).
///
/// # Safety
/// As `multiply`.
pub unsafe fn multiply_portable(a: &[Strided], b: &Panels, bias: Bias, c: *mut f32, c_strides: [usize; 2]) {
    let rows = check_parts(a, b, bias);
    for i in 0..rows {
        for j in 0..b.columns {
            let panel = b.panel(j / PANEL);
            let mut dot = 0.0;
            let mut k = 0;
            for part in a {
                for kk in 0..part.shape[1] {
                    dot += part.at(i, kk) * panel[k * PANEL + j % PANEL];
                    k += 1;
                }
            }
            *c.add(i * c_strides[0] + j * c_strides[1]) = dot + bias.at(i, j);
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use super::{Bias, Panels, Strided, GROUP, PANEL};
    use std::arch::x86_64::*;

    pub(crate) type Tile<const R: usize> = [[__m256; 2]; R];

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn multiply(
        a: &[Strided],
        rows: usize,
        b: &Panels,
        bias: Bias,
        c: *mut f32,
        c_strides: [usize; 2],
    ) {
        // Panel by panel, so that a panel stays in L1 while every group of rows reads it.
        for p in 0..b.panels() {
            let mut first = 0;
            while first < rows {
                let r = GROUP.min(rows - first);
                match r {
                    6 => group::<6>(a, b, p, first, bias, (c, c_strides)),
                    5 => group::<5>(a, b, p, first, bias, (c, c_strides)),
                    4 => group::<4>(a, b, p, first, bias, (c, c_strides)),
                    3 => group::<3>(a, b, p, first, bias, (c, c_strides)),
                    2 => group::<2>(a, b, p, first, bias, (c, c_strides)),
                    _ => group::<1>(a, b, p, first, bias, (c, c_strides)),
                }
                first += r;
            }
        }
    }

    #[inline(always)]
    unsafe fn group<const R: usize>(
        a: &[Strided],
        b: &Panels,
        p: usize,
        first: usize,
        bias: Bias,
        (c, [c_rows, c_cols]): (*mut f32, [usize; 2]),
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let (panel, mut k) = (b.panel(p).as_ptr(), 0);
        for part in a {
            let rows = part.data.as_ptr().add(first * part.strides[0]);
            accumulate::<R>(&mut acc, rows, part.strides, panel.add(k * PANEL), part.shape[1]);
            k += part.shape[1];
        }
        let columns = PANEL.min(b.columns - p * PANEL);
        match bias {
            Bias::None => {}
            Bias::Rows(_) => {
                for (r, acc) in acc.iter_mut().enumerate() {
                    let value = _mm256_set1_ps(bias.at(first + r, 0));
                    acc[0] = _mm256_add_ps(acc[0], value);
                    acc[1] = _mm256_add_ps(acc[1], value);
                }
            }
            Bias::Columns(_) => {
                let mut padded = [0.0; PANEL];
                for (j, v) in padded[..columns].iter_mut().enumerate() {
                    *v = bias.at(0, p * PANEL + j);
                }
                let (lo, hi) = (_mm256_loadu_ps(padded.as_ptr()), _mm256_loadu_ps(padded.as_ptr().add(8)));
                for acc in acc.iter_mut() {
                    acc[0] = _mm256_add_ps(acc[0], lo);
                    acc[1] = _mm256_add_ps(acc[1], hi);
                }
            }
        }
        store::<R>(&acc, c.add(first * c_rows + p * PANEL * c_cols), [c_rows, c_cols], columns);
    }

    /// R rows by one panel: Σ_k a[r·a_rows + k·a_cols] · panel[k·16 + j].
    #[inline(always)]
    pub(crate) unsafe fn tile<const R: usize>(
        a: *const f32,
        a_strides: [usize; 2],
        panel: *const f32,
        depth: usize,
    ) -> Tile<R> {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        accumulate::<R>(&mut acc, a, a_strides, panel, depth);
        acc
    }

    /// `tile`'s sum added to `acc`.
    #[inline(always)]
    unsafe fn accumulate<const R: usize>(
        acc: &mut Tile<R>,
        a: *const f32,
        [a_rows, a_cols]: [usize; 2],
        panel: *const f32,
        depth: usize,
    ) {
        for k in 0..depth {
            let b0 = _mm256_loadu_ps(panel.add(k * PANEL));
            let b1 = _mm256_loadu_ps(panel.add(k * PANEL + 8));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*a.add(r * a_rows + k * a_cols));
                acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
            }
        }
    }

    /// The tile's first `columns` columns to c (rows c_rows apart, columns c_cols apart).
    #[inline(always)]
    pub(crate) unsafe fn store<const R: usize>(
        acc: &Tile<R>,
        c: *mut f32,
        [c_rows, c_cols]: [usize; 2],
        columns: usize,
    ) {
        for (r, acc) in acc.iter().enumerate() {
            let row = c.add(r * c_rows);
            if c_cols == 1 && columns == PANEL {
                _mm256_storeu_ps(row, acc[0]);
                _mm256_storeu_ps(row.add(8), acc[1]);
            } else {
                let mut values = [0.0; PANEL];
                _mm256_storeu_ps(values.as_mut_ptr(), acc[0]);
                _mm256_storeu_ps(values.as_mut_ptr().add(8), acc[1]);
                for (j, &value) in values[..columns].iter().enumerate() {
                    *row.add(j * c_cols) = value;
                }
            }
        }
    }
}

/// The same product with AVX-512, where a panel is one vector: a tile is twelve rows by two
/// panels (24 accumulators; six rows where fewer than twelve are left), two loads of b and
/// twelve broadcasts of a per step of the sum. Six rows by two panels already beat the AVX2
/// tiles; twelve rows beat six as long as the accumulators are passed by value
/// (`accumulate`).
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use super::{Bias, Panels, Strided, GROUP, PANEL};
    use std::arch::x86_64::*;

    /// Panels of a tile. (Its 24 accumulators stay in registers only because `accumulate`
    /// takes them by value: through a reference, the compiler keeps them in memory.)
    pub(crate) const WIDE: usize = 2;

    pub(crate) type Tile<const R: usize, const W: usize> = [[__m512; W]; R];

    /// Depth of b that one pass over the rows reads: WIDE panels of it, 256 × 32 floats (32
    /// KB), stay in L1 while every group of rows reads them; the GNN's 512 deep (64 KB) do
    /// not, and run faster in two passes than in one.
    const DEPTH: usize = 256;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn multiply(
        a: &[Strided],
        rows: usize,
        b: &Panels,
        bias: Bias,
        c: *mut f32,
        c_strides: [usize; 2],
    ) {
        // Panels by WIDE and their depth by DEPTH, so that they stay in L1 while every group
        // of rows reads them; a pass after the first adds to what the ones before stored.
        let mut p = 0;
        while p < b.panels() {
            let wide = WIDE.min(b.panels() - p);
            // One pass at least, which stores the bias when b has no depth.
            for start in (0..b.depth.max(1)).step_by(DEPTH) {
                let depth = start..(start + DEPTH).min(b.depth);
                let mut first = 0;
                while first < rows {
                    let r = if rows - first >= 2 * GROUP { 2 * GROUP } else { GROUP.min(rows - first) };
                    let at = (p, first, depth.clone());
                    macro_rules! by_rows {
                        ($w:literal) => {
                            match r {
                                12 => group::<12, $w>(a, b, at, bias, (c, c_strides)),
                                6 => group::<6, $w>(a, b, at, bias, (c, c_strides)),
                                5 => group::<5, $w>(a, b, at, bias, (c, c_strides)),
                                4 => group::<4, $w>(a, b, at, bias, (c, c_strides)),
                                3 => group::<3, $w>(a, b, at, bias, (c, c_strides)),
                                2 => group::<2, $w>(a, b, at, bias, (c, c_strides)),
                                _ => group::<1, $w>(a, b, at, bias, (c, c_strides)),
                            }
                        };
                    }
                    match wide {
                        2 => by_rows!(2),
                        _ => by_rows!(1),
                    }
                    first += r;
                }
            }
            p += wide;
        }
    }

    /// Rows first.. (R of them) by panels p.. (W of them) of c, over `depth` of the sum: from
    /// zero on the first pass, from what c holds on the others, with the bias on the last.
    #[inline(always)]
    unsafe fn group<const R: usize, const W: usize>(
        a: &[Strided],
        b: &Panels,
        (p, first, depth): (usize, usize, std::ops::Range<usize>),
        bias: Bias,
        (c, c_strides): (*mut f32, [usize; 2]),
    ) {
        let columns = b.columns - p * PANEL;
        let c = c.add(first * c_strides[0] + p * PANEL * c_strides[1]);
        let mut acc =
            if depth.start == 0 { [[_mm512_setzero_ps(); W]; R] } else { load::<R, W>(c, c_strides, columns) };
        let mut k = 0;
        for part in a {
            let (start, end) = (k.max(depth.start), (k + part.shape[1]).min(depth.end));
            if start < end {
                let rows = part.data.as_ptr().add(first * part.strides[0] + (start - k) * part.strides[1]);
                let panels = std::array::from_fn(|w| b.panel(p + w).as_ptr().add(start * PANEL));
                acc = accumulate::<R, W>(acc, rows, part.strides, panels, end - start);
            }
            k += part.shape[1];
        }
        if depth.end < b.depth {
            return store::<R, W>(&acc, c, c_strides, columns);
        }
        match bias {
            Bias::None => {}
            Bias::Rows(_) => {
                for (r, acc) in acc.iter_mut().enumerate() {
                    let value = _mm512_set1_ps(bias.at(first + r, 0));
                    acc.iter_mut().for_each(|acc| *acc = _mm512_add_ps(*acc, value));
                }
            }
            Bias::Columns(_) => {
                for w in 0..W {
                    let mut padded = [0.0; PANEL];
                    for (j, v) in padded[..PANEL.min(columns - w * PANEL)].iter_mut().enumerate() {
                        *v = bias.at(0, (p + w) * PANEL + j);
                    }
                    let values = _mm512_loadu_ps(padded.as_ptr());
                    acc.iter_mut().for_each(|acc| acc[w] = _mm512_add_ps(acc[w], values));
                }
            }
        }
        store::<R, W>(&acc, c, c_strides, columns);
    }

    /// `store`'s elements back into a tile (zeros past `columns`).
    #[inline(always)]
    unsafe fn load<const R: usize, const W: usize>(
        c: *const f32,
        [c_rows, c_cols]: [usize; 2],
        columns: usize,
    ) -> Tile<R, W> {
        std::array::from_fn(|r| {
            std::array::from_fn(|w| {
                let (at, columns) = (c.add(r * c_rows + w * PANEL * c_cols), PANEL.min(columns - w * PANEL));
                if c_cols == 1 {
                    _mm512_maskz_loadu_ps(((1u32 << columns) - 1) as __mmask16, at)
                } else {
                    let mut values = [0.0; PANEL];
                    for (j, value) in values[..columns].iter_mut().enumerate() {
                        *value = *at.add(j * c_cols);
                    }
                    _mm512_loadu_ps(values.as_ptr())
                }
            })
        })
    }

    /// R rows by W panels: Σ_k a[r·a_rows + k·a_cols] · panels[w][k·16 + j].
    #[inline(always)]
    pub(crate) unsafe fn tile<const R: usize, const W: usize>(
        a: *const f32,
        a_strides: [usize; 2],
        panels: [*const f32; W],
        depth: usize,
    ) -> Tile<R, W> {
        accumulate::<R, W>([[_mm512_setzero_ps(); W]; R], a, a_strides, panels, depth)
    }

    /// `tile`'s sum added to `acc`, walking a's and the panels' pointers. (Through a reference
    /// to `acc`, the loop stored every accumulator on every step; with a's index computed
    /// from k, twelve rows ran no faster than six.)
    #[inline(always)]
    unsafe fn accumulate<const R: usize, const W: usize>(
        mut acc: Tile<R, W>,
        a: *const f32,
        [a_rows, a_cols]: [usize; 2],
        panels: [*const f32; W],
        depth: usize,
    ) -> Tile<R, W> {
        let (mut a, mut panels) = (a, panels);
        for _ in 0..depth {
            let b: [__m512; W] = std::array::from_fn(|w| _mm512_loadu_ps(panels[w]));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(r * a_rows));
                for (acc, &b) in acc.iter_mut().zip(&b) {
                    *acc = _mm512_fmadd_ps(x, b, *acc);
                }
            }
            a = a.add(a_cols);
            panels.iter_mut().for_each(|panel| *panel = panel.add(PANEL));
        }
        acc
    }

    /// The tile's first `columns` columns (all of its panels' from 16 · W on) to c (rows
    /// c_rows apart, columns c_cols apart).
    #[inline(always)]
    pub(crate) unsafe fn store<const R: usize, const W: usize>(
        acc: &Tile<R, W>,
        c: *mut f32,
        [c_rows, c_cols]: [usize; 2],
        columns: usize,
    ) {
        for (r, acc) in acc.iter().enumerate() {
            for (w, &acc) in acc.iter().enumerate() {
                let (at, columns) = (c.add(r * c_rows + w * PANEL * c_cols), PANEL.min(columns - w * PANEL));
                if c_cols == 1 {
                    _mm512_mask_storeu_ps(at, ((1u32 << columns) - 1) as __mmask16, acc);
                } else {
                    let mut values = [0.0; PANEL];
                    _mm512_storeu_ps(values.as_mut_ptr(), acc);
                    for (j, &value) in values[..columns].iter().enumerate() {
                        *at.add(j * c_cols) = value;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Kernel = unsafe fn(&[Strided], &Panels, Bias, *mut f32, [usize; 2]);

    /// Every kernel this CPU runs, by name.
    fn kernels() -> Vec<(&'static str, Kernel)> {
        let mut kernels: Vec<(&'static str, Kernel)> = vec![("portable", multiply_portable)];
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                kernels.push(("avx2", |a, b, bias, c, s| unsafe {
                    avx2::multiply(a, check_parts(a, b, bias), b, bias, c, s)
                }));
            }
            if has!("avx512f") {
                kernels.push(("avx512", |a, b, bias, c, s| unsafe {
                    avx512::multiply(a, check_parts(a, b, bias), b, bias, c, s)
                }));
            }
        }
        kernels
    }

    /// Every kernel against the definition in f64: rows on and off the groups of six and twelve,
    /// columns on and off the panels and vectors, depths on and past the avx512 form's passes
    /// of 256 (parts across them), each bias, a, b, c transposed, and a whole and in two parts
    /// along the depth.
    #[test]
    fn multiply_is_the_product_plus_the_bias() {
        let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 - 0.5;
        for (rows, depth, columns) in
            [(1, 1, 1), (6, 3, 16), (13, 37, 33), (5, 128, 129), (20, 2, 7), (31, 9, 17), (7, 600, 35), (8, 256, 20)]
        {
            let a: Vec<f32> = (0..rows * depth).map(|i| value(i, 1)).collect();
            let b: Vec<f32> = (0..depth * columns).map(|i| value(i, 2)).collect();
            let row_bias: Vec<f32> = (0..rows).map(|i| value(i, 3)).collect();
            let column_bias: Vec<f32> = (0..columns).map(|i| value(i, 4)).collect();
            for transposed in [false, true] {
                // a [rows, depth] and b [depth, columns], row-major or transposed in memory.
                let (a_view, b_view, c_strides) = if transposed {
                    (
                        Strided { data: &a, strides: [1, rows], shape: [rows, depth] },
                        Strided { data: &b, strides: [1, depth], shape: [depth, columns] },
                        [1, rows],
                    )
                } else {
                    (
                        Strided { data: &a, strides: [depth, 1], shape: [rows, depth] },
                        Strided { data: &b, strides: [columns, 1], shape: [depth, columns] },
                        [columns, 1],
                    )
                };
                let mut panels = Panels::default();
                panels.pack(b_view);
                let biases = [Bias::None, Bias::Rows(&row_bias), Bias::Columns(&column_bias), Bias::Rows(&[0.25])];
                // a whole, and as two parts along the depth (the first a third of it).
                let split = depth / 3;
                let parts = [
                    Strided { shape: [rows, split], ..a_view },
                    Strided { data: &a[split * a_view.strides[1]..], shape: [rows, depth - split], ..a_view },
                ];
                let forms: &[&[Strided]] = if split > 0 { &[&[a_view], &parts] } else { &[&[a_view]] };
                for (which, bias) in biases.into_iter().enumerate() {
                    for ((kernel, multiply), a_parts) in
                        kernels().into_iter().flat_map(|kernel| forms.iter().map(move |f| (kernel, *f)))
                    {
                        let mut c = vec![f32::NAN; rows * columns];
                        unsafe { multiply(a_parts, &panels, bias, c.as_mut_ptr(), c_strides) };
                        for i in 0..rows {
                            for j in 0..columns {
                                let dot: f64 =
                                    (0..depth).map(|k| a_view.at(i, k) as f64 * b_view.at(k, j) as f64).sum();
                                let want = dot + bias.at(i, j) as f64;
                                let got = c[i * c_strides[0] + j * c_strides[1]] as f64;
                                assert!(
                                    (got - want).abs() < 1e-5,
                                    "{rows}×{depth}×{columns} transposed {transposed} bias {which} {kernel} parts {}: ({i}, {j})",
                                    a_parts.len()
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Parts packed one after the other, or packed apart and then stacked, hold the panels of
    /// their concatenation, written out and packed whole: parts of one, several and more than a panel's rows, one of them
    /// transposed in memory, columns off the panels.
    #[test]
    fn stacked_parts_pack_as_their_concatenation() {
        let columns = 37;
        let depths = [1, 5, 20];
        let value = |i: usize, part: usize| (i * 31 + part * 1000) as f32;
        let parts: Vec<Vec<f32>> =
            depths.iter().enumerate().map(|(p, &d)| (0..d * columns).map(|i| value(i, p)).collect()).collect();
        let views: Vec<Strided> = parts
            .iter()
            .zip(depths)
            .enumerate()
            .map(|(p, (data, d))| {
                let strides = if p == 1 { [1, d] } else { [columns, 1] };
                Strided { data, strides, shape: [d, columns] }
            })
            .collect();
        let whole: Vec<f32> = views
            .iter()
            .flat_map(|v| (0..v.shape[0]).flat_map(move |r| (0..columns).map(move |j| v.at(r, j))))
            .collect();
        let depth = depths.iter().sum::<usize>();
        let (mut stacked, mut packed) = (Panels::default(), Panels::default());
        stacked.pack_stacked(&views);
        packed.pack(Strided { data: &whole, strides: [columns, 1], shape: [depth, columns] });
        assert_eq!((stacked.depth(), stacked.columns()), (depth, columns));
        for p in 0..packed.panels() {
            assert_eq!(stacked.panel(p), packed.panel(p), "panel {p}");
        }
        // The same from the parts packed apart.
        let apart: Vec<Panels> = views
            .iter()
            .map(|&v| {
                let mut panels = Panels::default();
                panels.pack(v);
                panels
            })
            .collect();
        let restacked = Panels::stacked(&apart.iter().collect::<Vec<_>>());
        assert_eq!((restacked.depth(), restacked.columns()), (depth, columns));
        for p in 0..packed.panels() {
            assert_eq!(restacked.panel(p), packed.panel(p), "panel {p} stacked from the packed parts");
        }
    }
}
