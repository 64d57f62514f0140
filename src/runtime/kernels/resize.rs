//! `Resize2d`: tract's Resize of an NCHW map along its height and width only (ALIKE's
//! aggregation upsamples each block's map to full resolution, bilinear, `align_corners`).
//! tract resamples axis by axis on one thread, copying the whole tensor into a vector first;
//! here each channel plane goes through both axes on its own, planes split over tract's pool,
//! with tract's own plans (the same taps and weights), the width first. Any other form (a
//! batch or channel axis resized) runs tract's op. A Slice of the first rows or columns of
//! its output that alone reads it is taken in (ALIKE's maps upsampled to the padded size and
//! cropped back to the image): only the rows and columns kept are computed and written.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::nn::resize::{AxisPlan, Resize};

use super::{for_each_task, fused_patch, sole_consumer};

/// tract's `resize`, with the plane-by-plane path for f32 NCHW maps.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Resize2d {
    resize: Resize,
    /// The output's rows and columns kept (a crop taken in), where not all.
    kept: [Option<usize>; 2],
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Resize,
) -> TractResult<Option<TypedModelPatch>> {
    let input = model.outlet_fact(node.inputs[0])?;
    let output = model.outlet_fact(OutletId::new(node.id, 0))?;
    let (Some(x), Some(y)) = (input.shape.as_concrete(), output.shape.as_concrete()) else { return Ok(None) };
    let planar = x.len() == 4 && y.len() == 4 && x[..2] == y[..2];
    if !planar || input.datum_type != f32::datum_type() {
        return Ok(None);
    }
    let kernel = Resize2d { resize: op.clone(), kept: [None; 2] };
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?))
}

/// The rule for a Slice of the first rows or columns of a `Resize2d`'s output, which nothing
/// else reads: the resize keeps only those.
pub fn crop_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &Slice,
) -> TractResult<Option<TypedModelPatch>> {
    let producer = model.node(node.inputs[0].node);
    let Some(resize) = producer.op_as::<Resize2d>() else { return Ok(None) };
    let (Ok(0), Ok(end)) = (op.start.to_usize(), op.end.to_usize()) else { return Ok(None) };
    if !(2..4).contains(&op.axis) || sole_consumer(model, producer).map(|n| n.id) != Some(node.id) {
        return Ok(None);
    }
    let mut kept = resize.kept;
    kept[op.axis - 2] = Some(end);
    let kernel = Resize2d { kept, ..resize.clone() };
    let name = format!("{}.cropped", producer.name);
    Ok(Some(fused_patch(model, name, kernel, &producer.inputs, &[OutletId::new(node.id, 0)])?.0))
}

impl Resize2d {
    /// The rows and columns kept of an output of `rows` × `columns`.
    fn kept_size(&self, rows: usize, columns: usize) -> [usize; 2] {
        [self.kept[0].unwrap_or(rows).min(rows), self.kept[1].unwrap_or(columns).min(columns)]
    }

    /// The output shape and per-axis scales, as tract's Resize computes them.
    fn shape_and_scales(&self, inputs: &[TValue]) -> TractResult<(TVec<usize>, TVec<f32>)> {
        let input = inputs[0].shape();
        let scales = self.resize.optional_scales_input.and_then(|i| inputs.get(i));
        let sizes = self.resize.optional_sizes_input.and_then(|i| inputs.get(i));
        let output = self.resize.compute_output_shape(input, scales.map(|t| &**t), sizes.map(|t| &**t))?;
        let scales: TVec<f32> = match scales.filter(|s| s.len() == input.len()) {
            Some(scales) => scales.cast_to::<f32>()?.try_as_plain_ram()?.as_slice::<f32>()?.into(),
            None => output.iter().zip(input).map(|(o, i)| *o as f32 / *i as f32).collect(),
        };
        Ok((output, scales))
    }

