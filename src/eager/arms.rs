//! final_proj and the three feature arms (SPEC §3), and the score matrices they give.

use candle_core::{Module, Tensor};

use super::layers::{Linear, Mlp, Params};
use crate::config::{ArmMode, ModelConfig};
use crate::error::Result;

/// The arm features of both images. `own`/`cross` are present for multi-arm models.
pub struct ArmFeatures {
    pub matched: [Tensor; 2],
    pub own: Option<[Tensor; 2]>,
    pub cross: Option<[Tensor; 2]>,
}

pub struct Arms {
    final_proj: Linear,
    matched: Option<Mlp>,
    own_cross: Option<(Mlp, Mlp)>,
    descriptor_dim: usize,
}

impl Arms {
    pub fn load(params: &dyn Params, config: &ModelConfig) -> Result<Self> {
        let layers = config.arm_dims().len() - 1;
        let arm = |name: &str| Mlp::load(params, &format!("arm.{name}"), layers);
        Ok(Self {
            final_proj: Linear::load(params, "final_proj")?,
            matched: if config.match_arm { Some(arm("match")?) } else { None },
            own_cross: match config.arms {
                ArmMode::Single => None,
                ArmMode::Multi => Some((arm("own")?, arm("cross")?)),
            },
            descriptor_dim: config.descriptor_dim,
        })
    }

    /// GNN outputs f0 [M, D], f1 [N, D] → final_proj → the arm features.
    pub fn forward(&self, f0: &Tensor, f1: &Tensor) -> Result<ArmFeatures> {
        let f0 = self.final_proj.forward(f0)?;
        let f1 = self.final_proj.forward(f1)?;
        let both = |mlp: &Mlp| -> Result<[Tensor; 2]> { Ok([mlp.forward(&f0)?, mlp.forward(&f1)?]) };
        let matched = match &self.matched {
            Some(mlp) => both(mlp)?,
            None => [f0.clone(), f1.clone()],
        };
        let (own, cross) = match &self.own_cross {
            Some((own, cross)) => (Some(both(own)?), Some(both(cross)?)),
            None => (None, None),
        };
        Ok(ArmFeatures { matched, own, cross })
    }

    /// S_match = f~A·f~Bᵀ, S_alpha = ownA·crossBᵀ, S_beta = crossA·ownBᵀ, each / √D → [arms, M, N].
    pub fn score_matrices(&self, arms: &ArmFeatures) -> Result<Tensor> {
        let mut pairs = vec![(&arms.matched[0], &arms.matched[1])];
        if let (Some(own), Some(cross)) = (&arms.own, &arms.cross) {
            pairs.push((&own[0], &cross[1]));
            pairs.push((&cross[0], &own[1]));
        }
        let scale = 1.0 / (self.descriptor_dim as f64).sqrt();
        let scores =
            pairs.into_iter().map(|(a, b)| a.matmul(&b.t()?)? * scale).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::stack(&scores, 0)?)
    }
}
