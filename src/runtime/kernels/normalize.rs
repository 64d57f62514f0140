//! `L2Normalize`: x / max(‖x‖₂, ε) along an axis that is not the last (ALIKE's dense map,
//! [1, 128, H, W] normalised over its channels), of x or of a range of x along that axis (the
//! head's slice of the 128 descriptor channels out of 129). tract runs it as the Slice, the
//! Square, the Sum, the Sqrt, the Max, the Recip and the product: four passes over the map
//! (157 MB at 640×480, beyond any cache). Here each task takes a strip of columns across the
//! axis, small enough to stay in cache between summing its squares and scaling it: the map is
//! read once and written once.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::math::{Max, Mul, Recip, Sqrt, Square};
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

use super::{for_each_task, fused_patch, is_binary, is_unary, sole_consumer, ColumnStrips};

/// Floats of a task's strip (rows × columns): 128 KB, in L2 between its two passes.
const STRIP_FLOATS: usize = 32 * 1024;

/// The rows `rows` of x along `axis` (all of them, or the range a Slice took), each column
/// divided by the larger of its norm over those rows and ε.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct L2Normalize {
    axis: usize,
    rows: (usize, usize),
    /// ε's bits (an f32, kept as bits so that the op is `Eq` and `Hash`).
    epsilon: u32,
}

/// The rule, on the Square: Square → Sum over one axis → Sqrt → Max with a constant ε →
/// Recip → the product with x, each read by the next alone; x's Slice along the same axis is
/// taken in when nothing else reads it.
pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    _: &ElementWiseOp,
) -> TractResult<Option<TypedModelPatch>> {
    if !is_unary::<Square>(node) {
        return Ok(None);
    }
    let x = node.inputs[0];
    let fact = model.outlet_fact(x)?;
    let Some(shape) = fact.shape.as_concrete().map(|s| s.to_vec()) else { return Ok(None) };
    if fact.datum_type != f32::datum_type() {
        return Ok(None);
    }
    let Some(sum) = sole_consumer(model, node) else { return Ok(None) };
    let Some(&[axis]) = sum.op_as::<Reduce>().filter(|r| r.reducer == Reducer::Sum).map(|r| r.axes.as_slice()) else {
        return Ok(None);
    };
    // Strips of columns need columns: the last axis, or a few columns, stay tract's.
    if shape[axis + 1..].iter().product::<usize>() < 16 {
        return Ok(None);
    }
    let Some(sqrt) = sole_consumer(model, sum).filter(|n| is_unary::<Sqrt>(n)) else { return Ok(None) };
    let Some(max) = sole_consumer(model, sqrt).filter(|n| is_binary::<Max>(n)) else { return Ok(None) };
    let Some(epsilon) = max.inputs.iter().find(|&&i| i != OutletId::new(sqrt.id, 0)).map(|&i| model.outlet_fact(i))
    else {
        return Ok(None);
    };
    let Some(epsilon) = epsilon?.konst.as_ref().filter(|k| k.len() == 1 && k.datum_type() == f32::datum_type()) else {
        return Ok(None);
    };
    let epsilon = epsilon.cast_to_scalar::<f32>()?;
    let Some(recip) = sole_consumer(model, max).filter(|n| is_unary::<Recip>(n)) else { return Ok(None) };
    let Some(product) = sole_consumer(model, recip).filter(|n| is_binary::<Mul>(n)) else {
        return Ok(None);
    };
    if !product.inputs.contains(&x) || model.outlet_fact(OutletId::new(product.id, 0))?.shape != fact.shape {
        return Ok(None);
    }
    // x = Slice(y) along the same axis, read by the Square and the product alone.
    let (mut input, mut rows) = (x, (0, shape[axis]));
    let producer = model.node(x.node);
    if let Some(slice) = producer.op_as::<Slice>().filter(|s| s.axis == axis) {
        let readers: Vec<usize> = producer.outputs[0].successors.iter().map(|s| s.node).collect();
        let only_ours = !model.outputs.contains(&x) && readers.iter().all(|&r| r == node.id || r == product.id);
        if let (true, Ok(start), Ok(end)) = (only_ours, slice.start.to_usize(), slice.end.to_usize()) {
            (input, rows) = (producer.inputs[0], (start, end));
        }
    }
    let kernel = L2Normalize { axis, rows, epsilon: epsilon.to_bits() };
    let name = format!("{}.l2-normalize", product.name);
    Ok(Some(fused_patch(model, name, kernel, &[input], &[OutletId::new(product.id, 0)])?.0))
}