    /// Every plane through the width's plan, then the height's: the scalar taps along the
    /// width on the input's rows only, the height's taps whole rows at a time (vectorised) at
    /// the output's size. tract goes the other way round (the same sums in another order: the
    /// values agree to rounding).
    fn resample(&self, x: &Tensor, output: &[usize], scales: &[f32]) -> TractResult<Tensor> {
        let &[_, _, h, w] = x.shape() else { bail!("Resize2d: the input must be [N, C, H, W]") };
        let (oh, ow) = (output[2], output[3]);
        let plan = |axis: usize, len_in, len_out| {
            (len_in != len_out || scales[axis] != 1.0).then(|| self.resize.plan_axis(scales[axis], len_in, len_out))
        };
        let (rows, columns) = (plan(2, h, oh), plan(3, w, ow));
        // The rows and columns computed: those kept.
        let [kh, kw] = self.kept_size(oh, ow);
        let shape = [output[0], output[1], kh, kw];
        // SAFETY: every element is written below: each output row is filled, then added to.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&shape)? };
        if out.len() == 0 {
            return Ok(out);
        }
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        {
            let mut target = out.try_as_plain_ram_mut()?;
            let target = target.as_slice_mut::<f32>()?;
            let task = |(plane, out): (&[f32], &mut [f32])| {
                // Along the width, each input row on its own (its columns kept), rows `stride`
                // apart.
                let (wide, stride) = match &columns {
                    None => (std::borrow::Cow::Borrowed(plane), w),
                    Some(p) => {
                        let mut wide = vec![0.0; h * kw];
                        for (row, wide) in plane.chunks_exact(w).zip(wide.chunks_exact_mut(kw)) {
                            man_simd::resample_row(wide, row, p.window, &p.indices, &p.weights, &p.extrapolated);
                        }
                        (std::borrow::Cow::Owned(wide), kw)
                    }
                };
                // Along the height: each output row kept the weighted sum of whole rows.
                for (y, row) in out.chunks_exact_mut(kw).enumerate() {
                    let Some(AxisPlan { window, indices, weights, extrapolated }) = &rows else {
                        row.copy_from_slice(&wide[y * stride..][..kw]);
                        continue;
                    };
                    row.fill(0.0);
                    if extrapolated[y] {
                        continue;
                    }
                    for (&at, &weight) in indices[y * window..][..*window].iter().zip(&weights[y * window..]) {
                        if weight != 0.0 {
                            man_simd::axpy(row, weight, &wide[at * stride..][..kw]);
                        }
                    }
                }
            };
            for_each_task(x.chunks_exact(h * w).zip(target.chunks_exact_mut(kh * kw)), task);
        }
        Ok(out)
    }
}

named_op!(Resize2d, "Resize2d");

impl EvalOp for Resize2d {
    not_out_of_plan!();

    fn eval(&self, context: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (output, scales) = self.shape_and_scales(&inputs)?;
        let x = &inputs[0];
        let planar = x.rank() == 4 && output[..2] == x.shape()[..2] && scales[..2] == [1.0, 1.0];
        if !planar || x.datum_type() != f32::datum_type() {
            let resized = self.resize.eval(context, inputs)?.remove(0);
            let [kh, kw] = self.kept_size(output[2], output[3]);
            return Ok(tvec!(resized.slice(2, 0, kh)?.slice(3, 0, kw)?.into_tvalue()));
        }
        Ok(tvec!(self.resample(x, &output, &scales)?.into_tvalue()))
    }
}

impl TypedOp for Resize2d {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut facts = self.resize.output_facts(inputs)?;
        for (axis, kept) in [2, 3].into_iter().zip(self.kept) {
            if let Some(kept) = kept {
                facts[0].shape.set(axis, TDim::Val(kept as i64));
            }
        }
        Ok(facts)
    }
}

#[cfg(test)]
mod tests {
    use super::super::assert_outputs_agree;
    use super::*;
    use tract_onnx::tract_core::ops::nn::resize::{CoordTransformer, Interpolator, Nearest};

    /// A model of tract's Resize to `sizes` (a constant input, as the graph's becomes).
    fn resize_model(shape: &[usize], sizes: &[i64], coord: CoordTransformer, interpolator: Interpolator) -> TypedModel {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let sizes = model.add_const("sizes", tensor1(sizes)).unwrap();
        let op = Resize {
            coord_transformer: coord,
            interpolator,
            nearest: Nearest::RoundPreferCeil,
            optional_scales_input: None,
            optional_sizes_input: Some(1),
        };
        let y = model.wire_node("resize", op, &[x, sizes]).unwrap();
        model.select_output_outlets(&y).unwrap();
        model
    }

