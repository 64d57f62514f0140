//! γ of kind `aliked` (ALIKED, design §3b): the dense and score maps, and the SDDH descriptors
//! at the keypoints. The deformable convolutions and SDDH's patches and samples are Gathers on
//! flattened maps at computed indices with bilinear weights (no DeformConv or GridSample, which
//! not every runtime has); the few divisions whose f32 rounding decides a patch position run
//! in f64 (`exact_div`).

use super::backbone::{
    aggregation_at, conv, l2_normalize, pointwise_conv, size_and_padded, upsample_align_corners, AggregationSource,
    BackboneOutputs,
};
use super::builder::{Attr, Elem, GraphBuilder, Value};
use super::sampler::{taps, Tap};
use crate::layout::{AlikedConv, AlikedLayout, Conv, SddhLayout, SELU_ALPHA, SELU_SCALE};

/// image [1, 3, H, W] → the dense map [1, dim, H, W] and the score map [1, 1, H, W].
pub fn aliked(g: &mut GraphBuilder, image: &Value, layout: &AlikedLayout) -> BackboneOutputs {
    let maps = blocks(g, image, layout);
    let features = aggregation(g, &maps, layout);
    let score = g.scoped("score_head", |g| {
        let [hidden @ .., last] = &layout.score_head;
        let x = hidden.iter().fold(features.clone(), |x, c| {
            let y = conv(g, &x, c);
            selu(g, &y)
        });
        let logit = conv(g, &x, last);
        g.unary("Sigmoid", &logit)
    });
    let score = maps.crop(g, &score);
    let dense = maps.crop(g, &features);
    BackboneOutputs { dense: l2_normalize(g, &dense, 1), score: Some(score) }
}

/// SDDH's descriptors [K, dim] at keypoints [K, 2] (pixels), L2-normalised. The dense map
/// is not made: the aggregation is computed at the pixels SDDH reads only, and normalised
/// there (`aggregation_at`), the same numbers without the full-resolution aggregation.
pub fn descriptors_at(g: &mut GraphBuilder, image: &Value, keypoints: &Value, layout: &AlikedLayout) -> Value {
    let maps = blocks(g, image, layout);
    g.scoped("desc_head", |g| sddh(g, &maps, keypoints, layout))
}

/// The four blocks' outputs on the padded image, and where the image lies in it.
struct Maps {
    blocks: Vec<Value>,
    /// f32 [2]: the image's first row and column in the padded map, its (H, W) and the
    /// padded (H, W).
    origin: Value,
    size: Value,
    padded_size: Value,
}

impl Maps {
    fn crop(&self, g: &mut GraphBuilder, x: &Value) -> Value {
        let ends = g.add(&self.origin, &self.size);
        let (starts, ends) = (g.cast(&self.origin, Elem::I64), g.cast(&ends, Elem::I64));
        let axes = g.const_i64(&[2, 3]);
        g.op("Slice", &[x, &starts, &ends, &axes], vec![])
    }
}

fn blocks(g: &mut GraphBuilder, image: &Value, layout: &AlikedLayout) -> Maps {
    let (padded, origin, size, padded_size) = pad_edges(g, image, layout.pad_multiple);
    let x1 = g.scoped("block1", |g| {
        layout.block1.iter().fold(padded, |x, c| {
            let y = conv(g, &x, c);
            selu(g, &y)
        })
    });
    let mut outputs = vec![x1];
    for (k, block) in layout.blocks.iter().enumerate() {
        let input = outputs.last().expect("block1").clone();
        let x = g.scoped(format!("block{}", k + 2), |g| {
            let p = block.pool as i64;
            let pooled = g.op(
                "AveragePool",
                &[&input],
                vec![("kernel_shape", Attr::Ints(vec![p, p])), ("strides", Attr::Ints(vec![p, p]))],
            );
            let h = aliked_conv(g, &pooled, &block.conv1);
            let h = selu(g, &h);
            let h = aliked_conv(g, &h, &block.conv2);
            let skip = conv(g, &pooled, &block.downsample);
            let sum = g.add(&h, &skip);
            selu(g, &sum)
        });
        outputs.push(x);
    }
    Maps { blocks: outputs, origin, size, padded_size }
}

