//! `Pointwise`: an EinSum that multiplies the channels of every position of a run-time
//! tensor by a constant weight matrix, `[p…, k, s…] · W[o, k] → [p…, o, s…]`: the 1×1
//! convolutions of the backbones (`p` the batch, `s` the pixels) and the matcher's linear
//! layers (`p` the keypoints, no `s`). tract packs the run-time operand of such a product on
//! every call (for a 1×1 convolution at full resolution that packing costs more than the
//! product). Here both common layouts go to `man_simd::multiply`: a channel-major image by
//! strips of pixels, each packed once for all the output channels (from the parts of a Concat
//! that only the product reads, where they lie), and a point-major one with Wᵀ packed once
//! when the plan is built; the mixed layouts go to faer's GEMM. A constant bias added to the
//! product (a convolution's, which tract's declutter leaves as an Add after the EinSum, and
//! which it then adds plane by plane) is taken in. It runs on tract's own thread pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Slice, TypedConcat};
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::Add;

use super::conv::PlainConv;
use super::normalize::L2Normalize;
use super::{for_each_task, fused_patch, is_binary, on_tract_pool, relu_after, sole_consumer, Prepared};

/// Per batch element b: `Y_b [s, o] = X_b [s, k] · Wᵀ`, the matrices read with their strides
/// (`[s, k]` of the input and `[s, o]` of the output: (K, 1) for a point-major tensor, (1, S)
/// for a channel-major one), the weights `[o, k]` or, `transposed`, `[k, o]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Pointwise {
    /// S, K, O (the batch follows from the output's shape).
    sizes: [usize; 3],
    input_strides: [isize; 2],
    output_strides: [isize; 2],
    transposed: bool,
    output_shape: TVec<usize>,
    /// A last input: O values (or one) added to every position's output.
    biased: bool,
    /// The channels of each input before the weights: x is their concatenation along k (a
    /// Concat taken in, channel-major only), or the one input (`[K]`).
    parts: TVec<usize>,
    /// Channel-major only: the first output channels normalised over the channels (an
    /// `L2Normalize` taken in) as an output of their own, the rest (if any) as a second.
    normalized: Option<Normalized>,
    /// Point-major only: Wᵀ packed when the plan is built, the weights then no input.
    packed: Option<PackedWeights>,
    /// Point-major only, what follows the product and its bias, in this order: a ReLU, and a
    /// residual added (a last input, of the output's shape).
    rectified: bool,
    residual: bool,
}

/// Wᵀ [k, o] as `man_simd::multiply` reads it, packed once: packing it on every call was a
/// measurable share of the GNN's products, on one thread while the other waited.
type PackedWeights = Prepared<man_simd::Panels>;

impl PackedWeights {
    fn new(weights: &[f32], [_, k, o]: [usize; 3], transposed: bool) -> Self {
        let mut panels = man_simd::Panels::default();
        let strides = if transposed { [o, 1] } else { [1, k] };
        panels.pack(man_simd::Strided { data: weights, strides, shape: [k, o] });
        Prepared(Arc::new(panels))
    }
}

impl std::fmt::Debug for PackedWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "Wᵀ [{}, {}] packed", self.0.depth(), self.0.columns())
    }
}

/// The output channels 0..`channels` (along output axis `axis`), each pixel's divided by the
/// larger of their norm and ε (`epsilon`'s bits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Normalized {
    axis: usize,
    channels: usize,
    epsilon: u32,
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &EinSum,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(facts) = super::f32_product_facts(model, node, op)? else { return Ok(None) };
    if facts[0].konst.is_some() || facts[1].konst.is_none() {
        return Ok(None);
    }
    let (Some(input), Some(weights)) = (facts[0].shape.as_concrete(), facts[1].shape.as_concrete()) else {
        return Ok(None);
    };
    let Some(kernel) = Pointwise::from_axes(op, input, weights) else { return Ok(None) };
    let konst = facts[1].konst.as_ref().expect("constant weights");
    let mut kernel = kernel.packing(konst.try_as_plain_ram()?.as_slice::<f32>()?);
    let mut inputs: TVec<OutletId> = node.inputs[..1 + kernel.takes_weights() as usize].into();
    let Some((add, bias)) = bias_added(model, node, op, &kernel.output_shape)? else {
        let name = node.name.clone();
        return Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(node.id, 0)])?.0));
    };
    kernel.biased = true;
    inputs.push(bias);
    let name = format!("{}.biased", node.name);
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(add.id, 0)])?.0))
}

/// A 1×1 convolution (stride 1, unpadded, one group, NCHW, f32, with its bias) as the
/// channel-major product it is, taken before tract's declutter: declutter turns it into an
/// EinSum and, when its input is a Concat or its output is sliced (ALIKE's dense head: four
/// parts in, the descriptors and the score out), splits it into a product per part and
/// slice and adds them up (8 products and their sums written at full resolution instead of
/// one). Plans built per shape only (the shapes must be concrete).
pub fn conv_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Conv,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(PlainConv { input, filters }) = PlainConv::of(model, node, op)? else { return Ok(None) };
    let [n, c_in, h, w] = input;
    let output = [n, filters[0], h, w];
    let unpadded = model.outlet_fact(OutletId::new(node.id, 0))?.shape.as_concrete() == Some(&output[..]);
    if filters[2] * filters[3] != 1 || !unpadded || model.outlet_fact(node.inputs[1])?.konst.is_none() {
        return Ok(None);
    }
    let s = h * w;
    let kernel = Pointwise {
        sizes: [s, c_in, filters[0]],
        input_strides: [1, s as isize],
        output_strides: [1, s as isize],
        transposed: false,
        output_shape: output.into(),
        biased: true,
        parts: tvec![c_in],
        normalized: None,
        packed: None,
        rectified: false,
        residual: false,
    };
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?))
}

/// A channel-major product whose input is a Concat along k read by it alone takes the
/// Concat's inputs instead: each strip of pixels is packed from the parts where they lie, and
/// the concatenation is never written (ALIKE's dense head: 128 channels at full resolution,
/// four parts).
pub fn concat_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Pointwise,
) -> TractResult<Option<TypedModelPatch>> {
    let concat = model.node(node.inputs[0].node);
    let Some(axis) = concat.op_as::<TypedConcat>().map(|c| c.axis) else { return Ok(None) };
    if !op.channel_major() || op.parts.len() != 1 || sole_consumer(model, concat).map(|n| n.id) != Some(node.id) {
        return Ok(None);
    }
    let (s, batch) = (op.sizes[0], op.batch());
    let facts = model.node_input_facts(concat.id)?;
    let mut parts = tvec![];
    for fact in &facts {
        let Some(shape) = fact.shape.as_concrete().filter(|_| fact.datum_type == f32::datum_type()) else {
            return Ok(None);
        };
        // Along k: the batch before the axis, the pixels after it.
        if shape[..axis].iter().product::<usize>() != batch || shape[axis + 1..].iter().product::<usize>() != s {
            return Ok(None);
        }
        parts.push(shape[axis]);
    }
    let kernel = Pointwise { parts, ..op.clone() };
    let inputs: TVec<OutletId> = concat.inputs.iter().chain(&node.inputs[1..]).copied().collect();
    let name = format!("{}.of-concat", node.name);
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(node.id, 0)])?.0))
}

