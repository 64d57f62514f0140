//! Max pooling, one input row at a time.

/// One input row of a max pooling whose windows of `k` tile the row: each output takes the
/// larger of itself and its window's values, by tract's comparison (`out < v`), so NaN inputs
/// are passed over as in tract.
pub fn max_pool_row(out: &mut [f32], row: &[f32], k: usize) {
    // The backbones' windows, with their sizes known to the compiler so that it vectorises
    // the folds (and with AVX2 where the CPU has it). An AVX-512 form of the fold of 2 (each
    // window's columns split in registers) was no faster: the pool is bound by memory.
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