/// The aggregation [1, dim, Hp, Wp] on the padded image.
fn aggregation(g: &mut GraphBuilder, maps: &Maps, layout: &AlikedLayout) -> Value {
    let padded_size = g.cast(&maps.padded_size, Elem::I64);
    let parts: Vec<Value> = g.scoped("aggregation", |g| {
        maps.blocks
            .iter()
            .zip(&layout.aggregation)
            .map(|(x, agg)| {
                let y = conv(g, x, &agg.conv);
                let y = selu(g, &y);
                if agg.upsample == 1 {
                    y
                } else {
                    upsample_align_corners(g, &y, &padded_size)
                }
            })
            .collect()
    });
    g.concat(&parts.iter().collect::<Vec<_>>(), 1)
}

fn selu(g: &mut GraphBuilder, x: &Value) -> Value {
    g.op("Selu", &[x], vec![("alpha", Attr::Float(SELU_ALPHA)), ("gamma", Attr::Float(SELU_SCALE))])
}

fn selu_rows(g: &mut GraphBuilder, x: Value) -> Value {
    selu(g, &x)
}

/// Pads x [1, C, H, W] by edge replication to multiples of `multiple`: ⌊pad/2⌋ before and
/// the rest after, on each axis. Returns the padded value, the image's first row and column
/// in it, (H, W) and the padded (H, W), all f32 [2]. Size arithmetic in float, as tract wants
/// for shape values.
fn pad_edges(g: &mut GraphBuilder, x: &Value, multiple: usize) -> (Value, Value, Value, Value) {
    g.scoped("pad", |g| {
        let (size, padded_size) = size_and_padded(g, x, multiple);
        let extra = g.sub(&padded_size, &size);
        let half = g.scalar(0.5);
        let before = g.mul(&extra, &half);
        let before = g.unary("Floor", &before);
        let after = g.sub(&extra, &before);
        let none = g.const_f32(&[2], &[0.0; 2]);
        let pads = g.concat(&[&none, &before, &none, &after], 0);
        let pads = g.cast(&pads, Elem::I64);
        let padded = g.op("Pad", &[x, &pads], vec![("mode", Attr::Str("edge"))]);
        (padded, before, size, padded_size)
    })
}

fn aliked_conv(g: &mut GraphBuilder, x: &Value, c: &AlikedConv) -> Value {
    match &c.offset {
        None => conv(g, x, &c.conv),
        Some(offset) => {
            let name = c.conv.name.trim_start_matches("backbone.").trim_end_matches(".regular_conv").to_string();
            g.scoped(name, |g| deformable_conv(g, x, &c.conv, offset))
        }
    }
}