/// A channel-major product whose output channels 0..d are normalised over the channels by
/// an `L2Normalize`, and whose other channels (if any) are one Slice, nothing else reading
/// it, normalises them itself: each strip of pixels while it is still in cache, and writes
/// the normalised channels and the rest as two outputs (ALIKE's head: the descriptors and the
/// score; VGG's descriptor head) instead of the whole product, read again.
pub fn normalized_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &L2Normalize,
) -> TractResult<Option<TypedModelPatch>> {
    let producer = model.node(node.inputs[0].node);
    let Some(product) = producer.op_as::<Pointwise>() else { return Ok(None) };
    let (axis, (first, d), epsilon) = op.rows();
    let [s, _, o] = product.sizes;
    let shape = &product.output_shape;
    let along_o = axis < shape.len() && shape[axis] == o && shape[axis + 1..].iter().product::<usize>() == s;
    let product_out = OutletId::new(producer.id, 0);
    if !product.channel_major()
        || product.normalized.is_some()
        || !along_o
        || first != 0
        || model.outputs.contains(&product_out)
    {
        return Ok(None);
    }
    // The readers: the normalisation, and the Slice of the rest.
    let mut rest = None;
    for reader in &producer.outputs[0].successors {
        let reader = model.node(reader.node);
        let is_rest = reader.op_as::<Slice>().is_some_and(|slice| {
            slice.axis == axis && slice.start.to_usize().ok() == Some(d) && slice.end.to_usize().ok() == Some(o)
        });
        match (reader.id == node.id, is_rest && rest.is_none()) {
            (true, _) => {}
            (false, true) => rest = Some(reader),
            (false, false) => return Ok(None),
        }
    }
    if rest.is_none() != (d == o) {
        return Ok(None);
    }
    let normalized = Some(Normalized { axis, channels: d, epsilon: epsilon.to_bits() });
    let kernel = Pointwise { normalized, ..product.clone() };
    let replaced: TVec<OutletId> = [node].into_iter().chain(rest).map(|n| OutletId::new(n.id, 0)).collect();
    let name = format!("{}.normalized", producer.name);
    Ok(Some(fused_patch(model, name, kernel, &producer.inputs, &replaced)?.0))
}

/// What follows a point-major product, taken in one at a time (each a pass over the output
/// of its own, in the GNN's MLPs): the product of the other part of a concatenation (tract's
/// declutter splits `W · [x; message]` into two products and their sum), a constant bias
/// along o, a ReLU, and a residual added.
pub fn epilogue_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Pointwise,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(next) = sole_consumer(model, node) else { return Ok(None) };
    let product = OutletId::new(node.id, 0);
    let same_output = model.outlet_fact(OutletId::new(next.id, 0))?.shape.as_concrete() == Some(&op.output_shape[..]);
    let Some(packed) = op.packed.as_ref().filter(|_| !op.residual && same_output) else { return Ok(None) };
    let inputs = op.roles(&node.inputs);
    if relu_after(model, node)?.is_some() {
        let kernel = Pointwise { rectified: true, ..op.clone() };
        let name = format!("{}.relu", node.name);
        return Ok(Some(fused_patch(model, name, kernel, &node.inputs, &[OutletId::new(next.id, 0)])?.0));
    }
    let Some(&other) = next.inputs.iter().find(|&&i| i != product).filter(|_| is_binary::<Add>(next)) else {
        return Ok(None);
    };
    let name = format!("{}.{}", node.name, next.name.rsplit('/').next().unwrap_or_default());
    let fact = model.outlet_fact(other)?;
    let (kernel, inputs): (Pointwise, TVec<OutletId>) =
        if let Some((theirs, their_node, their_packed)) = summed_product(model, next, other, op) {
            // W_a · x_a + W_b · x_b = [W_a W_b] · [x_a; x_b].
            let their_inputs = theirs.roles(&their_node.inputs);
            let k = op.sizes[1] + theirs.sizes[1];
            let kernel = Pointwise {
                sizes: [op.sizes[0], k, op.sizes[2]],
                input_strides: [k as isize, 1],
                parts: op.parts.iter().chain(&theirs.parts).copied().collect(),
                packed: Some(Prepared(Arc::new(man_simd::Panels::stacked(&[&packed.0, their_packed])))),
                biased: op.biased || theirs.biased,
                ..op.clone()
            };
            let xs = inputs.xs.iter().chain(their_inputs.xs);
            (kernel, xs.chain(inputs.bias.or(their_inputs.bias)).copied().collect())
        } else if fact.konst.is_some() {
            if op.biased || op.rectified || !bias_along_last(fact, &op.output_shape) {
                return Ok(None);
            }
            (Pointwise { biased: true, ..op.clone() }, inputs.xs.iter().chain([&other]).copied().collect())
        } else {
            let fits = fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(&op.output_shape[..]);
            if !fits {
                return Ok(None);
            }
            (Pointwise { residual: true, ..op.clone() }, node.inputs.iter().chain([&other]).copied().collect())
        };
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(next.id, 0)])?.0))
}

/// The other product of a sum `next` of two point-major products that `next` alone reads,
/// if `other` is one that can be summed with `op` in one product: of the same points and
/// outputs, neither followed by anything yet, at most one biased; with its packed weights.
fn summed_product<'m>(
    model: &'m TypedModel,
    next: &TypedNode,
    other: OutletId,
    op: &Pointwise,
) -> Option<(&'m Pointwise, &'m TypedNode, &'m man_simd::Panels)> {
    let their_node = model.node(other.node);
    let theirs = their_node.op_as::<Pointwise>()?;
    let alone = sole_consumer(model, their_node).map(|n| n.id) == Some(next.id);
    let fits = [theirs.sizes[0], theirs.sizes[2]] == [op.sizes[0], op.sizes[2]]
        && theirs.output_shape == op.output_shape
        && !(theirs.rectified || theirs.residual || op.rectified || (theirs.biased && op.biased));
    let packed = theirs.packed.as_ref().filter(|_| alone && fits)?;
    Some((theirs, their_node, &packed.0))
}

