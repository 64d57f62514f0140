//! γ, the dense description network (design §3): `vgg` (SuperPoint-style, stride 8),
//! `alike` (ALIKE's ALNet, stride 1, design §3a) and `aliked` (ALIKED, design §3b, in
//! `super::aliked`), as `layout::BackboneLayout` describes them.

use super::builder::{Attr, Elem, GraphBuilder, Value};
use super::sampler::{flat_index, sample_descriptors, taps, Tap};
use crate::layout::{Aggregation, AlikeLayout, BackboneLayout, Conv, VggLayer};

/// What γ gives: the dense map [1, D, H/s, W/s], L2-normalised per pixel, and for `alike`
/// the keypoint score map [1, 1, H, W].
pub struct BackboneOutputs {
    pub dense: Value,
    pub score: Option<Value>,
}

/// image [1, C, H, W] → the dense map (and score map).
pub fn backbone(g: &mut GraphBuilder, image: &Value) -> BackboneOutputs {
    let layout = g.weights().layout.backbone.clone();
    g.scoped("backbone", |g| match &layout {
        BackboneLayout::Vgg(layers) => BackboneOutputs { dense: vgg(g, image, layers), score: None },
        BackboneLayout::Alike(alike_layout) => alike(g, image, alike_layout),
        BackboneLayout::Aliked(aliked_layout) => super::aliked::aliked(g, image, aliked_layout),
    })
}

fn vgg(g: &mut GraphBuilder, image: &Value, layers: &[VggLayer]) -> Value {
    let mut x = image.clone();
    for layer in layers {
        x = conv(g, &x, &layer.conv);
        if layer.pool_after {
            x = max_pool(g, &x, 2); // floor rounding, ONNX's default
        }
    }
    l2_normalize(g, &x, 1)
}

/// γ's descriptors [M, D] at keypoints [M, 2] (image pixels), L2-normalised: the dense map
/// sampled as design §2 says. For `alike` the 1×1 head runs at the keypoints' four sampling taps
/// instead of at every pixel (each tap's upsampled features gathered from the maps before
/// upsampling): the same numbers, without the full-resolution head, its upsampling and its
/// normalisation, which are most of ALIKE's cost (`man bench --profile --alike n`). For
/// `aliked` they are its SDDH head's (design §3b), not samples of the dense map.
pub fn descriptors_at(g: &mut GraphBuilder, image: &Value, keypoints: &Value) -> Value {
    match g.weights().layout.backbone.clone() {
        BackboneLayout::Vgg(_) => {
            let dense = backbone(g, image).dense;
            sample_descriptors(g, &dense, keypoints)
        }
        BackboneLayout::Alike(layout) => g.scoped("backbone", |g| {
            let features = alike_features(g, image, &layout);
            g.scoped("head_at_keypoints", |g| head_at_keypoints(g, &features, &layout, keypoints))
        }),
        BackboneLayout::Aliked(layout) => {
            g.scoped("backbone", |g| super::aliked::descriptors_at(g, image, keypoints, &layout))
        }
    }
}

/// ALIKE up to its aggregation: the four blocks' outputs, with the image's (H, W) and its
/// padded (H, W), both i64 [2].
struct AlikeFeatures {
    blocks: Vec<Value>,
    size: Value,
    padded_size: Value,
}

fn alike_features(g: &mut GraphBuilder, image: &Value, layout: &AlikeLayout) -> AlikeFeatures {
    let (padded, size, padded_size) = pad_to_multiple(g, image, layout.pad_multiple as i64);
    let mut x = g.scoped("block1", |g| layout.block1.iter().fold(padded, |x, c| conv(g, &x, c)));
    let mut outputs = vec![x.clone()];
    for block in &layout.blocks {
        let name = block.conv1.name.trim_end_matches(".conv1").trim_start_matches("backbone.").to_string();
        x = g.scoped(name, |g| {
            let pooled = max_pool(g, &x, block.pool as i64);
            let h = conv(g, &pooled, &block.conv1);
            let h = conv(g, &h, &block.conv2);
            let skip = conv(g, &pooled, &block.downsample);
            let sum = g.add(&h, &skip);
            g.unary("Relu", &sum)
        });
        outputs.push(x.clone());
    }
    AlikeFeatures { blocks: outputs, size, padded_size }
}

