//! The attentional graph network (design §3): self and cross layers with multi-head attention
//! and a residual MLP update. Heads are contiguous channel blocks.

use super::builder::{Attr, GraphBuilder, Value};
use crate::config::LayerKind;
use crate::layout::GnnLayer;

/// x0 [M, D], x1 [N, D] → the features after every layer. Both images are updated from the
/// values before the layer.
pub fn gnn(g: &mut GraphBuilder, x0: &Value, x1: &Value) -> (Value, Value) {
    let (mut x0, mut x1) = (x0.clone(), x1.clone());
    for layer in &g.layout().gnn {
        (x0, x1) = g.scoped(layer.name.clone(), |g| {
            // Each image's q, k and v come from one matmul: in a self layer the image uses its
            // own k, v; in a cross layer the other image's.
            let p0 = g.scoped("image0", |g| project(g, layer, &x0));
            let p1 = g.scoped("image1", |g| project(g, layer, &x1));
            let (s0, s1) = match layer.kind {
                LayerKind::SelfAttention => (&p0, &p1),
                LayerKind::CrossAttention => (&p1, &p0),
            };
            let y0 = g.scoped("image0", |g| update(g, layer, &x0, &p0.q, s0));
            let y1 = g.scoped("image1", |g| update(g, layer, &x1, &p1.q, s1));
            (y0, y1)
        });
    }
    (x0, x1)
}

/// q, k, v of one image in head layout: q [h, K, dh], k [h, dh, K], and v transposed,
/// vt [h, dh, K].
struct Projections {
    q: Value,
    k: Value,
    vt: Value,
}

/// x [K, D] → its q, k, v by one Gemm with the stacked weights [Wq/√dh; Wk; Wv] (a constant
/// derived from the three spec parameters; the attention scale folded into Wq saves a pass
/// over every [h, M, N] logit tensor).
fn project(g: &mut GraphBuilder, layer: &GnnLayer, x: &Value) -> Projections {
    let config = &g.weights().config;
    let (d, h) = (config.descriptor_dim, config.heads);
    let dh = (d / h) as i64;
    let scale = 1.0 / (dh as f32).sqrt();
    let weights = g.weights();
    let part = |proj: &str, tensor: &str| {
        let data = &weights.get(&format!("{}.{tensor}", layer.projection(proj))).data;
        let factor = if proj == "q" { scale } else { 1.0 };
        data.iter().map(|v| v * factor).collect::<Vec<f32>>()
    };
    let stacked = |tensor| ["q", "k", "v"].iter().flat_map(|proj| part(proj, tensor)).collect::<Vec<f32>>();
    let weight = g.derived(&format!("{}.qkv.weight", layer.name), &[3 * d, d], &stacked("weight"));
    let bias = g.derived(&format!("{}.qkv.bias", layer.name), &[3 * d], &stacked("bias"));
    let qkv = g.op("Gemm", &[x, &weight, &bias], vec![("transB", Attr::Int(1))]); // [K, 3D]
    let heads = g.reshape(&qkv, &[-1, 3, h as i64, dh]);
    let [q, k, v] = [0, 1, 2].map(|i| {
        let part = g.slice(&heads, &[i], &[i + 1], &[1]);
        g.reshape(&part, &[-1, h as i64, dh]) // [K, h, dh]
    });
    Projections { q: g.transpose(&q, &[1, 0, 2]), k: g.transpose(&k, &[1, 2, 0]), vt: g.transpose(&v, &[1, 2, 0]) }
}

/// x ← x + Wm2 · ReLU(Wm1 · [x ; attention(q, source)]).
fn update(g: &mut GraphBuilder, layer: &GnnLayer, x: &Value, q: &Value, source: &Projections) -> Value {
    let message = attention(g, layer, q, source);
    let both = g.concat(&[x, &message], -1);
    let delta = g.mlp(&both, &layer.mlp);
    g.add(x, &delta)
}

/// Multi-head attention of q (pre-scaled) over the source's k, v, heads merged: [M, D].
fn attention(g: &mut GraphBuilder, layer: &GnnLayer, q: &Value, source: &Projections) -> Value {
    let d = g.weights().config.descriptor_dim as i64;
    let logits = g.matmul(q, &source.k); // already scaled by 1/√dh through Wq
    let prob = g.op("Softmax", &[&logits], vec![("axis", Attr::Int(-1))]);
    // vᵀ·probᵀ rather than prob·v: tract then packs the [h, M, N] probabilities as the
    // right-hand operand, which it reads contiguously (faster on this product).
    let prob_t = g.transpose(&prob, &[0, 2, 1]);
    let heads_t = g.matmul(&source.vt, &prob_t); // [h, dh, M]
    let heads = g.transpose(&heads_t, &[2, 0, 1]); // [M, h, dh]
    let merged = g.reshape(&heads, &[-1, d]);
    g.linear(&merged, &layer.projection("merge"))
}
