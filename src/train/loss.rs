//! The multi-task objective of design §6: L = L_match + L_ove + L_dee.

use candle_core::{Device, Tensor};

use super::labels::{MatchTargets, PairTruth};
use crate::eager::aux::AuxOutputs;
use crate::error::Result;

/// The loss terms of one pair; absent heads give `None`.
pub struct Losses {
    pub matching: Tensor,
    pub overlap: Option<Tensor>,
    pub depth: Option<Tensor>,
    /// The weighted descriptor loss on γ's sampled descriptors, when the config asks for it.
    pub descriptor: Option<Tensor>,
}

impl Losses {
    pub fn total(&self) -> Result<Tensor> {
        let mut total = self.matching.clone();
        for term in [&self.overlap, &self.depth, &self.descriptor].into_iter().flatten() {
            total = (total + term)?;
        }
        Ok(total)
    }
}

/// L_match: SuperGlue's negative log-likelihood of the log assignment [arms, M+1, N+1] over
/// the positives and the dustbin assignments, the mean over those terms, summed over arms.
/// Zero when the pair has no targets at all.
pub fn match_loss(log_assignment: &Tensor, targets: &MatchTargets) -> Result<Tensor> {
    let (_, m1, n1) = log_assignment.dims3()?;
    let (m, n) = (m1 - 1, n1 - 1);
    let flat: Vec<u32> = positive_indices(targets, n1).into_iter().chain(dustbin_indices(targets, m, n)).collect();
    mean_nll(log_assignment, flat)
}

/// L_match with positives and dustbins weighted half and half (each the mean over its own
/// terms), as SuperGlue trainers do: with many unseen keypoints the pooled mean is mostly
/// dustbin terms, which a model can satisfy by matching nothing.
pub fn balanced_match_loss(log_assignment: &Tensor, targets: &MatchTargets) -> Result<Tensor> {
    let (_, m1, n1) = log_assignment.dims3()?;
    let (m, n) = (m1 - 1, n1 - 1);
    let (positives, dustbins) = (positive_indices(targets, n1), dustbin_indices(targets, m, n));
    if positives.is_empty() || dustbins.is_empty() {
        return mean_nll(log_assignment, positives.into_iter().chain(dustbins).collect());
    }
    Ok(((mean_nll(log_assignment, positives)? + mean_nll(log_assignment, dustbins)?)? * 0.5)?)
}

fn positive_indices(targets: &MatchTargets, n1: usize) -> Vec<u32> {
    targets.positives.iter().map(|&(i, j)| (i * n1 + j) as u32).collect()
}

fn dustbin_indices(targets: &MatchTargets, m: usize, n: usize) -> Vec<u32> {
    let n1 = n + 1;
    targets
        .unmatched0
        .iter()
        .map(|&i| i * n1 + n)
        .chain(targets.unmatched1.iter().map(|&j| m * n1 + j))
        .map(|k| k as u32)
        .collect()
}

/// −mean of the log assignment at these flat indices, summed over arms; 0 without any.
fn mean_nll(log_assignment: &Tensor, flat: Vec<u32>) -> Result<Tensor> {
    let (arms, m1, n1) = log_assignment.dims3()?;
    if flat.is_empty() {
        return Ok(Tensor::zeros((), log_assignment.dtype(), log_assignment.device())?);
    }
    let count = flat.len();
    let indices = Tensor::from_vec(flat, count, log_assignment.device())?;
    let picked = log_assignment.reshape((arms, m1 * n1))?.index_select(&indices, 1)?;
    Ok((picked.mean(1)?.sum_all()? * -1.0)?)
}

/// A contrastive loss on the sampled descriptors d0 [M, D], d1 [N, D] (before the GNN), to
/// train the description network γ from scratch, where the paper starts from a pretrained
/// one: at each positive i↔j, the cross-entropy of softmax(d0·d1ᵀ/τ) towards j over row i and
/// towards i over column j, averaged. `None` without positives.
pub fn descriptor_loss(
    d0: &Tensor,
    d1: &Tensor,
    positives: &[(usize, usize)],
    temperature: f64,
) -> Result<Option<Tensor>> {
    if positives.is_empty() {
        return Ok(None);
    }
    let logits = (d0.matmul(&d1.t()?)? / temperature)?;
    let n = logits.dim(1)?;
    let flat: Vec<u32> = positives.iter().map(|&(i, j)| (i * n + j) as u32).collect();
    let index = Tensor::from_vec(flat, positives.len(), logits.device())?;
    let mut sum = Tensor::zeros((), logits.dtype(), logits.device())?;
    for dim in [1, 0] {
        let log_p = candle_nn::ops::log_softmax(&logits, dim)?.flatten_all()?.index_select(&index, 0)?;
        sum = (sum - log_p.mean_all()?)?;
    }
    Ok(Some((sum * 0.5)?))
}