/// Whether a fact is a constant f32 bias along the last axis of `output`: O values or one,
/// its other axes 1.
fn bias_along_last(fact: &TypedFact, output: &[usize]) -> bool {
    let Some(shape) = fact.shape.as_concrete() else { return false };
    let o = output.last().copied().unwrap_or(1);
    let along =
        shape.len() <= output.len() && shape.iter().rev().enumerate().all(|(i, &n)| n == 1 || (i == 0 && n == o));
    fact.datum_type == f32::datum_type() && along
}

/// The Add that alone reads the product and adds a constant bias along o to it (of O values
/// or one, the rest of its axes 1), and the bias's outlet.
fn bias_added<'m>(
    model: &'m TypedModel,
    node: &TypedNode,
    op: &EinSum,
    output: &[usize],
) -> TractResult<Option<(&'m TypedNode, OutletId)>> {
    let Some(add) = sole_consumer(model, node) else { return Ok(None) };
    if !is_binary::<Add>(add) {
        return Ok(None);
    }
    let product = OutletId::new(node.id, 0);
    let Some(&bias) = add.inputs.iter().find(|&&i| i != product) else { return Ok(None) };
    let fact = model.outlet_fact(bias)?;
    let o_axis = op.axes.iter_all_axes().find(|a| a.inputs[0].is_empty() && a.inputs[1].len() == 1);
    let o_axis = o_axis.and_then(|a| a.outputs[0].first().copied());
    let along_o = |shape: &[usize]| {
        shape.len() == output.len()
            && shape.iter().enumerate().all(|(i, &n)| n == 1 || (Some(i) == o_axis && n == output[i]))
    };
    let same_output = model.outlet_fact(OutletId::new(add.id, 0))?.shape.as_concrete() == Some(output);
    let bias_shape = fact.shape.as_concrete().map(|s| s.to_vec());
    let fits = fact.konst.is_some() && fact.datum_type == f32::datum_type() && bias_shape.is_some_and(|s| along_o(&s));
    Ok((fits && same_output).then_some((add, bias)))
}

/// What an EinSum axis is to the product.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Role {
    /// In the input and the output.
    Free(char),
    /// Summed: in the input and the weights.
    K,
    /// In the weights and the output.
    O,
}

impl Pointwise {
    /// Whether the input and the output are both channel-major (the one layout that takes a
    /// Concat or a normalisation in).
    fn channel_major(&self) -> bool {
        !point_major(self.input_strides) && !point_major(self.output_strides)
    }

    /// The kernel for an EinSum of this form, if it is one: one axis k in the input and the
    /// weights only, one axis o in the weights and the output only, the other axes in the
    /// input and the output in the same order (or of size 1 and in one of them only). Unless
    /// k and o are both last, the free axes before both are the batch; the rest, the
    /// matrices' s, must lie on one side of k in the input and on one side of o in the output,
    /// so that each is one stride.
    fn from_axes(op: &EinSum, input: &[usize], weights: &[usize]) -> Option<Self> {
        let rank = op.axes.rank(InOut::Out(0));
        let (mut input_order, mut output_order) = (vec![None; input.len()], vec![None; rank]);
        let mut output_shape: TVec<usize> = tvec![1; rank];
        // The summed axes (their places in the input and in the weights) and o's place in the
        // weights.
        let (mut summed, mut o_in_weights) = (Vec::new(), None);
        for axis in op.axes.iter_all_axes() {
            let (x, w, y) = (&axis.inputs[0], &axis.inputs[1], &axis.outputs[0]);
            match (x.len(), w.len(), y.len()) {
                (1, 1, 0) => {
                    input_order[x[0]] = Some(Role::K);
                    summed.push((x[0], w[0]));
                }
                (0, 1, 1) => {
                    output_order[y[0]] = Some(Role::O);
                    output_shape[y[0]] = weights[w[0]];
                    o_in_weights = Some(w[0]);
                }
                (1, 0, 1) => {
                    input_order[x[0]] = Some(Role::Free(axis.repr));
                    output_order[y[0]] = Some(Role::Free(axis.repr));
                    output_shape[y[0]] = input[x[0]];
                }
                (1, 0, 0) if input[x[0]] == 1 => {}
                (0, 0, 1) => {}
                _ => return None,
            }
        }
        // Several summed axes are one k when they lie side by side, in the same order, in the
        // input and in the weights, o before or after them all (tract folds the message's
        // head split, [h, d, points], into the product that follows it).
        if summed.is_empty() {
            return None;
        }
        // In the input's order, each next one right after the last in both tensors.
        summed.sort();
        let side_by_side = summed.windows(2).all(|p| p[1] == (p[0].0 + 1, p[0].1 + 1));
        let o_in_weights = o_in_weights.unwrap_or(weights.len() - 1);
        let transposed = o_in_weights != 0;
        if !side_by_side || weights.len() != summed.len() + 1 || summed[0].1 != usize::from(!transposed) {
            return None;
        }
        // Size-1 axes count for nothing; what is left of either side, in order, the summed
        // axes as one.
        let sized = |order: Vec<Option<Role>>, shape: &[usize]| -> Vec<(Role, usize)> {
            let mut side: Vec<(Role, usize)> = Vec::new();
            for (role, n) in order.into_iter().zip(shape).filter_map(|(role, &n)| role.map(|r| (r, n))) {
                match side.last_mut() {
                    Some((Role::K, k)) if role == Role::K => *k *= n,
                    _ => side.push((role, n)),
                }
            }
            side.retain(|&(_, n)| n > 1);
            side
        };
        let (x, y) = (sized(input_order, input), sized(output_order, &output_shape));
        let free = |side: &[(Role, usize)]| {
            side.iter().filter(|(r, _)| matches!(r, Role::Free(_))).copied().collect::<Vec<_>>()
        };
        if free(&x) != free(&y) || x.iter().filter(|(r, _)| *r == Role::K).count() > 1 {
            return None;
        }
        let position = |side: &[(Role, usize)], role: Role| side.iter().position(|(r, _)| *r == role);
        // k or o of size 1 is absent from its side: then it may stand anywhere, say last.
        let (at_k, at_o) = (position(&x, Role::K).unwrap_or(x.len()), position(&y, Role::O).unwrap_or(y.len()));
        // Point-major on both sides, every free axis is s (one product); otherwise the free
        // axes before both k and o are the batch.
        let last = |side: &[(Role, usize)], at: usize| at + 1 >= side.len();
        let batch_axes = if last(&x, at_k) && last(&y, at_o) { 0 } else { at_k.min(at_o) };
        let batch: usize = x[..batch_axes].iter().map(|(_, n)| n).product();
        let rest = |side: &[(Role, usize)], at: usize| -> Option<(usize, bool)> {
            // The free axes after the batch: before the summed (or produced) axis, or after it.
            let (before, after) = (&side[batch_axes..at.min(side.len())], side.get(at + 1..).unwrap_or(&[]));
            let size = |axes: &[(Role, usize)]| axes.iter().map(|(_, n)| n).product::<usize>();
            match (before.is_empty(), after.is_empty()) {
                (_, true) => Some((size(before), true)),
                (true, false) => Some((size(after), false)),
                (false, false) => None,
            }
        };
        let ((s, point_major_in), (s_out, point_major_out)) = (rest(&x, at_k)?, rest(&y, at_o)?);
        let (k, o) = (summed.iter().map(|s| weights[s.1]).product::<usize>(), weights[o_in_weights]);
        if s != s_out || k != input.iter().product::<usize>() / (batch * s) {
            return None;
        }
        let strides = |point_major: bool, width: usize| {
            if point_major {
                [width as isize, 1]
            } else {
                [1, s as isize]
            }
        };
        Some(Self {
            sizes: [s, k, o],
            input_strides: strides(point_major_in, k),
            output_strides: strides(point_major_out, o),
            transposed,
            output_shape,
            biased: false,
            parts: tvec![k],
            normalized: None,
            packed: None,
            rectified: false,
            residual: false,
        })
    }

