//! The attentional graph network (SPEC §3): self and cross layers with multi-head attention
//! and a residual MLP update. Heads are contiguous channel blocks.

use super::builder::{Attr, GraphBuilder, Value};
use crate::config::LayerKind;

/// x0 [M, D], x1 [N, D] → the features after every layer. Both images are updated from the
/// values before the layer.
pub fn gnn(g: &mut GraphBuilder, x0: &Value, x1: &Value) -> (Value, Value) {
    let layers = g.weights().config.layers.clone();
    let (mut x0, mut x1) = (x0.clone(), x1.clone());
    for (l, kind) in layers.into_iter().enumerate() {
        let prefix = format!("gnn.{l}");
        (x0, x1) = g.scoped(prefix.clone(), |g| {
            let (s0, s1) = match kind {
                LayerKind::SelfAttention => (x0.clone(), x1.clone()),
                LayerKind::CrossAttention => (x1.clone(), x0.clone()),
            };
            let y0 = g.scoped("image0", |g| update(g, &prefix, &x0, &s0));
            let y1 = g.scoped("image1", |g| update(g, &prefix, &x1, &s1));
            (y0, y1)
        });
    }
    (x0, x1)
}

/// x ← x + Wm2 · ReLU(Wm1 · [x ; attention(x, source)]).
fn update(g: &mut GraphBuilder, prefix: &str, x: &Value, source: &Value) -> Value {
    let message = attention(g, prefix, x, source);
    let both = g.concat(&[x, &message], -1);
    let delta = g.mlp(&both, &format!("{prefix}.mlp"), 2);
    g.add(x, &delta)
}

/// Multi-head attention of x [M, D] over source [N, D], merged: [M, D].
fn attention(g: &mut GraphBuilder, prefix: &str, x: &Value, source: &Value) -> Value {
    let config = &g.weights().config;
    let (d, h) = (config.descriptor_dim as i64, config.heads as i64);
    let dh = d / h;
    let q = g.linear(x, &format!("{prefix}.q"));
    let k = g.linear(source, &format!("{prefix}.k"));
    let v = g.linear(source, &format!("{prefix}.v"));
    let q = g.reshape(&q, &[-1, h, dh]);
    let q = g.transpose(&q, &[1, 0, 2]); // [h, M, dh]
    let k = g.reshape(&k, &[-1, h, dh]);
    let k = g.transpose(&k, &[1, 2, 0]); // [h, dh, N]
    let v = g.reshape(&v, &[-1, h, dh]);
    let v = g.transpose(&v, &[1, 0, 2]); // [h, N, dh]
    let logits = g.matmul(&q, &k);
    let scale = g.scalar(1.0 / (dh as f32).sqrt());
    let logits = g.mul(&logits, &scale);
    let prob = g.op("Softmax", &[&logits], vec![("axis", Attr::Int(-1))]);
    let heads = g.matmul(&prob, &v); // [h, M, dh]
    let heads = g.transpose(&heads, &[1, 0, 2]);
    let merged = g.reshape(&heads, &[-1, d]);
    g.linear(&merged, &format!("{prefix}.merge"))
}
