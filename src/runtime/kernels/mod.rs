//! tract ops of our own, swapped into tract's typed model by rewrite rules
//! before tract optimises it: the exported `.onnx` stays portable, and only the pure-Rust
//! runtime carries them. They are on unless `MAN_TRACT_KERNELS=off` (or
//! `Model::with_tract_kernels(false)`); `man bench` times tract with and without them side
//! by side (the README's Performance section has the figures: the convolutions halve the
//! default model's descriptors graph).
//!
//! - `attention::Attention`: softmax(q·k)·v fused, by groups of queries (the GNN's attention).
//! - `matmul::BatchedMatMul`: the other matrix products of two run-time operands (the arms'
//!   scores, the Sinkhorn's products that are not in a sweep).
//! - `sinkhorn::SinkhornSweep`: the iterations of a block of the scaling-form Sinkhorn (K·b,
//!   then aᵀ·K), each in one pass over K, a large K arm by arm.
//! - `shifted_exp::ShiftedExp`: exp(z + v − rowmax) and its row sums in one pass (the
//!   Sinkhorn's block start).
//! - `broadcast::RowBroadcast`: sums and products with rows broadcast over leading axes (the
//!   Sinkhorn's z + v).
//! - `normalize::L2Normalize`: x / max(‖x‖₂, ε) over an axis that is not the last, of x or
//!   of a slice of it (ALIKE's dense map), in one read and one write.
//! - `argmax::ColumnArgMax`: ArgMax over an axis that is not the last, rows read in order;
//!   `argmax::RowArgMax` over the last, rows split over the pool.
//! - `sum::ColumnSum`: ReduceSum over an axis that is not the last, the same way (ALIKE's
//!   corners and taps at the keypoints).
//! - `conv::Conv2d`: the backbones' k×k convolutions, computed directly (four output channels
//!   at a time in registers) or, the wider 3×3 ones, by Winograd's F(4×4, 3×3), with the ReLU
//!   after them; `conv::Conv2dPair` two direct ones one after the other, the first's output
//!   kept in cache (ALIKE's block1).
//! - `dustbins::Dustbins`: the scores with the dustbins' column and row (two Concats) in one
//!   pass.
//! - `gather::GatherPixels`: a Gather over a map's pixels, read where the map lies (no copy
//!   to reshape it first).
//! - `resize::Resize2d`: Resize of a map's height and width, plane by plane over the pool,
//!   with a crop of its first rows and columns taken in.
//! - `pool::MaxPool2d`: max pooling by windows that tile the image, planes over the pool.
//! - `pointwise::Pointwise`: products with constant weights (1×1 convolutions, linear
//!   layers) on `man_simd`'s GEMM, of a Concat's parts where they lie, with an `L2Normalize`
//!   of its output taken in.

/// tract's `Op` for a kernel: its name in profiles, and the typed op it is.
macro_rules! named_op {
    ($op:ty, $name:literal) => {
        impl Op for $op {
            fn name(&self) -> StaticName {
                $name.into()
            }

            op_as_typed_op!();
        }
    };
}

mod argmax;
mod attention;
mod broadcast;
mod conv;
mod dustbins;
mod gather;
mod matmul;
mod normalize;
mod pointwise;
mod pool;
mod resize;
mod shifted_exp;
mod sinkhorn;
mod sum;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::model::Rewriter;
use tract_onnx::tract_core::ops::array::{Gather, Slice, TypedConcat};
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::cnn::{Conv, MaxPool};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::resize::Resize;
use tract_onnx::tract_core::ops::nn::{Reduce, Softmax};

pub use argmax::{ColumnArgMax, RowArgMax};
pub use attention::Attention;
pub use broadcast::RowBroadcast;
pub use conv::{Conv2d, Conv2dPair};
pub use dustbins::Dustbins;
pub use gather::GatherPixels;
pub use matmul::BatchedMatMul;
pub use normalize::L2Normalize;
pub use pointwise::Pointwise;
pub use pool::MaxPool2d;
pub use resize::Resize2d;
pub use shifted_exp::ShiftedExp;
pub use sinkhorn::SinkhornSweep;

