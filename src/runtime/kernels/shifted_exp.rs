//! `ShiftedExp`: K = exp(x − c) with c = rowmax(x) over the last axis, and K's row sums
//! beside it, x optionally a row-broadcast sum z + v: the scaling-form Sinkhorn's block
//! start (K = exp(Z + v − c), then the first iteration's K·1), and the first half of a
//! log-sum-exp. tract runs it as up to five passes over the tensor (the add, the max, the
//! subtraction, the exp, the sum; 50 MB each at 2048 keypoints, beyond any cache); here each
//! row is read once, made in L1 (`man_simd::shifted_exp`), and written once.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Add, Exp, Sub};
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

use super::broadcast::RowOffsets;
use super::{for_each_task, fused_patch, is_binary, is_unary, sole_consumer};

/// Rows per task: whole rows of a few thousand floats, several per task to outweigh handing
/// it out.
const ROWS_PER_TASK: usize = 16;

/// Inputs x, or z and a row-broadcast v (x = z + v); outputs K = exp(x − c) (x's shape), c
/// and K's row sums (x's shape with a last axis of 1).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ShiftedExp;

/// The rule, on the Exp.
pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    _: &ElementWiseOp,
) -> TractResult<Option<TypedModelPatch>> {
    if !is_unary::<Exp>(node) {
        return Ok(None);
    }
    // exp(x − c): a Sub read by the Exp alone, of x and of c = max(x) over the last axis.
    let sub = model.node(node.inputs[0].node);
    if !is_binary::<Sub>(sub) || sole_consumer(model, sub).map(|n| n.id) != Some(node.id) {
        return Ok(None);
    }
    let (x, c) = (sub.inputs[0], sub.inputs[1]);
    let max = model.node(c.node);
    let fact = model.outlet_fact(x)?;
    let Some(shape) = fact.shape.as_concrete().map(|s| s.to_vec()) else { return Ok(None) };
    let last = shape.len().wrapping_sub(1);
    let is_row_max = |n: &TypedNode, reducer: Reducer| {
        n.op_as::<Reduce>().is_some_and(|r| r.reducer == reducer && r.axes.as_slice() == [last])
    };
    if shape.is_empty() || shape[last] == 0 || fact.datum_type != f32::datum_type() {
        return Ok(None);
    }
    if !is_row_max(max, Reducer::Max) || max.inputs[0] != x {
        return Ok(None);
    }
    // x = z + v is taken in when nothing else reads x.
    let x_node = model.node(x.node);
    let readers: Vec<usize> = x_node.outputs[x.slot].successors.iter().map(|s| s.node).collect();
    let only_ours = !model.outputs.contains(&x) && readers.iter().all(|&r| r == max.id || r == sub.id);
    let is_add = is_binary::<Add>(x_node);
    let mut inputs = tvec![x];
    if only_ours && is_add {
        let facts = model.node_input_facts(x_node.id)?;
        let shapes: Vec<Option<&[usize]>> = facts.iter().map(|f| f.shape.as_concrete()).collect();
        let f32s = facts.iter().all(|f| f.datum_type == f32::datum_type());
        if let (true, [Some(a), Some(b)]) = (f32s, shapes.as_slice()) {
            if *a == shape.as_slice() && by_rows(a, b) {
                inputs = tvec![x_node.inputs[0], x_node.inputs[1]];
            } else if *b == shape.as_slice() && by_rows(b, a) {
                inputs = tvec![x_node.inputs[1], x_node.inputs[0]];
            }
        }
    }
    let name = format!("{}.shifted", node.name);
    let (mut patch, fused) = fused_patch(model, name, ShiftedExp, &inputs, &[OutletId::new(node.id, 0), c])?;
    // K's row sums where the graph takes them (the block's first iteration).
    for reader in &node.outputs[0].successors {
        let sum = model.node(reader.node);
        if is_row_max(sum, Reducer::Sum) {
            patch.shunt_outside(model, OutletId::new(sum.id, 0), fused[2])?;
        }
    }
    Ok(Some(patch))
}

/// Whether `row` is `full` or broadcasts over it by whole rows: the same rank and last axis,
/// every other axis equal or 1.
fn by_rows(full: &[usize], row: &[usize]) -> bool {
    row.len() == full.len() && row.last() == full.last() && full.iter().zip(row).all(|(&f, &r)| r == f || r == 1)
}

/// A task's rows of K, with their c and sums.
type TaskRows<'a> = ((&'a mut [f32], &'a mut [f32]), &'a mut [f32]);

