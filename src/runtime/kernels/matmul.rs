//! `BatchedMatMul`: an EinSum `[b…, m, k] · [b…, k, n] → [b…, m, n]` whose two operands are
//! both run-time values (attention's q·kᵀ and probabilities·v, the scaling-form Sinkhorn's
//! matrix-vector products). tract packs such operands on every call; faer's GEMM reads them
//! with their strides as they are, so a transposed operand (kᵀ) costs no copy. It runs on
//! tract's own thread pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

use super::on_tract_pool;

/// Where an operand's batch axes and its two matrix axes are; a matrix axis the operand
/// does not have is of size 1 (a matrix-vector product: the Sinkhorn's uᵀ·K and K·v).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(super) struct MatrixAxes {
    pub batch: Vec<usize>,
    pub rows: Option<usize>,
    pub cols: Option<usize>,
}

impl MatrixAxes {
    pub fn size(axis: Option<usize>, shape: &[usize]) -> usize {
        axis.map_or(1, |a| shape[a])
    }

    pub fn stride(axis: Option<usize>, strides: &[isize]) -> isize {
        axis.map_or(1, |a| strides[a])
    }
}

/// C = A · B batched over shared leading axes, f32.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct BatchedMatMul {
    pub(super) a: MatrixAxes,
    pub(super) b: MatrixAxes,
    pub(super) c: MatrixAxes,
    rank: usize,
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &EinSum,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(kernel) = BatchedMatMul::for_node(model, node, op)? else { return Ok(None) };
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?))
}

impl BatchedMatMul {
    /// The kernel for this EinSum node, if it is a product of two run-time f32 operands in a
    /// form the kernel does: batch axes that agree in size (no broadcasting), axes of one
    /// tensor only of size 1, and every size known.
    pub(super) fn for_node(model: &TypedModel, node: &TypedNode, op: &EinSum) -> TractResult<Option<Self>> {
        let Some(facts) = super::f32_product_facts(model, node, op)? else { return Ok(None) };
        if facts.iter().any(|f| f.konst.is_some()) {
            return Ok(None); // constant weights: `Pointwise`'s
        }
        let Some((kernel, single)) = Self::from_axes(op) else { return Ok(None) };
        let (a, b) = (facts[0].shape.as_concrete(), facts[1].shape.as_concrete());
        let (Some(a), Some(b)) = (a, b) else { return Ok(None) };
        let batch_differs = kernel.a.batch.iter().zip(&kernel.b.batch).any(|(&i, &j)| a[i] != b[j]);
        let singles_are_one = single[0].iter().all(|&i| a[i] == 1) && single[1].iter().all(|&j| b[j] == 1);
        let k_differs = MatrixAxes::size(kernel.a.cols, a) != MatrixAxes::size(kernel.b.rows, b);
        Ok((!batch_differs && singles_are_one && !k_differs).then_some(kernel))
    }

    /// The kernel for an EinSum of this form, if it is one: every axis either batch (in A, B
    /// and C), m (A and C), n (B and C), k (A and B), one each of m, n, k, or a size-1 axis
    /// of one tensor only (e.g. a head axis of one before a reshape); the sizes of those are
    /// for the rule to check. Returns the kernel and the size-1 axes per input.
    fn from_axes(op: &EinSum) -> Option<(Self, [Vec<usize>; 2])> {
        let rank = op.axes.rank(InOut::Out(0));
        let (mut m, mut n, mut k) = (None, None, None);
        let (mut batch, mut single, mut output_only) = (Vec::new(), [Vec::new(), Vec::new()], Vec::new());
        for axis in op.axes.iter_all_axes() {
            let one = |positions: &TVec<usize>| match positions.len() {
                0 => Some(None),
                1 => Some(Some(positions[0])),
                _ => None,
            };
            let (pa, pb, pc) = (one(&axis.inputs[0])?, one(&axis.inputs[1])?, one(&axis.outputs[0])?);
            match (pa, pb, pc) {
                (Some(i), Some(j), Some(o)) => batch.push((i, j, o)),
                (Some(i), None, Some(o)) if m.is_none() => m = Some((Some(i), o)),
                (None, Some(j), Some(o)) if n.is_none() => n = Some((Some(j), o)),
                (Some(i), Some(j), None) if k.is_none() => k = Some((i, j)),
                (Some(i), None, None) => single[0].push(i),
                (None, Some(j), None) => single[1].push(j),
                (None, None, Some(o)) => output_only.push(o),
                _ => return None,
            }
        }
        // An output axis of size 1 in neither operand stands for a missing m or n; with none
        // left, the output has no such axis at all (a vector product whose axis of one tract
        // squeezed away once the shapes were concrete: the full graph's Sinkhorn aᵀ·K as
        // `akb,akn->an`).
        let mut output_only = output_only.into_iter();
        let mut missing = || output_only.next().map_or((None, None), |o| (None, Some(o)));
        let (ma, mc) = m.map_or_else(&mut missing, |(a, c)| (a, Some(c)));
        let (nb, nc) = n.map_or_else(&mut missing, |(b, c)| (b, Some(c)));
        let (ka, kb) = k?;
        batch.sort_by_key(|&(_, _, o)| o);
        let kernel = Self {
            a: MatrixAxes { batch: batch.iter().map(|t| t.0).collect(), rows: ma, cols: Some(ka) },
            b: MatrixAxes { batch: batch.iter().map(|t| t.1).collect(), rows: Some(kb), cols: nb },
            c: MatrixAxes { batch: batch.iter().map(|t| t.2).collect(), rows: mc, cols: nc },
            rank,
        };
        Some((kernel, single))
    }