/// What an op prepares from the model's constants when the plan is built (packed or
/// transformed weights), shared by the op's copies and compared by identity, not by value:
/// tract compares and hashes ops while it optimises a plan, and comparing every value of
/// every product's weights made that slow at the superglue size.
#[derive(Clone)]
struct Prepared<T>(std::sync::Arc<T>);

impl<T> PartialEq for Prepared<T> {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl<T> Eq for Prepared<T> {}

impl<T> std::hash::Hash for Prepared<T> {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        std::sync::Arc::as_ptr(&self.0).hash(state);
    }
}

/// Whether plans get our kernels by default: unless `MAN_TRACT_KERNELS=off`.
pub fn enabled() -> bool {
    std::env::var("MAN_TRACT_KERNELS").map_or(true, |v| v != "off")
}

/// Replaces every op our kernels do better in `model` (decluttered, concrete shapes).
pub fn rewrite(model: &mut TypedModel) -> TractResult<()> {
    // Attention, the Sinkhorn's sweeps and block starts, the normalisation first: their rules
    // take several ops, which the others would otherwise take one by one.
    Rewriter::<()>::default()
        .with_rule_for::<Softmax>("faer-attention", attention::rule)
        .with_rule_for::<EinSum>("sinkhorn-sweep", sinkhorn::rule)
        .with_rule_for::<ElementWiseOp>("shifted-exp", shifted_exp::rule)
        .with_rule_for::<ElementWiseOp>("l2-normalize", normalize::rule)
        .rewrite(&(), model)?;
    Rewriter::<()>::default()
        .with_rule_for::<SinkhornSweep>("sinkhorn-chain", sinkhorn::chain_rule)
        .with_rule_for::<EinSum>("faer-batched-matmul", matmul::rule)
        .with_rule_for::<EinSum>("faer-pointwise", pointwise::rule)
        .with_rule_for::<Pointwise>("pointwise-of-concat", pointwise::concat_rule)
        .with_rule_for::<Pointwise>("pointwise-epilogue", pointwise::epilogue_rule)
        .with_rule_for::<Attention>("attention-of-parts", attention::slice_rule)
        .with_rule_for::<L2Normalize>("normalized-pointwise", pointwise::normalized_rule)
        .with_rule_for::<Conv>("faer-conv", conv::rule)
        .with_rule_for::<MaxPool>("max-pool", pool::rule)
        .with_rule_for::<Reduce>("argmax", argmax::rule)
        .with_rule_for::<Reduce>("column-sum", sum::rule)
        .with_rule_for::<Gather>("gather-pixels", gather::rule)
        .with_rule_for::<Resize>("resize-2d", resize::rule)
        .with_rule_for::<Slice>("cropped-resize", resize::crop_rule)
        .with_rule_for::<TypedConcat>("dustbins", dustbins::rule)
        .rewrite(&(), model)?;
    // Pairs of the convolutions the pass above made (with their ReLUs taken in), and the
    // broadcasting Adds that no product took in as its bias.
    Rewriter::<()>::default()
        .with_rule_for::<Conv2d>("conv-pair", conv::pair_rule)
        .with_rule_for::<TypedBinOp>("row-broadcast", broadcast::rule)
        .rewrite(&(), model)
}

/// What our kernels take before tract's declutter, in plans built per input shape: 1×1
/// convolutions, which declutter would otherwise split (`pointwise::conv_rule`).
pub fn rewrite_before_declutter(model: &mut TypedModel) -> TractResult<()> {
    Rewriter::<()>::default().with_rule_for::<Conv>("pointwise-conv", pointwise::conv_rule).rewrite(&(), model)
}

/// The input facts of an EinSum that is a plain f32 product of two f32 operands (what both
/// product kernels take), or None.
fn f32_product_facts<'m>(
    model: &'m TypedModel,
    node: &TypedNode,
    op: &EinSum,
) -> TractResult<Option<TVec<&'m TypedFact>>> {
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let facts = model.node_input_facts(node.id)?;
    Ok(facts.iter().all(|f| f.datum_type == f32::datum_type()).then_some(facts))
}

