//! The auxiliary heads (design §3): φ overlap on the match-arm features, ψ_A depth region on
//! the alpha features, ψ_B on the beta features. Logits per keypoint; the sigmoid is applied
//! where probabilities are wanted (the losses take logits).

use candle_core::{Module, Tensor};

use super::layers::{Mlp, Params};
use crate::error::Result;
use crate::layout::{self, ArmFeatures, AuxKind, Layout};

pub struct AuxHeads {
    heads: Vec<(layout::AuxHead, Mlp)>,
}

/// Head logits [K] for image 0 and image 1; absent heads are `None`.
#[derive(Default)]
pub struct AuxOutputs {
    pub overlap: Option<[Tensor; 2]>,
    /// ψ_A(ownA), ψ_A(crossB): region of image A.
    pub depth_a: Option<[Tensor; 2]>,
    /// ψ_B(crossA), ψ_B(ownB): region of image B.
    pub depth_b: Option<[Tensor; 2]>,
}

impl AuxHeads {
    pub fn load(params: &dyn Params, layout: &Layout) -> Result<Self> {
        let heads = layout.aux.iter().map(|h| Ok((h.clone(), Mlp::load(params, &h.mlp)?))).collect::<Result<_>>()?;
        Ok(Self { heads })
    }

    /// The logits of every head, and (graph output name, probabilities) for each image.
    pub fn forward(&self, features: &ArmFeatures<Tensor>) -> Result<AuxOutputs> {
        let mut out = AuxOutputs::default();
        for (head, mlp) in &self.heads {
            let [a, b] = features.pair(head.sides);
            let logits = Some([mlp.forward(a)?.flatten_all()?, mlp.forward(b)?.flatten_all()?]);
            match head.kind {
                AuxKind::Overlap => out.overlap = logits,
                AuxKind::DepthA => out.depth_a = logits,
                AuxKind::DepthB => out.depth_b = logits,
            }
        }
        Ok(out)
    }

    /// Sigmoid probabilities by graph output name (`overlap0`, `depth_a1`, …).
    pub fn probabilities(&self, logits: &AuxOutputs) -> Result<Vec<(&'static str, Vec<f32>)>> {
        let mut out = Vec::new();
        for (head, _) in &self.heads {
            let values = match head.kind {
                AuxKind::Overlap => &logits.overlap,
                AuxKind::DepthA => &logits.depth_a,
                AuxKind::DepthB => &logits.depth_b,
            };
            for (name, t) in head.outputs.iter().zip(values.iter().flatten()) {
                out.push((*name, candle_nn::ops::sigmoid(t)?.to_vec1()?));
            }
        }
        Ok(out)
    }
}
