//! γ, the dense description network (SPEC §3): `vgg` (SuperPoint-style, stride 8) and
//! `alike` (ALIKE's ALNet, stride 1, SPEC §3a), as `layout::BackboneLayout` describes them.

use super::builder::{Attr, Elem, GraphBuilder, Value};
use crate::layout::{AlikeLayout, BackboneLayout, Conv, VggLayer};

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

fn alike(g: &mut GraphBuilder, image: &Value, layout: &AlikeLayout) -> BackboneOutputs {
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
    let parts: Vec<Value> = g.scoped("aggregation", |g| {
        layout
            .aggregation
            .iter()
            .zip(&outputs)
            .map(|(agg, x)| {
                let y = conv(g, x, &agg.conv);
                if agg.upsample == 1 {
                    y
                } else {
                    upsample_align_corners(g, &y, &padded_size)
                }
            })
            .collect()
    });
    let mut x = g.concat(&parts.iter().collect::<Vec<_>>(), 1);
    g.scoped("head", |g| {
        for c in &layout.head {
            x = conv(g, &x, c);
        }
        let (starts, axes) = (g.const_i64(&[0, 0]), g.const_i64(&[2, 3]));
        let x = g.op("Slice", &[&x, &starts, &size, &axes], vec![]); // crop the padding
        let dim = layout.head.last().expect("a head").out as i64 - 1;
        let dense = g.slice(&x, &[0], &[dim], &[1]);
        let logit = g.slice(&x, &[dim], &[dim + 1], &[1]);
        BackboneOutputs { dense: l2_normalize(g, &dense, 1), score: Some(g.unary("Sigmoid", &logit)) }
    })
}

/// Zero-pads the bottom and right of x [1, C, H, W] to multiples of `multiple`; returns the
/// padded value, (H, W) and the padded (H, W), both i64 [2]. The size arithmetic is done in
/// float, as tract wants for shape values (RUNTIME-NOTES).
fn pad_to_multiple(g: &mut GraphBuilder, x: &Value, multiple: i64) -> (Value, Value, Value) {
    g.scoped("pad", |g| {
        let shape = g.shape_f32(x);
        let size = g.slice(&shape, &[2], &[4], &[0]);
        let by = g.scalar(multiple as f32);
        let blocks = g.div(&size, &by);
        let blocks = g.unary("Ceil", &blocks);
        let padded_size = g.mul(&blocks, &by);
        let extra = g.sub(&padded_size, &size);
        let before = g.const_f32(&[6], &[0.0; 6]);
        let pads = g.concat(&[&before, &extra], 0);
        let pads = g.cast(&pads, Elem::I64);
        let padded = g.op("Pad", &[x, &pads], vec![]);
        (padded, g.cast(&size, Elem::I64), g.cast(&padded_size, Elem::I64))
    })
}

/// Bilinear upsampling of x [1, C, h, w] to `size` (H, W), align_corners (ONNX Resize).
fn upsample_align_corners(g: &mut GraphBuilder, x: &Value, size: &Value) -> Value {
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
fn conv(g: &mut GraphBuilder, x: &Value, c: &Conv) -> Value {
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
}
