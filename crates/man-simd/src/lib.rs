//! The inner loops of `man`'s tract kernels that no kernel crate at hand provides. They live in
//! a crate of their own so that they are built at opt-level 3 without debug assertions in every
//! profile (see the workspace's `Cargo.toml`): `man` itself builds at opt-level 1 with debug
//! assertions for the test suite, where these loops are not vectorised and every unaligned
//! load carries a check, 5–8× slower.

/// out = x + y, element by element (over the shortest of the three).
pub fn add(out: &mut [f32], x: &[f32], y: &[f32]) {
    for ((o, a), b) in out.iter_mut().zip(x).zip(y) {
        *o = a + b;
    }
}

/// One input row of a max pooling whose windows of `k` tile the row: each output takes the
/// larger of itself and its window's values, by tract's comparison (`out < v`), so NaN inputs
/// are passed over as in tract.
pub fn max_pool_row(out: &mut [f32], row: &[f32], k: usize) {
    for (o, window) in out.iter_mut().zip(row.chunks_exact(k)) {
        for &v in window {
            if *o < v {
                *o = v;
            }
        }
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

/// One row of a Sinkhorn iteration's sweep over its kernel K: `(row, b, part, μ)` → a = μ ·
/// recip(row·b), then part += a · row (the row still in L1 from the dot product); returns a.
/// The numbers are those of a dot product followed by tract's Recip and Mul.
pub type RowSweep = fn(&[f32], &[f32], &mut [f32], f32) -> f32;

/// The row kernel for this CPU, chosen once per sweep rather than per row.
pub fn row_sweep_kernel() -> RowSweep {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the kernel is compiled for.
        return |row, b, part, mu| unsafe { row_sweep_avx2(row, b, part, mu) };
    }
    row_sweep_portable
}

/// The row kernel without SIMD intrinsics (other CPUs; also the reference the tests hold the
/// intrinsics to).
pub fn row_sweep_portable(row: &[f32], b: &[f32], part: &mut [f32], mu: f32) -> f32 {
    let n = row.len().min(b.len()).min(part.len());
    // Eight partial sums, so that the compiler vectorises the dot product.
    let mut sums = [0f32; 8];
    let (row_body, b_body) = (row[..n].chunks_exact(8), b[..n].chunks_exact(8));
    let tail: f32 = row_body.remainder().iter().zip(b_body.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in row_body.zip(b_body) {
        for lane in 0..8 {
            sums[lane] += x[lane] * y[lane];
        }
    }
    let a = mu * (sums.iter().sum::<f32>() + tail).recip();
    for (p, x) in part[..n].iter_mut().zip(&row[..n]) {
        *p += a * x;
    }
    a
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn row_sweep_avx2(row: &[f32], b: &[f32], part: &mut [f32], mu: f32) -> f32 {
    use std::arch::x86_64::*;
    let n = row.len().min(b.len()).min(part.len());
    let (r, bp, p) = (row.as_ptr(), b.as_ptr(), part.as_mut_ptr());
    // Four accumulators of eight lanes hide the FMA latency.
    let mut sums = [_mm256_setzero_ps(); 4];
    let wide = n / 32 * 32;
    for i in (0..wide).step_by(32) {
        for (lane, sum) in sums.iter_mut().enumerate() {
            let at = i + 8 * lane;
            *sum = _mm256_fmadd_ps(_mm256_loadu_ps(r.add(at)), _mm256_loadu_ps(bp.add(at)), *sum);
        }
    }
    let mut lanes = [0f32; 8];
    let total = _mm256_add_ps(_mm256_add_ps(sums[0], sums[1]), _mm256_add_ps(sums[2], sums[3]));
    _mm256_storeu_ps(lanes.as_mut_ptr(), total);
    let dot = lanes.iter().sum::<f32>() + (wide..n).map(|j| row[j] * b[j]).sum::<f32>();
    let a = mu * dot.recip();
    let scale = _mm256_set1_ps(a);
    let wide = n / 8 * 8;
    for i in (0..wide).step_by(8) {
        _mm256_storeu_ps(p.add(i), _mm256_fmadd_ps(scale, _mm256_loadu_ps(r.add(i)), _mm256_loadu_ps(p.add(i))));
    }
    for j in wide..n {
        part[j] += a * row[j];
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both row kernels against the definition in f64, at lengths on and off the vector
    /// widths (8, 32) and shorter than one vector.
    #[test]
    fn row_sweep_is_a_dot_product_then_an_axpy() {
        for n in [1, 7, 8, 31, 32, 33, 2049] {
            let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 + 0.1;
            let row: Vec<f32> = (0..n).map(|i| value(i, 1)).collect();
            let b: Vec<f32> = (0..n).map(|i| value(i, 2)).collect();
            let start: Vec<f32> = (0..n).map(|i| value(i, 3)).collect();
            let dot: f64 = row.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            let want_a = 0.7 / dot;
            for kernel in [row_sweep_kernel(), row_sweep_portable] {
                let mut part = start.clone();
                let a = kernel(&row, &b, &mut part, 0.7) as f64;
                assert!((a - want_a).abs() <= 1e-6 * want_a, "n {n}: a {a} against {want_a}");
                for j in 0..n {
                    let want = start[j] as f64 + want_a * row[j] as f64;
                    assert!((part[j] as f64 - want).abs() <= 1e-6 * want, "n {n}: part[{j}]");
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
    fn add_sums_element_by_element() {
        let (x, y) = ([1.0, 2.0, 3.5], [0.5, -2.0, 4.0]);
        let mut out = [0.0; 3];
        add(&mut out, &x, &y);
        assert_eq!(out, [1.5, 0.0, 7.5]);
    }
}
