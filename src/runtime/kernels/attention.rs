//! `Attention`: softmax(q·k)·v, the three ops of one attention as the GNN's graph has them (an
//! EinSum of two run-time operands, a Softmax along the keys, an EinSum of the probabilities
//! with v), in one pass over blocks of queries. Each block's scores are computed, normalised
//! and multiplied by v while they are in cache, so the [h, M, N] scores tensor is never
//! written out: unfused, it is written by the first product, read and written by the softmax
//! and read by the second product (16 MB each time per attention at 1024 keypoints).

use tract_linalg::element_wise::ElementWise;
use tract_linalg::reduce::{MapReduce, Reduce};
use tract_linalg::routines::{Func, SoftmaxRowsF32};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use super::matmul::{batch_offsets, BatchedMatMul, MatrixAxes};
use super::{on_tract_pool, sole_consumer};

/// The scores of one block of queries, in floats: 512 KB, half an L2 cache of this class of
/// machine, so a block's scores stay in cache between the softmax and the second product.
const BLOCK_SCORES: usize = 1 << 17;

/// Queries per block for `keys` keys: as many as fit BLOCK_SCORES, at least 16 (fewer make
/// faer pack k and v too often for too little work) and at most 256.
fn query_block(keys: usize) -> usize {
    (BLOCK_SCORES / keys.max(1)).clamp(16, 256)
}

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
    let along_keys = op.axes.as_slice() == [scores.c.cols.expect("C has its columns")];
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
    let mut patch = TypedModelPatch::default();
    let taps = [scores_node.inputs[0], scores_node.inputs[1], v_input]
        .iter()
        .map(|&outlet| patch.tap_model(model, outlet))
        .collect::<TractResult<TVec<_>>>()?;
    let kernel = Attention { scores, values, probabilities_first };
    let fused = patch.wire_node(format!("{}.attention", values_node.name), kernel, &taps)?;
    patch.shunt_outside(model, OutletId::new(values_node.id, 0), fused[0])?;
    Ok(Some(patch))
}

impl Attention {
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

/// Softmax of contiguous rows with tract's own kernels, so the numbers are those of tract's
/// Softmax op (which picks the same kernels for the same row lengths).
enum RowSoftmax {
    /// Whole rows in one kernel (rows of a multiple of 4).
    Rows(SoftmaxRowsF32),
    /// The maximum, then the exponentials and their sum, then the scaling.
    Steps { max: Box<dyn Reduce<f32>>, exp_sum: Box<dyn MapReduce<f32, f32>>, scale: Box<dyn ElementWise<f32, f32>> },
}

impl RowSoftmax {
    fn new(row_len: usize) -> TractResult<Self> {
        if let Some(rows) = tract_linalg::routines::softmax_rows_f32().filter(|_| row_len.is_multiple_of(4)) {
            return Ok(Self::Rows(rows));
        }
        Ok(Self::Steps {
            max: Func::ReduceMax.reduce_f32()?,
            exp_sum: Func::Softmax2.map_reduce_f32()?,
            scale: Func::MulByScalar.ew_f32_param()?,
        })
    }

