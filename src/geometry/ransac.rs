//! Input checks and the RANSAC loop shared by the essential-matrix and
//! homography estimators.

use crate::geometry::error::{GeometryError, Result};
use rand::seq::index;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Local optimisation stops after this many refits even if each one still
/// lowers the cost; in practice it converges in two or three.
const MAX_REFITS: usize = 10;

/// The refit uses the points within this multiple of the threshold: a model
/// from a noisy minimal sample is biased, and refitting only on the points
/// that agree with it would inherit the bias (as in LO-RANSAC).
const LO_WIDENING: f64 = 2.0;

pub(crate) fn check_correspondences(p0: &[[f64; 2]], p1: &[[f64; 2]], needed: usize) -> Result<()> {
    if p0.len() != p1.len() {
        return Err(GeometryError::LengthMismatch { left: p0.len(), right: p1.len() });
    }
    if p0.len() < needed {
        return Err(GeometryError::TooFewPoints { needed, got: p0.len() });
    }
    if p0.iter().chain(p1).flatten().any(|x| !x.is_finite()) {
        return Err(GeometryError::InvalidParameter("coordinates must be finite".into()));
    }
    Ok(())
}

pub(crate) struct Params {
    pub threshold: f64,
    pub confidence: f64,
    pub max_iterations: usize,
    pub seed: u64,
}

impl Params {
    fn check(&self) -> Result<()> {
        if !(self.threshold > 0.0 && self.threshold.is_finite()) {
            return Err(GeometryError::InvalidParameter(format!("threshold must be positive, got {}", self.threshold)));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(GeometryError::InvalidParameter(format!(
                "confidence must lie in (0, 1), got {}",
                self.confidence
            )));
        }
        Ok(())
    }
}

pub(crate) struct Consensus<M> {
    pub model: M,
    pub inliers: Vec<bool>,
    pub count: usize,
    /// MSAC cost Σ min(e², threshold²): lower is better. Unlike the bare
    /// inlier count it prefers the model that fits its inliers more tightly,
    /// so a least-squares refit is not rejected for losing a borderline point.
    pub cost: f64,
}

fn consensus<M>(model: M, n: usize, threshold: f64, error: &impl Fn(&M, usize) -> f64) -> Consensus<M> {
    let errors: Vec<f64> = (0..n).map(|i| error(&model, i)).collect();
    let inliers: Vec<bool> = errors.iter().map(|&e| e <= threshold).collect();
    Consensus {
        model,
        count: inliers.iter().filter(|&&b| b).count(),
        inliers,
        cost: errors.iter().map(|e| e.min(threshold).powi(2)).sum(),
    }
}

/// Number of samples needed to draw one all-inlier sample with the given
/// confidence when a share `inlier_ratio` of the data are inliers.
fn required_iterations(confidence: f64, inlier_ratio: f64, sample_size: usize) -> usize {
    let p_good = inlier_ratio.powi(sample_size as i32);
    if p_good >= 1.0 {
        return 1;
    }
    // ln_1p keeps precision when p_good is tiny; the cast saturates.
    ((1.0 - confidence).ln() / (-p_good).ln_1p()).ceil().max(1.0) as usize
}

/// Runs RANSAC over `n` correspondences. `hypotheses` turns a minimal sample
/// into candidate models (none for a degenerate sample), `error` is the
/// residual of correspondence `i` under a model, and `refit` proposes
/// improved models from a model and its inlier mask (local optimisation,
/// run whenever a new best model is found).
pub(crate) fn run<M>(
    n: usize,
    sample_size: usize,
    params: &Params,
    mut hypotheses: impl FnMut(&[usize]) -> Vec<M>,
    error: impl Fn(&M, usize) -> f64,
    refit: impl Fn(&M, &[bool]) -> Vec<M>,
) -> Result<Consensus<M>> {
    params.check()?;
    // Local optimisation: refit on the inliers (and on the widened set, see
    // LO_WIDENING) while that lowers the cost.
    let optimise = |mut best: Consensus<M>| {
        for _ in 0..MAX_REFITS {
            let wide: Vec<bool> = (0..n).map(|i| error(&best.model, i) <= LO_WIDENING * params.threshold).collect();
            let Some(candidate) = refit(&best.model, &wide)
                .into_iter()
                .chain(refit(&best.model, &best.inliers))
                .map(|m| consensus(m, n, params.threshold, &error))
                .min_by(|a, b| a.cost.total_cmp(&b.cost))
                .filter(|c| c.cost < best.cost)
            else {
                break;
            };
            best = candidate;
        }
        best
    };
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut limit = params.max_iterations;
    let mut best: Option<Consensus<M>> = None;
    let mut iteration = 0;
    while iteration < limit {
        iteration += 1;
        let sample = index::sample(&mut rng, n, sample_size).into_vec();
        for model in hypotheses(&sample) {
            let candidate = consensus(model, n, params.threshold, &error);
            if best.as_ref().is_none_or(|b| candidate.cost < b.cost) {
                let candidate = optimise(candidate);
                let ratio = candidate.count as f64 / n as f64;
                limit = limit.min(required_iterations(params.confidence, ratio, sample_size));
                best = Some(candidate);
            }
        }
    }
    best.ok_or(GeometryError::NoModel)
}

/// Selects the entries of `points` whose mask entry is set.
pub(crate) fn select(points: &[[f64; 2]], mask: &[bool]) -> Vec<[f64; 2]> {
    points.iter().zip(mask).filter_map(|(p, &keep)| keep.then_some(*p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iteration_count_matches_the_formula() {
        // 50% inliers, 4-point samples, 99%: ln(0.01)/ln(1 - 1/16) = 71.36.
        assert_eq!(required_iterations(0.99, 0.5, 4), 72);
        assert_eq!(required_iterations(0.99, 1.0, 4), 1);
        assert_eq!(required_iterations(0.99, 0.0, 4), usize::MAX);
    }

    #[test]
    fn checks_reject_bad_input() {
        let p = [[0.0, 0.0]; 3];
        assert_eq!(check_correspondences(&p, &p[..2], 1), Err(GeometryError::LengthMismatch { left: 3, right: 2 }));
        assert_eq!(check_correspondences(&p, &p, 4), Err(GeometryError::TooFewPoints { needed: 4, got: 3 }));
        assert!(check_correspondences(&[[f64::INFINITY, 0.0]], &[[0.0, 0.0]], 1).is_err());
    }

    #[test]
    fn fits_a_line_through_outliers() {
        // Model: y = a x; ten points on y = 2x and five far off it.
        let pts: Vec<[f64; 2]> = (0..15)
            .map(|i| {
                let x = i as f64 + 1.0;
                if i < 10 {
                    [x, 2.0 * x]
                } else {
                    [x, -7.0 * x]
                }
            })
            .collect();
        let params = Params { threshold: 1e-9, confidence: 0.999, max_iterations: 100, seed: 7 };
        let best = run(
            pts.len(),
            1,
            &params,
            |s| vec![pts[s[0]][1] / pts[s[0]][0]],
            |a, i| (pts[i][1] - a * pts[i][0]).abs(),
            |_, _| Vec::new(),
        )
        .unwrap();
        assert_eq!(best.count, 10);
        assert!((best.model - 2.0).abs() < 1e-12);
        let bad = Params { confidence: 1.0, ..params };
        assert!(run(pts.len(), 1, &bad, |_| vec![0.0], |_, _| 0.0, |_, _| Vec::new()).is_err());
    }
}
