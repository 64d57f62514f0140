//! Argmax, down the columns of a matrix taken row by row (`argmax_update`) or along one row
//! (`row_argmax`), both by tract's ArgMax's comparison.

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
}
