//! `Attention`: softmax(q·k)·v, the three ops of one attention as the GNN's graph has them (an
//! EinSum of two run-time operands, a Softmax along the keys, an EinSum of the probabilities
//! with v), in one pass over groups of queries (`man_simd::attend`). Each group's scores are
//! computed, normalised and multiplied by v while they are in L1, so the [h, M, N] scores
//! tensor is never written out: unfused, it is written by the first product, read and written
//! by the softmax and read by the second product (16 MB each time per attention at 1024
//! keypoints).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use super::matmul::{batch_offsets, BatchedMatMul, MatrixAxes};
use super::{for_each_task, fused_patch, sole_consumer, try_for_each_task};

/// Queries per task: eight of the kernel's groups of six, so that a head's queries make
/// enough tasks for the pool and each task enough work for its start.
const QUERIES_PER_TASK: usize = 48;

/// softmax(q·k)·v batched over the shared leading axes, f32. Inputs q, k, v as the two
/// EinSums read them.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Attention {
    /// The scores' product: q as its `a`, k as its `b`.
    scores: BatchedMatMul,
    /// The second product, with the probabilities as its `a` (`probabilities_first`) or its
    /// `b` (then v is its `a`, and the product is the transposed (probabilities·v)ᵀ = vᵀ·pᵀ).
    values: BatchedMatMul,
    probabilities_first: bool,
    /// Per input (q, k, v): read as index i of axis a of the tensor given, `Some((a, i))`
    /// (one of the three parts of the GNN's stacked projection, taken in place of a Slice
    /// that copied it out).
    parts_of: [Option<(usize, usize)>; 3],
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Softmax,
) -> TractResult<Option<TypedModelPatch>> {
    if op.kind != SoftmaxKind::Softmax || op.quant_output_dt.is_some() {
        return Ok(None);
    }
    let scores_node = model.node(node.inputs[0].node);
    let Some(values_node) = sole_consumer(model, node) else { return Ok(None) };
    if sole_consumer(model, scores_node).map(|n| n.id) != Some(node.id) {
        return Ok(None);
    }
    let (Some(scores_op), Some(values_op)) = (scores_node.op_as::<EinSum>(), values_node.op_as::<EinSum>()) else {
        return Ok(None);
    };
    let Some(scores) = BatchedMatMul::for_node(model, scores_node, scores_op)? else { return Ok(None) };
    let Some(values) = BatchedMatMul::for_node(model, values_node, values_op)? else { return Ok(None) };
    let probabilities_first = values_node.inputs[0] == OutletId::new(node.id, 0);
    // The probabilities as the second product reads them: their rows (queries) and columns
    // (keys), and batch axes in the order of the scores'.
    let (p, p_rows, p_cols) = if probabilities_first {
        (&values.a, values.a.rows, values.a.cols)
    } else {
        (&values.b, values.b.cols, values.b.rows)
    };
    let along_keys = scores.c.cols.is_some_and(|keys| op.axes.as_slice() == [keys]);
    if !along_keys || p_rows != scores.c.rows || p_cols != scores.c.cols || p.batch != scores.c.batch {
        return Ok(None);
    }
    // Nothing to attend to, or nothing to attend with: tract's own ops handle it.
    let empty = |outlet: OutletId| model.outlet_fact(outlet).map(|f| f.shape.volume() == TDim::Val(0));
    let v_input = values_node.inputs[probabilities_first as usize];
    for outlet in [scores_node.inputs[0], scores_node.inputs[1], v_input, OutletId::new(values_node.id, 0)] {
        if empty(outlet)? {
            return Ok(None);
        }
    }
    let kernel = Attention { scores, values, probabilities_first, parts_of: [None; 3] };
    let inputs = [scores_node.inputs[0], scores_node.inputs[1], v_input];
    let name = format!("{}.attention", values_node.name);
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(values_node.id, 0)])?.0))
}

/// Inputs that are one index of an axis of another tensor (q, k and v sliced out of the
/// GNN's stacked projection [K, 3, h, dh]) are read where they lie in it: the Slice copied
/// each out (three per layer and image).
pub fn slice_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Attention,
) -> TractResult<Option<TypedModelPatch>> {
    let (mut inputs, mut parts_of) = (node.inputs.clone(), op.parts_of);
    for (input, part_of) in inputs.iter_mut().zip(&mut parts_of) {
        let producer = model.node(input.node);
        let Some(slice) = producer.op_as::<Slice>() else { continue };
        let (Ok(start), Ok(end)) = (slice.start.to_usize(), slice.end.to_usize()) else { continue };
        let whole = model.outlet_fact(producer.inputs[0])?;
        if part_of.is_some() || end != start + 1 || whole.datum_type != f32::datum_type() {
            continue;
        }
        (*input, *part_of) = (producer.inputs[0], Some((slice.axis, start)));
    }
    if parts_of == op.parts_of {
        return Ok(None);
    }
    let kernel = Attention { parts_of, ..op.clone() };
    let name = format!("{}.of-parts", node.name);
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(node.id, 0)])?.0))
}

