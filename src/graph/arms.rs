//! final_proj and the three feature arms (design §3), and the score matrices they give.

use super::builder::{GraphBuilder, Value};
use crate::layout::{ArmFeatures, Feature};

pub fn final_proj(g: &mut GraphBuilder, f: &Value) -> Value {
    let name = &g.layout().final_proj;
    g.scoped(name.clone(), |g| g.linear(f, name))
}

/// f0 [M, D], f1 [N, D] (after final_proj) → the arm features.
pub fn arms(g: &mut GraphBuilder, f0: &Value, f1: &Value) -> ArmFeatures<Value> {
    let layout = g.layout();
    let arm = |g: &mut GraphBuilder, feature: Feature| -> Option<[Value; 2]> {
        let mlp = layout.arm_mlp(feature)?;
        Some(g.scoped(mlp.name.clone(), |g| [g.mlp(f0, mlp), g.mlp(f1, mlp)]))
    };
    let matched = arm(g, Feature::Matched).unwrap_or_else(|| [f0.clone(), f1.clone()]);
    ArmFeatures { matched, own: arm(g, Feature::Own), cross: arm(g, Feature::Cross) }
}

/// The score matrices, stacked in arm order: S = left(image 0) · right(image 1)ᵀ / √D for
/// each arm of the layout (match: f~A·f~Bᵀ, alpha: ownA·crossBᵀ, beta: crossA·ownBᵀ) → [arms, M, N].
pub fn score_matrices(g: &mut GraphBuilder, features: &ArmFeatures<Value>) -> Value {
    let d = g.weights().config.descriptor_dim;
    let arms = &g.layout().arms;
    g.scoped("scores", |g| {
        let mut left = Vec::new();
        let mut right = Vec::new();
        for arm in arms {
            let [a, b] = features.pair(arm.sides);
            left.push(g.unsqueeze(a, &[0]));
            right.push(g.unsqueeze(b, &[0]));
        }
        let left = g.concat(&left.iter().collect::<Vec<_>>(), 0); // [arms, M, D]
        let right = g.concat(&right.iter().collect::<Vec<_>>(), 0); // [arms, N, D]
        let right = g.transpose(&right, &[0, 2, 1]);
        let scores = g.matmul(&left, &right);
        let scale = g.scalar(1.0 / (d as f32).sqrt());
        g.mul(&scores, &scale)
    })
}
