//! Dustbins and the log-domain Sinkhorn (design §3), all arms at once on [arms, M+1, N+1].

use candle_core::{Tensor, D};

use super::layers::Params;
use crate::error::Result;
use crate::layout::Layout;

/// The transport problem of one pair: the score matrix with dustbins and its marginals.
pub struct Transport {
    /// Z [A, M+1, N+1].
    pub z: Tensor,
    /// log_mu [1, M+1, 1], log_nu [1, 1, N+1].
    pub log_mu: Tensor,
    pub log_nu: Tensor,
    /// −log(M+N).
    pub norm: f64,
}

pub struct Sinkhorn {
    /// bin_score of each arm, [1, 1, 1] each. Kept apart and concatenated per forward: a
    /// copy made at load time would not see the training's in-place updates.
    bins: Vec<Tensor>,
}

impl Sinkhorn {
    pub fn load(params: &dyn Params, layout: &Layout) -> Result<Self> {
        let bins = layout
            .arms
            .iter()
            .map(|arm| params.tensor(&arm.bin_score())?.reshape((1, 1, 1)).map_err(Into::into))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self::from_bins(bins))
    }

    /// From the bin scores of the arms, [1, 1, 1] each.
    pub fn from_bins(bins: Vec<Tensor>) -> Self {
        Self { bins }
    }

    /// scores [A, M, N] → Z [A, M+1, N+1] with each arm's bin score in the extra row, column
    /// and corner, and the marginals.
    pub fn add_dustbins(&self, scores: &Tensor) -> Result<Transport> {
        let (a, m, n) = scores.dims3()?;
        let bins = Tensor::cat(&self.bins, 0)?;
        let column = bins.broadcast_as((a, m, 1))?;
        let with_column = Tensor::cat(&[scores, &column], 2)?;
        let row = bins.broadcast_as((a, 1, n + 1))?;
        let z = Tensor::cat(&[&with_column, &row], 1)?;
        let norm = -((m + n) as f64).ln();
        let marginal = |count: usize, other: usize| {
            let mut values = vec![norm as f32; count];
            values.push(((other as f64).ln() + norm) as f32);
            values
        };
        let device = scores.device();
        Ok(Transport {
            z,
            log_mu: Tensor::from_vec(marginal(m, n), (1, m + 1, 1), device)?.to_dtype(scores.dtype())?,
            log_nu: Tensor::from_vec(marginal(n, m), (1, 1, n + 1), device)?.to_dtype(scores.dtype())?,
            norm,
        })
    }
}

/// Transport → log assignment P = Z + u + v + log(M+N) after `iterations` updates
/// `u = log_mu − LSE_j(Z + v)`, `v = log_nu − LSE_i(Z + u)` from u = v = 0.
pub fn log_sinkhorn(transport: &Transport, iterations: usize) -> Result<Tensor> {
    let Transport { z, log_mu, log_nu, norm } = transport;
    let (a, _, n1) = z.dims3()?;
    let mut u = log_mu.zeros_like()?.broadcast_as((a, log_mu.dim(1)?, 1))?.contiguous()?;
    let mut v = Tensor::zeros((a, 1, n1), z.dtype(), z.device())?;
    for _ in 0..iterations {
        u = log_mu.broadcast_sub(&log_sum_exp(&z.broadcast_add(&v)?, D::Minus1)?)?;
        v = log_nu.broadcast_sub(&log_sum_exp(&z.broadcast_add(&u)?, D::Minus2)?)?;
    }
    Ok((z.broadcast_add(&u)?.broadcast_add(&v)? - *norm)?)
}

/// Max-shifted log Σ exp over `dim`, keeping the dim.
pub fn log_sum_exp(x: &Tensor, dim: D) -> candle_core::Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    max.broadcast_add(&x.broadcast_sub(&max)?.exp()?.sum_keepdim(dim)?.log()?)
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    /// Rows of exp(P) / (M + N) sum to μ and columns to ν (design §3).
    #[test]
    fn assignments_have_the_spec_marginals() {
        let (m, n) = (3usize, 4usize);
        let scores: Vec<f32> = (0..m * n).map(|k| ((k * 7) % 5) as f32 - 2.0).collect();
        let scores = Tensor::from_vec(scores, (1, m, n), &Device::Cpu).unwrap();
        let bin = Tensor::new(&[[[1f32]]], &Device::Cpu).unwrap();
        let transport = Sinkhorn::from_bins(vec![bin]).add_dustbins(&scores).unwrap();
        let p: Vec<f32> = log_sinkhorn(&transport, 200).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let k = (m + n) as f32;
        let prob = |i: usize, j: usize| p[i * (n + 1) + j].exp() / k;
        for i in 0..=m {
            let expected = if i < m { 1.0 / k } else { n as f32 / k };
            assert!(((0..=n).map(|j| prob(i, j)).sum::<f32>() - expected).abs() < 1e-5, "row {i}");
        }
        for j in 0..=n {
            let expected = if j < n { 1.0 / k } else { m as f32 / k };
            assert!(((0..=m).map(|i| prob(i, j)).sum::<f32>() - expected).abs() < 1e-5, "column {j}");
        }
    }
}