impl Attention {
    /// Input i's shape as the products read it: its part's, where it is part of the tensor.
    fn read_shape<D: Clone + From<usize>>(&self, i: usize, shape: &[D]) -> TVec<D> {
        let mut shape: TVec<D> = shape.into();
        if let Some((axis, _)) = self.parts_of[i] {
            shape[axis] = D::from(1);
        }
        shape
    }

    /// Where input i's part starts in the tensor given (strides in elements).
    fn read_offset(&self, i: usize, strides: &[isize]) -> usize {
        self.parts_of[i].map_or(0, |(axis, index)| index * strides[axis] as usize)
    }

    fn output_shape<D: Clone + From<usize>>(&self, q: &[D], k: &[D], v: &[D]) -> Vec<D> {
        let p = self.scores.output_shape(q, k);
        if self.probabilities_first {
            self.values.output_shape(&p, v)
        } else {
            self.values.output_shape(v, &p)
        }
    }

    /// v's batch axes, and its axes as a [keys, d] matrix; the output's as a [queries, d] one.
    fn v_and_output_axes(&self) -> (&[usize], [Option<usize>; 2], [Option<usize>; 2]) {
        let (a, c) = (&self.values.a, &self.values.c);
        if self.probabilities_first {
            let b = &self.values.b;
            (&b.batch, [b.rows, b.cols], [c.rows, c.cols])
        } else {
            (&a.batch, [a.cols, a.rows], [c.cols, c.rows])
        }
    }
}

named_op!(Attention, "FaerAttention");

impl EvalOp for Attention {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let plain = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<TVec<_>>>()?;
        for (input, part_of) in inputs.iter().zip(&self.parts_of) {
            if let Some((axis, index)) = *part_of {
                let shape = input.shape();
                ensure!(
                    axis < shape.len() && index < shape[axis],
                    "FaerAttention: no part {index} of axis {axis} in {shape:?}"
                );
            }
        }
        let [tq, tk, tv] = [0, 1, 2].map(|i| inputs[i].strides());
        let [q, k, v] = [0, 1, 2].map(|i| {
            let offset = self.read_offset(i, inputs[i].strides());
            plain[i].as_slice::<f32>().map(|data| &data[offset.min(data.len())..])
        });
        let (q, k, v) = (q?, k?, v?);
        let [sq, sk, sv] = [0, 1, 2].map(|i| self.read_shape(i, inputs[i].shape()));
        let (sq, sk, sv) = (&sq[..], &sk[..], &sv[..]);
        // SAFETY: every element is written below: each (batch, query, d) by its task, the
        // rule having refused empty tensors.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape(sq, sk, sv))? };
        let to = out.strides().to_vec();
        let (qa, ka) = (&self.scores.a, &self.scores.b);
        let (queries, keys, depth) =
            (MatrixAxes::size(qa.rows, sq), MatrixAxes::size(ka.cols, sk), MatrixAxes::size(qa.cols, sq));
        let (v_batch, [v_rows, v_cols], [o_rows, o_cols]) = self.v_and_output_axes();
        let width = MatrixAxes::size(v_cols, sv);
        let sizes: Vec<usize> = qa.batch.iter().map(|&i| sq[i]).collect();
        let batches = sizes.iter().product::<usize>();
        let offsets = |batch| {
            batch_offsets(batch, &sizes, [&qa.batch, &ka.batch, v_batch, &self.values.c.batch], [tq, tk, tv, &to])
                .map(|offset| offset as usize)
        };
        // A plain tensor's strides are never negative.
        let strides =
            |axes: [Option<usize>; 2], strides: &[isize]| axes.map(|a| MatrixAxes::stride(a, strides) as usize);
        let mut heads = vec![man_simd::PackedHead::default(); batches];
        for_each_task(heads.iter_mut().enumerate(), |(batch, head)| {
            let [_, ok, ov, _] = offsets(batch);
            head.pack(
                man_simd::Strided { data: &k[ok..], strides: strides([ka.cols, ka.rows], tk), shape: [keys, depth] },
                man_simd::Strided { data: &v[ov..], strides: strides([v_rows, v_cols], tv), shape: [keys, width] },
            );
        });
        let (q_strides, o_strides) = (strides([qa.rows, qa.cols], tq), strides([o_rows, o_cols], &to));
        // An address, not a pointer, so the tasks can go to tract's pool (Send).
        let o = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let chunks = queries.div_ceil(QUERIES_PER_TASK);
        try_for_each_task(0..batches * chunks, |task| {
            let (batch, first) = (task / chunks, task % chunks * QUERIES_PER_TASK);
            let rows = QUERIES_PER_TASK.min(queries - first);
            let [oq, _, _, oo] = offsets(batch);
            let q =
                man_simd::Strided { data: &q[oq + first * q_strides[0]..], strides: q_strides, shape: [rows, depth] };
            // SAFETY: the output rows of different tasks are disjoint, and each lies inside
            // the output (offsets and strides are its own).
            unsafe {
                let o = (o as *mut f32).add(oo + first * o_strides[0]);
                man_simd::attend(&heads[batch], q, o, o_strides, &mut Vec::new());
            }
            Ok(())
        })?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for Attention {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let [q, k, v] = [0, 1, 2].map(|i| self.read_shape(i, &inputs[i].shape));
        Ok(tvec!(f32::fact(self.output_shape(&q, &k, &v))))
    }
}