fn alike(g: &mut GraphBuilder, image: &Value, layout: &AlikeLayout) -> BackboneOutputs {
    let AlikeFeatures { blocks, size, padded_size } = alike_features(g, image, layout);
    let parts: Vec<Value> = g.scoped("aggregation", |g| {
        let (starts, axes) = (g.const_i64(&[0, 0]), g.const_i64(&[2, 3]));
        blocks
            .iter()
            .zip(&layout.aggregation)
            .map(|(x, agg)| {
                let y = conv(g, x, &agg.conv);
                let y = if agg.upsample == 1 { y } else { upsample_align_corners(g, &y, &padded_size) };
                // Cropped back to the image here rather than after the head (design §3a), which
                // is per pixel: the same numbers, the head computed on the image's pixels
                // only, and its normalisation right after it.
                g.op("Slice", &[&y, &starts, &size, &axes], vec![])
            })
            .collect()
    });
    let mut x = g.concat(&parts.iter().collect::<Vec<_>>(), 1);
    g.scoped("head", |g| {
        for c in &layout.head {
            x = conv(g, &x, c);
        }
        let dim = layout.head.last().expect("a head").out as i64 - 1;
        let dense = g.slice(&x, &[0], &[dim], &[1]);
        let logit = g.slice(&x, &[dim], &[dim + 1], &[1]);
        BackboneOutputs { dense: l2_normalize(g, &dense, 1), score: Some(g.unary("Sigmoid", &logit)) }
    })
}

/// The dense map of `alike` at the keypoints, bilinearly sampled (stride 1: map position =
/// pixel), computed per tap: the aggregation at the taps (`aggregation_at`), and the head as
/// a matrix product on it. The four taps of
/// all keypoints are stacked into one column [4M, 1] (tap-major), so that each part is looked
/// up and the head run once for all of them: about a third of the nodes, which is what
/// tract's plan building pays for (`man bench --pipeline`).
fn head_at_keypoints(g: &mut GraphBuilder, f: &AlikeFeatures, layout: &AlikeLayout, keypoints: &Value) -> Value {
    let dim = layout.head.last().expect("a head").out as i64 - 1;
    let (size, padded) = (g.cast(&f.size, Elem::F32), g.cast(&f.padded_size, Elem::F32));
    let (first, second) = (g.const_i64(&[0]), g.const_i64(&[1]));
    let one = g.scalar(1.0);
    let [h, w, hp, wp] =
        [(&size, &first), (&size, &second), (&padded, &first), (&padded, &second)].map(|(v, i)| g.gather(v, i, 0));
    let (max_x, max_y) = (g.sub(&w, &one), g.sub(&h, &one));
    let x = g.slice(keypoints, &[0], &[1], &[1]);
    let y = g.slice(keypoints, &[1], &[2], &[1]);
    let outer = taps(g, &x, &y, &max_x, &max_y);
    let stack = |g: &mut GraphBuilder, field: fn(&Tap) -> &Value| {
        let column: Vec<&Value> = outer.iter().map(field).collect();
        g.concat(&column, 0)
    };
    let tap = Tap { x: stack(g, |t| &t.x), y: stack(g, |t| &t.y), weight: stack(g, |t| &t.weight) };
    let sources: Vec<AggregationSource> =
        f.blocks.iter().zip(&layout.aggregation).map(|(block, agg)| AggregationSource::raw(g, block, agg)).collect();
    let mut x = aggregation_at(g, &sources, &layout.aggregation, [&wp, &hp], [&tap.x, &tap.y], |_, rows| rows);
    for c in &layout.head {
        x = pointwise_conv(g, &x, c);
    }
    let descriptors = g.slice(&x, &[0], &[dim], &[1]);
    let descriptors = l2_normalize(g, &descriptors, -1);
    let weighted = g.mul(&descriptors, &tap.weight);
    let per_tap = g.reshape(&weighted, &[4, -1, dim]);
    let sum = g.reduce("ReduceSum", &per_tap, &[0], false);
    l2_normalize(g, &sum, -1)
}

