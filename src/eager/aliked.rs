//! γ of kind `aliked` (ALIKED, design §3b) in candle: the dense and score maps, and SDDH's
//! descriptors at the keypoints, as `graph::aliked` computes them. ALIKED serves as a frozen
//! γ: the deformable convolutions' and SDDH's sampling positions are read out of their
//! tensors, so gradients reach the sampled values but not the positions.

use candle_core::{Module, Tensor};

use super::backbone::{upsample_align_corners, BackboneOutputs};
use super::layers::{l2_normalize, Conv2d, Params};
use super::sampler::bilinear_at;
use crate::error::Result;
use crate::layout::{self, AlikedLayout, SddhLayout, SELU_ALPHA, SELU_SCALE};
use crate::vision::dkd::{grid_position, round_trip};

pub struct Aliked {
    block1: [Conv2d; 2],
    blocks: Vec<Block>,
    /// Each aggregation conv and its upsampling factor.
    aggregation: Vec<(Conv2d, usize)>,
    score_head: [Conv2d; 4],
    head: Sddh,
    pad_multiple: usize,
}

struct Block {
    pool: usize,
    conv1: AlikedConv,
    conv2: AlikedConv,
    downsample: Conv2d,
}

enum AlikedConv {
    Plain(Conv2d),
    /// `offset_conv`, and the 3×3 weights as [out, C·9] with their bias [out, 1].
    Deformable {
        offset: Conv2d,
        weight: Tensor,
        bias: Tensor,
    },
}

struct Sddh {
    kernel: usize,
    samples: usize,
    /// `offset_conv.0` as [2M, dim·K·K] and its bias.
    patch_weight: Tensor,
    patch_bias: Tensor,
    /// `offset_conv.2` as [2M, 2M] and its bias.
    offset_weight: Tensor,
    offset_bias: Tensor,
    /// `sf_conv` as [dim, dim].
    sample_weight: Tensor,
    /// `agg_weights` as [M·dim, dim].
    agg: Tensor,
}

/// SELU, ALIKED's gate.
fn selu(x: &Tensor) -> candle_core::Result<Tensor> {
    x.elu(SELU_ALPHA as f64)? * SELU_SCALE as f64
}

/// A conv's weight as a matrix [out, in·k·k], and its bias.
fn matrix(params: &dyn Params, c: &layout::Conv) -> Result<(Tensor, Option<Tensor>)> {
    let weight = params.tensor(&format!("{}.weight", c.name))?.reshape((c.out, c.inp * c.kernel * c.kernel))?;
    let bias = match c.bias {
        true => Some(params.tensor(&format!("{}.bias", c.name))?),
        false => None,
    };
    Ok((weight, bias))
}

impl AlikedConv {
    fn load(params: &dyn Params, c: &layout::AlikedConv) -> Result<Self> {
        Ok(match &c.offset {
            None => AlikedConv::Plain(Conv2d::load(params, &c.conv)?),
            Some(offset) => {
                let (weight, bias) = matrix(params, &c.conv)?;
                let bias = bias.expect("BN folded into the regular conv gives it a bias").reshape((c.conv.out, 1))?;
                AlikedConv::Deformable { offset: Conv2d::load(params, offset)?, weight, bias }
            }
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            AlikedConv::Plain(conv) => Ok(conv.forward(x)?),
            AlikedConv::Deformable { offset, weight, bias } => deformable_conv(x, offset, weight, bias),
        }
    }
}

/// torchvision's deform_conv2d, 3×3, padding 1, no mask (see `graph::aliked`).
fn deformable_conv(x: &Tensor, offset: &Conv2d, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let hw = h * w;
    let limit = h.max(w) as f32 / 4.0;
    let offsets: Vec<f32> = offset.forward(x)?.clamp(-limit, limit)?.flatten_all()?.to_vec1()?;
    // Tap k of pixel p at k·hw + p, the order of [C, 9, hw] below.
    let mut positions = Vec::with_capacity(9 * hw);
    for k in 0..9 {
        let (di, dj) = ((k / 3) as f32 - 1.0, (k % 3) as f32 - 1.0);
        for p in 0..hw {
            let (row, column) = ((p / w) as f32, (p % w) as f32);
            let dy = offsets[2 * k * hw + p];
            let dx = offsets[(2 * k + 1) * hw + p];
            positions.push([column + dj + dx, row + di + dy]);
        }
    }
    let (indices, weights) = bilinear_at(&positions, (w, h));
    let device = x.device();
    let indices = Tensor::from_vec(indices, 4 * 9 * hw, device)?;
    let weights = Tensor::from_vec(weights, (1, 4, 9 * hw), device)?;
    let map = x.reshape((c, hw))?;
    let taps = map.index_select(&indices, 1)?.reshape((c, 4, 9 * hw))?.broadcast_mul(&weights)?.sum(1)?;
    let columns = taps.reshape((c * 9, hw))?;
    let y = weight.matmul(&columns)?.broadcast_add(bias)?;
    Ok(y.reshape((1, weight.dim(0)?, h, w))?)
}

/// k×k average pool, stride k (the padded map divides evenly).
fn avg_pool(x: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h / k, k, w / k, k))?.mean(5)?.mean(3)
}

