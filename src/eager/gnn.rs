//! The attentional graph network (design §3): self and cross layers with multi-head attention
//! and a residual MLP update. Heads are contiguous channel blocks.

use candle_core::{Module, Tensor, D};

use super::layers::{Linear, Mlp, Params};
use crate::config::LayerKind;
use crate::error::Result;
use crate::layout::{GnnLayer, Layout};

pub struct AttentionalLayer {
    kind: LayerKind,
    heads: usize,
    q: Linear,
    k: Linear,
    v: Linear,
    merge: Linear,
    mlp: Mlp,
}

impl AttentionalLayer {
    fn load(params: &dyn Params, layer: &GnnLayer, heads: usize) -> Result<Self> {
        let linear = |name: &str| Linear::load(params, &layer.projection(name));
        Ok(Self {
            kind: layer.kind,
            heads,
            q: linear("q")?,
            k: linear("k")?,
            v: linear("v")?,
            merge: linear("merge")?,
            mlp: Mlp::load(params, &layer.mlp)?,
        })
    }

    /// Updates both images from the values before the layer.
    fn forward(&self, x0: &Tensor, x1: &Tensor) -> Result<(Tensor, Tensor)> {
        let (s0, s1) = match self.kind {
            LayerKind::SelfAttention => (x0, x1),
            LayerKind::CrossAttention => (x1, x0),
        };
        Ok((self.update(x0, s0)?, self.update(x1, s1)?))
    }

    /// x ← x + Wm2 · ReLU(Wm1 · [x ; attention(x, source)]).
    fn update(&self, x: &Tensor, source: &Tensor) -> Result<Tensor> {
        let message = self.attention(x, source)?;
        let both = Tensor::cat(&[x, &message], 1)?;
        Ok((x + self.mlp.forward(&both)?)?)
    }

    /// Multi-head attention of x [M, D] over source [N, D], merged: [M, D].
    fn attention(&self, x: &Tensor, source: &Tensor) -> Result<Tensor> {
        let (m, d) = x.dims2()?;
        let n = source.dim(0)?;
        let (h, dh) = (self.heads, d / self.heads);
        let q = self.q.forward(x)?.reshape((m, h, dh))?.transpose(0, 1)?.contiguous()?;
        let k = self.k.forward(source)?.reshape((n, h, dh))?.transpose(0, 1)?;
        let k = k.transpose(1, 2)?.contiguous()?; // [h, dh, N]
        let v = self.v.forward(source)?.reshape((n, h, dh))?.transpose(0, 1)?.contiguous()?;
        let logits = (q.matmul(&k)? * (1.0 / (dh as f64).sqrt()))?;
        let prob = candle_nn::ops::softmax(&logits, D::Minus1)?;
        let heads = prob.matmul(&v)?; // [h, M, dh]
        let merged = heads.transpose(0, 1)?.contiguous()?.reshape((m, d))?;
        Ok(self.merge.forward(&merged)?)
    }
}

pub struct Gnn {
    layers: Vec<AttentionalLayer>,
}

impl Gnn {
    pub fn load(params: &dyn Params, layout: &Layout, heads: usize) -> Result<Self> {
        let layers =
            layout.gnn.iter().map(|layer| AttentionalLayer::load(params, layer, heads)).collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// x0 [M, D], x1 [N, D] → the features after every layer.
    pub fn forward(&self, x0: &Tensor, x1: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mut x0, mut x1) = (x0.clone(), x1.clone());
        for layer in &self.layers {
            (x0, x1) = layer.forward(&x0, &x1)?;
        }
        Ok((x0, x1))
    }
}
