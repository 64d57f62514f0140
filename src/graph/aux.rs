//! The auxiliary heads (SPEC §3; training targets, optional graph outputs): φ overlap on the
//! match-arm features, ψ_A depth region on the alpha features, ψ_B on the beta features.

use super::arms::ArmFeatures;
use super::builder::{GraphBuilder, Value};

/// (output name, value [1, K]) for each auxiliary output the model has.
pub fn aux_heads(g: &mut GraphBuilder, arms: &ArmFeatures) -> Vec<(&'static str, Value)> {
    let config = g.weights().config.clone();
    let mut outputs = Vec::new();
    if config.aux.overlap {
        outputs.push(("overlap0", head(g, "overlap", &arms.matched[0])));
        outputs.push(("overlap1", head(g, "overlap", &arms.matched[1])));
    }
    if let (true, Some(own), Some(cross)) = (config.aux.depth, &arms.own, &arms.cross) {
        // alpha targets image A: ownA and crossB; beta targets image B: crossA and ownB.
        outputs.push(("depth_a0", head(g, "depth_a", &own[0])));
        outputs.push(("depth_a1", head(g, "depth_a", &cross[1])));
        outputs.push(("depth_b0", head(g, "depth_b", &cross[0])));
        outputs.push(("depth_b1", head(g, "depth_b", &own[1])));
    }
    outputs
}

/// features [K, D] → sigmoid(MLP) as [1, K].
fn head(g: &mut GraphBuilder, name: &str, features: &Value) -> Value {
    let prefix = format!("aux.{name}");
    g.scoped(prefix.clone(), |g| {
        let logit = g.mlp(features, &prefix, 3);
        let prob = g.unary("Sigmoid", &logit);
        g.reshape(&prob, &[1, -1])
    })
}
