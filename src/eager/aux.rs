//! The auxiliary heads (SPEC §3): φ overlap on the match-arm features, ψ_A depth region on
//! the alpha features, ψ_B on the beta features. Sigmoid probabilities per keypoint.

use candle_core::{Module, Tensor};

use super::arms::ArmFeatures;
use super::layers::{Mlp, Params};
use crate::config::ModelConfig;
use crate::error::Result;

pub struct AuxHeads {
    overlap: Option<Mlp>,
    depth: Option<(Mlp, Mlp)>,
}

/// Head outputs as probabilities [K]; absent heads are `None`.
pub struct AuxOutputs {
    pub overlap: Option<[Tensor; 2]>,
    /// ψ_A(ownA), ψ_A(crossB): region of image A.
    pub depth_a: Option<[Tensor; 2]>,
    /// ψ_B(crossA), ψ_B(ownB): region of image B.
    pub depth_b: Option<[Tensor; 2]>,
}

impl AuxHeads {
    pub fn load(params: &dyn Params, config: &ModelConfig) -> Result<Self> {
        let head = |name: &str| Mlp::load(params, &format!("aux.{name}"), 3);
        Ok(Self {
            overlap: if config.aux.overlap { Some(head("overlap")?) } else { None },
            depth: if config.aux.depth { Some((head("depth_a")?, head("depth_b")?)) } else { None },
        })
    }

    /// Logits (before the sigmoid) of every head, for losses that want them.
    pub fn logits(&self, arms: &ArmFeatures) -> Result<AuxOutputs> {
        let run = |mlp: &Mlp, a: &Tensor, b: &Tensor| -> Result<[Tensor; 2]> {
            Ok([mlp.forward(a)?.flatten_all()?, mlp.forward(b)?.flatten_all()?])
        };
        let overlap = match &self.overlap {
            Some(mlp) => Some(run(mlp, &arms.matched[0], &arms.matched[1])?),
            None => None,
        };
        let (depth_a, depth_b) = match (&self.depth, &arms.own, &arms.cross) {
            (Some((psi_a, psi_b)), Some(own), Some(cross)) => {
                (Some(run(psi_a, &own[0], &cross[1])?), Some(run(psi_b, &cross[0], &own[1])?))
            }
            _ => (None, None),
        };
        Ok(AuxOutputs { overlap, depth_a, depth_b })
    }

    pub fn forward(&self, arms: &ArmFeatures) -> Result<AuxOutputs> {
        let sigmoid = |x: Option<[Tensor; 2]>| -> Result<Option<[Tensor; 2]>> {
            x.map(|[a, b]| Ok([candle_nn::ops::sigmoid(&a)?, candle_nn::ops::sigmoid(&b)?])).transpose()
        };
        let logits = self.logits(arms)?;
        Ok(AuxOutputs {
            overlap: sigmoid(logits.overlap)?,
            depth_a: sigmoid(logits.depth_a)?,
            depth_b: sigmoid(logits.depth_b)?,
        })
    }
}