/// Mean binary cross-entropy of sigmoid(logits) against targets in {0, 1}, in the stable
/// form max(x, 0) − x·y + log(1 + e^−|x|).
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let softplus = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    Ok((logits.relu()? - (logits * targets)? + softplus)?.mean_all()?)
}

/// L_ove over both images (every keypoint has a label) and L_dee's four terms (alpha and beta
/// heads of A and B, on keypoints in the overlap with valid depth in both views).
pub fn aux_losses(logits: &AuxOutputs, truth: &PairTruth, device: &Device) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let overlap = match &logits.overlap {
        Some(heads) => {
            let mut sum = Tensor::zeros((), candle_core::DType::F32, device)?;
            for (image, head) in heads.iter().enumerate() {
                let labels: Vec<f32> =
                    truth.keypoints[image].iter().map(|k| f32::from(u8::from(k.overlap()))).collect();
                let count = labels.len();
                sum = (sum + bce_with_logits(head, &Tensor::from_vec(labels, count, device)?)?)?;
            }
            Some(sum)
        }
        None => None,
    };
    let depth = match (&logits.depth_a, &logits.depth_b) {
        (Some([alpha0, alpha1]), Some([beta0, beta1])) => {
            let [t0, t1] = [truth.depth_targets(0), truth.depth_targets(1)];
            // ψ_A: ownA against A's region at pA, crossB against A's region at pB's match;
            // ψ_B: crossA against B's region at pA's match, ownB against B's region at pB.
            let terms = [
                (alpha0, &t0.indices, &t0.own),
                (alpha1, &t1.indices, &t1.cross),
                (beta0, &t0.indices, &t0.cross),
                (beta1, &t1.indices, &t1.own),
            ];
            let mut sum = Tensor::zeros((), candle_core::DType::F32, device)?;
            for (head, indices, regions) in terms {
                if indices.is_empty() {
                    continue;
                }
                let index = Tensor::from_slice(indices, indices.len(), device)?;
                let selected = head.index_select(&index, 0)?;
                sum = (sum + bce_with_logits(&selected, &Tensor::from_slice(regions, regions.len(), device)?)?)?;
            }
            Some(sum)
        }
        _ => None,
    };
    Ok((overlap, depth))
}

#[cfg(test)]
mod tests {
    use candle_core::Var;

    use super::*;
    use crate::eager::sinkhorn::{log_sinkhorn, Sinkhorn, Transport};