    /// A product with a point-major output packs Wᵀ now, once for every run (the weights are
    /// then no longer an input); the other forms are left as they are.
    fn packing(self, weights: &[f32]) -> Self {
        if !self.by_points() {
            return self;
        }
        Self { packed: Some(PackedWeights::new(weights, self.sizes, self.transposed)), ..self }
    }

    /// Whether `multiply_points` does this product: a point-major output, from a point-major
    /// input or a channel-major one of one batch element (the GNN's projections of the
    /// channel-major descriptors).
    fn by_points(&self) -> bool {
        point_major(self.output_strides) && (point_major(self.input_strides) || self.batch() == 1)
    }

    /// The batch elements: the output's elements over each one's S × O.
    fn batch(&self) -> usize {
        let [s, _, o] = self.sizes;
        self.output_shape.iter().product::<usize>() / (s * o).max(1)
    }

    /// Whether the weights are an input (not packed into the op).
    fn takes_weights(&self) -> bool {
        self.packed.is_none()
    }

    /// The op's inputs (or its node's input outlets) by role.
    fn roles<'i, T>(&self, inputs: &'i [T]) -> Roles<'i, T> {
        let (xs, mut rest) = inputs.split_at(self.parts.len().min(inputs.len()));
        let mut next = |present: bool| {
            let (first, tail) = rest.split_first().filter(|_| present)?;
            rest = tail;
            Some(first)
        };
        Roles { xs, weights: next(self.takes_weights()), bias: next(self.biased), residual: next(self.residual) }
    }
}

/// A Pointwise's inputs: x's parts, the weights (unless packed), the bias, the residual.
struct Roles<'i, T> {
    xs: &'i [T],
    weights: Option<&'i T>,
    bias: Option<&'i T>,
    residual: Option<&'i T>,
}

named_op!(Pointwise, "FaerPointwise");

impl EvalOp for Pointwise {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let roles = self.roles(&inputs);
        let xs: TVec<&Tensor> = roles.xs.iter().map(|x| &**x).collect();
        let [weights, bias, residual] = [roles.weights, roles.bias, roles.residual].map(|t| t.map(|t| &**t));
        let outputs = self.multiply(&xs, weights, bias, residual)?;
        Ok(outputs.into_iter().map(|t| t.into_tvalue()).collect())
    }
}

impl Pointwise {
    /// The product of `inputs` (the parts of x) and the weights: an input unless packed into
    /// the op.
    fn multiply(
        &self,
        inputs: &[&Tensor],
        weights: Option<&Tensor>,
        bias: Option<&Tensor>,
        residual: Option<&Tensor>,
    ) -> TractResult<TVec<Tensor>> {
        let [s, k, o] = self.sizes;
        let plain = inputs.iter().map(|x| x.try_as_plain_ram()).collect::<TractResult<TVec<_>>>()?;
        let xs = plain.iter().map(|x| x.as_slice::<f32>()).collect::<TractResult<TVec<_>>>()?;
        let batch = self.batch();
        let sized = xs.len() == self.parts.len() && xs.iter().zip(&self.parts).all(|(x, &c)| x.len() == batch * s * c);
        let shapes = || inputs.iter().map(|x| x.shape()).collect::<Vec<_>>();
        ensure!(sized, "FaerPointwise: inputs {:?} for {:?}", shapes(), self.sizes);
        let (weights, packed) = match (weights, &self.packed) {
            (None, Some(packed)) => return Ok(tvec![self.multiply_points(&xs, &packed.0, bias, residual)?]),
            (Some(weights), None) => (weights, weights.try_as_plain_ram()?),
            _ => bail!("FaerPointwise: weights both packed and given, or neither"),
        };
        let w = packed.as_slice::<f32>()?;
        ensure!(w.len() == k * o, "FaerPointwise: inputs {:?} and weights {:?}", shapes(), weights.shape());
        match (point_major(self.input_strides), point_major(self.output_strides), &xs[..]) {
            (false, false, _) => return self.multiply_planes(&xs, w, bias),
            // A product that was not packed when the plan was built (a 1×1 convolution of one
            // pixel, taken as channel-major before declutter): packed now.
            (_, true, &[_]) if self.by_points() => {
                let packed = PackedWeights::new(w, self.sizes, self.transposed);
                return Ok(tvec![self.multiply_points(&xs, &packed.0, bias, residual)?]);
            }
            (_, _, &[_]) => {}
            _ => bail!("FaerPointwise: a concatenation in for a product that is not channel-major"),
        }
        let x = xs[0];
        // Wᵀ [k, o].
        let w = if self.transposed {
            faer::MatRef::from_row_major_slice(w, k, o)
        } else {
            faer::MatRef::from_row_major_slice(w, o, k).transpose()
        };
        // SAFETY: every element is written below: by the bias, or by the products
        // (Accum::Replace).
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape)? };
        let mut y = out.try_as_plain_ram_mut()?;
        let y = y.as_slice_mut::<f32>()?;
        let ([xs, xk], [ys, yo]) = (self.input_strides, self.output_strides);
        let accumulate = match bias {
            None => faer::Accum::Replace,
            Some(bias) => {
                let bias = bias.try_as_plain_ram()?;
                let bias = bias_values(Some(&bias), o)?.expect("a bias");
                let of = |j: usize| bias[if bias.len() == 1 { 0 } else { j }];
                for y in y.chunks_exact_mut(s * o) {
                    if yo == 1 {
                        // Point-major: each point's row of o is the bias.
                        for row in y.chunks_exact_mut(o) {
                            row.iter_mut().enumerate().for_each(|(j, v)| *v = of(j));
                        }
                    } else {
                        // Channel-major: output channel j's plane is its bias.
                        y.chunks_exact_mut(s).enumerate().for_each(|(j, plane)| plane.fill(of(j)));
                    }
                }
                faer::Accum::Add
            }
        };
        on_tract_pool(|threads| {
            let par = if threads > 1 { faer::Par::rayon(threads) } else { faer::Par::Seq };
            for (x, y) in x.chunks_exact(s * k).zip(y.chunks_exact_mut(s * o)) {
                // SAFETY: both views lie inside their batch element's slice (strides of a
                // contiguous [s, k] or [k, s], and [s, o] or [o, s]).
                let (x, y) = unsafe {
                    (
                        faer::MatRef::<f32>::from_raw_parts(x.as_ptr(), s, k, xs, xk),
                        faer::MatMut::<f32>::from_raw_parts_mut(y.as_mut_ptr(), s, o, ys, yo),
                    )
                };
                faer::linalg::matmul::matmul(y, accumulate, x, w, 1.0, par);
            }
        });
        Ok(tvec![out])
    }
}