#[cfg(test)]
mod tests {
    use super::super::assert_outputs_agree;
    use super::*;
    use tract_onnx::tract_core::model::Rewriter;

    /// The fused kernel against the three ops summed and normalised by their definitions, on
    /// both forms of the second product, at key counts on and off the kernel's 8-lane vectors
    /// and 16-key panels, and with enough queries for several tasks, the last one partial.
    #[test]
    fn attention_is_softmax_of_scores_times_values() {
        for (queries, keys, probabilities_first) in
            [(37, 53, true), (70, 64, false), (1, 7, false), (33, 1, true), (70, 4100, true)]
        {
            assert!(keys < 4100 || QUERIES_PER_TASK < queries, "the last case spans tasks");
            let (heads, depth, width) = (3, 5, 4);
            let value = |seed: usize| move |i: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 - 0.5;
            // q [h, M, dk], k as [h, N, dk] read transposed (as the graph's are), v [h, N, dv].
            let data = |len: usize, seed: usize| (0..len).map(value(seed)).collect::<Vec<f32>>();
            let (q, k, v) =
                (data(heads * queries * depth, 1), data(heads * keys * depth, 2), data(heads * keys * width, 3));
            let tensors = [(&q, [heads, queries, depth]), (&k, [heads, keys, depth]), (&v, [heads, keys, width])]
                .map(|(data, shape)| Tensor::from_shape(&shape, data).unwrap());
            let scores = EinSum::new("hmk,hnk->hmn".parse().unwrap(), f32::datum_type());
            let values = if probabilities_first {
                EinSum::new("hmn,hnd->hmd".parse().unwrap(), f32::datum_type())
            } else {
                EinSum::new("hnd,hmn->hdm".parse().unwrap(), f32::datum_type())
            };
            let mut model = TypedModel::default();
            let [wq, wk, wv] =
                [0, 1, 2].map(|i| model.add_source(format!("input{i}"), f32::fact(tensors[i].shape())).unwrap());
            let s = model.wire_node("scores", scores, &[wq, wk]).unwrap();
            let p = model.wire_node("softmax", Softmax::new(tvec!(2), None, SoftmaxKind::Softmax), &s).unwrap();
            let inputs = if probabilities_first { [p[0], wv] } else { [wv, p[0]] };
            let o = model.wire_node("values", values, &inputs).unwrap();
            model.select_output_outlets(&o).unwrap();
            let softmax_node = model.node(p[0].node).clone();
            let patch = rule(&(), &model, &softmax_node, "softmax", softmax_node.op_as::<Softmax>().unwrap())
                .unwrap()
                .expect("the three ops fuse");
            patch.apply(&mut model).unwrap();
            let model = model.into_compact().unwrap();
            assert_eq!(model.nodes().iter().filter(|n| n.op_is::<Attention>()).count(), 1);
            assert!(!model.nodes().iter().any(|n| n.op_is::<Softmax>()), "the softmax is fused away");
            let plan = model.into_runnable().unwrap();
            let got = plan.run(tensors.map(|t| t.into_tvalue()).into_iter().collect()).unwrap();
            let got = got[0].try_as_plain_ram().unwrap();
            let got = got.as_slice::<f32>().unwrap();
            for h in 0..heads {
                for m in 0..queries {
                    let s: Vec<f32> = (0..keys)
                        .map(|n| {
                            (0..depth).map(|c| q[(h * queries + m) * depth + c] * k[(h * keys + n) * depth + c]).sum()
                        })
                        .collect();
                    let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let total: f32 = s.iter().map(|x| (x - max).exp()).sum();
                    for d in 0..width {
                        let want: f32 =
                            (0..keys).map(|n| (s[n] - max).exp() / total * v[(h * keys + n) * width + d]).sum();
                        let at = if probabilities_first {
                            (h * queries + m) * width + d
                        } else {
                            (h * width + d) * queries + m
                        };
                        assert!(
                            (got[at] - want).abs() < 1e-5,
                            "({queries}, {keys}, {probabilities_first}) h{h} m{m} d{d}"
                        );
                    }
                }
            }
        }
    }