impl Aliked {
    pub fn load(params: &dyn Params, a: &AlikedLayout) -> Result<Self> {
        let conv = |c: &layout::Conv| Conv2d::load(params, c);
        let load_block = |b: &layout::AlikedBlock| {
            Ok(Block {
                pool: b.pool,
                conv1: AlikedConv::load(params, &b.conv1)?,
                conv2: AlikedConv::load(params, &b.conv2)?,
                downsample: conv(&b.downsample)?,
            })
        };
        let [s0, s1, s2, s3] = &a.score_head;
        Ok(Self {
            block1: [conv(&a.block1[0])?, conv(&a.block1[1])?],
            blocks: a.blocks.iter().map(load_block).collect::<Result<_>>()?,
            aggregation: a.aggregation.iter().map(|agg| Ok((conv(&agg.conv)?, agg.upsample))).collect::<Result<_>>()?,
            score_head: [conv(s0)?, conv(s1)?, conv(s2)?, conv(s3)?],
            head: Sddh::load(params, &a.descriptor_head)?,
            pad_multiple: a.pad_multiple,
        })
    }

    /// image [1, 3, H, W] → the dense map [1, dim, H, W] and the score map [1, 1, H, W].
    pub fn forward(&self, image: &Tensor) -> Result<BackboneOutputs> {
        let maps = self.maps(image)?;
        let mut x = maps.features.clone();
        for conv in &self.score_head[..3] {
            x = selu(&conv.forward(&x)?)?;
        }
        let score = candle_nn::ops::sigmoid(&self.score_head[3].forward(&x)?)?;
        Ok(BackboneOutputs { dense: maps.dense()?, score: Some(maps.crop(&score)?) })
    }

    /// SDDH's descriptors [N, dim] at keypoints (pixels), L2-normalised.
    pub fn describe(&self, image: &Tensor, keypoints: &[[f32; 2]]) -> Result<Tensor> {
        self.head.forward(&self.maps(image)?.dense()?, keypoints)
    }

    fn maps(&self, image: &Tensor) -> Result<Maps> {
        let (_, _, h, w) = image.dims4()?;
        let m = self.pad_multiple;
        let (pad_h, pad_w) = (h.next_multiple_of(m) - h, w.next_multiple_of(m) - w);
        let (top, left) = (pad_h / 2, pad_w / 2);
        let padded = image.pad_with_same(2, top, pad_h - top)?.pad_with_same(3, left, pad_w - left)?;
        let (hp, wp) = (h + pad_h, w + pad_w);
        let mut x = selu(&self.block1[1].forward(&selu(&self.block1[0].forward(&padded)?)?)?)?;
        let mut outputs = vec![x.clone()];
        for block in &self.blocks {
            let pooled = avg_pool(&x, block.pool)?;
            let residual = block.conv2.forward(&selu(&block.conv1.forward(&pooled)?)?)?;
            x = selu(&(residual + block.downsample.forward(&pooled)?)?)?;
            outputs.push(x.clone());
        }
        let parts = self
            .aggregation
            .iter()
            .zip(&outputs)
            .map(|((conv, upsample), x)| {
                let y = selu(&conv.forward(x)?)?;
                if *upsample == 1 {
                    Ok(y)
                } else {
                    upsample_align_corners(&y, hp, wp)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Maps { features: Tensor::cat(&parts, 1)?, top, left, h, w })
    }
}

/// The concatenated aggregation on the padded image, and where the image lies in it.
struct Maps {
    features: Tensor,
    top: usize,
    left: usize,
    h: usize,
    w: usize,
}

impl Maps {
    fn crop(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.narrow(2, self.top, self.h)?.narrow(3, self.left, self.w)?)
    }

    fn dense(&self) -> Result<Tensor> {
        Ok(l2_normalize(&self.crop(&self.features)?, 1)?)
    }
}

/// The first row or column of SDDH's K×K patch around the round-tripped keypoint coordinate
/// p, on an axis whose last pixel is `last`: LightGlue's fallback extraction, trunc(trunc(p) −
/// K/2 + 1) clamped to [0, last − K] (so a patch never holds the last row or column), and to
/// 0 on an axis of only K pixels.
fn patch_corner(p: f32, last: f32, k: usize) -> usize {
    let corner = (p.trunc() - k as f32 / 2.0 + 1.0).trunc();
    corner.min(last - k as f32).max(0.0) as usize
}

impl Sddh {
    fn load(params: &dyn Params, head: &SddhLayout) -> Result<Self> {
        let (patch_weight, patch_bias) = matrix(params, &head.patch_conv)?;
        let (offset_weight, offset_bias) = matrix(params, &head.offset_conv)?;
        let (sample_weight, _) = matrix(params, &head.sample_conv)?;
        let [m, dim, _] = head.agg_shape();
        Ok(Self {
            kernel: head.kernel,
            samples: head.samples,
            patch_weight,
            patch_bias: patch_bias.expect("offset_conv.0 has a bias"),
            offset_weight,
            offset_bias: offset_bias.expect("offset_conv.2 has a bias"),
            sample_weight,
            agg: params.tensor(&head.agg_weights)?.reshape((m * dim, dim))?,
        })
    }

