//! The rows of a Sinkhorn iteration's sweep over its kernel K: each row's dot product with b,
//! then that row's share of Kᵀa, added to a partial sum. The kernel for the CPU is chosen
//! once per sweep (`row_sweep_kernel`) and called on every task's rows.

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
/// part hold the loop back. Each dot product keeps its own four accumulators, so the sums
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
// The AVX-512 form is the AVX2 one at twice the width; it has not been timed against it. Its
// tests also run on an emulated CPU (`tests/avx512-emulated.sh`).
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
