//! `RowBroadcast`: x + y or x · y where y holds whole rows broadcast over some of x's leading
//! axes, e.g. [A, M, N] + [A, 1, N] (the Sinkhorn's z + v, once per block and at the end) or
//! [1, C, H, W] · [1, 1, H, W] (a map times a per-pixel factor). tract takes a generic,
//! single-threaded path for these when an axis that is not broadcast comes before the one that
//! is; here each output row is one vectorisable loop and the rows are split over tract's pool.
//! Broadcasts along the last axis (a column, [A, M, 1]) stay tract's: it has a fast kernel for
//! them.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::{Add, Mul};

use super::for_each_task;

/// Rows per task: enough work per task (at N of a few hundred) to outweigh handing it out.
const ROWS_PER_TASK: usize = 16;

/// x + y or x · y, f32, y broadcast over x by whole rows; `row_first`: y is the first input.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowBroadcast {
    op: Arithmetic,
    row_first: bool,
}

/// The elementwise operations taken (both commutative, so the order of the inputs does not
/// change the numbers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Arithmetic {
    Add,
    Mul,
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &TypedBinOp,
) -> TractResult<Option<TypedModelPatch>> {
    let arithmetic = match &op.0 {
        o if o.is::<Add>() => Arithmetic::Add,
        o if o.is::<Mul>() => Arithmetic::Mul,
        _ => return Ok(None),
    };
    if op.1.is_some() {
        return Ok(None);
    }
    let facts = model.node_input_facts(node.id)?;
    if facts.iter().any(|f| f.datum_type != f32::datum_type()) {
        return Ok(None);
    }
    let (Some(a), Some(b)) = (facts[0].shape.as_concrete(), facts[1].shape.as_concrete()) else { return Ok(None) };
    let Some(row_first) = [false, true].into_iter().find(|&row_first| {
        let (full, row) = if row_first { (b, a) } else { (a, b) };
        is_row_broadcast(full, row)
    }) else {
        return Ok(None);
    };
    let kernel = RowBroadcast { op: arithmetic, row_first };
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?))
}

/// Whether `row` broadcasts over `full` by whole rows: the same rank and last axis (longer
/// than one), every other axis equal or 1, and at least one of them broadcast.
fn is_row_broadcast(full: &[usize], row: &[usize]) -> bool {
    let rank = full.len();
    rank >= 2
        && row.len() == rank
        && full[rank - 1] > 1
        && row[rank - 1] == full[rank - 1]
        && full.iter().zip(row).all(|(&f, &r)| r == f || r == 1)
        && full.iter().zip(row).any(|(&f, &r)| r != f)
}

impl RowBroadcast {
    fn apply(&self, x: &Tensor, y: &Tensor) -> TractResult<Tensor> {
        let (x, y) = if self.row_first { (y, x) } else { (x, y) };
        let (shape, row_shape) = (x.shape(), y.shape());
        let n = shape[shape.len() - 1];
        let offsets = RowOffsets::new(shape, row_shape);
        let (xs, ys) = (x.try_as_plain_ram()?, y.try_as_plain_ram()?);
        let (xs, ys) = (xs.as_slice::<f32>()?, ys.as_slice::<f32>()?);
        // SAFETY: every element is written below (the tasks' chunks cover the output).
        let mut out = unsafe { Tensor::uninitialized::<f32>(shape)? };
        {
            let mut plain = out.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let task = |(index, rows): (usize, &mut [f32])| {
                for (r, out_row) in rows.chunks_mut(n).enumerate() {
                    let row = index * ROWS_PER_TASK + r;
                    let offset = offsets.of(row);
                    let (x_row, y_row) = (&xs[row * n..(row + 1) * n], &ys[offset..offset + n]);
                    match self.op {
                        Arithmetic::Add => man_simd::add(out_row, x_row, y_row),
                        Arithmetic::Mul => man_simd::mul(out_row, x_row, y_row),
                    }
                }
            };
            for_each_task(out.chunks_mut(n * ROWS_PER_TASK).enumerate(), task);
        }
        Ok(out)
    }
}

