//! `Dustbins`: the scores [A, M, N] with the dustbins' column [A, M, C] beside them and row
//! [A, R, N + C] below, [A, M + R, N + C] (design §3's Z, C = R = 1), in one pass. The graph
//! writes it as two Concats, along the last axis and then along the rows; tract runs each as a
//! copy of its own, so Z was written twice and read once more (at 1024 keypoints, three arms:
//! 12.6 MB each time). Here each output row is its score row then its column values, copied
//! once, rows split over tract's pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::TypedConcat;

use super::{for_each_task, fused_patch, sole_consumer};

/// Output rows per task: about 64 K values at N = 1024, enough to outweigh handing it out.
const ROWS_PER_TASK: usize = 64;

/// [x, column] along the last axis, then that and `row` along the rows: x [A, M, N], column
/// [A, M, C], row [A, R, N + C] → [A, M + R, N + C], f32.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Dustbins;

named_op!(Dustbins, "Dustbins");

/// A Concat along axis 1 of two rank-3 f32 parts, the first of them a Concat along axis 2 of
/// two parts that it alone reads.
pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &TypedConcat,
) -> TractResult<Option<TypedModelPatch>> {
    if op.axis != 1 || node.inputs.len() != 2 {
        return Ok(None);
    }
    let inner = model.node(node.inputs[0].node);
    let beside = inner.op_as::<TypedConcat>().is_some_and(|c| c.axis == 2 && inner.inputs.len() == 2);
    if !beside || sole_consumer(model, inner).map(|n| n.id) != Some(node.id) {
        return Ok(None);
    }
    let inputs = [inner.inputs[0], inner.inputs[1], node.inputs[1]];
    for input in inputs {
        let fact = model.outlet_fact(input)?;
        if fact.datum_type != f32::datum_type() || fact.shape.as_concrete().is_none_or(|s| s.len() != 3) {
            return Ok(None);
        }
    }
    let name = format!("{}.dustbins", node.name);
    Ok(Some(fused_patch(model, name, Dustbins, &inputs, &[OutletId::new(node.id, 0)])?.0))
}

impl Dustbins {
    /// The parts' shapes, checked against each other: ([A, M, N], C, R).
    fn sizes(x: &[usize], column: &[usize], row: &[usize]) -> TractResult<([usize; 3], usize, usize)> {
        let (&[a, m, n], &[ca, cm, c], &[ra, r, rw]) = (x, column, row) else {
            bail!("Dustbins: parts of rank 3, not {x:?}, {column:?} and {row:?}")
        };
        ensure!(
            ca == a && cm == m && ra == a && rw == n + c,
            "Dustbins: parts {x:?}, {column:?} and {row:?} do not fit"
        );
        Ok(([a, m, n], c, r))
    }
}

impl EvalOp for Dustbins {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(Self::join(&inputs)?.into_tvalue()))
    }
}

impl Dustbins {
    /// The output of x, column and row.
    fn join(inputs: &[TValue]) -> TractResult<Tensor> {
        let ([a, m, n], c, r) = Self::sizes(inputs[0].shape(), inputs[1].shape(), inputs[2].shape())?;
        let parts = inputs.iter().map(|t| t.try_as_plain_ram()?.as_slice::<f32>()).collect::<TractResult<TVec<_>>>()?;
        let (x, column, row) = (parts[0], parts[1], parts[2]);
        let (rows, width) = (m + r, n + c);
        // SAFETY: every element is written below: each output row by the task holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[a, rows, width])? };
        // An address, not a pointer, so that the tasks can go to tract's pool (Send); each
        // writes only its own rows.
        let output = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let tasks = (0..a).flat_map(|arm| (0..rows).step_by(ROWS_PER_TASK).map(move |first| (arm, first)));
        for_each_task(tasks, |(arm, first)| {
            for i in first..(first + ROWS_PER_TASK).min(rows) {
                // SAFETY: output row i of this arm, inside the output and this task's alone.
                let out = unsafe {
                    std::slice::from_raw_parts_mut((output as *mut f32).add((arm * rows + i) * width), width)
                };
                if i < m {
                    out[..n].copy_from_slice(&x[(arm * m + i) * n..][..n]);
                    out[n..].copy_from_slice(&column[(arm * m + i) * c..][..c]);
                } else {
                    out.copy_from_slice(&row[(arm * r + i - m) * width..][..width]);
                }
            }
        });
        Ok(out)
    }
}

impl TypedOp for Dustbins {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let shape =
            |i: usize| inputs[i].shape.as_concrete().map(|s| s.to_vec()).context("Dustbins needs concrete shapes");
        let ([a, m, n], c, r) = Self::sizes(&shape(0)?, &shape(1)?, &shape(2)?)?;
        Ok(tvec!(f32::fact([a, m + r, n + c])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the output written out element by element, at sizes on and off a task's rows,
    /// with a column and a row of one (the dustbins) and of several.
    #[test]
    fn dustbins_are_the_two_concats() {
        for ([a, m, n], c, r) in [([3, 5, 7], 1, 1), ([2, 130, 9], 2, 3), ([1, 1, 1], 1, 1)] {
            let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
            let part = |shape: [usize; 3], salt: usize| -> (Vec<f32>, TValue) {
                let values: Vec<f32> = (0..shape.iter().product()).map(|i| value(i, salt)).collect();
                (values.clone(), Tensor::from_shape(&shape, &values).unwrap().into_tvalue())
            };
            let ((x, xt), (column, ct), (row, rt)) = (part([a, m, n], 1), part([a, m, c], 2), part([a, r, n + c], 3));
            let out = Dustbins::join(&[xt, ct, rt]).unwrap();
            assert_eq!(out.shape(), &[a, m + r, n + c]);
            let out = out.try_as_plain_ram().unwrap();
            let out = out.as_slice::<f32>().unwrap();
            for (arm, i, j) in (0..a).flat_map(|arm| (0..m + r).flat_map(move |i| (0..n + c).map(move |j| (arm, i, j))))
            {
                let want = match (i < m, j < n) {
                    (true, true) => x[(arm * m + i) * n + j],
                    (true, false) => column[(arm * m + i) * c + j - n],
                    (false, _) => row[(arm * r + i - m) * (n + c) + j],
                };
                assert_eq!(
                    out[(arm * (m + r) + i) * (n + c) + j],
                    want,
                    "{a}×{m}×{n} with {c} and {r} at ({arm}, {i}, {j})"
                );
            }
        }
    }

    #[test]
    fn parts_that_do_not_fit_are_named() {
        let part = |shape: &[usize]| Tensor::zero::<f32>(shape).unwrap().into_tvalue();
        let err = Dustbins::join(&[part(&[2, 3, 4]), part(&[2, 3, 1]), part(&[2, 1, 4])]).unwrap_err();
        assert!(format!("{err:?}").contains("do not fit"), "{err:?}");
    }
}