impl ShiftedExp {
    /// K, c and the row sums of x (`inputs[0]`), or of z + v (`inputs[0]`, `inputs[1]`).
    fn eval_rows(inputs: &[TValue]) -> TractResult<[Tensor; 3]> {
        let shape = inputs[0].shape();
        let n = shape[shape.len() - 1];
        let mut column = shape.to_vec();
        *column.last_mut().expect("rank ≥ 1") = 1;
        let plain = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<TVec<_>>>()?;
        let x = plain[0].as_slice::<f32>()?;
        let row = match plain.get(1) {
            Some(v) => Some((v.as_slice::<f32>()?, RowOffsets::new(shape, inputs[1].shape()))),
            None => None,
        };
        // SAFETY: every element is written below (the tasks' chunks cover all three).
        let mut out = unsafe {
            [
                Tensor::uninitialized::<f32>(shape)?,
                Tensor::uninitialized::<f32>(&column)?,
                Tensor::uninitialized::<f32>(&column)?,
            ]
        };
        {
            let [k, c, s] = &mut out;
            let (mut k, mut c, mut s) =
                (k.try_as_plain_ram_mut()?, c.try_as_plain_ram_mut()?, s.try_as_plain_ram_mut()?);
            let (k, c, s) = (k.as_slice_mut::<f32>()?, c.as_slice_mut::<f32>()?, s.as_slice_mut::<f32>()?);
            let task = |(index, ((k, c), s)): (usize, TaskRows)| {
                for (r, ((k, c), s)) in k.chunks_mut(n).zip(c.iter_mut()).zip(s.iter_mut()).enumerate() {
                    let at = (index * ROWS_PER_TASK + r) * n;
                    match &row {
                        Some((v, offsets)) => man_simd::add(k, &x[at..at + n], &v[offsets.of(at / n)..][..n]),
                        None => k.copy_from_slice(&x[at..at + n]),
                    }
                    (*c, *s) = man_simd::shifted_exp(k);
                }
            };
            let chunks =
                k.chunks_mut(n * ROWS_PER_TASK).zip(c.chunks_mut(ROWS_PER_TASK)).zip(s.chunks_mut(ROWS_PER_TASK));
            for_each_task(chunks.enumerate(), task);
        }
        Ok(out)
    }
}

named_op!(ShiftedExp, "ShiftedExp");

impl EvalOp for ShiftedExp {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(Self::eval_rows(&inputs)?.into_iter().map(|t| t.into_tvalue()).collect())
    }
}

