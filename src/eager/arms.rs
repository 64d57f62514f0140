//! final_proj and the three feature arms (design §3), and the score matrices they give.

use candle_core::{Module, Tensor};

use super::layers::{Linear, Mlp, Params};
use crate::error::Result;
use crate::layout::{ArmFeatures, Feature, Layout};

pub struct Arms {
    final_proj: Linear,
    matched: Option<Mlp>,
    own: Option<Mlp>,
    cross: Option<Mlp>,
    /// The two sides of each score matrix, in arm order.
    pairings: Vec<[Feature; 2]>,
    descriptor_dim: usize,
}

impl Arms {
    pub fn load(params: &dyn Params, layout: &Layout, descriptor_dim: usize) -> Result<Self> {
        let arm = |feature| layout.arm_mlp(feature).map(|mlp| Mlp::load(params, mlp)).transpose();
        Ok(Self {
            final_proj: Linear::load(params, &layout.final_proj)?,
            matched: arm(Feature::Matched)?,
            own: arm(Feature::Own)?,
            cross: arm(Feature::Cross)?,
            pairings: layout.arms.iter().map(|a| a.sides).collect(),
            descriptor_dim,
        })
    }

    /// GNN outputs f0 [M, D], f1 [N, D] → final_proj → the arm features.
    pub fn forward(&self, f0: &Tensor, f1: &Tensor) -> Result<ArmFeatures<Tensor>> {
        let f0 = self.final_proj.forward(f0)?;
        let f1 = self.final_proj.forward(f1)?;
        let both = |mlp: &Option<Mlp>| -> Result<Option<[Tensor; 2]>> {
            mlp.as_ref().map(|m| Ok([m.forward(&f0)?, m.forward(&f1)?])).transpose()
        };
        let matched = both(&self.matched)?.unwrap_or_else(|| [f0.clone(), f1.clone()]);
        Ok(ArmFeatures { matched, own: both(&self.own)?, cross: both(&self.cross)? })
    }

    /// S = left(image 0) · right(image 1)ᵀ / √D per arm (match: f~A·f~Bᵀ, alpha: ownA·crossBᵀ,
    /// beta: crossA·ownBᵀ) → [arms, M, N].
    pub fn score_matrices(&self, features: &ArmFeatures<Tensor>) -> Result<Tensor> {
        let scale = 1.0 / (self.descriptor_dim as f64).sqrt();
        let scores = self
            .pairings
            .iter()
            .map(|&sides| {
                let [a, b] = features.pair(sides);
                a.matmul(&b.t()?)? * scale
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::stack(&scores, 0)?)
    }
}
