//! The small building blocks shared by the eager components: Linear, MLP, Conv2d.

use candle_core::{Module, Tensor};

use crate::error::Result;
use crate::layout;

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

/// An MLP of the layout: Linear layers with ReLU between them, none after the last.
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub fn load(params: &dyn Params, mlp: &layout::Mlp) -> Result<Self> {
        let layers = mlp.layers().map(|(prefix, _, _)| Linear::load(params, &prefix)).collect::<Result<_>>()?;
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

/// A convolution of the layout: "same" padding for odd kernels, stride 1, bias and ReLU as
/// the layout says.
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    padding: usize,
    relu: bool,
}

impl Conv2d {
    pub fn load(params: &dyn Params, conv: &layout::Conv) -> Result<Self> {
        let bias = match conv.bias {
            true => Some(params.tensor(&format!("{}.bias", conv.name))?.reshape((1, conv.out, 1, 1))?),
            false => None,
        };
        Ok(Self {
            weight: params.tensor(&format!("{}.weight", conv.name))?,
            bias,
            padding: conv.kernel / 2,
            relu: conv.relu,
        })
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut y = x.conv2d(&self.weight, self.padding, 1, 1, 1)?;
        if let Some(bias) = &self.bias {
            y = y.broadcast_add(bias)?;
        }
        if self.relu {
            y = y.relu()?;
        }
        Ok(y)
    }
}

/// x / max(‖x‖₂, 1e-12) along `dim`, as torch's `F.normalize`.
pub fn l2_normalize(x: &Tensor, dim: usize) -> candle_core::Result<Tensor> {
    // √(‖x‖² + ε²) is max(‖x‖, ε) to f32 precision (the graph's form), and unlike it has a
    // finite gradient at x = 0: a keypoint whose four taps all fall outside the map samples a
    // zero descriptor, and √ at 0 would back-propagate NaN.
    let norm = (x.sqr()?.sum_keepdim(dim)? + 1e-24)?.sqrt()?;
    x.broadcast_div(&norm)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::Device;

    use super::*;

    struct Map(HashMap<&'static str, Tensor>);

    impl Params for Map {
        fn tensor(&self, name: &str) -> Result<Tensor> {
            Ok(self.0[name].clone())
        }
    }

    #[test]
    fn a_linear_layer_on_hand_values() {
        let cpu = &Device::Cpu;
        let params = Map(HashMap::from([
            ("l.weight", Tensor::new(&[[1f32, 2.0], [0.0, -1.0], [3.0, 0.5]], cpu).unwrap()),
            ("l.bias", Tensor::new(&[0.5f32, 0.0, -1.0], cpu).unwrap()),
        ]));
        let y: Vec<f32> = Linear::load(&params, "l")
            .unwrap()
            .forward(&Tensor::new(&[[2f32, 4.0]], cpu).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y, vec![10.5, -4.0, 7.0]);
    }

    /// Centre weight 1, right neighbour 2, bias −1, ReLU, on a 3×3 image 1..9 (the graph's
    /// test case).
    #[test]
    fn a_convolution_on_hand_values() {
        let cpu = &Device::Cpu;
        let kernel =
            Tensor::new(&[0f32, 0.0, 0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0], cpu).unwrap().reshape((1, 1, 3, 3)).unwrap();
        let params = Map(HashMap::from([("c.weight", kernel), ("c.bias", Tensor::new(&[-1f32], cpu).unwrap())]));
        let spec = layout::Conv { name: "c".into(), inp: 1, out: 1, kernel: 3, bias: true, relu: true };
        let image = Tensor::arange(1f32, 10.0, cpu).unwrap().reshape((1, 1, 3, 3)).unwrap();
        let y: Vec<f32> =
            Conv2d::load(&params, &spec).unwrap().forward(&image).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, vec![4.0, 7.0, 2.0, 13.0, 16.0, 5.0, 22.0, 25.0, 8.0]);
    }
}
