//! tract ops of our own, backed by faer, swapped into tract's typed model by rewrite rules
//! before tract optimises it: the exported `.onnx` stays portable, and only the pure-Rust
//! runtime carries them. They are on unless `MAN_TRACT_KERNELS=off` (or
//! `Model::with_tract_kernels(false)`); `man bench` times tract with and without them side
//! by side (the README's Performance section has the figures: the convolutions halve the
//! default model's descriptors graph).
//!
//! - `matmul::BatchedMatMul`: matrix products of two run-time operands (attention, Sinkhorn).
//! - `conv::Conv2d`: the backbones' k×k convolutions, as im2col tiles on faer's GEMM.

mod conv;
mod matmul;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::model::Rewriter;
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;

pub use conv::Conv2d;
pub use matmul::BatchedMatMul;

/// Whether plans get our kernels by default: unless `MAN_TRACT_KERNELS=off`.
pub fn enabled() -> bool {
    std::env::var("MAN_TRACT_KERNELS").map_or(true, |v| v != "off")
}

/// Replaces every op our kernels do better in `model` (decluttered, concrete shapes).
pub fn rewrite(model: &mut TypedModel) -> TractResult<()> {
    Rewriter::<()>::default()
        .with_rule_for::<EinSum>("faer-batched-matmul", matmul::rule)
        .with_rule_for::<Conv>("faer-conv", conv::rule)
        .rewrite(&(), model)
}

/// Runs `work` on the thread pool tract's plan runs on (one pool for both, not two on the
/// same cores), telling it how many threads that pool has.
fn on_tract_pool<R: Send>(work: impl FnOnce(usize) -> R + Send) -> R {
    match tract_linalg::multithread::current_tract_executor() {
        tract_linalg::multithread::Executor::MultiThread(pool) => {
            let threads = pool.current_num_threads();
            pool.install(|| work(threads))
        }
        _ => work(1),
    }
}
