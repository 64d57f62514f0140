//! Floating-point operation counts of the graphs, component by component in the design's order, for
//! the benchmark's achieved GFLOP/s. Matmuls and convolutions count 2 per multiply-add;
//! elementwise ops (exp and log included) count 1 per element.

use super::sinkhorn::SinkhornForm;
use crate::layout::{Layout, Mlp};

fn mlp(mlp: &Mlp, rows: usize) -> u64 {
    mlp.layers().map(|(_, inp, out)| 2 * (rows * inp * out) as u64).sum()
}

/// The backbone's convolutions on an H×W image (on the padded size for `alike`).
pub fn backbone(layout: &Layout, height: usize, width: usize) -> u64 {
    let (w, h) = layout.backbone.padded_size((width, height));
    // Floor rounding at each 2×2 pool composes to one floor division by the total factor.
    layout
        .backbone
        .convs()
        .iter()
        .map(|(c, s)| 2 * ((h / s) * (w / s) * c.out * c.inp * c.kernel * c.kernel) as u64)
        .sum()
}

/// The attentional GNN for M and N keypoints.
pub fn gnn(layout: &Layout, d: usize, m: usize, n: usize) -> u64 {
    layout
        .gnn
        .iter()
        .map(|layer| {
            let one_side = |k: usize, s: usize| {
                let projections = 2 * (2 * k * d * d + 2 * s * d * d) as u64; // q, merge on k rows; k, v on s
                let attention = 2 * 2 * (k * s * d) as u64; // QKᵀ and PV
                projections + attention + mlp(&layer.mlp, k)
            };
            match layer.kind {
                crate::config::LayerKind::SelfAttention => one_side(m, m) + one_side(n, n),
                crate::config::LayerKind::CrossAttention => one_side(m, n) + one_side(n, m),
            }
        })
        .sum()
}

/// kenc, GNN, final_proj, arms and score matrices: everything of the matcher but Sinkhorn.
pub fn matcher_without_sinkhorn(layout: &Layout, d: usize, m: usize, n: usize) -> u64 {
    let arm_mlps: u64 = layout.arm_mlps.iter().map(|(_, a)| mlp(a, m + n)).sum();
    mlp(&layout.kenc, m + n)
        + gnn(layout, d, m, n)
        + 2 * ((m + n) * d * d) as u64 // final_proj
        + arm_mlps
        + layout.arms.len() as u64 * 2 * (m * n * d) as u64
}

/// The Sinkhorn iterations on all arms.
pub fn sinkhorn(layout: &Layout, m: usize, n: usize, iterations: usize, form: SinkhornForm) -> u64 {
    let cells = (layout.arms.len() * (m + 1) * (n + 1)) as u64;
    let iterations = iterations as u64;
    match form {
        // Per half-step: add, max, sub, exp, sum (log on a vector is negligible).
        SinkhornForm::Log => iterations * 2 * 5 * cells,
        // Per block: add, max, sub, exp; per iteration two matrix-vector products.
        SinkhornForm::Scaling { block } => {
            iterations.div_ceil(block.max(1) as u64) * 4 * cells + iterations * 4 * cells
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    fn tiny() -> Layout {
        Layout::new(&ModelConfig::preset("tiny").unwrap())
    }

    #[test]
    fn vgg_backbone_counted_by_hand() {
        // tiny: widths 16-32-64-64, convDa 128, D 64, on 17×9 (pools: 8×4, 4×2, 2×1).
        let mac = |h: u64, w: u64, out: u64, inp: u64, k: u64| 2 * h * w * out * inp * k * k;
        let expected = mac(17, 9, 16, 1, 3)
            + mac(17, 9, 16, 16, 3)
            + mac(8, 4, 32, 16, 3)
            + mac(8, 4, 32, 32, 3)
            + mac(4, 2, 64, 32, 3)
            + mac(4, 2, 64, 64, 3)
            + mac(2, 1, 64, 64, 3)
            + mac(2, 1, 64, 64, 3)
            + mac(2, 1, 128, 64, 3)
            + mac(2, 1, 64, 128, 1);
        assert_eq!(backbone(&tiny(), 17, 9), expected);
    }

    #[test]
    fn matcher_counted_by_hand() {
        // One [self, cross] pair would be layers of the preset; count tiny's 4 layers at M = 3,
        // N = 5, D = 64: per side q, merge on its rows, k, v on the source's, QKᵀ and PV, and
        // the 128-128-64 MLP.
        let d = 64u64;
        let side =
            |k: u64, s: u64| 2 * (2 * k * d * d + 2 * s * d * d) + 4 * k * s * d + 2 * k * (128 * 128 + 128 * 64);
        let layer_self = side(3, 3) + side(5, 5);
        let layer_cross = side(3, 5) + side(5, 3);
        assert_eq!(gnn(&tiny(), 64, 3, 5), 2 * (layer_self + layer_cross));
        // kenc 2-32-64-64, final_proj, three 64-64-64 arms, three 3×5 score matrices.
        let rows = 8u64;
        let expected = 2 * rows * (2 * 32 + 32 * 64 + 64 * 64)
            + gnn(&tiny(), 64, 3, 5)
            + 2 * rows * d * d
            + 3 * 2 * rows * 2 * d * d
            + 3 * 2 * 3 * 5 * d;
        assert_eq!(matcher_without_sinkhorn(&tiny(), 64, 3, 5), expected);
        let log = sinkhorn(&tiny(), 99, 99, 100, SinkhornForm::Log);
        assert_eq!(log, 100 * 10 * 3 * 100 * 100);
        assert!(sinkhorn(&tiny(), 99, 99, 100, SinkhornForm::Scaling { block: 10 }) < log);
    }
}