    /// dense [1, dim, H, W] (cropped, normalised), keypoints (pixels) → [N, dim]; the patch
    /// and the samples as `graph::aliked::sddh` takes them.
    fn forward(&self, dense: &Tensor, keypoints: &[[f32; 2]]) -> Result<Tensor> {
        let (_, dim, h, w) = dense.dims4()?;
        let (n, k, m) = (keypoints.len(), self.kernel, self.samples);
        let device = dense.device();
        let last = [(w - 1) as f32, (h - 1) as f32];
        let kp: Vec<[f32; 2]> = keypoints.iter().map(|&p| [0, 1].map(|i| round_trip(p[i], last[i]))).collect();
        let mut patch_indices = Vec::with_capacity(n * k * k);
        for p in &kp {
            let [cx, cy] = [0, 1].map(|i| patch_corner(p[i], last[i], k));
            for t in 0..k * k {
                patch_indices.push(((cy + t / k) * w + cx + t % k) as u32);
            }
        }
        let map = dense.reshape((dim, h * w))?;
        let patch_indices = Tensor::from_vec(patch_indices, n * k * k, device)?;
        // [dim, N·K·K] → [N, dim·K·K], the order of the weights [2M, dim, K, K].
        let patches = map.index_select(&patch_indices, 1)?.reshape((dim, n, k * k))?.transpose(0, 1)?;
        let patches = patches.contiguous()?.reshape((n, dim * k * k))?;
        let hidden = selu(&patches.matmul(&self.patch_weight.t()?)?.broadcast_add(&self.patch_bias)?)?;
        let offsets = hidden.matmul(&self.offset_weight.t()?)?.broadcast_add(&self.offset_bias)?;
        let limit = h.max(w) as f32 / 4.0;
        let offsets: Vec<f32> = offsets.clamp(-limit, limit)?.flatten_all()?.to_vec1()?;
        let positions: Vec<[f32; 2]> = (0..n * m)
            .map(|s| {
                let (i, j) = (s / m, s % m);
                let row = &offsets[i * 2 * m..(i + 1) * 2 * m];
                [grid_position(kp[i][0] + row[j], last[0]), grid_position(kp[i][1] + row[m + j], last[1])]
            })
            .collect();
        let (indices, weights) = bilinear_at(&positions, (w, h));
        let indices = Tensor::from_vec(indices, 4 * n * m, device)?;
        let weights = Tensor::from_vec(weights, (4, n * m, 1), device)?;
        let rows = map.t()?.contiguous()?;
        let samples = rows.index_select(&indices, 0)?.reshape((4, n * m, dim))?.broadcast_mul(&weights)?.sum(0)?;
        let features = selu(&samples.matmul(&self.sample_weight.t()?)?)?;
        let descriptors = features.reshape((n, m * dim))?.matmul(&self.agg)?;
        Ok(l2_normalize(&descriptors, 1)?)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;
    use crate::eager::WeightParams;
    use crate::testing::ConstantOffsets;

    #[test]
    fn the_patch_corner_follows_lightglues_fallback() {
        let corner = |p: f32| patch_corner(p, 122.0, 3);
        let corners: Vec<usize> = [0.0, 1.0, 1.99, 2.0, 60.5, 119.0, 121.5, 122.0].map(corner).to_vec();
        assert_eq!(corners, vec![0, 0, 0, 1, 59, 118, 119, 119]);
        // 7 comes back from the round trip just below 7, and its patch starts one earlier.
        assert!(round_trip(7.0, 122.0) < 7.0);
        assert_eq!(corner(round_trip(7.0, 122.0)), 5);
        // An axis of only K pixels: the patch is the whole axis.
        assert_eq!(patch_corner(2.0, 2.0, 3), 0);
    }

    /// Offsets of +1 column on every tap shift the map one column left (column 0 aside),
    /// offsets 0 give the plain conv.
    #[test]
    fn a_deformable_conv_with_constant_offsets_is_a_shifted_conv() {
        let cpu = Device::Cpu;
        for shift in [0.0, 1.0] {
            let case = ConstantOffsets::new(shift, (5, 6));
            let params = WeightParams { weights: &case.weights, device: cpu.clone() };
            let run = |conv: &dyn Fn(&Tensor) -> Result<Tensor>, x: &[f32]| -> Vec<f32> {
                let x = Tensor::from_slice(x, case.shape.as_slice(), &cpu).unwrap();
                conv(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap()
            };
            let deformable = AlikedConv::load(&params, &case.conv).unwrap();
            let plain = Conv2d::load(&params, &case.conv.conv).unwrap();
            let got = run(&|x| deformable.forward(x), &case.input);
            let expected = run(&|x| Ok(plain.forward(x)?), case.plain_input(shift));
            case.assert_agree(&got, &expected, shift);
        }
    }
}