/// The aggregation of `alike` and `aliked` (each block's 1×1 conv, `gate` after it, upsampled
/// to the padded size `padded` (W, H) and concatenated) at the padded map's pixels (x, y)
/// [n, 1], as rows [n, Σ out]. Each block's output is looked up at the pixel, or at its four
/// corners in a coarser block's grid (align corners), and convolved and interpolated there:
/// the values of convolving the whole maps and looking up after, for 4 or 16 rows a pixel
/// instead of full-resolution maps (the largest cost of the graph otherwise). A block whose
/// `AggregationSource` is already convolved is only looked up: cheaper where the looked-up
/// corners outnumber the pixels of its grid.
pub(super) fn aggregation_at(
    g: &mut GraphBuilder,
    sources: &[AggregationSource],
    aggregation: &[Aggregation],
    [wp, hp]: [&Value; 2],
    [x, y]: [&Value; 2],
    gate: fn(&mut GraphBuilder, Value) -> Value,
) -> Value {
    let one = g.scalar(1.0);
    let (last_xp, last_yp) = (g.sub(wp, &one), g.sub(hp, &one));
    let features: Vec<Value> = sources
        .iter()
        .zip(aggregation)
        .map(|(source, agg)| {
            // The block's width and last pixel.
            let up = g.scalar(agg.upsample as f32);
            let (width, height) = (g.div(wp, &up), g.div(hp, &up));
            let convolved = |g: &mut GraphBuilder, index: &Value| {
                let columns = g.gather(&source.columns, index, 1);
                let rows = g.transpose(&columns, &[1, 0]);
                if source.convolved {
                    return rows;
                }
                let rows = pointwise_conv(g, &rows, &agg.conv);
                gate(g, rows)
            };
            if agg.upsample == 1 {
                let index = flat_index(g, x, y, &width);
                return convolved(g, &index);
            }
            let (last_x, last_y) = (g.sub(&width, &one), g.sub(&height, &one));
            // Resize with align_corners: source = target · (in − 1) / (out − 1).
            let sx = g.mul(x, &last_x);
            let sx = g.div(&sx, &last_xp);
            let sy = g.mul(y, &last_y);
            let sy = g.div(&sy, &last_yp);
            // The four corners of every pixel convolved as one stack, then weighted and summed.
            let corners = taps(g, &sx, &sy, &last_x, &last_y);
            let indices: Vec<Value> = corners.iter().map(|c| c.index(g, &width)).collect();
            let index = g.concat(&indices.iter().collect::<Vec<_>>(), 0);
            let rows = convolved(g, &index);
            let per_corner = g.reshape(&rows, &[4, -1, agg.conv.out as i64]);
            let weights: Vec<&Value> = corners.iter().map(|c| &c.weight).collect();
            let weights = g.concat(&weights, 0);
            let weights = g.reshape(&weights, &[4, -1, 1]);
            let weighted = g.mul(&per_corner, &weights);
            g.reduce("ReduceSum", &weighted, &[0], false)
        })
        .collect();
    g.concat(&features.iter().collect::<Vec<_>>(), 1)
}

/// A block's output as `aggregation_at` reads it: columns [C, h·w], raw (convolved at the
/// looked-up pixels), or already through its aggregation conv and gate.
pub(super) struct AggregationSource {
    pub columns: Value,
    pub convolved: bool,
}

impl AggregationSource {
    pub(super) fn raw(g: &mut GraphBuilder, block: &Value, agg: &Aggregation) -> Self {
        Self { columns: g.reshape(block, &[agg.conv.inp as i64, -1]), convolved: false }
    }
}