impl L2Normalize {
    /// The axis, the rows along it that are normalised, and ε.
    pub(super) fn rows(&self) -> (usize, (usize, usize), f32) {
        (self.axis, self.rows, f32::from_bits(self.epsilon))
    }

    fn output_shape(&self, input: &[usize]) -> TVec<usize> {
        let mut shape: TVec<usize> = input.into();
        shape[self.axis] = self.rows.1 - self.rows.0;
        shape
    }

    fn normalize(&self, x: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        ensure!(self.rows.1 <= shape[self.axis], "L2Normalize: rows {:?} of {}", self.rows, shape[self.axis]);
        let (first_row, rows) = (self.rows.0, self.rows.1 - self.rows.0);
        let epsilon = f32::from_bits(self.epsilon);
        let columns: usize = shape[self.axis + 1..].iter().product();
        let input = ColumnStrips::new(shape, self.axis, (STRIP_FLOATS / rows.max(1)).clamp(16, columns.max(16)));
        let output = ColumnStrips { rows, ..input };
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        // SAFETY: every element is written below, each column by the task holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape(shape))? };
        if out.len() == 0 {
            return Ok(out);
        }
        // An address, not a pointer, so the tasks can go to tract's pool (Send).
        let y = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        for_each_task(0..output.tasks(), |task| {
            let columns = input.strip_columns(task);
            for r in 0..rows {
                // SAFETY: this strip's columns of output row r: inside the output, and
                // written by this task only.
                let out =
                    unsafe { std::slice::from_raw_parts_mut((y as *mut f32).add(output.start(task, r)), columns) };
                out.copy_from_slice(input.row(x, task, first_row + r));
            }
            // SAFETY: as above, the strip's rows, one after the other.
            unsafe {
                normalize_columns((y as *mut f32).add(output.start(task, 0)), [rows, columns], output.columns, epsilon)
            };
        });
        Ok(out)
    }
}

/// Divides each of the `columns` columns of the `rows` rows at `y` (`stride` apart) by the
/// larger of its norm and ε, in place: the squares summed row by row, then tract's Sqrt, Max
/// and Recip, then the products (the numbers of tract's ops one after the other, with the
/// sums over the rows in order).
///
/// # Safety
/// Each row's `columns` values at `y + r * stride` must be valid for reads and writes and
/// neither read nor written by anyone else during the call.
pub(super) unsafe fn normalize_columns(y: *mut f32, [rows, columns]: [usize; 2], stride: usize, epsilon: f32) {
    let mut scales = vec![0.0; columns];
    for r in 0..rows {
        man_simd::add_squares(&mut scales, std::slice::from_raw_parts(y.add(r * stride), columns));
    }
    for s in &mut scales {
        *s = 1.0 / s.sqrt().max(epsilon);
    }
    for r in 0..rows {
        man_simd::scale(std::slice::from_raw_parts_mut(y.add(r * stride), columns), &scales);
    }
}

named_op!(L2Normalize, "L2Normalize");

impl EvalOp for L2Normalize {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.normalize(&inputs[0])?.into_tvalue()))
    }
}

impl TypedOp for L2Normalize {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        shape[self.axis] = TDim::Val((self.rows.1 - self.rows.0) as i64);
        Ok(tvec!(f32::fact(shape)))
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::assert_outputs_agree;
    use super::*;
    use tract_onnx::tract_core::ops::array::Slice;

