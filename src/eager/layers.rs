//! The small building blocks shared by the eager components: Linear, MLP, Conv2d.

use candle_core::{Module, Tensor};

use crate::error::Result;

/// Where the eager model gets its parameter tensors: plain tensors from `Weights` for
/// inference, or trainable variables.
pub trait Params {
    fn tensor(&self, name: &str) -> Result<Tensor>;
}

/// `x · Wᵀ + b`, x of shape [rows, in].
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn load(params: &dyn Params, prefix: &str) -> Result<Self> {
        Ok(Self {
            weight: params.tensor(&format!("{prefix}.weight"))?,
            bias: params.tensor(&format!("{prefix}.bias"))?,
        })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
    }
}

/// Linear layers `prefix.0 …` with ReLU between them, none after the last.
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub fn load(params: &dyn Params, prefix: &str, layers: usize) -> Result<Self> {
        let layers = (0..layers).map(|i| Linear::load(params, &format!("{prefix}.{i}"))).collect::<Result<_>>()?;
        Ok(Self { layers })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Conv2d with "same" padding for odd kernels, stride 1.
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    padding: usize,
}

impl Conv2d {
    pub fn load(params: &dyn Params, prefix: &str, kernel: usize) -> Result<Self> {
        let bias = params.tensor(&format!("{prefix}.bias"))?;
        let channels = bias.dims1()?;
        Ok(Self {
            weight: params.tensor(&format!("{prefix}.weight"))?,
            bias: bias.reshape((1, channels, 1, 1))?,
            padding: kernel / 2,
        })
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.conv2d(&self.weight, self.padding, 1, 1, 1)?.broadcast_add(&self.bias)
    }
}

/// x / max(‖x‖₂, 1e-12) along `dim`, as torch's `F.normalize`.
pub fn l2_normalize(x: &Tensor, dim: usize) -> candle_core::Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(dim)?.sqrt()?.maximum(1e-12)?;
    x.broadcast_div(&norm)
}