/// A 1×1 convolution applied to rows x [M, in] → [M, out], then ReLU if asked.
pub(super) fn pointwise_conv(g: &mut GraphBuilder, x: &Value, c: &Conv) -> Value {
    let weight = g.param(&format!("{}.weight", c.name));
    let weight = g.reshape(&weight, &[c.out as i64, c.inp as i64]);
    let weight = g.transpose(&weight, &[1, 0]);
    let mut y = g.matmul(x, &weight);
    if c.bias {
        let bias = g.param(&format!("{}.bias", c.name));
        y = g.add(&y, &bias);
    }
    if c.relu {
        g.unary("Relu", &y)
    } else {
        y
    }
}

/// Zero-pads the bottom and right of x [1, C, H, W] to multiples of `multiple`; returns the
/// padded value, (H, W) and the padded (H, W), both i64 [2]. The size arithmetic is done in
/// float, as tract wants for shape values (RUNTIME-NOTES).
fn pad_to_multiple(g: &mut GraphBuilder, x: &Value, multiple: i64) -> (Value, Value, Value) {
    g.scoped("pad", |g| {
        let (size, padded_size) = size_and_padded(g, x, multiple as usize);
        let extra = g.sub(&padded_size, &size);
        let before = g.const_f32(&[6], &[0.0; 6]);
        let pads = g.concat(&[&before, &extra], 0);
        let pads = g.cast(&pads, Elem::I64);
        let padded = g.op("Pad", &[x, &pads], vec![]);
        (padded, g.cast(&size, Elem::I64), g.cast(&padded_size, Elem::I64))
    })
}

/// (H, W) of x [1, C, H, W] and the next multiples of `multiple`, both f32 [2].
pub(super) fn size_and_padded(g: &mut GraphBuilder, x: &Value, multiple: usize) -> (Value, Value) {
    let shape = g.shape_f32(x);
    let size = g.slice(&shape, &[2], &[4], &[0]);
    let by = g.scalar(multiple as f32);
    let blocks = g.div(&size, &by);
    let blocks = g.unary("Ceil", &blocks);
    let padded_size = g.mul(&blocks, &by);
    (size, padded_size)
}

/// Bilinear upsampling of x [1, C, h, w] to `size` (H, W), align_corners (ONNX Resize).
pub(super) fn upsample_align_corners(g: &mut GraphBuilder, x: &Value, size: &Value) -> Value {
    let batch_channels = g.dims(x, 0, 2);
    let sizes = g.concat(&[&batch_channels, size], 0);
    let none = Value(String::new());
    g.op(
        "Resize",
        &[x, &none, &none, &sizes],
        vec![("mode", Attr::Str("linear")), ("coordinate_transformation_mode", Attr::Str("align_corners"))],
    )
}

/// A convolution as the layout gives it: "same" zero padding, stride 1, then ReLU if asked.
pub(super) fn conv(g: &mut GraphBuilder, x: &Value, c: &Conv) -> Value {
    let name = c.name.trim_start_matches("backbone.").to_string();
    g.scoped(name, |g| {
        let mut inputs = vec![x.clone(), g.param(&format!("{}.weight", c.name))];
        if c.bias {
            inputs.push(g.param(&format!("{}.bias", c.name)));
        }
        let k = c.kernel as i64;
        let pad = k / 2;
        let y = g.op(
            "Conv",
            &inputs.iter().collect::<Vec<_>>(),
            vec![("kernel_shape", Attr::Ints(vec![k, k])), ("pads", Attr::Ints(vec![pad; 4]))],
        );
        if c.relu {
            g.unary("Relu", &y)
        } else {
            y
        }
    })
}

/// k×k max-pool, stride k, floor rounding.
fn max_pool(g: &mut GraphBuilder, x: &Value, k: i64) -> Value {
    g.op("MaxPool", &[x], vec![("kernel_shape", Attr::Ints(vec![k, k])), ("strides", Attr::Ints(vec![k, k]))])
}