    /// Against tract's own Resize on the same values (to rounding: the axes go in the other
    /// order): bilinear `align_corners`
    /// upsampling by 2, 4 and an uneven factor, a downsampling, the height only, a cubic
    /// one with half-pixel centres; a Resize of the channels is left to tract.
    #[test]
    fn resize_is_tracts_resize() {
        let cases: [(&[usize], &[i64], CoordTransformer, Interpolator); 5] = [
            (&[1, 3, 5, 7], &[1, 3, 10, 14], CoordTransformer::AlignCorners, Interpolator::Linear),
            (&[2, 2, 4, 6], &[2, 2, 16, 24], CoordTransformer::AlignCorners, Interpolator::Linear),
            (&[1, 2, 9, 8], &[1, 2, 13, 3], CoordTransformer::HalfPixel, Interpolator::Linear),
            (&[1, 2, 5, 6], &[1, 2, 11, 6], CoordTransformer::AlignCorners, Interpolator::Linear),
            (&[1, 1, 6, 5], &[1, 1, 12, 10], CoordTransformer::HalfPixel, Interpolator::Cubic),
        ];
        for (shape, sizes, coord, interpolator) in cases {
            let tracts = resize_model(shape, sizes, coord, interpolator);
            let mut ours = tracts.clone();
            Rewriter::<()>::default().with_rule_for::<Resize>("resize", rule).rewrite(&(), &mut ours).unwrap();
            assert!(ours.nodes().iter().any(|n| n.op_is::<Resize2d>()), "{shape:?} -> {sizes:?}: taken");
            let len: usize = shape.iter().product();
            let x: Vec<f32> = (0..len).map(|i| ((i * 7919) % 101) as f32 / 10.0 - 5.0).collect();
            let x = Tensor::from_shape(shape, &x).unwrap();
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap();
            assert_outputs_agree(&run(ours), &run(tracts), 1e-5, &format!("{shape:?} -> {sizes:?}"));
        }
        let channels = resize_model(&[1, 2, 4, 4], &[1, 4, 4, 4], CoordTransformer::AlignCorners, Interpolator::Linear);
        let mut ours = channels.clone();
        Rewriter::<()>::default().with_rule_for::<Resize>("resize", rule).rewrite(&(), &mut ours).unwrap();
        assert!(!ours.nodes().iter().any(|n| n.op_is::<Resize2d>()), "a Resize of the channels is tract's");
    }

    /// Resize then a crop of its first rows and columns (ALIKE's parts), the crop taken in,
    /// against tract's Resize and Slices on the same values; when the whole resize is also
    /// an output, the crop is left as it is. Also a crop of the columns only, after a resize
    /// of the height only (the width's plan absent).
    #[test]
    fn a_crop_after_the_resize_is_taken_in() {
        // (input shape, resized sizes, rows and columns kept, whether the resize is also read)
        type Case<'a> = (&'a [usize], &'a [i64], [Option<usize>; 2], bool);
        let cases: [Case; 3] = [
            (&[1, 3, 5, 7], &[1, 3, 10, 14], [Some(9), Some(11)], false),
            (&[1, 3, 5, 7], &[1, 3, 10, 14], [Some(9), Some(11)], true),
            (&[2, 2, 4, 6], &[2, 2, 9, 6], [None, Some(5)], false),
        ];
        for (shape, sizes, crop, also_read) in cases {
            let mut tracts = resize_model(shape, sizes, CoordTransformer::AlignCorners, Interpolator::Linear);
            let mut y = tracts.output_outlets().unwrap()[0];
            let resized = y;
            for (axis, kept) in [2, 3].into_iter().zip(crop) {
                if let Some(kept) = kept {
                    y = tracts.wire_node(format!("crop{axis}"), Slice::new(axis, 0, kept), &[y]).unwrap()[0];
                }
            }
            let outputs = if also_read { vec![y, resized] } else { vec![y] };
            tracts.select_output_outlets(&outputs).unwrap();
            let mut ours = tracts.clone();
            Rewriter::<()>::default()
                .with_rule_for::<Resize>("resize", rule)
                .with_rule_for::<Slice>("cropped-resize", crop_rule)
                .rewrite(&(), &mut ours)
                .unwrap();
            let kept: Vec<_> = ours.nodes().iter().filter_map(|n| n.op_as::<Resize2d>()).map(|r| r.kept).collect();
            let want = if also_read { [None, None] } else { crop };
            assert_eq!(kept, vec![want], "{shape:?} -> {sizes:?} cropped to {crop:?}, read elsewhere {also_read}");
            let len: usize = shape.iter().product();
            let x: Vec<f32> = (0..len).map(|i| ((i * 7919) % 101) as f32 / 10.0 - 5.0).collect();
            let x = Tensor::from_shape(shape, &x).unwrap();
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap();
            assert_outputs_agree(&run(ours), &run(tracts), 1e-5, &format!("{shape:?} cropped to {crop:?}"));
        }
    }
}