/// Whether `node` is tract's unary `O`, with no output type of its own (not quantised).
/// The one axis a Reduce of an f32 tensor of concrete shape reduces, and the tensor's rank,
/// or None (what the column and row reductions take).
fn reduced_f32_axis(model: &TypedModel, node: &TypedNode, op: &Reduce) -> TractResult<Option<(usize, usize)>> {
    let fact = model.outlet_fact(node.inputs[0])?;
    let Some(rank) = fact.shape.as_concrete().map(|s| s.len()) else { return Ok(None) };
    let &[axis] = op.axes.as_slice() else { return Ok(None) };
    Ok((fact.datum_type == f32::datum_type() && axis < rank).then_some((axis, rank)))
}

fn is_unary<O: ElementWiseMiniOp>(node: &TypedNode) -> bool {
    node.op_as::<ElementWiseOp>().is_some_and(|e| e.0.is::<O>() && e.1.is_none())
}

/// Whether `node` is tract's binary `O`, with no output type of its own (not quantised).
fn is_binary<O: BinMiniOp>(node: &TypedNode) -> bool {
    node.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<O>() && b.1.is_none())
}

/// The node that alone reads `node` and is max(x, 0) (ONNX's Relu as tract declutters it: a
/// Max with a constant zero), with an output of `node`'s shape.
fn relu_after<'m>(model: &'m TypedModel, node: &TypedNode) -> TractResult<Option<&'m TypedNode>> {
    let Some(next) = sole_consumer(model, node) else { return Ok(None) };
    if !is_binary::<Max>(next) {
        return Ok(None);
    }
    let x = OutletId::new(node.id, 0);
    let Some(&other) = next.inputs.iter().find(|&&i| i != x) else { return Ok(None) };
    let zero = model.outlet_fact(other)?.konst.as_ref().is_some_and(|k| {
        k.datum_type() == f32::datum_type()
            && k.len() == 1
            && k.try_as_plain_ram().ok().and_then(|k| k.as_slice::<f32>().ok().map(|v| v[0] == 0.0)) == Some(true)
    });
    let same_shape = model.outlet_fact(OutletId::new(next.id, 0))?.shape == model.outlet_fact(x)?.shape;
    Ok((zero && same_shape).then_some(next))
}

/// The node that alone reads `node`'s single output, which is not a model output.
fn sole_consumer<'m>(model: &'m TypedModel, node: &TypedNode) -> Option<&'m TypedNode> {
    if node.outputs.len() != 1 || model.outputs.contains(&OutletId::new(node.id, 0)) {
        return None;
    }
    match node.outputs[0].successors.as_slice() {
        [only] => Some(model.node(only.node)),
        _ => None,
    }
}

/// A patch that wires `kernel`, named `name`, to the outlets `inputs` of `model` and puts its
/// outputs in place of `replaced`, one for one (a kernel that takes in several of tract's
/// nodes); and the kernel's outputs, for a rule that wires more.
fn fused_patch(
    model: &TypedModel,
    name: String,
    kernel: impl Into<Box<dyn TypedOp>>,
    inputs: &[OutletId],
    replaced: &[OutletId],
) -> TractResult<(TypedModelPatch, TVec<OutletId>)> {
    let mut patch = TypedModelPatch::default();
    let taps = inputs.iter().map(|&outlet| patch.tap_model(model, outlet)).collect::<TractResult<TVec<_>>>()?;
    let outputs = patch.wire_node(name, kernel, &taps)?;
    for (&old, &new) in replaced.iter().zip(&outputs) {
        patch.shunt_outside(model, old, new)?;
    }
    Ok((patch, outputs))
}