    #[test]
    fn descriptor_loss_gradient_matches_finite_differences() {
        let device = Device::Cpu;
        let values: Vec<f64> = (0..12).map(|k| ((k * 29 % 13) as f64 - 6.0) * 0.2).collect();
        let d1 =
            Tensor::from_vec((0..16).map(|k| ((k * 7 % 5) as f64 - 2.0) * 0.4).collect::<Vec<_>>(), (4, 4), &device)
                .unwrap();
        let positives = [(0, 2), (2, 0)];
        let loss = |d0: &Tensor| descriptor_loss(d0, &d1, &positives, 0.5).unwrap().unwrap();
        let d0 = Var::from_vec(values.clone(), (3, 4), &device).unwrap();
        let grads = loss(d0.as_tensor()).backward().unwrap();
        let analytic: Vec<f64> = grads.get(d0.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for k in 0..values.len() {
            let shifted = |delta: f64| {
                let mut v = values.clone();
                v[k] += delta;
                loss(&Tensor::from_vec(v, (3, 4), &device).unwrap()).to_scalar::<f64>().unwrap()
            };
            let numeric = (shifted(1e-6) - shifted(-1e-6)) / 2e-6;
            assert!((numeric - analytic[k]).abs() < 1e-6, "d0 {k}: {numeric} vs {}", analytic[k]);
        }
        assert!(descriptor_loss(d0.as_tensor(), &d1, &[], 0.5).unwrap().is_none());
    }

    /// The 2×2 case by hand: Z = [[s00, s01, b], [s10, s11, b], [b, b, b]] with M = N = 2, one
    /// Sinkhorn iteration, positive (0, 0), dustbins for A's 1 and B's 1.
    #[test]
    fn match_loss_equals_the_hand_computed_value() {
        let (s, b) = ([[1.0f64, -0.5], [0.25, 2.0]], 0.5f64);
        let z = [[s[0][0], s[0][1], b], [s[1][0], s[1][1], b], [b, b, b]];
        let norm = -(4.0f64).ln();
        let log_mu = [norm, norm, (2.0f64).ln() + norm];
        let log_nu = log_mu;
        let lse = |v: [f64; 3]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
        let u: [f64; 3] = std::array::from_fn(|i| log_mu[i] - lse(z[i]));
        let v: [f64; 3] = std::array::from_fn(|j| log_nu[j] - lse(std::array::from_fn(|i| z[i][j] + u[i])));
        let p = |i: usize, j: usize| z[i][j] + u[i] + v[j] - norm;
        let expected = -(p(0, 0) + p(1, 2) + p(2, 1)) / 3.0;

        let device = Device::Cpu;
        let flat: Vec<f32> = z.iter().flatten().map(|&x| x as f32).collect();
        let transport = Transport {
            z: Tensor::from_vec(flat, (1, 3, 3), &device).unwrap(),
            log_mu: Tensor::from_vec(log_mu.map(|x| x as f32).to_vec(), (1, 3, 1), &device).unwrap(),
            log_nu: Tensor::from_vec(log_nu.map(|x| x as f32).to_vec(), (1, 1, 3), &device).unwrap(),
            norm,
        };
        let p_tensor = log_sinkhorn(&transport, 1).unwrap();
        let targets = MatchTargets { positives: vec![(0, 0)], unmatched0: vec![1], unmatched1: vec![1] };
        let loss = match_loss(&p_tensor, &targets).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((loss - expected).abs() < 1e-5, "{loss} vs {expected}");
        // Balanced: half the positive's NLL, half the mean of the two dustbin terms.
        let balanced = balanced_match_loss(&p_tensor, &targets).unwrap().to_scalar::<f32>().unwrap() as f64;
        let expected_balanced = -0.5 * p(0, 0) - 0.25 * (p(1, 2) + p(2, 1));
        assert!((balanced - expected_balanced).abs() < 1e-5, "{balanced} vs {expected_balanced}");
        // Two identical arms sum.
        let two = Tensor::cat(&[&p_tensor, &p_tensor], 0).unwrap();
        let loss2 = match_loss(&two, &targets).unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((loss2 - 2.0 * expected).abs() < 1e-5);
    }

    /// Finite differences (f64) of L_match through Sinkhorn and of the BCE against autograd.
    #[test]
    fn loss_gradients_match_finite_differences() {
        let device = Device::Cpu;
        let values: Vec<f64> = (0..2 * 3 * 4).map(|k| ((k * 37 % 11) as f64 - 5.0) * 0.3).collect();
        let scores = Var::from_vec(values.clone(), (2, 3, 4), &device).unwrap();
        let targets = MatchTargets { positives: vec![(0, 1), (2, 3)], unmatched0: vec![1], unmatched1: vec![0, 2] };
        let logits = Var::from_vec(vec![0.3f64, -1.2, 2.5, 0.0], 4, &device).unwrap();
        let labels = Tensor::from_vec(vec![1.0f64, 0.0, 1.0, 0.0], 4, &device).unwrap();
        let sinkhorn = Sinkhorn::from_bins(vec![Tensor::full(0.7f64, (1, 1, 1), &device).unwrap(); 2]);
        let loss = |scores: &Tensor, logits: &Tensor| -> Tensor {
            let p = log_sinkhorn(&sinkhorn.add_dustbins(scores).unwrap(), 5).unwrap();
            (match_loss(&p, &targets).unwrap() + bce_with_logits(logits, &labels).unwrap()).unwrap()
        };
        let loss_of = |scores: &Tensor, logits: &Tensor| loss(scores, logits).to_scalar::<f64>().unwrap();
        let total = loss(scores.as_tensor(), logits.as_tensor());
        let grads = total.backward().unwrap();
        let analytic: Vec<f64> = grads.get(scores.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let eps = 1e-6;
        for k in 0..values.len() {
            let shifted = |delta: f64| {
                let mut v = values.clone();
                v[k] += delta;
                loss_of(&Tensor::from_vec(v, (2, 3, 4), &device).unwrap(), logits.as_tensor())
            };
            let numeric = (shifted(eps) - shifted(-eps)) / (2.0 * eps);
            assert!((numeric - analytic[k]).abs() < 1e-6, "score {k}: {numeric} vs {}", analytic[k]);
        }
        let analytic: Vec<f64> = grads.get(logits.as_tensor()).unwrap().to_vec1().unwrap();
        let base: Vec<f64> = logits.as_tensor().to_vec1().unwrap();
        for k in 0..4 {
            let shifted = |delta: f64| {
                let mut v = base.clone();
                v[k] += delta;
                loss_of(scores.as_tensor(), &Tensor::from_vec(v, 4, &device).unwrap())
            };
            let numeric = (shifted(eps) - shifted(-eps)) / (2.0 * eps);
            assert!((numeric - analytic[k]).abs() < 1e-6, "logit {k}: {numeric} vs {}", analytic[k]);
        }
    }
}