    /// x [2, 7, 3, 11] (a zero column among them, so that ε decides it), sliced to rows 1..6
    /// along axis 1 when `sliced`, then tract's normalisation: Square, Sum, Sqrt, Max with
    /// the constant ε, Recip, the product. `extra_reader`: the slice is also a model output.
    fn normalization(sliced: bool, extra_reader: bool, epsilon_is_constant: bool) -> TypedModel {
        let mut model = TypedModel::default();
        let shape = [2, 7, 3, 11];
        let mut x = model.add_source("x", f32::fact(shape)).unwrap();
        if sliced {
            x = model.wire_node("slice", Slice::new(1, 1, 6), &[x]).unwrap()[0];
        }
        let epsilon = if epsilon_is_constant {
            model.add_const("epsilon", tensor4(&[[[[1e-12f32]]]])).unwrap()
        } else {
            model.add_source("epsilon", f32::fact([1, 1, 1, 1])).unwrap()
        };
        let product = wire_normalization(&mut model, x, epsilon);
        let mut outputs = vec![product];
        if extra_reader {
            outputs.push(x);
        }
        model.select_output_outlets(&outputs).unwrap();
        model
    }

    /// x / max(‖x‖₂, ε) over axis 1 as tract's ops: Square, Sum, Sqrt, Max, Recip, Mul.
    pub(in crate::runtime::kernels) fn wire_normalization(
        model: &mut TypedModel,
        x: OutletId,
        epsilon: OutletId,
    ) -> OutletId {
        use tract_onnx::tract_core::ops::math;
        let mut wire =
            |name: &str, op: Box<dyn TypedOp>, inputs: &[OutletId]| model.wire_node(name, op, inputs).unwrap()[0];
        let square = wire("square", Box::new(math::square()), &[x]);
        let sum = wire("sum", Box::new(Reduce::new(tvec![1], Reducer::Sum)), &[square]);
        let norm = wire("sqrt", Box::new(math::sqrt()), &[sum]);
        let norm = wire("max", Box::new(math::max()), &[norm, epsilon]);
        let recip = wire("recip", Box::new(math::recip()), &[norm]);
        wire("product", Box::new(math::mul()), &[x, recip])
    }

    fn run(model: TypedModel, inputs: usize) -> TVec<TValue> {
        let values: Vec<f32> = (0..2 * 7 * 3 * 11)
            .map(|i| if i % 11 == 4 { 0.0 } else { ((i * 7919) % 200) as f32 / 50.0 - 2.0 })
            .collect();
        let mut feed = tvec![Tensor::from_shape(&[2, 7, 3, 11], &values).unwrap().into_tvalue()];
        if inputs == 2 {
            feed.push(tensor4(&[[[[1e-12f32]]]]).into_tvalue());
        }
        model.into_runnable().unwrap().run(feed).unwrap()
    }

    /// Against tract's own ops on the same values, plain and of a slice (taken in, or left to
    /// tract when something else reads the slice); an ε that is not a constant is refused.
    #[test]
    fn l2_normalize_is_tracts_normalization() {
        for (sliced, extra_reader, rows) in [(false, false, (0, 7)), (true, false, (1, 6)), (true, true, (0, 5))] {
            let tracts = normalization(sliced, extra_reader, true);
            let mut ours = tracts.clone();
            Rewriter::<()>::default()
                .with_rule_for::<ElementWiseOp>("l2-normalize", rule)
                .rewrite(&(), &mut ours)
                .unwrap();
            let kernel = ours.nodes().iter().find_map(|n| n.op_as::<L2Normalize>()).expect("taken");
            assert_eq!(kernel.rows, rows, "sliced {sliced}, read elsewhere {extra_reader}");
            let case = format!("sliced {sliced}, read elsewhere {extra_reader}");
            assert_outputs_agree(&run(ours, 1), &run(tracts, 1), 1e-6, &case);
        }
        let mut model = normalization(false, false, false);
        Rewriter::<()>::default()
            .with_rule_for::<ElementWiseOp>("l2-normalize", rule)
            .rewrite(&(), &mut model)
            .unwrap();
        assert!(!model.nodes().iter().any(|n| n.op_is::<L2Normalize>()), "an ε computed at run time");
        run(model, 2);
    }
}