/// A tensor as [outer, rows, columns] (the axes before one axis, that axis, the axes after
/// it) in tasks of a strip of up to `width` columns of one outer index, read row by row: the
/// reductions over an axis that is not the last, each row of a strip one vectorisable loop.
#[derive(Debug, Clone, Copy)]
struct ColumnStrips {
    outer: usize,
    rows: usize,
    columns: usize,
    width: usize,
}

impl ColumnStrips {
    fn new(shape: &[usize], axis: usize, width: usize) -> Self {
        let (outer, columns) = (shape[..axis].iter().product(), shape[axis + 1..].iter().product());
        Self { outer, rows: shape[axis], columns, width: width.max(1) }
    }

    fn tasks(&self) -> usize {
        self.outer * self.columns.div_ceil(self.width)
    }

    /// `task`'s outer index and first column.
    fn place(&self, task: usize) -> (usize, usize) {
        let per_outer = self.columns.div_ceil(self.width);
        (task / per_outer, task % per_outer * self.width)
    }

    /// The columns of `task`'s strip.
    fn strip_columns(&self, task: usize) -> usize {
        self.width.min(self.columns - self.place(task).1)
    }

    /// Where `task`'s strip of row `r` starts in the tensor.
    fn start(&self, task: usize, r: usize) -> usize {
        let (o, first) = self.place(task);
        (o * self.rows + r) * self.columns + first
    }

    /// `task`'s strip of row `r` of `x`.
    fn row<'x>(&self, x: &'x [f32], task: usize, r: usize) -> &'x [f32] {
        &x[self.start(task, r)..][..self.strip_columns(task)]
    }

    /// Runs `reduce(task, part)` for every strip on tract's pool, `part` the strip's columns
    /// of `reduced` (the tensor with the rows reduced to one, [outer, columns]).
    fn for_each_reduced<T: Send>(&self, reduced: &mut [T], reduce: impl Fn(usize, &mut [T]) + Sync + Send) {
        // The reduced tensor's chunks are the strips, in the same order.
        let parts = reduced.chunks_mut(self.columns).flat_map(|outer| outer.chunks_mut(self.width)).enumerate();
        for_each_task(parts, |(task, part)| reduce(task, part));
    }
}

/// Asserts that a plan with our kernels and tract's own give the same outputs: the same shapes,
/// every f32 value within `tolerance` (a NaN only where the other is NaN too).
#[cfg(test)]
fn assert_outputs_agree(ours: &[TValue], tracts: &[TValue], tolerance: f32, case: &str) {
    assert_eq!(ours.len(), tracts.len(), "{case}: outputs");
    for (a, b) in ours.iter().zip(tracts) {
        assert_eq!(a.shape(), b.shape(), "{case}");
        let (a, b) = (a.try_as_plain_ram().unwrap(), b.try_as_plain_ram().unwrap());
        let (a, b) = (a.as_slice::<f32>().unwrap(), b.as_slice::<f32>().unwrap());
        let far = |i: &usize| (a[*i] - b[*i]).abs() > tolerance || a[*i].is_nan() != b[*i].is_nan();
        if let Some(i) = (0..a.len()).find(far) {
            panic!("{case}: at {i}, {} against {}", a[i], b[i]);
        }
    }
}

/// Runs `task` on each of `tasks` on tract's pool (in order on this thread when the pool has
/// one thread or there is none), stopping at the first error.
fn try_for_each_task<T: Send>(
    tasks: impl Iterator<Item = T> + Send,
    task: impl Fn(T) -> TractResult<()> + Sync + Send,
) -> TractResult<()> {
    on_tract_pool(|threads| {
        use rayon::prelude::*;
        if threads > 1 {
            tasks.collect::<Vec<_>>().into_par_iter().try_for_each(task)
        } else {
            tasks.into_iter().try_for_each(task)
        }
    })
}

/// `try_for_each_task` for tasks that cannot fail.
fn for_each_task<T: Send>(tasks: impl Iterator<Item = T> + Send, task: impl Fn(T) + Sync + Send) {
    try_for_each_task(tasks, |t| {
        task(t);
        Ok(())
    })
    .expect("the tasks return no errors")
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
