//! γ, the dense description network (design §3): `vgg` (SuperPoint-style, stride 8),
//! `alike` (ALIKE's ALNet, stride 1, design §3a) and `aliked` (ALIKED, design §3b, in
//! `super::aliked`), as `layout::BackboneLayout` describes them.

use candle_core::{Device, Module, Tensor};

use super::aliked::Aliked;
use super::layers::{l2_normalize, Conv2d, Params};
use super::sampler::sample_descriptors;
use crate::error::Result;
use crate::layout::{self, BackboneLayout};

/// What γ gives: the dense map [1, D, H/s, W/s], L2-normalised per pixel, and for `alike`
/// the keypoint score map [1, 1, H, W].
pub struct BackboneOutputs {
    pub dense: Tensor,
    pub score: Option<Tensor>,
}

pub enum Backbone {
    Vgg(Vec<(Conv2d, bool)>),
    Alike(Alike),
    Aliked(Box<Aliked>),
}

pub struct Alike {
    block1: [Conv2d; 2],
    /// (pool, conv1, conv2, downsample) of block2 … block4.
    blocks: Vec<(usize, Conv2d, Conv2d, Conv2d)>,
    aggregation: Vec<Conv2d>,
    head: Vec<Conv2d>,
    pad_multiple: usize,
}

impl Backbone {
    pub fn load(params: &dyn Params, layout: &BackboneLayout) -> Result<Self> {
        let conv = |c: &layout::Conv| Conv2d::load(params, c);
        Ok(match layout {
            BackboneLayout::Vgg(layers) => {
                Backbone::Vgg(layers.iter().map(|l| Ok((conv(&l.conv)?, l.pool_after))).collect::<Result<_>>()?)
            }
            BackboneLayout::Alike(a) => Backbone::Alike(Alike {
                block1: [conv(&a.block1[0])?, conv(&a.block1[1])?],
                blocks: a
                    .blocks
                    .iter()
                    .map(|b| Ok((b.pool, conv(&b.conv1)?, conv(&b.conv2)?, conv(&b.downsample)?)))
                    .collect::<Result<_>>()?,
                aggregation: a.aggregation.iter().map(|agg| conv(&agg.conv)).collect::<Result<_>>()?,
                head: a.head.iter().map(conv).collect::<Result<_>>()?,
                pad_multiple: a.pad_multiple,
            }),
            BackboneLayout::Aliked(a) => Backbone::Aliked(Box::new(Aliked::load(params, a)?)),
        })
    }

    /// image [1, C, H, W] → the dense map (and score map).
    pub fn forward(&self, image: &Tensor) -> Result<BackboneOutputs> {
        match self {
            Backbone::Vgg(layers) => {
                let mut x = image.clone();
                for (conv, pool_after) in layers {
                    x = conv.forward(&x)?;
                    if *pool_after {
                        x = max_pool(&x, 2)?;
                    }
                }
                Ok(BackboneOutputs { dense: l2_normalize(&x, 1)?, score: None })
            }
            Backbone::Alike(alike) => alike.forward(image),
            Backbone::Aliked(aliked) => aliked.forward(image),
        }
    }

    /// γ's descriptors [M, D] at keypoints (image pixels), L2-normalised: the dense map of
    /// stride `stride` sampled (design §2), or for `aliked` its SDDH head (design §3b).
    pub fn describe(&self, image: &Tensor, keypoints: &[[f32; 2]], stride: usize) -> Result<Tensor> {
        match self {
            Backbone::Aliked(aliked) => aliked.describe(image, keypoints),
            _ => sample_descriptors(&self.forward(image)?.dense, keypoints, stride),
        }
    }
}

