//! Helpers of the unit tests (the integration tests have theirs in `tests/common`).

/// The largest elementwise |a − b| of two equally long slices, NaN where any is NaN (not
/// f32::max, which drops a NaN: NaN fails every bound put on the result).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "slices of different lengths");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |m, d| if m.is_nan() || d <= m { m } else { d })
}
