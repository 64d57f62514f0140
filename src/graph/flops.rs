//! Floating-point operation counts of the graphs, component by component in SPEC order, for
//! the benchmark's achieved GFLOP/s. Matmuls and convolutions count 2 per multiply-add;
//! elementwise ops (exp and log included) count 1 per element.

use super::sinkhorn::SinkhornForm;
use crate::config::ModelConfig;
use crate::weights::backbone_convs;

fn mlp(dims: &[usize], rows: usize) -> u64 {
    dims.windows(2).map(|w| 2 * (rows * w[0] * w[1]) as u64).sum()
}

/// The backbone on an H×W image.
pub fn backbone(config: &ModelConfig, height: usize, width: usize) -> u64 {
    let (mut h, mut w) = (height, width);
    let mut total = 0;
    for (name, out, inp, k) in backbone_convs(config) {
        total += 2 * (h * w * out * inp * k * k) as u64;
        if matches!(name, "conv1b" | "conv2b" | "conv3b") {
            (h, w) = (h / 2, w / 2);
        }
    }
    total
}

/// The attentional GNN for M and N keypoints.
pub fn gnn(config: &ModelConfig, m: usize, n: usize) -> u64 {
    let d = config.descriptor_dim;
    let layer = |k: usize, s: usize| {
        let projections = 2 * (2 * k * d * d + 2 * s * d * d) as u64; // q, merge on k rows; k, v on s
        let attention = 2 * 2 * (k * s * d) as u64; // QKᵀ and PV
        projections + attention + mlp(&[2 * d, 2 * d, d], k)
    };
    config
        .layers
        .iter()
        .map(|kind| match kind {
            crate::config::LayerKind::SelfAttention => layer(m, m) + layer(n, n),
            crate::config::LayerKind::CrossAttention => layer(m, n) + layer(n, m),
        })
        .sum()
}

/// kenc, GNN, final_proj, arms and score matrices: everything of the matcher but Sinkhorn.
pub fn matcher_without_sinkhorn(config: &ModelConfig, m: usize, n: usize) -> u64 {
    let d = config.descriptor_dim;
    let arms = config.arm_names().len() as u64;
    let arm_mlps = crate::weights::arm_mlps(config).len() as u64;
    mlp(&config.kenc_dims(), m + n)
        + gnn(config, m, n)
        + mlp(&[d, d], m + n)
        + arm_mlps * mlp(&config.arm_dims(), m + n)
        + arms * 2 * (m * n * d) as u64
}

/// The Sinkhorn iterations on all arms.
pub fn sinkhorn(config: &ModelConfig, m: usize, n: usize, iterations: usize, form: SinkhornForm) -> u64 {
    let cells = (config.arm_names().len() * (m + 1) * (n + 1)) as u64;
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

    #[test]
    fn counts_follow_the_shapes() {
        let c = ModelConfig::preset("tiny").unwrap();
        // conv1a alone on 8×8: 2·8·8·16·1·9.
        assert!(backbone(&c, 8, 8) > 2 * 8 * 8 * 16 * 9);
        // The GNN is linear in the keypoints at fixed ratio plus the quadratic attention.
        let (small, large) = (gnn(&c, 100, 100), gnn(&c, 200, 200));
        assert!(large > 2 * small && large < 4 * small);
        let log = sinkhorn(&c, 99, 99, 100, SinkhornForm::Log);
        assert_eq!(log, 100 * 10 * 3 * 100 * 100);
        assert!(sinkhorn(&c, 99, 99, 100, SinkhornForm::Scaling { block: 10 }) < log);
    }
}