    /// q, k and v sliced out of one stacked tensor, along its first axis and along a middle
    /// one (as the GNN's [K, 3, h, dh]), read in place, against tract's own Slices and ops on
    /// the same values; a slice of several indices (v, the first keys of another tensor) is
    /// left to tract.
    #[test]
    fn parts_of_a_stacked_tensor_are_read_in_place() {
        let (heads, n, depth) = (2, 37, 5);
        let value = |i: usize| ((i * 7919) % 1009) as f32 / 1009.0 - 0.5;
        for (axis, stacked, [scores, values], v_of_another) in [
            (0, [3, heads, n, depth], ["ahmk,ahnk->ahmn", "ahmn,ahnd->ahmd"], false),
            (1, [heads, 3, n, depth], ["hamk,hank->hamn", "hamn,hand->hamd"], false),
            (1, [heads, 2, n, depth], ["hamk,hank->hamn", "hamn,hand->hamd"], true),
        ] {
            let mut model = TypedModel::default();
            let source = model.add_source("stacked", f32::fact(stacked)).unwrap();
            let other_shape = [heads, 1, n + 3, depth];
            let other = model.add_source("other", f32::fact(other_shape)).unwrap();
            let [q, k, v] = [0, 1, 2].map(|i| {
                let (part, of) = if i == 2 && v_of_another {
                    (Slice::new(2, 0, n), other)
                } else {
                    (Slice::new(axis, i, i + 1), source)
                };
                model.wire_node(format!("part{i}"), part, &[of]).unwrap()[0]
            });
            let scores = EinSum::new(scores.parse().unwrap(), f32::datum_type());
            let s = model.wire_node("scores", scores, &[q, k]).unwrap();
            let p = model.wire_node("softmax", Softmax::new(tvec!(3), None, SoftmaxKind::Softmax), &s).unwrap();
            let values = EinSum::new(values.parse().unwrap(), f32::datum_type());
            let o = model.wire_node("values", values, &[p[0], v]).unwrap();
            model.select_output_outlets(&o).unwrap();
            let mut ours = model.clone();
            Rewriter::<()>::default()
                .with_rule_for::<Softmax>("attention", rule)
                .with_rule_for::<Attention>("attention-of-parts", slice_rule)
                .rewrite(&(), &mut ours)
                .unwrap();
            let case = format!("axis {axis}, v of another {v_of_another}");
            let attention = ours.nodes().iter().find_map(|n| n.op_as::<Attention>()).expect(&case);
            let slices = ours.nodes().iter().filter(|n| n.op_is::<Slice>()).count();
            let expected = [Some((axis, 0)), Some((axis, 1)), (!v_of_another).then_some((axis, 2))];
            assert_eq!((attention.parts_of, slices), (expected, v_of_another as usize), "{case}");
            let data = |shape: &[usize], salt: usize| {
                let values: Vec<f32> = (0..shape.iter().product()).map(|i| value(i + salt)).collect();
                Tensor::from_shape(shape, &values).unwrap().into_tvalue()
            };
            let inputs = tvec![data(&stacked, 0), data(&other_shape, 17)];
            let run = |m: TypedModel| m.into_runnable().unwrap().run(inputs.clone()).unwrap();
            assert_outputs_agree(&run(ours), &run(model), 1e-5, &case);
        }
    }

    /// A softmax along the queries, or one whose scores feed anything else, is left alone.
    #[test]
    fn attention_refuses_what_it_does_not_do() {
        let fact = f32::fact([2, 6, 3]);
        for (axis, shared) in [(1, false), (2, true)] {
            let mut model = TypedModel::default();
            let [q, k, v] = ["q", "k", "v"].map(|name| model.add_source(name, fact.clone()).unwrap());
            let scores = EinSum::new("hmk,hnk->hmn".parse().unwrap(), f32::datum_type());
            let s = model.wire_node("scores", scores, &[q, k]).unwrap();
            let p = model.wire_node("softmax", Softmax::new(tvec!(axis), None, SoftmaxKind::Softmax), &s).unwrap();
            let values = EinSum::new("hmn,hnd->hmd".parse().unwrap(), f32::datum_type());
            let o = model.wire_node("values", values, &[p[0], v]).unwrap();
            let outputs = if shared { vec![o[0], s[0]] } else { vec![o[0]] };
            model.select_output_outlets(&outputs).unwrap();
            let node = model.node(p[0].node);
            assert!(rule(&(), &model, node, "softmax", node.op_as::<Softmax>().unwrap()).unwrap().is_none());
        }
    }
}
