//! Evaluation metrics as in SuperGlue's evaluation scripts.

/// Thresholds (degrees) of SuperGlue's pose AUC.
pub const POSE_AUC_THRESHOLDS: [f64; 3] = [5.0, 10.0, 20.0];

/// Thresholds (pixels) of the homography corner-error AUC.
pub const HOMOGRAPHY_AUC_THRESHOLDS: [f64; 3] = [1.0, 3.0, 5.0];

/// A match is correct when its epipolar error (SuperGlue's
/// `compute_epipolar_error`, normalised coordinates) is below this.
pub const EPIPOLAR_THRESHOLD: f64 = 5e-4;

/// Area under the recall-vs-error curve up to each threshold, divided by
/// the threshold (SuperGlue's `pose_auc`). Failures may be `f64::INFINITY`;
/// they count in the denominator but never reach a threshold.
pub fn pose_auc(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    if errors.is_empty() {
        return vec![0.0; thresholds.len()];
    }
    let mut sorted = errors.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len() as f64;
    // The curve starts at (0, 0); point i has recall (i + 1) / n.
    let e: Vec<f64> = std::iter::once(0.0).chain(sorted).collect();
    let recall: Vec<f64> = (0..e.len()).map(|i| i as f64 / n).collect();
    thresholds
        .iter()
        .map(|&t| {
            // np.searchsorted(errors, t): first index with errors[i] >= t.
            let last = e.partition_point(|&x| x < t);
            // Trapezoids between the curve points below t, then a flat
            // segment at the last recall up to t.
            let area: f64 = (1..last).map(|i| (e[i] - e[i - 1]) * (recall[i] + recall[i - 1]) / 2.0).sum::<f64>()
                + (t - e[last - 1]) * recall[last - 1];
            area / t
        })
        .collect()
}

/// `pose_auc` on mean corner errors (pixels) at 1, 3 and 5 px.
pub fn homography_auc(corner_errors: &[f64]) -> Vec<f64> {
    pose_auc(corner_errors, &HOMOGRAPHY_AUC_THRESHOLDS)
}

/// Share of errors at most `threshold` (0 for no errors).
pub fn accuracy_at(errors: &[f64], threshold: f64) -> f64 {
    share(errors.iter().filter(|&&e| e <= threshold).count(), errors.len())
}

/// Share of matches whose epipolar error is below [`EPIPOLAR_THRESHOLD`]
/// (0 for no matches).
pub fn precision(epipolar_errors: &[f64]) -> f64 {
    share(correct_matches(epipolar_errors), epipolar_errors.len())
}

/// Number of matches whose epipolar error is below [`EPIPOLAR_THRESHOLD`].
pub fn correct_matches(epipolar_errors: &[f64]) -> usize {
    epipolar_errors.iter().filter(|&&e| e < EPIPOLAR_THRESHOLD).count()
}

/// Correct matches over keypoints detected in image A (0 without keypoints).
pub fn matching_score(n_correct: usize, n_keypoints0: usize) -> f64 {
    share(n_correct, n_keypoints0)
}

fn share(count: usize, total: usize) -> f64 {
    if total == 0 {
        0.0
    } else {
        count as f64 / total as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_auc_by_hand() {
        // errors [1, 2, 3, 100], threshold 5: curve points (0,0), (1,.25),
        // (2,.5), (3,.75), then flat at .75 up to 5. Area = .125 + .375 +
        // .625 + 2 · .75 = 2.625; divided by 5 gives 0.525.
        let auc = pose_auc(&[3.0, 100.0, 1.0, 2.0], &[5.0]);
        assert!((auc[0] - 0.525).abs() < 1e-12);
        // Threshold 2 stops at the second point (searchsorted is left):
        // area = .125 + (2 - 1) · .25 = .375, / 2 = 0.1875.
        // Threshold 200 covers everything: .125 + .375 + .625
        // + (100 - 3) · .875 + (200 - 100) · 1 = 186, / 200 = 0.93.
        let auc = pose_auc(&[1.0, 2.0, 3.0, 100.0], &[2.0, 200.0]);
        assert!((auc[0] - 0.1875).abs() < 1e-12);
        assert!((auc[1] - 0.93).abs() < 1e-12);
    }

    #[test]
    fn failures_and_empty_input() {
        // One failure out of two: recall 0.5 from error 0 on.
        // Area up to 10 = 10 · 0.5 → AUC 0.5.
        let auc = pose_auc(&[0.0, f64::INFINITY], &[10.0]);
        assert!((auc[0] - 0.5).abs() < 1e-12);
        assert_eq!(pose_auc(&[f64::INFINITY; 3], &POSE_AUC_THRESHOLDS), vec![0.0; 3]);
        assert_eq!(pose_auc(&[], &[5.0]), vec![0.0]);
        // Perfect estimates give AUC 1.
        assert_eq!(homography_auc(&[0.0; 4]), vec![1.0; 3]);
    }

    #[test]
    fn shares() {
        assert_eq!(accuracy_at(&[0.5, 1.0, 2.0, f64::INFINITY], 1.0), 0.5);
        assert_eq!(accuracy_at(&[], 1.0), 0.0);
        let epi = [1e-4, 4.9e-4, 5e-4, 1e-2];
        assert_eq!(correct_matches(&epi), 2);
        assert_eq!(precision(&epi), 0.5);
        assert_eq!(precision(&[]), 0.0);
        assert_eq!(matching_score(2, 8), 0.25);
        assert_eq!(matching_score(0, 0), 0.0);
    }
}