    pub(super) fn output_shape<D: Clone + From<usize>>(&self, a: &[D], b: &[D]) -> Vec<D> {
        let mut shape = vec![D::from(1); self.rank];
        for (&o, &i) in self.c.batch.iter().zip(&self.a.batch) {
            shape[o] = a[i].clone();
        }
        if let Some(rows) = self.c.rows {
            shape[rows] = self.a.rows.map_or(D::from(1), |r| a[r].clone());
        }
        if let Some(cols) = self.c.cols {
            shape[cols] = self.b.cols.map_or(D::from(1), |c| b[c].clone());
        }
        shape
    }
}

/// The offsets of batch `index` (its multi-index over batch axes of `sizes`, the last
/// fastest) into tensors whose batch axes are `axes` (one list per tensor, in the same order)
/// with `strides`.
pub(super) fn batch_offsets<const T: usize>(
    index: usize,
    sizes: &[usize],
    axes: [&[usize]; T],
    strides: [&[isize]; T],
) -> [isize; T] {
    let mut offsets = [0; T];
    let mut rest = index;
    for (axis, &size) in sizes.iter().enumerate().rev() {
        let at = (rest % size) as isize;
        rest /= size;
        for t in 0..T {
            offsets[t] += at * strides[t][axes[t][axis]];
        }
    }
    offsets
}

named_op!(BatchedMatMul, "FaerBatchedMatMul");

impl EvalOp for BatchedMatMul {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (a, b) = (inputs[0].try_as_plain_ram()?, inputs[1].try_as_plain_ram()?);
        let (a, b) = (a.as_slice::<f32>()?, b.as_slice::<f32>()?);
        let (sa, sb) = (inputs[0].shape(), inputs[1].shape());
        let shape = self.output_shape(sa, sb);
        let (m, k, n) =
            (MatrixAxes::size(self.a.rows, sa), MatrixAxes::size(self.a.cols, sa), MatrixAxes::size(self.b.cols, sb));
        // Zeroing the output would cost a pass over it (a 16 MB attention matrix) for nothing:
        // the products replace every element, unless there is nothing to sum.
        let mut out = if k == 0 {
            Tensor::zero::<f32>(&shape)?
        } else {
            // SAFETY: every element is written by the products below (Accum::Replace).
            unsafe { Tensor::uninitialized::<f32>(&shape)? }
        };
        let (ta, tb, tc) = (inputs[0].strides(), inputs[1].strides(), out.strides().to_vec());
        let sizes: Vec<usize> = self.a.batch.iter().map(|&i| sa[i]).collect();
        let batches: usize = sizes.iter().product();
        // An address, not a pointer, so the closure can go to tract's pool (Send).
        let c = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let run = |par: faer::Par| {
            for index in 0..batches {
                let [oa, ob, oc] =
                    batch_offsets(index, &sizes, [&self.a.batch, &self.b.batch, &self.c.batch], [ta, tb, &tc]);
                // SAFETY: each view lies inside its buffer (offsets and strides are the
                // tensors' own), and the output views of different batches are
                // disjoint.
                unsafe {
                    let lhs = faer::MatRef::<f32>::from_raw_parts(
                        a.as_ptr().offset(oa),
                        m,
                        k,
                        MatrixAxes::stride(self.a.rows, ta),
                        MatrixAxes::stride(self.a.cols, ta),
                    );
                    let rhs = faer::MatRef::<f32>::from_raw_parts(
                        b.as_ptr().offset(ob),
                        k,
                        n,
                        MatrixAxes::stride(self.b.rows, tb),
                        MatrixAxes::stride(self.b.cols, tb),
                    );
                    let dst = faer::MatMut::<f32>::from_raw_parts_mut(
                        (c as *mut f32).offset(oc),
                        m,
                        n,
                        MatrixAxes::stride(self.c.rows, &tc),
                        MatrixAxes::stride(self.c.cols, &tc),
                    );
                    faer::linalg::matmul::matmul(dst, faer::Accum::Replace, lhs, rhs, 1.0, par);
                }
            }
        };
        on_tract_pool(|threads| run(if threads > 1 { faer::Par::rayon(threads) } else { faer::Par::Seq }));
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for BatchedMatMul {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let shape = self.output_shape(&inputs[0].shape.to_tvec(), &inputs[1].shape.to_tvec());
        Ok(tvec!(f32::fact(shape)))
    }
}
