//! `ColumnSum`: ReduceSum of an f32 tensor over an axis that is not the last, with the axis
//! kept at 1: ALIKE's descriptors graph adds up the four corners and the four taps of every
//! keypoint so ([4, rows, C] over the first axis, six of them). tract walks each output
//! element's strided column on its own; here the rows are added in order into strips of the
//! output, the strips split over tract's pool, as `argmax::ColumnArgMax` does.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

use super::{reduced_f32_axis, ColumnStrips};

/// Columns per task: a slice of every row long enough for a vectorised add.
const COLUMNS_PER_TASK: usize = 1024;

/// The sum over `axis` (not the last) of an f32 tensor, with `axis` kept at 1.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ColumnSum {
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
    if op.reducer != Reducer::Sum || axis + 1 == rank {
        return Ok(None);
    }
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, ColumnSum { axis })?))
}

impl ColumnSum {
    fn sum(&self, x: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        let columns: usize = shape[self.axis + 1..].iter().product();
        let mut out_shape = shape.to_vec();
        out_shape[self.axis] = 1;
        let mut sum = Tensor::zero::<f32>(&out_shape)?;
        if columns == 0 || shape[self.axis] == 0 {
            return Ok(sum);
        }
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        let strips = ColumnStrips::new(shape, self.axis, COLUMNS_PER_TASK);
        strips.for_each_reduced(sum.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?, |task, sum| {
            for r in 0..shape[self.axis] {
                man_simd::axpy(sum, 1.0, strips.row(x, task, r));
            }
        });
        Ok(sum)
    }
}

named_op!(ColumnSum, "ColumnSum");

impl EvalOp for ColumnSum {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.sum(&inputs[0])?.into_tvalue()))
    }
}

impl TypedOp for ColumnSum {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        shape[self.axis] = TDim::Val(1);
        Ok(tvec!(f32::fact(shape)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sum_model(shape: &[usize], axis: usize) -> TypedModel {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let sum = model.wire_node("sum", Reduce::new(tvec![axis], Reducer::Sum), &[x]).unwrap();
        model.select_output_outlets(&sum).unwrap();
        model
    }

    /// Against tract's own Reduce on the same tensor: the first axis (the descriptors graph's)
    /// with several column tasks and the last partial, a middle axis, a single row, and NaN and
    /// ∞ passed through; the last axis is left to tract.
    #[test]
    fn column_sum_is_tracts_sum() {
        for (shape, axis) in [(vec![4, 600, 7], 0), (vec![3, 5, 1030], 1), (vec![2, 1, 9], 1), (vec![1, 3, 4], 0)] {
            let len: usize = shape.iter().product();
            let mut x: Vec<f32> = (0..len).map(|i| ((i * 7919) % 1013) as f32 / 97.0 - 5.0).collect();
            x[len / 2] = f32::NAN;
            x[len / 3] = f32::INFINITY;
            let x = Tensor::from_shape(&shape, &x).unwrap();
            let tracts = sum_model(&shape, axis);
            let node = tracts.nodes().iter().find(|n| n.name == "sum").unwrap();
            let patch = rule(&(), &tracts, node, "sum", node.op_as::<Reduce>().unwrap()).unwrap().expect("taken");
            let mut ours = tracts.clone();
            patch.apply(&mut ours).unwrap();
            assert!(ours.nodes().iter().any(|n| n.op_is::<ColumnSum>()));
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap();
            super::super::assert_outputs_agree(&run(ours), &run(tracts), 1e-5, &format!("{shape:?} over {axis}"));
        }
        let last = sum_model(&[3, 4], 1);
        let node = last.nodes().iter().find(|n| n.name == "sum").unwrap();
        assert!(rule(&(), &last, node, "sum", node.op_as::<Reduce>().unwrap()).unwrap().is_none());
    }
}
