//! γ, the dense description network (SPEC §3): SuperPoint-style VGG, stride 8.

use super::builder::{Attr, GraphBuilder, Value};
use crate::config::BackboneKind;
use crate::weights::backbone_convs;

/// image [1, 1, H, W] → dense [1, D, H/8, W/8], L2-normalised per pixel.
pub fn backbone(g: &mut GraphBuilder, image: &Value) -> Value {
    let config = g.weights().config.clone();
    match config.backbone.kind {
        BackboneKind::Vgg => g.scoped("backbone", |g| {
            let mut x = image.clone();
            for (name, _, _, k) in backbone_convs(&config) {
                x = conv(g, &x, name, k);
                if name != "convDb" {
                    x = g.unary("Relu", &x);
                }
                // Pools after stages 1–3 (floor rounding, ONNX's default).
                if matches!(name, "conv1b" | "conv2b" | "conv3b") {
                    x = g.op(
                        "MaxPool",
                        &[&x],
                        vec![("kernel_shape", Attr::Ints(vec![2, 2])), ("strides", Attr::Ints(vec![2, 2]))],
                    );
                }
            }
            l2_normalize(g, &x, 1)
        }),
    }
}

fn conv(g: &mut GraphBuilder, x: &Value, name: &str, k: usize) -> Value {
    g.scoped(name, |g| {
        let w = g.param(&format!("backbone.{name}.weight"));
        let b = g.param(&format!("backbone.{name}.bias"));
        let pad = (k / 2) as i64;
        g.op(
            "Conv",
            &[x, &w, &b],
            vec![("kernel_shape", Attr::Ints(vec![k as i64, k as i64])), ("pads", Attr::Ints(vec![pad; 4]))],
        )
    })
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