    fn run(&self, data: &mut [f32], row_len: usize) -> TractResult<()> {
        match self {
            Self::Rows(kernel) => kernel(data, row_len),
            Self::Steps { max, exp_sum, scale } => {
                for row in data.chunks_mut(row_len) {
                    let max = max.run(row)?;
                    let sum = exp_sum.run_with_params(row, max)?;
                    scale.run_with_params(row, sum.recip())?;
                }
            }
        }
        Ok(())
    }
}

named_op!(Attention, "FaerAttention");

impl EvalOp for Attention {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let plain = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<TVec<_>>>()?;
        let [q, k, v] = [0, 1, 2].map(|i| plain[i].as_slice::<f32>());
        let (q, k, v) = (q?, k?, v?);
        let [sq, sk, sv] = [0, 1, 2].map(|i| inputs[i].shape());
        let [tq, tk, tv] = [0, 1, 2].map(|i| inputs[i].strides());
        // SAFETY: every element is written below: each (batch, query, d) by one block's
        // product (Accum::Replace), the rule having refused empty tensors.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape(sq, sk, sv))? };
        let to = out.strides().to_vec();
        let (qa, ka) = (&self.scores.a, &self.scores.b);
        let (queries, keys, depth) =
            (MatrixAxes::size(qa.rows, sq), MatrixAxes::size(ka.cols, sk), MatrixAxes::size(qa.cols, sq));
        let (v_batch, [v_rows, v_cols], [o_rows, o_cols]) = self.v_and_output_axes();
        let width = MatrixAxes::size(v_cols, sv);
        let sizes: Vec<usize> = qa.batch.iter().map(|&i| sq[i]).collect();
        let block = query_block(keys);
        let blocks = queries.div_ceil(block);
        let jobs = sizes.iter().product::<usize>() * blocks;
        let softmax = RowSoftmax::new(keys)?;
        // An address, not a pointer, so the jobs can go to tract's pool (Send).
        let o = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        // A block's scores in a tensor of tract's (aligned) rather than a Vec: tract's softmax
        // kernels treat a row's unaligned head apart from its body, so the numbers would
        // otherwise depend on where the allocator put the buffer.
        let buffer = || Tensor::zero::<f32>(&[block.min(queries) * keys]);
        let job = |job: usize, buffer: &mut TractResult<Tensor>| -> TractResult<()> {
            let (batch, first) = (job / blocks, job % blocks * block);
            let rows = block.min(queries - first);
            let [oq, ok, ov, oo] =
                batch_offsets(batch, &sizes, [&qa.batch, &ka.batch, v_batch, &self.values.c.batch], [tq, tk, tv, &to]);
            let buffer = buffer.as_mut().map_err(|e| format_err!("allocating a block of scores: {e}"))?;
            let mut plain = buffer.try_as_plain_ram_mut()?;
            let scores = &mut plain.as_slice_mut::<f32>()?[..rows * keys];
            // SAFETY: each view lies inside its buffer (offsets and strides are the tensors'
            // own, the block's rows within the queries), and the output blocks of different
            // jobs are disjoint.
            unsafe {
                let q = faer::MatRef::<f32>::from_raw_parts(
                    q.as_ptr().offset(oq + first as isize * MatrixAxes::stride(qa.rows, tq)),
                    rows,
                    depth,
                    MatrixAxes::stride(qa.rows, tq),
                    MatrixAxes::stride(qa.cols, tq),
                );
                let k = faer::MatRef::<f32>::from_raw_parts(
                    k.as_ptr().offset(ok),
                    depth,
                    keys,
                    MatrixAxes::stride(ka.rows, tk),
                    MatrixAxes::stride(ka.cols, tk),
                );
                let s = faer::MatMut::<f32>::from_raw_parts_mut(scores.as_mut_ptr(), rows, keys, keys as isize, 1);
                faer::linalg::matmul::matmul(s, faer::Accum::Replace, q, k, 1.0, faer::Par::Seq);
            }
            softmax.run(scores, keys)?;
            unsafe {
                let p = faer::MatRef::<f32>::from_raw_parts(scores.as_ptr(), rows, keys, keys as isize, 1);
                let v = faer::MatRef::<f32>::from_raw_parts(
                    v.as_ptr().offset(ov),
                    keys,
                    width,
                    MatrixAxes::stride(v_rows, tv),
                    MatrixAxes::stride(v_cols, tv),
                );
                let dst = faer::MatMut::<f32>::from_raw_parts_mut(
                    (o as *mut f32).offset(oo + first as isize * MatrixAxes::stride(o_rows, &to)),
                    rows,
                    width,
                    MatrixAxes::stride(o_rows, &to),
                    MatrixAxes::stride(o_cols, &to),
                );
                faer::linalg::matmul::matmul(dst, faer::Accum::Replace, p, v, 1.0, faer::Par::Seq);
            }
            Ok(())
        };
        on_tract_pool(|threads| {
            use rayon::prelude::*;
            if threads > 1 {
                (0..jobs).into_par_iter().try_for_each_init(buffer, |scores, index| job(index, scores))
            } else {
                let mut scores = buffer();
                (0..jobs).try_for_each(|index| job(index, &mut scores))
            }
        })?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for Attention {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let [q, k, v] = [0, 1, 2].map(|i| inputs[i].shape.to_tvec());
        Ok(tvec!(f32::fact(self.output_shape(&q, &k, &v))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fused kernel against the three ops summed and normalised by their definitions, on
    /// both forms of the second product and at row lengths on and off the softmax kernel's
    /// width of 4, and with enough keys for several blocks of queries, the last one partial.
    #[test]
    fn attention_is_softmax_of_scores_times_values() {
        for (queries, keys, probabilities_first) in
            [(37, 53, true), (70, 64, false), (1, 7, false), (33, 1, true), (70, 4100, true)]
        {
            assert!(keys < 4100 || query_block(keys) < queries, "the last case spans blocks");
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
