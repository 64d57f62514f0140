//! final_proj and the three feature arms (SPEC §3), and the score matrices they give.

use super::builder::{GraphBuilder, Value};
use crate::config::ArmMode;

/// The arm features of both images. `own`/`cross` are present for multi-arm models.
pub struct ArmFeatures {
    pub matched: [Value; 2],
    pub own: Option<[Value; 2]>,
    pub cross: Option<[Value; 2]>,
}

pub fn final_proj(g: &mut GraphBuilder, f: &Value) -> Value {
    g.scoped("final_proj", |g| g.linear(f, "final_proj"))
}

/// f0 [M, D], f1 [N, D] (after final_proj) → the arm features.
pub fn arms(g: &mut GraphBuilder, f0: &Value, f1: &Value) -> ArmFeatures {
    let config = g.weights().config.clone();
    let layers = config.arm_dims().len() - 1;
    let arm = |g: &mut GraphBuilder, name: &str| -> [Value; 2] {
        let prefix = format!("arm.{name}");
        g.scoped(prefix.clone(), |g| [g.mlp(f0, &prefix, layers), g.mlp(f1, &prefix, layers)])
    };
    let matched = if config.match_arm { arm(g, "match") } else { [f0.clone(), f1.clone()] };
    let (own, cross) = match config.arms {
        ArmMode::Single => (None, None),
        ArmMode::Multi => (Some(arm(g, "own")), Some(arm(g, "cross"))),
    };
    ArmFeatures { matched, own, cross }
}

/// The score matrices, stacked in arm order: S_match = f~A·f~Bᵀ, S_alpha = ownA·crossBᵀ,
/// S_beta = crossA·ownBᵀ, each divided by √D → [arms, M, N].
pub fn score_matrices(g: &mut GraphBuilder, arms: &ArmFeatures) -> Value {
    let d = g.weights().config.descriptor_dim;
    g.scoped("scores", |g| {
        let mut pairs = vec![(&arms.matched[0], &arms.matched[1])];
        if let (Some(own), Some(cross)) = (&arms.own, &arms.cross) {
            pairs.push((&own[0], &cross[1]));
            pairs.push((&cross[0], &own[1]));
        }
        let mut left = Vec::new();
        let mut right = Vec::new();
        for (a, b) in pairs {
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