/// x / max(‖x‖₂, 1e-12) along `axis`, as torch's `F.normalize`.
pub fn l2_normalize(g: &mut GraphBuilder, x: &Value, axis: i64) -> Value {
    let sq = g.mul(x, x);
    let sum = g.reduce("ReduceSum", &sq, &[axis], true);
    let norm = g.unary("Sqrt", &sum);
    let eps = g.scalar(1e-12);
    let norm = g.op("Max", &[&norm, &eps], vec![]);
    g.div(x, &norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::graph::builder::testing::{close, run};
    use crate::weights::Weights;

    /// conv1a of tiny with a hand kernel in output channel 0: the centre weight 1, the right
    /// neighbour 2, bias −1, then ReLU, on a 3×3 image 1..9 with zero padding.
    #[test]
    fn a_convolution_on_hand_values() {
        let mut weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
        let w = weights.get_mut("backbone.conv1a.weight");
        w.data.iter_mut().for_each(|v| *v = 0.0);
        (w.data[4], w.data[5]) = (1.0, 2.0);
        weights.get_mut("backbone.conv1a.bias").data[0] = -1.0;
        let BackboneLayout::Vgg(layers) = weights.layout.backbone.clone() else { panic!("tiny is vgg") };
        let image: Vec<f32> = (1..=9).map(|v| v as f32).collect();
        let out = run(&weights, &[("image", &[1, 1, 3, 3], &image)], |g, x| vec![(conv(g, &x[0], &layers[0].conv), 4)]);
        // y = x[r][c] + 2·x[r][c+1] − 1, the right neighbour 0 past the edge.
        let expected = [4.0, 7.0, 2.0, 13.0, 16.0, 5.0, 22.0, 25.0, 8.0];
        assert!(close(&out[0].1[..9], &expected, 1e-6), "{:?}", &out[0].1[..9]);
    }

    /// final_proj set to 2·I with bias 1 maps x to 2x + 1.
    #[test]
    fn a_linear_layer_on_hand_values() {
        let mut weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
        let d = weights.config.descriptor_dim;
        let w = weights.get_mut("final_proj.weight");
        w.data = (0..d * d).map(|k| if k % (d + 1) == 0 { 2.0 } else { 0.0 }).collect();
        weights.get_mut("final_proj.bias").data = vec![1.0; d];
        let x: Vec<f32> = (0..d).map(|k| k as f32 * 0.5).collect();
        let out = run(&weights, &[("x", &[1, d], &x)], |g, x| vec![(g.linear(&x[0], "final_proj"), 2)]);
        let expected: Vec<f32> = x.iter().map(|v| 2.0 * v + 1.0).collect();
        assert!(close(&out[0].1, &expected, 1e-5));
    }

    /// The full graph's per-keypoint ALIKE head gives what sampling the dense map gives, at an
    /// image size that is padded (70×45 → 96×64) and at keypoints on every edge, for a head
    /// without (`n`) and with (`l`) `convhead1`.
    #[test]
    fn alike_head_at_the_keypoints_equals_sampling_the_dense_map() {
        for name in ["n", "l"] {
            let variant = crate::import::alike::Variant::by_name(name).unwrap();
            let mut config = ModelConfig::preset("tiny").unwrap();
            (config.backbone, config.descriptor_dim) = (variant.backbone(), variant.dim);
            let weights = Weights::init(&config, 3).unwrap();
            let (w, h) = (70, 45);
            let image: Vec<f32> = (0..3 * w * h).map(|i| ((i * 7919) % 1013) as f32 / 1013.0).collect();
            let keypoints =
                [0.0, 0.0, 69.0, 44.0, 69.0, 10.3, 35.7, 44.0, 12.25, 30.5, 0.4, 22.9, 50.5, 0.0, 31.99, 31.01];
            let out = run(&weights, &[("image", &[1, 3, h, w], &image), ("kp", &[8, 2], &keypoints)], |g, x| {
                let dense = backbone(g, &x[0]).dense;
                vec![(descriptors_at(g, &x[0], &x[1]), 2), (sample_descriptors(g, &dense, &x[1]), 2)]
            });
            assert_eq!(out[0].0, vec![8, variant.dim]);
            let worst = crate::testing::max_abs_diff(&out[0].1, &out[1].1);
            assert!(worst < 1e-5, "alike-{name}: off by {worst}");
        }
    }
}
