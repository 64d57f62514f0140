//! `GatherPixels`: a Gather over the pixels of a feature map, which the graph writes as a
//! reshape merging the map's trailing axes ([1, C, H, W] → [1, C, H·W]) and a Gather along the
//! merged axis (ALIKE's descriptors at the keypoints' taps). tract's reshape of a value that
//! another node also reads (the map feeds the next block too) copies the whole map first (at
//! full resolution 20–37 MB, and in a fresh process every fresh page of it faulted in); here
//! the taps are read from the map where it lies, channels split over tract's pool.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Gather;
use tract_onnx::tract_core::ops::change_axes::AxisOp;

use super::{for_each_task, fused_patch, sole_consumer};

/// Gathers along the trailing `merged` axes of a contiguous f32 tensor, taken as one axis
/// (of their product), by i64 indices (negative ones count from the end, as in Gather).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct GatherPixels {
    merged: usize,
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Gather,
) -> TractResult<Option<TypedModelPatch>> {
    let reshape = model.node(node.inputs[0].node);
    let Some(AxisOp::Reshape(at, from, to)) = reshape.op_as::<AxisOp>() else { return Ok(None) };
    if sole_consumer(model, reshape).map(|n| n.id) != Some(node.id) || op.output_type.is_some() {
        return Ok(None);
    }
    let (data, indices) = (model.outlet_fact(reshape.inputs[0])?, model.outlet_fact(node.inputs[1])?);
    let Some(shape) = data.shape.as_concrete() else { return Ok(None) };
    // The reshape merges the trailing axes into one, and the Gather runs along it.
    let trailing = at + from.len() == shape.len() && to.len() == 1 && op.axis == *at && from.len() >= 2;
    let plain = data.datum_type == f32::datum_type() && indices.datum_type == i64::datum_type();
    if !trailing || !plain || data.konst.is_some() {
        return Ok(None);
    }
    let kernel = GatherPixels { merged: from.len() };
    let (name, inputs) = (format!("{}.pixels", node.name), [reshape.inputs[0], node.inputs[1]]);
    Ok(Some(fused_patch(model, name, kernel, &inputs, &[OutletId::new(node.id, 0)])?.0))
}

impl GatherPixels {
    fn output_shape<D: Clone>(&self, data: &[D], indices: &[D]) -> TractResult<TVec<D>> {
        ensure!(data.len() >= self.merged, "GatherPixels: {} axes to merge in a rank-{} map", self.merged, data.len());
        let mut shape: TVec<D> = data[..data.len() - self.merged].into();
        shape.extend(indices.iter().cloned());
        Ok(shape)
    }

    fn gather(&self, data: &Tensor, indices: &Tensor) -> TractResult<Tensor> {
        let shape = self.output_shape(data.shape(), indices.shape())?;
        let pixels: usize = data.shape()[data.rank() - self.merged..].iter().product();
        let indices = indices.try_as_plain_ram()?;
        let resolved = indices
            .as_slice::<i64>()?
            .iter()
            .map(|&i| {
                let at = if i < 0 { i + pixels as i64 } else { i };
                usize::try_from(at)
                    .ok()
                    .filter(|&at| at < pixels)
                    .ok_or_else(|| format_err!("GatherPixels: index {i} outside a map of {pixels} pixels"))
            })
            .collect::<TractResult<Vec<usize>>>()?;
        let mut out = Tensor::zero::<f32>(&shape)?;
        if resolved.is_empty() || pixels == 0 {
            return Ok(out);
        }
        {
            let data = data.try_as_plain_ram()?;
            let data = data.as_slice::<f32>()?;
            let mut plain = out.try_as_plain_ram_mut()?;
            let rows = plain.as_slice_mut::<f32>()?;
            let planes = data.chunks_exact(pixels).zip(rows.chunks_exact_mut(resolved.len()));
            for_each_task(planes, |(plane, row)| man_simd::gather(row, plane, &resolved));
        }
        Ok(out)
    }
}

named_op!(GatherPixels, "GatherPixels");

impl EvalOp for GatherPixels {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.gather(&inputs[0], &inputs[1])?.into_tvalue()))
    }
}

impl TypedOp for GatherPixels {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.output_shape(&inputs[0].shape, &inputs[1].shape)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The graph's form: a map reshaped to merge its last two axes, then gathered along them,
    /// with the map also read by another node (as the next block reads it).
    fn gather_model(shape: &[usize], indices: &Tensor, axis: usize) -> TypedModel {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let rank = shape.len();
        let from: TVec<TDim> = shape[rank - 2..].iter().map(|&n| n.into()).collect();
        let to: TVec<TDim> = tvec![(shape[rank - 2] * shape[rank - 1]).into()];
        let flat = model.wire_node("flat", AxisOp::Reshape(rank - 2, from, to), &[x]).unwrap();
        let index = model.add_const("index", indices.clone()).unwrap();
        let gather = Gather { axis, output_type: None };
        let gathered = model.wire_node("gather", gather, &[flat[0], index]).unwrap();
        let other = model.wire_node("other", tract_onnx::tract_core::ops::math::square(), &[x]).unwrap();
        model.select_output_outlets(&[gathered[0], other[0]]).unwrap();
        model
    }

    fn rewritten(model: &TypedModel) -> TypedModel {
        let mut ours = model.clone();
        Rewriter::<()>::default().with_rule_for::<Gather>("gather-pixels", rule).rewrite(&(), &mut ours).unwrap();
        ours
    }

    /// Against tract's reshape and Gather on the same values: indices of rank 1 and 2, a
    /// negative one, the first and last pixels; a Gather along another axis is left to tract,
    /// and an index past the map is an error, not a read outside it.
    #[test]
    fn gather_pixels_is_the_reshape_and_gather() {
        let shape = [1, 3, 5, 7];
        let x: Vec<f32> = (0..105).map(|i| i as f32 * 0.5 - 20.0).collect();
        let x = Tensor::from_shape(&shape, &x).unwrap();
        for indices in [Tensor::from_shape(&[4], &[0i64, 34, -1, 17]).unwrap(), tensor2(&[[3i64, 9, 0], [33, 1, 2]])] {
            let tracts = gather_model(&shape, &indices, 2);
            let ours = rewritten(&tracts);
            assert!(ours.nodes().iter().any(|n| n.op_is::<GatherPixels>()), "taken");
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap();
            assert_eq!(run(ours), run(tracts), "indices {indices:?}");
        }
        let along_channels = gather_model(&shape, &tensor1(&[0i64, 2]), 1);
        assert!(!rewritten(&along_channels).nodes().iter().any(|n| n.op_is::<GatherPixels>()));
        let past = GatherPixels { merged: 2 }.gather(&x, &tensor1(&[35i64]));
        assert!(past.unwrap_err().to_string().contains("index 35 outside a map of 35 pixels"));
    }
}
