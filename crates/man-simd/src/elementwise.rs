//! Loops over rows, element by element: sums, products, a multiply-add, a gather by index and
//! one row's resampling. They have no vector forms of their own: they are plain loops, left to
//! the compiler to vectorise at this crate's opt-level. Each does the arithmetic of the tract
//! op it stands in for, in the same order, so that the results are tract's.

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

/// out[i] = values[at[i]] (over the shorter of `out` and `at`).
///
/// # Panics
/// If an index is outside `values`.
pub fn gather(out: &mut [f32], values: &[f32], at: &[usize]) {
    for (o, &i) in out.iter_mut().zip(at) {
        *o = values[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