impl Pointwise {
    /// The channel-major product (a 1×1 convolution), Y [o, s] = W [o, k] · X [k, s] + bias,
    /// by `man_simd::multiply` on strips of pixels, each packed once for all the output
    /// channels: faer's GEMM was slower on them, the narrow ones (16 → 32 channels) most.
    fn multiply_planes(&self, xs: &[&[f32]], w: &[f32], bias: Option<&Tensor>) -> TractResult<TVec<Tensor>> {
        let [s, k, o] = self.sizes;
        let w = man_simd::Strided { data: w, strides: if self.transposed { [1, o] } else { [k, 1] }, shape: [o, k] };
        let bias = bias.map(|b| b.try_as_plain_ram()).transpose()?;
        let bias = bias_values(bias.as_ref(), o)?;
        let batch = self.batch();
        // The output channels of each output: all, or the normalised ones and the rest.
        let d = self.normalized.map_or(o, |n| n.channels);
        let channels: TVec<std::ops::Range<usize>> = [0..d, d..o].into_iter().filter(|r| !r.is_empty()).collect();
        let shapes = self.output_shapes();
        // SAFETY: every element is written below, each pixel column by the task holding it.
        let mut outs = shapes
            .iter()
            .map(|shape| unsafe { Tensor::uninitialized::<f32>(shape) })
            .collect::<TractResult<TVec<_>>>()?;
        // Pixels per task: their k planes' columns, packed, fill at most about 128 KB, so that
        // they stay in cache while every group of output channels reads them; and at least 8
        // tasks.
        let strip = (32 * 1024 / k.max(1)).min(s.div_ceil(8)).clamp(16, 2048).div_ceil(16) * 16;
        let strips = s.div_ceil(strip);
        // Addresses, not pointers, so the tasks can go to tract's pool (Send).
        let ys = outs
            .iter_mut()
            .map(|out| Ok(out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize))
            .collect::<TractResult<TVec<usize>>>()?;
        for_each_task(0..batch * strips, |task| {
            let (b, first) = (task / strips, task % strips * strip);
            let columns = strip.min(s - first);
            let mut pixels = man_simd::Panels::default();
            let parts: TVec<man_simd::Strided> = xs
                .iter()
                .zip(&self.parts)
                .map(|(x, &c)| man_simd::Strided {
                    data: &x[b * s * c + first..],
                    strides: [s, 1],
                    shape: [c, columns],
                })
                .collect();
            pixels.pack_stacked(&parts);
            for (range, &y) in channels.iter().zip(&ys) {
                let rows =
                    man_simd::Strided { data: &w.data[range.start * w.strides[0]..], shape: [range.len(), k], ..w };
                let bias = bias.map_or(man_simd::Bias::None, |values| {
                    man_simd::Bias::Rows(if values.len() == 1 { values } else { &values[range.clone()] })
                });
                // SAFETY: columns first.. of this batch element's planes of this output:
                // inside it, and written by this task only.
                let y = unsafe { (y as *mut f32).add((b * range.len()) * s + first) };
                unsafe { man_simd::multiply(rows, &pixels, bias, y, [s, 1]) };
            }
            if let Some(n) = self.normalized {
                // SAFETY: as above, the normalised output's planes, still in cache.
                let y = unsafe { (ys[0] as *mut f32).add(b * d * s + first) };
                unsafe { super::normalize::normalize_columns(y, [d, columns], s, f32::from_bits(n.epsilon)) };
            }
        });
        Ok(outs)
    }

    /// The output shapes: one, or the normalised channels' and the rest's.
    fn output_shapes(&self) -> TVec<TVec<usize>> {
        let Some(n) = self.normalized else { return tvec![self.output_shape.clone()] };
        let o = self.sizes[2];
        let with = |channels: usize| {
            let mut shape = self.output_shape.clone();
            shape[n.axis] = channels;
            shape
        };
        [n.channels, o - n.channels].into_iter().filter(|&c| c > 0).map(with).collect()
    }

