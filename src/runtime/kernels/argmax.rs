//! ArgMax of f32 tensors, the first of equal maxima (tract's `ArgMax(false)`), as i64 with
//! the axis kept at 1: the matcher's argmaxes over each arm's assignment [A, M, N].
//! - `ColumnArgMax`, over an axis that is not the last (→ [A, 1, N]). tract walks each output
//!   element's strided column on its own, 50 MB of scattered reads at 2048 keypoints (the
//!   costliest op after the GNN's and the Sinkhorn's); here the rows are read in order, each
//!   updating the best of every column it crosses, and the columns are split over tract's
//!   pool.
//! - `RowArgMax`, over the last axis (→ [A, M, 1]): tract's reduction there runs on one
//!   thread; here rows by `man_simd::row_argmax`, split over the pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

use super::{for_each_task, reduced_f32_axis, ColumnStrips};

/// Columns per task: a slice of every row long enough for a vectorised update.
const COLUMNS_PER_TASK: usize = 512;

/// Rows per task of `RowArgMax`.
const ROWS_PER_TASK: usize = 64;

/// The argmax over `axis` (not the last) of an f32 tensor, the first of equal maxima (tract's
/// `ArgMax(false)`), as i64 with `axis` kept at 1.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ColumnArgMax {
    axis: usize,
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Reduce,
) -> TractResult<Option<TypedModelPatch>> {
    let Some((axis, rank)) = reduced_f32_axis(model, node, op)? else { return Ok(None) };
    if op.reducer != Reducer::ArgMax(false) {
        return Ok(None);
    }
    let patch = if axis + 1 == rank {
        TypedModelPatch::replace_single_op(model, node, &node.inputs, RowArgMax)?
    } else {
        TypedModelPatch::replace_single_op(model, node, &node.inputs, ColumnArgMax { axis })?
    };
    Ok(Some(patch))
}

impl ColumnArgMax {
    fn argmax(&self, x: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        let rows = shape[self.axis];
        let columns: usize = shape[self.axis + 1..].iter().product();
        let mut out_shape = shape.to_vec();
        out_shape[self.axis] = 1;
        let mut argmax = Tensor::zero::<i64>(&out_shape)?;
        if columns == 0 || rows == 0 {
            return Ok(argmax);
        }
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        let strips = ColumnStrips::new(shape, self.axis, COLUMNS_PER_TASK);
        strips.for_each_reduced(argmax.try_as_plain_ram_mut()?.as_slice_mut::<i64>()?, |task, argmax| {
            let mut best = vec![f32::MIN; argmax.len()];
            for r in 0..rows {
                man_simd::argmax_update(strips.row(x, task, r), &mut best, argmax, r as i64);
            }
        });
        Ok(argmax)
    }
}

named_op!(ColumnArgMax, "ColumnArgMax");

impl EvalOp for ColumnArgMax {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.argmax(&inputs[0])?.into_tvalue()))
    }
}

impl TypedOp for ColumnArgMax {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        shape[self.axis] = TDim::Val(1);
        Ok(tvec!(i64::fact(shape)))
    }
}

/// The argmax over the last axis of an f32 tensor, as `ColumnArgMax` over the others.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowArgMax;

impl RowArgMax {
    fn argmax(x: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        let columns = shape.last().copied().unwrap_or(1);
        let mut out_shape = shape.to_vec();
        if let Some(last) = out_shape.last_mut() {
            *last = 1;
        }
        let mut argmax = Tensor::zero::<i64>(&out_shape)?;
        if columns == 0 {
            return Ok(argmax);
        }
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        {
            let mut out = argmax.try_as_plain_ram_mut()?;
            let out = out.as_slice_mut::<i64>()?;
            let tasks = out.chunks_mut(ROWS_PER_TASK).zip(x.chunks(ROWS_PER_TASK * columns));
            for_each_task(tasks, |(argmax, rows): (&mut [i64], &[f32])| {
                for (argmax, row) in argmax.iter_mut().zip(rows.chunks_exact(columns)) {
                    *argmax = man_simd::row_argmax(row) as i64;
                }
            });
        }
        Ok(argmax)
    }
}

named_op!(RowArgMax, "RowArgMax");

impl EvalOp for RowArgMax {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(Self::argmax(&inputs[0])?.into_tvalue()))
    }
}

impl TypedOp for RowArgMax {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        if let Some(last) = shape.last_mut() {
            *last = TDim::Val(1);
        }
        Ok(tvec!(i64::fact(shape)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argmax_model(shape: &[usize], axis: usize) -> TypedModel {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let argmax = model.wire_node("argmax", Reduce::new(tvec![axis], Reducer::ArgMax(false)), &[x]).unwrap();
        model.select_output_outlets(&argmax).unwrap();
        model
    }

    fn rewritten(model: &TypedModel) -> Option<TypedModel> {
        let node = model.nodes().iter().find(|n| n.name == "argmax").unwrap();
        let patch = rule(&(), model, node, "argmax", node.op_as::<Reduce>().unwrap()).unwrap()?;
        let mut model = model.clone();
        patch.apply(&mut model).unwrap();
        Some(model)
    }

    /// Against tract's own Reduce on the same tensor: the middle axis (the matcher's) with
    /// several column tasks and the last partial, the first axis, ties (many equal values)
    /// and a single row; and the last axis, with several row tasks, the last partial, rows of
    /// one value and rows off the 16 lanes.
    #[test]
    fn argmax_is_tracts_argmax() {
        for (shape, axis) in [
            (vec![3, 37, 1100], 1),
            (vec![5, 4, 3], 0),
            (vec![2, 50, 7], 1),
            (vec![2, 1, 9], 1),
            (vec![3, 45, 1025], 2),
            (vec![2, 70, 1], 2),
            (vec![130, 17], 1),
        ] {
            let len: usize = shape.iter().product();
            // Values from a small set, so that columns hold ties.
            let x: Vec<f32> = (0..len).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
            let x = Tensor::from_shape(&shape, &x).unwrap();
            let tracts = argmax_model(&shape, axis);
            let ours = rewritten(&tracts).expect("taken");
            let last = axis + 1 == shape.len();
            assert!(ours.nodes().iter().any(|n| if last { n.op_is::<RowArgMax>() } else { n.op_is::<ColumnArgMax>() }));
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap().remove(0);
            assert_eq!(run(ours), run(tracts), "{shape:?} over {axis}");
        }
    }
}
