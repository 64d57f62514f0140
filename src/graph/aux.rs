//! The auxiliary heads (design §3; training targets, optional graph outputs): φ overlap on the
//! match-arm features, ψ_A depth region on the alpha features, ψ_B on the beta features.

use super::builder::{GraphBuilder, Value};
use crate::layout::{ArmFeatures, Mlp};

/// (output name, value [1, K]) for each auxiliary output the model has.
pub fn aux_heads(g: &mut GraphBuilder, features: &ArmFeatures<Value>) -> Vec<(&'static str, Value)> {
    let mut outputs = Vec::new();
    for head in &g.layout().aux {
        for (image, input) in features.pair(head.sides).into_iter().enumerate() {
            outputs.push((head.outputs[image], probability(g, &head.mlp, input)));
        }
    }
    outputs
}

/// features [K, D] → sigmoid(MLP) as [1, K].
fn probability(g: &mut GraphBuilder, mlp: &Mlp, features: &Value) -> Value {
    g.scoped(mlp.name.clone(), |g| {
        let logit = g.mlp(features, mlp);
        let prob = g.unary("Sigmoid", &logit);
        g.reshape(&prob, &[1, -1])
    })
}
