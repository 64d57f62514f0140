//! `MaxPool2d`: max pooling whose windows tile the image (stride = kernel, no padding, NCHW,
//! f32): the backbones' 2×2 and 4×4 pools. tract walks them on one thread, each tap a strided
//! read; here the channel planes are split over tract's pool and each output row folds its
//! input rows window by window. The comparison is tract's (`if out < v { v }`, from the
//! lowest f32), so both pick the same values.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::MaxPool;
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::for_each_task;

/// Max pooling of [N, C, H, W] by `kernel` windows that tile it → [N, C, H / kh, W / kw].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct MaxPool2d {
    kernel: [usize; 2],
}

pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &MaxPool,
) -> TractResult<Option<TypedModelPatch>> {
    let spec = &op.pool_spec;
    let tiles = op.with_index_outputs.is_none()
        && spec.data_format == DataFormat::NCHW
        && spec.rank() == 2
        && spec.strides().as_ref() == spec.kernel_shape.as_slice()
        && spec.dilations().iter().all(|&d| d == 1);
    let fact = model.outlet_fact(node.inputs[0])?;
    let Some(input) = fact.shape.as_concrete() else { return Ok(None) };
    if !tiles || fact.datum_type != f32::datum_type() || input.len() != 4 {
        return Ok(None);
    }
    let unpadded = spec.computed_padding(&input[2..]).iter().all(|p| p.pad_before == 0 && p.pad_after == 0);
    let kernel = [spec.kernel_shape[0], spec.kernel_shape[1]];
    let (h, w) = (input[2], input[3]);
    let expected = [input[0], input[1], h / kernel[0], w / kernel[1]];
    let output = model.outlet_fact(OutletId::new(node.id, 0))?.shape.as_concrete().map(|s| s.to_vec());
    if !unpadded || h < kernel[0] || w < kernel[1] || output.as_deref() != Some(&expected[..]) {
        return Ok(None);
    }
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, MaxPool2d { kernel })?))
}

impl MaxPool2d {
    fn pool(&self, x: &Tensor) -> TractResult<Tensor> {
        let &[n, c, h, w] = x.shape() else { bail!("MaxPool2d: the input must be [N, C, H, W]") };
        let [kh, kw] = self.kernel;
        let (oh, ow) = (h / kh, w / kw);
        // SAFETY: every row is filled below before it is folded into.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c, oh, ow])? };
        if out.len() == 0 {
            return Ok(out);
        }
        let plain = x.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        {
            let mut plain = out.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let task = |(input, output): (&[f32], &mut [f32])| {
                for (oy, row) in output.chunks_exact_mut(ow).enumerate() {
                    row.fill(f32::MIN);
                    for ky in 0..kh {
                        man_simd::max_pool_row(row, &input[(oy * kh + ky) * w..][..ow * kw], kw);
                    }
                }
            };
            let planes = x.chunks_exact(h * w).zip(out.chunks_exact_mut(oh * ow));
            for_each_task(planes, task);
        }
        Ok(out)
    }
}

named_op!(MaxPool2d, "MaxPool2d");

impl EvalOp for MaxPool2d {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.pool(&inputs[0])?.into_tvalue()))
    }
}

impl TypedOp for MaxPool2d {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut shape = inputs[0].shape.to_tvec();
        ensure!(shape.len() == 4, "MaxPool2d: the input must be [N, C, H, W]");
        for (axis, &k) in [2, 3].iter().zip(&self.kernel) {
            shape[*axis] = shape[*axis].clone() / k as u64;
        }
        Ok(tvec!(f32::fact(shape)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    fn pool_model(shape: &[usize], kernel: usize, stride: usize) -> TypedModel {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![kernel, kernel],
            padding: PaddingSpec::Valid,
            dilations: None,
            strides: Some(tvec![stride, stride]),
            input_channels: shape[1],
            output_channels: shape[1],
        };
        let pool = model.wire_node("pool", MaxPool { pool_spec: spec, with_index_outputs: None }, &[x]).unwrap();
        model.select_output_outlets(&pool).unwrap();
        model
    }

    fn rewritten(model: &TypedModel) -> Option<TypedModel> {
        let node = model.nodes().iter().find(|n| n.name == "pool").unwrap();
        let patch = rule(&(), model, node, "pool", node.op_as::<MaxPool>().unwrap()).unwrap()?;
        let mut model = model.clone();
        patch.apply(&mut model).unwrap();
        Some(model)
    }

    /// Against tract's own MaxPool on the same tensor: 2×2 with odd sides (the last row and
    /// column dropped), 4×4 over several images and channels, a single window, values with
    /// ties and negatives; overlapping windows are left to tract.
    #[test]
    fn max_pool_is_tracts_max_pool() {
        for (shape, kernel) in [([1, 3, 7, 9], 2), ([2, 4, 16, 12], 4), ([1, 1, 2, 2], 2), ([1, 2, 9, 33], 4)] {
            let len: usize = shape.iter().product();
            let x: Vec<f32> = (0..len).map(|i| ((i * 7919) % 23) as f32 - 11.0).collect();
            let x = Tensor::from_shape(&shape, &x).unwrap();
            let tracts = pool_model(&shape, kernel, kernel);
            let ours = rewritten(&tracts).expect("taken");
            assert!(ours.nodes().iter().any(|n| n.op_is::<MaxPool2d>()));
            let run = |m: TypedModel| m.into_runnable().unwrap().run(tvec![x.clone().into_tvalue()]).unwrap().remove(0);
            assert_eq!(run(ours), run(tracts), "{shape:?} by {kernel}");
        }
        assert!(rewritten(&pool_model(&[1, 2, 8, 8], 3, 2)).is_none(), "overlapping windows are tract's");
    }
}