impl Alike {
    fn forward(&self, image: &Tensor) -> Result<BackboneOutputs> {
        let (_, _, h, w) = image.dims4()?;
        let (hp, wp) = (h.next_multiple_of(self.pad_multiple), w.next_multiple_of(self.pad_multiple));
        let padded = image.pad_with_zeros(2, 0, hp - h)?.pad_with_zeros(3, 0, wp - w)?;
        let mut x = self.block1[1].forward(&self.block1[0].forward(&padded)?)?;
        let mut outputs = vec![x.clone()];
        for (pool, conv1, conv2, downsample) in &self.blocks {
            let pooled = max_pool(&x, *pool)?;
            let residual = conv2.forward(&conv1.forward(&pooled)?)?;
            x = (residual + downsample.forward(&pooled)?)?.relu()?;
            outputs.push(x.clone());
        }
        let parts = self
            .aggregation
            .iter()
            .zip(&outputs)
            // Cropped back to the image before the head, as the graph does (the same numbers).
            .map(|(conv, x)| Ok(upsample_align_corners(&conv.forward(x)?, hp, wp)?.narrow(2, 0, h)?.narrow(3, 0, w)?))
            .collect::<Result<Vec<_>>>()?;
        let mut x = Tensor::cat(&parts, 1)?;
        for conv in &self.head {
            x = conv.forward(&x)?;
        }
        let dim = x.dim(1)? - 1;
        let dense = l2_normalize(&x.narrow(1, 0, dim)?, 1)?;
        let score = candle_nn::ops::sigmoid(&x.narrow(1, dim, 1)?)?;
        Ok(BackboneOutputs { dense, score: Some(score) })
    }
}

/// k×k max-pool, stride k, floor rounding. Written as reshape + max because candle's
/// `max_pool2d` backward is scaled wrong (RUNTIME-NOTES) and training uses this path.
pub fn max_pool(x: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let (hk, wk) = (h / k, w / k);
    x.narrow(2, 0, k * hk)?.narrow(3, 0, k * wk)?.reshape((n, c, hk, k, wk, k))?.max(5)?.max(3)
}

/// Bilinear upsampling of x [1, C, h, w] to H × W with align_corners, as two interpolation
/// matrices (R_y · x · R_xᵀ): differentiable, unlike candle's `upsample_bilinear2d`.
pub(super) fn upsample_align_corners(x: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if (h, w) == (height, width) {
        return Ok(x.clone());
    }
    let ry = interpolation_matrix(h, height, x.device())?; // [H, h]
    let rx = interpolation_matrix(w, width, x.device())?; // [W, w]
    Ok(ry.broadcast_matmul(&x.broadcast_matmul(&rx.t()?)?)?)
}

/// [out, inp]: row o holds the linear weights of input pixel o·(inp − 1)/(out − 1).
fn interpolation_matrix(inp: usize, out: usize, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; out * inp];
    for o in 0..out {
        let pos = if out > 1 { o as f64 * (inp - 1) as f64 / (out - 1) as f64 } else { 0.0 };
        let i0 = (pos.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let frac = (pos - i0 as f64) as f32;
        m[o * inp + i0] += 1.0 - frac;
        m[o * inp + i1] += frac;
    }
    Ok(Tensor::from_vec(m, (out, inp), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn align_corners_keeps_the_corners_and_interpolates_between() {
        // 2 → 5 pixels: positions 0, 0.25, 0.5, 0.75, 1 of [10, 20].
        let x = Tensor::new(&[10f32, 20.0], &Device::Cpu).unwrap().reshape((1, 1, 1, 2)).unwrap();
        let y = upsample_align_corners(&x, 1, 5).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(y, vec![10.0, 12.5, 15.0, 17.5, 20.0]);
    }

    #[test]
    fn max_pool_takes_the_block_maximum_with_floor_rounding() {
        let x = Tensor::arange(0f32, 30.0, &Device::Cpu).unwrap().reshape((1, 1, 5, 6)).unwrap();
        let y = max_pool(&x, 2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(y, vec![7.0, 9.0, 11.0, 19.0, 21.0, 23.0]);
    }
}