/// Where each row of a tensor of shape `full` finds its row in one of the same rank and last
/// axis whose other axes are `full`'s or 1.
pub(super) struct RowOffsets {
    full: Vec<usize>,
    /// The row tensor's strides as seen from `full`'s index: 0 along its broadcast axes.
    strides: Vec<usize>,
}

impl RowOffsets {
    pub(super) fn new(full: &[usize], row: &[usize]) -> Self {
        let natural = Tensor::natural_strides(row);
        let strides =
            row.iter().zip(natural.iter()).map(|(&size, &stride)| if size == 1 { 0 } else { stride as usize });
        Self { full: full.to_vec(), strides: strides.collect() }
    }

    /// The offset of the row for `full`'s row `row` (rows counted over the leading axes, last
    /// fastest).
    pub(super) fn of(&self, row: usize) -> usize {
        let (mut rest, mut offset) = (row, 0);
        for axis in (0..self.full.len() - 1).rev() {
            offset += rest % self.full[axis] * self.strides[axis];
            rest /= self.full[axis];
        }
        offset
    }
}

named_op!(RowBroadcast, "RowBroadcast");

impl EvalOp for RowBroadcast {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.apply(&inputs[0], &inputs[1])?.into_tvalue()))
    }
}

impl TypedOp for RowBroadcast {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(inputs[if self.row_first { 1 } else { 0 }].shape.clone())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sum and the product against their definitions, for rows broadcast over the middle
    /// axis (the Sinkhorn's), over the first, over both, and as either input; forms tract does
    /// well itself (columns, equal shapes) or that are not row broadcasts are left to it.
    #[test]
    fn row_broadcast_is_the_sum_or_the_product() {
        let value = |i: usize, seed: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0;
        let cases: [(&[usize], &[usize]); 4] =
            [(&[3, 37, 53], &[3, 1, 53]), (&[3, 37, 53], &[1, 37, 53]), (&[2, 5, 7], &[1, 1, 7]), (&[40, 3], &[1, 3])];
        for (full, row) in cases {
            let x: Vec<f32> = (0..full.iter().product()).map(|i| value(i, 1)).collect();
            let y: Vec<f32> = (0..row.iter().product()).map(|i| value(i, 2)).collect();
            let (xt, yt) = (Tensor::from_shape(full, &x).unwrap(), Tensor::from_shape(row, &y).unwrap());
            for (row_first, op) in [false, true].into_iter().flat_map(|r| [(r, Arithmetic::Add), (r, Arithmetic::Mul)])
            {
                assert!(is_row_broadcast(full, row), "{full:?} + {row:?}");
                let kernel = RowBroadcast { op, row_first };
                let out = if row_first { kernel.apply(&yt, &xt) } else { kernel.apply(&xt, &yt) }.unwrap();
                assert_eq!(out.shape(), full);
                let out = out.try_as_plain_ram().unwrap();
                let out = out.as_slice::<f32>().unwrap();
                let strides = Tensor::natural_strides(full);
                for (i, &got) in out.iter().enumerate() {
                    // y's element at x's index with the broadcast axes at 0.
                    let mut j = 0;
                    for axis in 0..full.len() {
                        let at = i / strides[axis] as usize % full[axis];
                        j = j * row[axis] + if row[axis] == 1 { 0 } else { at };
                    }
                    let want = match op {
                        Arithmetic::Add => x[i] + y[j],
                        Arithmetic::Mul => x[i] * y[j],
                    };
                    assert_eq!(got, want, "{full:?} {op:?} {row:?} at {i}");
                }
            }
        }
        for (full, other) in
            [(&[3, 5, 7][..], &[3, 5, 1][..]), (&[3, 5, 7], &[3, 5, 7]), (&[3, 1, 7], &[1, 5, 7]), (&[5, 1], &[1, 1])]
        {
            assert!(!is_row_broadcast(full, other), "{full:?} + {other:?} is tract's");
        }
    }
}