impl TypedOp for ShiftedExp {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let shape = inputs[0].shape.to_tvec();
        let mut column = shape.clone();
        *column.last_mut().ok_or_else(|| format_err!("ShiftedExp: x must have an axis"))? = TDim::Val(1);
        Ok(tvec!(f32::fact(shape), f32::fact(column.clone()), f32::fact(column)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::binary::TypedBinOp;
    use tract_onnx::tract_core::ops::math::{add, exp, sub};

    /// The block start as the decluttered graph has it: x = z (+ v), c = max(x), K = exp(x −
    /// c), K's row sums; outputs K, c and the sums, and x itself if `x_out`.
    fn block_start(shape: &[usize], v_shape: Option<&[usize]>, x_out: bool) -> TypedModel {
        let mut model = TypedModel::default();
        let z = model.add_source("z", f32::fact(shape)).unwrap();
        let x = match v_shape {
            Some(v_shape) => {
                let v = model.add_source("v", f32::fact(v_shape)).unwrap();
                model.wire_node("x", add(), &[z, v]).unwrap()[0]
            }
            None => z,
        };
        let last = shape.len() - 1;
        let c = model.wire_node("c", Reduce::new(tvec![last], Reducer::Max), &[x]).unwrap();
        let shifted = model.wire_node("shifted", sub(), &[x, c[0]]).unwrap();
        let k = model.wire_node("k", exp(), &shifted).unwrap();
        let sums = model.wire_node("sums", Reduce::new(tvec![last], Reducer::Sum), &k).unwrap();
        let mut outputs = vec![k[0], c[0], sums[0]];
        if x_out {
            outputs.push(x);
        }
        model.select_output_outlets(&outputs).unwrap();
        model
    }

    fn fused(mut model: TypedModel) -> TypedModel {
        let anchor = model.nodes().iter().find(|n| n.name == "k").unwrap().clone();
        let patch = rule(&(), &model, &anchor, "k", anchor.op_as::<ElementWiseOp>().unwrap()).unwrap().expect("fuses");
        patch.apply(&mut model).unwrap();
        model.into_compact().unwrap()
    }

    /// K, c and the sums against their definitions in f64: with v broadcast over the middle
    /// axis (the Sinkhorn's) and over the first, without v, rows longer and shorter than the
    /// exp kernel's 32 lanes, several tasks with the last partial, one element; and with x a
    /// model output the sum is not taken in.
    #[test]
    fn shifted_exp_is_the_block_start() {
        // x's shape, v's (if any), whether x is also a model output.
        type Case<'a> = (&'a [usize], Option<&'a [usize]>, bool);
        let cases: [Case; 6] = [
            (&[3, 37, 53], Some(&[3, 1, 53]), false),
            (&[2, 40, 7], Some(&[1, 40, 7]), false),
            (&[3, 37, 53], None, false),
            (&[2, 5, 2049], Some(&[2, 1, 2049]), false),
            (&[1, 1, 1], Some(&[1, 1, 1]), false),
            (&[3, 37, 53], Some(&[3, 1, 53]), true),
        ];
        for (shape, v_shape, x_out) in cases {
            let case = format!("{shape:?} + {v_shape:?}, x out {x_out}");
            let value = |seed: usize| move |i: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 20.0 - 25.0;
            let z: Vec<f32> = (0..shape.iter().product()).map(value(1)).collect();
            let v: Vec<f32> = v_shape.map_or(vec![], |s| (0..s.iter().product()).map(value(2)).collect());
            let model = fused(block_start(shape, v_shape, x_out));
            assert_eq!(model.nodes().iter().filter(|n| n.op_is::<ShiftedExp>()).count(), 1, "{case}");
            let tract_ops = model.nodes().iter().filter(|n| n.op_is::<Reduce>() || n.op_is::<ElementWiseOp>()).count();
            assert_eq!(tract_ops, 0, "{case}: the max, exp and sum fused away");
            let adds = model.nodes().iter().filter(|n| n.op_is::<TypedBinOp>()).count();
            assert_eq!(adds, (v_shape.is_some() && x_out) as usize, "{case}: z + v taken in unless read elsewhere");
            let mut inputs = tvec![Tensor::from_shape(shape, &z).unwrap().into_tvalue()];
            if let Some(v_shape) = v_shape {
                inputs.push(Tensor::from_shape(v_shape, &v).unwrap().into_tvalue());
            }
            let got = model.into_runnable().unwrap().run(inputs).unwrap();
            let plain = [0, 1, 2].map(|i| got[i].try_as_plain_ram().unwrap());
            let [k, c, sums] = [0, 1, 2].map(|i| plain[i].as_slice::<f32>().unwrap());
            let n = shape[shape.len() - 1];
            let offsets = v_shape.map(|s| RowOffsets::new(shape, s));
            for r in 0..z.len() / n {
                let x: Vec<f64> = (0..n)
                    .map(|j| z[r * n + j] as f64 + offsets.as_ref().map_or(0.0, |o| v[o.of(r) + j] as f64))
                    .collect();
                let max = x.iter().copied().fold(f64::MIN, f64::max);
                assert!((c[r] as f64 - max).abs() <= 1e-5 * max.abs().max(1.0), "{case}: c[{r}]");
                let mut sum = 0.0;
                for j in 0..n {
                    let want = (x[j] - max).exp();
                    sum += want;
                    assert!((k[r * n + j] as f64 - want).abs() <= 1e-5, "{case}: K[{r}, {j}]");
                }
                assert!((sums[r] as f64 - sum).abs() <= 1e-5 * sum, "{case}: sums[{r}]");
            }
        }
    }

    /// A max over another axis, or an exp of something else, is left to tract.
    #[test]
    fn shifted_exp_refuses_other_reductions() {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([2, 3, 4])).unwrap();
        let c = model.wire_node("c", Reduce::new(tvec![1], Reducer::Max), &[x]).unwrap();
        let shifted = model.wire_node("shifted", sub(), &[x, c[0]]).unwrap();
        let k = model.wire_node("k", exp(), &shifted).unwrap();
        let direct = model.wire_node("direct", exp(), &[x]).unwrap();
        model.select_output_outlets(&[k[0], direct[0]]).unwrap();
        for name in ["k", "direct"] {
            let node = model.nodes().iter().find(|n| n.name == name).unwrap();
            assert!(rule(&(), &model, node, name, node.op_as::<ElementWiseOp>().unwrap()).unwrap().is_none(), "{name}");
        }
    }
}