/// torchvision's deform_conv2d, 3×3, padding 1, no mask, on x [1, C, h, w]: tap k = 3i + j
/// of pixel (y, x) reads x bilinearly at (y + i − 1 + dy_k, x + j − 1 + dx_k), zeros outside,
/// with (dy_k, dx_k) channels 2k and 2k + 1 of `offset_conv`(x), clamped to ±max(h, w)/4;
/// the 3×3 weights then apply to the taps as one product [out, 9C] · [9C, h·w].
fn deformable_conv(g: &mut GraphBuilder, x: &Value, c: &Conv, offset_conv: &Conv) -> Value {
    let offsets = conv(g, x, offset_conv);
    let shape = g.shape_f32(x);
    let (two, three) = (g.scalar_i64(2), g.scalar_i64(3));
    let h = g.gather(&shape, &two, 0);
    let w = g.gather(&shape, &three, 0);
    let largest = g.op("Max", &[&h, &w], vec![]);
    let quarter = g.scalar(0.25);
    let limit = g.mul(&largest, &quarter);
    let offsets = clamp_symmetric(g, &offsets, &limit);
    let offsets = g.reshape(&offsets, &[9, 2, -1]);
    let dy = g.slice(&offsets, &[0], &[1], &[1]);
    let dy = g.reshape(&dy, &[9, -1]);
    let dx = g.slice(&offsets, &[1], &[2], &[1]);
    let dx = g.reshape(&dx, &[9, -1]);
    // Every pixel's row and column [1, h·w], row-major, and each tap's shift [9, 1].
    let (zero, one) = (g.scalar(0.0), g.scalar(1.0));
    let rows = g.op("Range", &[&zero, &h, &one], vec![]);
    let rows = g.unsqueeze(&rows, &[1]);
    let columns = g.op("Range", &[&zero, &w, &one], vec![]);
    let columns = g.unsqueeze(&columns, &[0]);
    let hw = g.dims(x, 2, 4);
    let [rows, columns] = [rows, columns].map(|v| {
        let grid = g.expand(&v, &hw);
        g.reshape(&grid, &[1, -1])
    });
    let shift_rows = g.const_f32(&[9, 1], &[-1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    let shift_columns = g.const_f32(&[9, 1], &[-1.0, 0.0, 1.0, -1.0, 0.0, 1.0, -1.0, 0.0, 1.0]);
    let py = g.add(&rows, &shift_rows);
    let py = g.add(&py, &dy);
    let px = g.add(&columns, &shift_columns);
    let px = g.add(&px, &dx);
    let (max_x, max_y) = (g.sub(&w, &one), g.sub(&h, &one));
    let map = g.reshape(x, &[c.inp as i64, -1]);
    let mut sum: Option<Value> = None;
    for tap in taps(g, &px, &py, &max_x, &max_y) {
        let index = tap.index(g, &w);
        let corner = g.gather(&map, &index, 1);
        let weight = g.reshape(&tap.weight, &[1, -1]);
        let term = g.mul(&corner, &weight);
        sum = Some(match sum {
            None => term,
            Some(acc) => g.add(&acc, &term),
        });
    }
    // [C, 9·h·w] as [C·9, h·w]: row c·9 + k, as the weights [out, C, 3, 3] flatten.
    let columns = g.reshape(&sum.expect("four corners"), &[9 * c.inp as i64, -1]);
    let weight = g.param(&format!("{}.weight", c.name));
    let weight = g.reshape(&weight, &[c.out as i64, 9 * c.inp as i64]);
    let y = g.matmul(&weight, &columns);
    let bias = g.param(&format!("{}.bias", c.name));
    let bias = g.reshape(&bias, &[c.out as i64, 1]);
    let y = g.add(&y, &bias);
    let out = g.const_i64(&[1, c.out as i64]);
    let size = g.dims(x, 2, 4);
    let out_shape = g.concat(&[&out, &size], 0);
    g.op("Reshape", &[&y, &out_shape], vec![])
}

/// x clamped to [−limit, limit].
fn clamp_symmetric(g: &mut GraphBuilder, x: &Value, limit: &Value) -> Value {
    let low = g.unary("Neg", limit);
    let x = g.op("Max", &[x, &low], vec![]);
    g.op("Min", &[&x, limit], vec![])
}

/// a / b rounded as f32 division rounds it: tract computes every float division as a
/// product with the reciprocal, which can be one ulp off, and SDDH's patch is chosen by
/// truncating a position computed with such divisions. The f64 quotient rounds to the
/// correctly rounded f32 one (53 bits ≥ 2·24 + 2, even with the reciprocal's error).
fn exact_div(g: &mut GraphBuilder, a: &Value, b: &Value) -> Value {
    let (a, b) = (g.cast(a, Elem::F64), g.cast(b, Elem::F64));
    let q = g.div(&a, &b);
    g.cast(&q, Elem::F32)
}

/// Rounds towards zero (torch's `.long()` of a float).
fn trunc(g: &mut GraphBuilder, x: &Value) -> Value {
    let zero = g.scalar(0.0);
    let negative = g.op("Less", &[x, &zero], vec![]);
    let up = g.unary("Ceil", x);
    let down = g.unary("Floor", x);
    g.op("Where", &[&negative, &up, &down], vec![])
}

/// ALIKED's keypoint normalisation and back, in f32 as it does it: kn = kp / wh · 2 − 1,
/// kp' = (kn / 2 + 0.5) · wh, wh = (W − 1, H − 1).
fn round_trip(g: &mut GraphBuilder, kp: &Value, wh: &Value) -> Value {
    let (one, two, half) = (g.scalar(1.0), g.scalar(2.0), g.scalar(0.5));
    let unit = exact_div(g, kp, wh);
    let unit = g.mul(&unit, &two);
    let normalised = g.sub(&unit, &one);
    let halved = g.mul(&normalised, &half);
    let shifted = g.add(&halved, &half);
    g.mul(&shifted, wh)
}

/// grid_sample's view of a pixel position p (align_corners): g = 2p / last − 1, then the
/// source index (g + 1) / 2 · last, in f32 as torch does it.
fn grid_position(g: &mut GraphBuilder, p: &Value, last: &Value) -> Value {
    let (one, two, half) = (g.scalar(1.0), g.scalar(2.0), g.scalar(0.5));
    let doubled = g.mul(p, &two);
    let unit = exact_div(g, &doubled, last);
    let normalised = g.sub(&unit, &one);
    let shifted = g.add(&normalised, &one);
    let halved = g.mul(&shifted, &half);
    g.mul(&halved, last)
}

/// SDDH at keypoints [N, 2] → [N, dim], on the dense map of `maps`. The patch is
/// LightGlue's fallback extraction: its top-left corner trunc(p − K/2 + 1), p the truncated
/// round-tripped keypoint, clamped to [0, W − 1 − K] × [0, H − 1 − K].
fn sddh(g: &mut GraphBuilder, maps: &Maps, keypoints: &Value, layout: &AlikedLayout) -> Value {
    let head = &layout.descriptor_head;
    let (dim, k, m) = (head.dim as i64, head.kernel, head.samples as i64);
    let (first, second) = (g.const_i64(&[0]), g.const_i64(&[1]));
    let [(h, w), (top, left), (hp, wp)] =
        [&maps.size, &maps.origin, &maps.padded_size].map(|v| (g.gather(v, &first, 0), g.gather(v, &second, 0)));
    // The dense map at image pixels (x, y) (inside the image, any shape) as rows [count,
    // dim]: the aggregation at those pixels of the padded map, normalised. block1's part is
    // convolved at the pixels; the coarser ones on their grids, which SDDH's corners outnumber.
    let sources: Vec<AggregationSource> = g.scoped("aggregation", |g| {
        maps.blocks
            .iter()
            .zip(&layout.aggregation)
            .map(|(block, agg)| {
                if agg.upsample == 1 {
                    return AggregationSource::raw(g, block, agg);
                }
                let part = conv(g, block, &agg.conv);
                let part = selu(g, &part);
                AggregationSource { columns: g.reshape(&part, &[agg.conv.out as i64, -1]), convolved: true }
            })
            .collect()
    });
    let pixels = |g: &mut GraphBuilder, x: &Value, y: &Value| {
        let (x, y) = (g.add(x, &left), g.add(y, &top));
        let (x, y) = (g.reshape(&x, &[-1, 1]), g.reshape(&y, &[-1, 1]));
        let rows = aggregation_at(g, &sources, &layout.aggregation, [&wp, &hp], [&x, &y], selu_rows);
        l2_normalize(g, &rows, -1)
    };
    let one = g.scalar(1.0);
    let (last_x, last_y) = (g.sub(&w, &one), g.sub(&h, &one));
    let wh = g.concat(&[&last_x, &last_y], 0);
    let kp = round_trip(g, keypoints, &wh);

    let truncated = trunc(g, &kp);
    let centre = g.scalar(k as f32 / 2.0);
    let corner = g.sub(&truncated, &centre);
    let corner = g.add(&corner, &one);
    let corner = trunc(g, &corner);
    let zero = g.scalar(0.0);
    let side = g.scalar(k as f32);
    let highest = g.sub(&wh, &side);
    // Min first: on a map of only K columns (rows) the patch starts at 0, not at −1.
    let corner = g.op("Min", &[&corner, &highest], vec![]);
    let corner = g.op("Max", &[&corner, &zero], vec![]);
    let cx = g.slice(&corner, &[0], &[1], &[1]);
    let cy = g.slice(&corner, &[1], &[2], &[1]);
    // The patch's pixels [N, K·K] (row a, column b at a·K + b).
    let steps: Vec<(f32, f32)> = (0..k * k).map(|t| ((t / k) as f32, (t % k) as f32)).collect();
    let patch_rows = g.const_f32(&[1, k * k], &steps.iter().map(|s| s.0).collect::<Vec<_>>());
    let patch_columns = g.const_f32(&[1, k * k], &steps.iter().map(|s| s.1).collect::<Vec<_>>());
    let y = g.add(&cy, &patch_rows);
    let x = g.add(&cx, &patch_columns);
    let patch = pixels(g, &x, &y);
    let patch = g.reshape(&patch, &[-1, (k * k) as i64 * dim]);
    let offsets = patch_offsets(g, &patch, head);
    let largest = g.op("Max", &[&h, &w], vec![]);
    let quarter = g.scalar(0.25);
    let limit = g.mul(&largest, &quarter);
    let offsets = clamp_symmetric(g, &offsets, &limit);

    // The M samples [N, M] at the keypoint plus its offsets, bilinear, zeros outside.
    let dx = g.slice(&offsets, &[0], &[m], &[1]);
    let dy = g.slice(&offsets, &[m], &[2 * m], &[1]);
    let kx = g.slice(&kp, &[0], &[1], &[1]);
    let ky = g.slice(&kp, &[1], &[2], &[1]);
    let px = g.add(&kx, &dx);
    let py = g.add(&ky, &dy);
    let px = grid_position(g, &px, &last_x);
    let py = grid_position(g, &py, &last_y);
    // The four corners of all samples looked up as one column, corner-major.
    let corners = taps(g, &px, &py, &last_x, &last_y);
    let stack = |g: &mut GraphBuilder, field: fn(&Tap) -> &Value| {
        let parts: Vec<Value> = corners.iter().map(|c| g.reshape(field(c), &[-1, 1])).collect();
        g.concat(&parts.iter().collect::<Vec<_>>(), 0)
    };
    let (x, y, weight) = (stack(g, |c| &c.x), stack(g, |c| &c.y), stack(g, |c| &c.weight));
    let rows = pixels(g, &x, &y);
    let weighted = g.mul(&rows, &weight);
    let per_corner = g.reshape(&weighted, &[4, -1, dim]);
    let samples = g.reduce("ReduceSum", &per_corner, &[0], false);
    // [N·M, dim] (sample-minor) → sf_conv, SELU → [N, M·dim] · agg [M·dim, dim].
    let features = pointwise_conv(g, &samples, &head.sample_conv);
    let features = selu(g, &features);
    let features = g.reshape(&features, &[-1, m * dim]);
    let agg = g.param(&head.agg_weights);
    let agg = g.reshape(&agg, &[m * dim, dim]);
    let descriptors = g.matmul(&features, &agg);
    l2_normalize(g, &descriptors, -1)
}

/// The patches [N, K·K·dim] (pixel-major) → `offset_conv.0` (K×K, valid), SELU,
/// `offset_conv.2` → [N, 2M]: all dx, then all dy.
fn patch_offsets(g: &mut GraphBuilder, patch: &Value, head: &SddhLayout) -> Value {
    let c = &head.patch_conv;
    let name = format!("{}.weight", c.name);
    let param = g.weights().get(&name);
    // [2M, dim, K, K] → [2M, K, K, dim], the patch's order.
    let (k, inp) = (c.kernel, c.inp);
    let mut pixel_major = vec![0f32; param.data.len()];
    for o in 0..c.out {
        for ch in 0..inp {
            for t in 0..k * k {
                pixel_major[(o * k * k + t) * inp + ch] = param.data[(o * inp + ch) * k * k + t];
            }
        }
    }
    let weight = g.derived(&format!("{name}.pixel_major"), &[c.out, k * k * inp], &pixel_major);
    let bias = g.param(&format!("{}.bias", c.name));
    let hidden = g.op("Gemm", &[patch, &weight, &bias], vec![("transB", Attr::Int(1))]);
    let hidden = selu(g, &hidden);
    pointwise_conv(g, &hidden, &head.offset_conv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::builder::testing::run;
    use crate::testing::ConstantOffsets;

    /// As the eager test: offsets of +1 column on every tap shift the map one column left
    /// (column 0 aside), offsets 0 give the plain conv.
    #[test]
    fn a_deformable_conv_with_constant_offsets_is_a_shifted_conv() {
        for shift in [0.0, 1.0] {
            let case = ConstantOffsets::new(shift, (4, 7));
            let inputs =
                [("x", case.shape.as_slice(), case.input.as_slice()), ("plain", &case.shape, case.plain_input(shift))];
            let out = run(&case.weights, &inputs, |g, v| {
                vec![(aliked_conv(g, &v[0], &case.conv), 4), (conv(g, &v[1], &case.conv.conv), 4)]
            });
            case.assert_agree(&out[0].1, &out[1].1, shift);
        }
    }
}