    /// The point-major product (a linear layer), Y [s, o] = X [s, k] · Wᵀ + bias, X given as
    /// its parts along k (each point-major, or channel-major for one batch element), by
    /// `man_simd::multiply_parts` with Wᵀ packed and the points split over the pool; then
    /// the ReLU and the residual, each task's rows while they are in cache.
    fn multiply_points(
        &self,
        xs: &[&[f32]],
        weights: &man_simd::Panels,
        bias: Option<&Tensor>,
        residual: Option<&Tensor>,
    ) -> TractResult<Tensor> {
        let o = self.sizes[2];
        let bias = bias.map(|b| b.try_as_plain_ram()).transpose()?;
        let bias = bias_values(bias.as_ref(), o)?.map_or(man_simd::Bias::None, man_simd::Bias::Columns);
        let points = self.output_shape.iter().product::<usize>() / o;
        let residual = residual.map(|r| r.try_as_plain_ram()).transpose()?;
        let residual = residual.as_ref().map(|r| r.as_slice::<f32>()).transpose()?;
        ensure!(
            residual.is_none_or(|r| r.len() == points * o) && residual.is_some() == self.residual,
            "FaerPointwise: a residual of {:?} values for {points} × {o}",
            residual.map(|r| r.len())
        );
        // SAFETY: every element is written below, each point's row by the task holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape)? };
        // 8 tasks (fewer for fewer points) of whole tiles of twelve points, as equal as they
        // go: in tasks of 72 points, one thread had 288 of 512 points and the other 224.
        let tiles = points.div_ceil(12);
        let tasks = tiles.clamp(1, 8);
        let start = |task: usize| (task * tiles / tasks * 12).min(points);
        let y = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        for_each_task(0..tasks, |task| {
            let (first, count) = (start(task), start(task + 1) - start(task));
            let parts: TVec<man_simd::Strided> = xs
                .iter()
                .zip(&self.parts)
                .map(|(x, &k)| {
                    let strides = if point_major(self.input_strides) { [k, 1] } else { [1, points] };
                    man_simd::Strided { data: &x[first * strides[0]..], strides, shape: [count, k] }
                })
                .collect();
            // SAFETY: points first..first + count of the output: inside it, and written (and
            // then read) by this task only.
            let y = unsafe {
                let y = (y as *mut f32).add(first * o);
                man_simd::multiply_parts(&parts, weights, bias, y, [o, 1]);
                std::slice::from_raw_parts_mut(y, count * o)
            };
            if self.rectified {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            if let Some(residual) = residual {
                y.iter_mut().zip(&residual[first * o..][..count * o]).for_each(|(v, r)| *v += r);
            }
        });
        Ok(out)
    }
}

/// Whether a product's `[s, k]` or `[s, o]` strides are point-major (k or o contiguous).
fn point_major(strides: [isize; 2]) -> bool {
    strides[1] == 1
}

/// A bias's values, checked against the O outputs it is added to (O values, or one).
fn bias_values<'b>(
    bias: Option<&'b tract_onnx::tract_core::internal::PlainView<'_>>,
    o: usize,
) -> TractResult<Option<&'b [f32]>> {
    let Some(bias) = bias else { return Ok(None) };
    let values = bias.as_slice::<f32>()?;
    ensure!(values.len() == o || values.len() == 1, "FaerPointwise: a bias of {} values for {o}", values.len());
    Ok(Some(values))
}

impl TypedOp for Pointwise {
    as_op!();

    fn output_facts(&self, _: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(self.output_shapes().iter().map(|shape| f32::fact(&**shape)).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::super::assert_outputs_agree;
    use super::*;
    use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};

    fn value(i: usize, salt: usize) -> f32 {
        ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0
    }

    /// The EinSum summed by its definition: every combination of axis values adds
    /// x · w into y.
    fn einsum(op: &EinSum, (x, xs): (&[f32], &[usize]), (w, ws): (&[f32], &[usize]), ys: &[usize]) -> Vec<f32> {
        let axes: Vec<_> = op.axes.iter_all_axes().collect();
        let size = |a: &Axis| a.inputs[0].first().map(|&i| xs[i]).or(a.inputs[1].first().map(|&i| ws[i])).unwrap_or(1);
        let sizes: Vec<usize> = axes.iter().map(|a| size(a)).collect();
        let offset = |positions: &[&TVec<usize>], shape: &[usize], at: &[usize]| -> usize {
            let mut strides = vec![1; shape.len()];
            for i in (0..shape.len().saturating_sub(1)).rev() {
                strides[i] = strides[i + 1] * shape[i + 1];
            }
            positions.iter().zip(at).map(|(p, &v)| p.first().map_or(0, |&i| strides[i] * v)).sum()
        };
        let mut y = vec![0.0; ys.iter().product()];
        for flat in 0..sizes.iter().product() {
            let (mut rest, mut at) = (flat, vec![0; sizes.len()]);
            for (a, &n) in at.iter_mut().zip(&sizes) {
                (*a, rest) = (rest % n, rest / n);
            }
            let [px, pw, py] = [0, 1, 2].map(|t| -> Vec<&TVec<usize>> {
                axes.iter().map(|a| if t < 2 { &a.inputs[t] } else { &a.outputs[0] }).collect()
            });
            y[offset(&py, ys, &at)] += x[offset(&px, xs, &at)] * w[offset(&pw, ws, &at)];
        }
        y
    }

    /// The forms tract's declutter leaves of 1×1 convolutions and linear layers, against the
    /// definition: channel-major in and out (two images, weights transposed, pixels for
    /// several tasks with the last partial, and a batch of one dropped), channel-major in and
    /// point-major out (the transpose folded in), point-major (a size-1 axis in and out, two
    /// free axes as one), a batch before both, and two summed axes side by side (the message's
    /// heads and depth); forms the kernel cannot do in one stride, and summed axes in another
    /// order or around o, refused.
    #[test]
    fn pointwise_is_the_einsum() {
        let cases: [(&str, &[usize], &[usize]); 12] = [
            ("akm,nak->mn", &[4, 3, 7], &[5, 4, 3]),
            ("akm,akn->nm", &[2, 3, 7], &[2, 3, 5]),
            ("NIHW,OI->NOHW", &[2, 3, 5, 7], &[4, 3]),
            ("NIHW,IO->NOHW", &[2, 3, 5, 7], &[3, 4]),
            ("NIHW,OI->NOHW", &[1, 130, 3, 700], &[5, 130]),
            ("IHW,OI->NOHW", &[3, 5, 7], &[4, 3]),
            ("NIHW,OI->HWO", &[1, 6, 5, 3], &[4, 6]),
            ("NIHW,OI->HWO", &[1, 40, 7, 11], &[33, 40]),
            ("amk,nk->mn", &[1, 37, 6], &[5, 6]),
            ("mk,kn->amn", &[37, 6], &[6, 5]),
            ("bks,ok->bso", &[3, 4, 5], &[2, 4]),
            ("bsk,ok->bso", &[3, 5, 4], &[2, 4]),
        ];
        for (expr, xs, ws) in cases {
            let op = EinSum::new(expr.parse().unwrap(), f32::datum_type());
            let x: Vec<f32> = (0..xs.iter().product()).map(|i| value(i, 1)).collect();
            let w: Vec<f32> = (0..ws.iter().product()).map(|i| value(i, 2)).collect();
            let kernel = Pointwise::from_axes(&op, xs, ws).unwrap_or_else(|| panic!("{expr}: not taken"));
            // The weights packed when the plan is built (point-major), and given as an input.
            for kernel in [kernel.clone().packing(&w), kernel] {
                let weights = Tensor::from_shape(ws, &w).unwrap();
                let weights = kernel.takes_weights().then_some(&weights);
                let out =
                    kernel.multiply(&[&Tensor::from_shape(xs, &x).unwrap()], weights, None, None).unwrap().remove(0);
                let expected = einsum(&op, (&x, xs), (&w, ws), out.shape());
                let out = out.try_as_plain_ram().unwrap();
                let worst = crate::testing::max_abs_diff(out.as_slice::<f32>().unwrap(), &expected);
                assert!(worst < 1e-5, "{expr}, weights packed {}: off by {worst}", !kernel.takes_weights());
            }
        }
        for (expr, xs, ws) in [
            ("nkhw,ok->hnwo", &[2, 3, 4, 5][..], &[6, 3][..]),
            ("akm,nka->mn", &[4, 3, 7], &[5, 3, 4]),
            ("akm,ank->mn", &[4, 3, 7], &[4, 5, 3]),
            ("nk,ok->on", &[2, 3], &[3, 3]),
        ] {
            let op = EinSum::new(expr.parse().unwrap(), f32::datum_type());
            let taken = Pointwise::from_axes(&op, xs, ws).is_some();
            assert_eq!(taken, expr == "nk,ok->on", "{expr}");
        }
    }

    /// A constant bias added after the product, taken in, against tract's own EinSum and Add
    /// on the same values: per output channel of a channel-major image, per column of a
    /// point-major product, and one value for all; a bias that varies along another axis is
    /// left to tract.
    #[test]
    fn a_bias_after_the_product_is_taken_in() {
        // (product, x's shape, w's shape, the bias's shape, whether the kernel takes it in)
        let cases = [
            ("NIHW,OI->NOHW", &[2, 3, 5, 7][..], &[4, 3][..], &[1, 4, 1, 1][..], true),
            ("amk,nk->amn", &[1, 37, 6], &[5, 6], &[1, 1, 5], true),
            ("NIHW,OI->NOHW", &[1, 3, 5, 7], &[4, 3], &[1, 1, 1, 1], true),
            ("NIHW,OI->NOHW", &[1, 3, 5, 7], &[4, 3], &[1, 1, 5, 1], false),
        ];
        for (expr, xs, ws, bs, taken) in cases {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact(xs)).unwrap();
            let w: Vec<f32> = (0..ws.iter().product()).map(|i| value(i, 2)).collect();
            let w = model.add_const("w", Tensor::from_shape(ws, &w).unwrap()).unwrap();
            let b: Vec<f32> = (0..bs.iter().product()).map(|i| value(i, 3)).collect();
            let b = model.add_const("b", Tensor::from_shape(bs, &b).unwrap()).unwrap();
            let op = EinSum::new(expr.parse().unwrap(), f32::datum_type());
            let product = model.wire_node("product", op, &[x, w]).unwrap();
            let sum = model.wire_node("add", TypedBinOp(Box::new(Add), None), &[product[0], b]).unwrap();
            model.select_output_outlets(&sum).unwrap();
            let mut ours = model.clone();
            Rewriter::<()>::default().with_rule_for::<EinSum>("pointwise", rule).rewrite(&(), &mut ours).unwrap();
            let biased = ours.nodes().iter().any(|n| n.op_as::<Pointwise>().is_some_and(|p| p.biased));
            assert_eq!(biased, taken, "{expr} + {bs:?}");
            let input: Vec<f32> = (0..xs.iter().product()).map(|i| value(i, 1)).collect();
            let input = Tensor::from_shape(xs, &input).unwrap();
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![input.clone().into_tvalue()]).unwrap();
            assert_outputs_agree(&run(ours), &run(model), 1e-5, &format!("{expr} + {bs:?}"));
        }
    }

    /// The GNN's MLP as tract's declutter leaves it, x ← x + W₂ · ReLU(W₁ · [x; m] + b₁) + b₂
    /// (the first product split over the concatenation's two parts and summed), in two
    /// products with all the rest taken in, against tract's own ops on the same values; with
    /// a product also read elsewhere, the sum stays tract's, and the values the same.
    #[test]
    fn the_mlp_is_two_products() {
        let (points, [kx, km, hidden, o]) = (37, [5, 3, 6, 5]);
        for read_elsewhere in [false, true] {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact([points, kx])).unwrap();
            let m = model.add_source("m", f32::fact([points, km])).unwrap();
            let mut konst = |name: &str, shape: &[usize], salt: usize| {
                let values: Vec<f32> = (0..shape.iter().product()).map(|i| value(i, salt)).collect();
                model.add_const(name, Tensor::from_shape(shape, &values).unwrap()).unwrap()
            };
            let (wx, wm, b1) =
                (konst("wx", &[hidden, kx], 1), konst("wm", &[hidden, km], 2), konst("b1", &[1, hidden], 3));
            let (w2, b2) = (konst("w2", &[o, hidden], 4), konst("b2", &[1, o], 5));
            let zero = model.add_const("zero", Tensor::from_shape(&[1, 1], &[0f32]).unwrap()).unwrap();
            let product = |model: &mut TypedModel, name: &str, inputs: [OutletId; 2]| {
                let op = EinSum::new("mk,nk->mn".parse().unwrap(), f32::datum_type());
                model.wire_node(name, op, &inputs).unwrap()[0]
            };
            let binary = |model: &mut TypedModel, name: &str, op: Box<dyn BinMiniOp>, inputs: [OutletId; 2]| {
                model.wire_node(name, TypedBinOp(op, None), &inputs).unwrap()[0]
            };
            let px = product(&mut model, "px", [x, wx]);
            let pm = product(&mut model, "pm", [m, wm]);
            let sum = binary(&mut model, "sum", Box::new(Add), [px, pm]);
            let biased = binary(&mut model, "add-b1", Box::new(Add), [sum, b1]);
            let hidden_out =
                binary(&mut model, "relu", Box::new(tract_onnx::tract_core::ops::math::Max), [biased, zero]);
            let p2 = product(&mut model, "p2", [hidden_out, w2]);
            let out = binary(&mut model, "add-b2", Box::new(Add), [p2, b2]);
            let residual_in = model.add_source("r", f32::fact([points, o])).unwrap();
            let out = binary(&mut model, "residual", Box::new(Add), [residual_in, out]);
            let outputs = if read_elsewhere { vec![out, pm] } else { vec![out] };
            model.select_output_outlets(&outputs).unwrap();
            let mut ours = model.clone();
            super::super::rewrite(&mut ours).unwrap();
            let ours = ours.into_compact().unwrap();
            let products: Vec<&Pointwise> = ours.nodes().iter().filter_map(|n| n.op_as::<Pointwise>()).collect();
            let sums = ours.nodes().iter().filter(|n| n.op_is::<TypedBinOp>()).count();
            if read_elsewhere {
                assert_eq!((products.len(), sums), (3, 1), "the sum left to tract, the rest taken in");
            } else {
                assert_eq!((products.len(), sums), (2, 0), "two products, nothing else");
                assert_eq!(products[0].parts, tvec![kx, km]);
                assert!(products[0].biased && products[0].rectified && !products[0].residual);
                assert!(products[1].biased && !products[1].rectified && products[1].residual);
            }
            let data = |shape: [usize; 2], salt: usize| {
                let values: Vec<f32> = (0..shape[0] * shape[1]).map(|i| value(i, salt)).collect();
                Tensor::from_shape(&shape, &values).unwrap().into_tvalue()
            };
            let inputs = tvec![data([points, kx], 6), data([points, km], 7), data([points, o], 8)];
            let run = |m: TypedModel| m.into_runnable().unwrap().run(inputs.clone()).unwrap();
            assert_outputs_agree(&run(ours), &run(model), 1e-5, &format!("read elsewhere {read_elsewhere}"));
        }
    }

    /// A 1×1 convolution's product (with its bias) of a Concat along the channels, the
    /// Concat taken in, against tract's own Concat, EinSum and Add on the same values: two
    /// images, parts of 3, 1 and 2 channels, pixels for several strips; a Concat that another
    /// node also reads is left to tract.
    #[test]
    fn a_concatenation_in_is_taken_in() {
        let (n, parts, (h, w), o) = (2, [3, 1, 2], (5, 300), 4);
        for also_read in [false, true] {
            let mut model = TypedModel::default();
            let xs: Vec<OutletId> = parts
                .iter()
                .enumerate()
                .map(|(i, &c)| model.add_source(format!("x{i}"), f32::fact([n, c, h, w])).unwrap())
                .collect();
            let concat = model.wire_node("concat", TypedConcat { axis: 1 }, &xs).unwrap()[0];
            let k = parts.iter().sum::<usize>();
            let weights: Vec<f32> = (0..o * k).map(|i| value(i, 2)).collect();
            let weights = model.add_const("w", Tensor::from_shape(&[o, k], &weights).unwrap()).unwrap();
            let bias: Vec<f32> = (0..o).map(|i| value(i, 3)).collect();
            let bias = model.add_const("b", Tensor::from_shape(&[1, o, 1, 1], &bias).unwrap()).unwrap();
            let op = EinSum::new("NIHW,OI->NOHW".parse().unwrap(), f32::datum_type());
            let product = model.wire_node("product", op, &[concat, weights]).unwrap()[0];
            let sum = model.wire_node("add", TypedBinOp(Box::new(Add), None), &[product, bias]).unwrap()[0];
            let outputs = if also_read { vec![sum, concat] } else { vec![sum] };
            model.select_output_outlets(&outputs).unwrap();
            let mut ours = model.clone();
            Rewriter::<()>::default()
                .with_rule_for::<EinSum>("pointwise", rule)
                .with_rule_for::<Pointwise>("pointwise-of-concat", concat_rule)
                .rewrite(&(), &mut ours)
                .unwrap();
            let kernel = ours.nodes().iter().find_map(|n| n.op_as::<Pointwise>()).expect("a product taken");
            let want: Vec<usize> = if also_read { vec![k] } else { parts.to_vec() };
            assert_eq!(kernel.parts.to_vec(), want);
            let inputs: TVec<TValue> = parts
                .iter()
                .enumerate()
                .map(|(i, &c)| {
                    let x: Vec<f32> = (0..n * c * h * w).map(|j| value(j, 10 + i)).collect();
                    Tensor::from_shape(&[n, c, h, w], &x).unwrap().into_tvalue()
                })
                .collect();
            let run = |m: TypedModel| m.into_runnable().unwrap().run(inputs.clone()).unwrap();
            assert_outputs_agree(&run(ours), &run(model), 1e-5, &format!("read elsewhere {also_read}"));
        }
    }

    /// A 1×1 convolution's product whose first channels are normalised (the rest sliced
    /// off, or none left), the normalisation taken in, against tract's own ops on the same
    /// values; a product that something else also reads is left as it is.
    #[test]
    fn a_normalization_after_the_product_is_taken_in() {
        let (n, k, (h, w), o) = (2, 5, (3, 40), 7);
        // (normalised channels, whether the whole product is also an output)
        for (d, also_read) in [(4, false), (7, false), (4, true)] {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact([n, k, h, w])).unwrap();
            let weights: Vec<f32> = (0..o * k).map(|i| value(i, 2)).collect();
            let weights = model.add_const("w", Tensor::from_shape(&[o, k], &weights).unwrap()).unwrap();
            let op = EinSum::new("NIHW,OI->NOHW".parse().unwrap(), f32::datum_type());
            let product = model.wire_node("conv", op, &[x, weights]).unwrap()[0];
            let epsilon = model.add_const("epsilon", tensor4(&[[[[1e-12f32]]]])).unwrap();
            let head =
                if d < o { model.wire_node("head", Slice::new(1, 0, d), &[product]).unwrap()[0] } else { product };
            let normalized = super::super::normalize::tests::wire_normalization(&mut model, head, epsilon);
            let mut outputs = vec![normalized];
            if d < o {
                outputs.push(model.wire_node("rest", Slice::new(1, d, o), &[product]).unwrap()[0]);
            }
            if also_read {
                outputs.push(product);
            }
            model.select_output_outlets(&outputs).unwrap();
            let mut ours = model.clone();
            super::super::rewrite(&mut ours).unwrap();
            let kernel = ours.nodes().iter().find_map(|n| n.op_as::<Pointwise>()).expect("a product taken");
            let want = (!also_read).then_some(d);
            assert_eq!(kernel.normalized.map(|n| n.channels), want, "{d} of {o}, read elsewhere {also_read}");
            let input: Vec<f32> = (0..n * k * h * w).map(|i| if i % w == 3 { 0.0 } else { value(i, 1) }).collect();
            let input = tvec![Tensor::from_shape(&[n, k, h, w], &input).unwrap().into_tvalue()];
            let run = |m: TypedModel| m.into_runnable().unwrap().run(input.clone()).unwrap();
            assert_outputs_agree(&run(ours), &run(model), 1e-5, &format!("{d} of {o}, read elsewhere {also_read}"));
        }
    }
}
