//! `Conv2d`: a k×k convolution (NCHW, one group, stride 1, no dilation, f32), the backbones'
//! 3×3 convolutions, as im2col tiles on faer's GEMM. tract gathers the patches of such a
//! convolution lazily inside its matrix kernel; here each tile of output pixels has its patch
//! matrix written once (one contiguous row copy per kernel tap and output row, small enough
//! to stay in cache) and multiplied by the filters [C_out, C_in·k·k] into the output, which
//! is NCHW as it comes out of the product. Tiles are independent and run on tract's pool.
//! 1×1 convolutions are matrix products as they lie: tract turns them into EinSums, which
//! `pointwise::Pointwise` takes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::on_tract_pool;

/// Patch-matrix entries per tile: 128 K floats, half a megabyte, so a tile's patches and its
/// output stay in a core's cache while the product reads them.
const TILE_ENTRIES: usize = 128 * 1024;

/// The convolution of an input [N, C_in, H, W] with filters [C_out, C_in, kh, kw] and a bias
/// ([C_out], or one value for all) into [N, C_out, H + pad_top + pad_bottom − kh + 1, …],
/// zero padding.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Conv2d {
    kernel: [usize; 2],
    /// Top, bottom, left, right.
    padding: [usize; 4],
}

pub fn rule(_: &(), model: &TypedModel, node: &TypedNode, _: &str, op: &Conv) -> TractResult<Option<TypedModelPatch>> {
    let spec = &op.pool_spec;
    let plain = op.q_params.is_none()
        && op.group == 1
        && op.kernel_fmt == KernelFormat::OIHW
        && spec.data_format == DataFormat::NCHW
        && spec.rank() == 2
        && spec.strides().iter().all(|&s| s == 1)
        && spec.dilations().iter().all(|&d| d == 1)
        && spec.kernel_shape.iter().product::<usize>() > 1
        && node.inputs.len() == 3;
    if !plain {
        return Ok(None);
    }
    let facts = model.node_input_facts(node.id)?;
    if facts.iter().any(|f| f.datum_type != f32::datum_type()) {
        return Ok(None);
    }
    let (Some(input), Some(filters), Some(bias)) =
        (facts[0].shape.as_concrete(), facts[1].shape.as_concrete(), facts[2].shape.as_concrete())
    else {
        return Ok(None);
    };
    let bias_len: usize = bias.iter().product();
    if input.len() != 4 || filters.len() != 4 || filters[1] != input[1] || (bias_len != 1 && bias_len != filters[0]) {
        return Ok(None);
    }
    let padding = spec.computed_padding(&input[2..]);
    let kernel = Conv2d {
        kernel: [filters[2], filters[3]],
        padding: [padding[0].pad_before, padding[0].pad_after, padding[1].pad_before, padding[1].pad_after],
    };
    if kernel.output_size(input[2], input[3]).is_none() {
        return Ok(None);
    }
    Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?))
}

impl Conv2d {
    /// Output height and width for an input of `h`×`w`, when the kernel fits.
    fn output_size(&self, h: usize, w: usize) -> Option<(usize, usize)> {
        let [top, bottom, left, right] = self.padding;
        let out_h = (h + top + bottom + 1).checked_sub(self.kernel[0]).filter(|&v| v > 0)?;
        let out_w = (w + left + right + 1).checked_sub(self.kernel[1]).filter(|&v| v > 0)?;
        Some((out_h, out_w))
    }

    /// Writes the patch matrix [C_in·kh·kw, pixels] of the output pixels `first..first +
    /// pixels` (row-major over the output plane) of one input image [C_in, h, w].
    fn patches(&self, image: &[f32], (h, w): (usize, usize), out_w: usize, first: usize, patches: &mut [f32]) {
        let pixels = patches.len() / (image.len() / (h * w) * self.kernel[0] * self.kernel[1]);
        let [top, _, left, _] = self.padding;
        let mut rows = patches.chunks_exact_mut(pixels);
        for channel in image.chunks_exact(h * w) {
            for dy in 0..self.kernel[0] {
                for dx in 0..self.kernel[1] {
                    let row = rows.next().expect("one patch row per channel and tap");
                    let mut done = 0;
                    while done < pixels {
                        // One run along an output row: the input row it reads, zeros where the
                        // kernel hangs over the padding.
                        let (y, x) = ((first + done) / out_w, (first + done) % out_w);
                        let run = (out_w - x).min(pixels - done);
                        let target = &mut row[done..done + run];
                        match (y + dy).checked_sub(top).filter(|&iy| iy < h) {
                            None => target.fill(0.0),
                            Some(iy) => {
                                // Output x reads input x + dx − left: inside the row for x in
                                // [left − dx, w + left − dx), a plain copy there.
                                let source = &channel[iy * w..(iy + 1) * w];
                                let inside = |x: usize| (x + dx).clamp(left, w + left) - left;
                                let (from, to) = (inside(x), inside(x + run));
                                let lead = (from + left).saturating_sub(x + dx).min(run);
                                target[..lead].fill(0.0);
                                target[lead..lead + to - from].copy_from_slice(&source[from..to]);
                                target[lead + to - from..].fill(0.0);
                            }
                        }
                        done += run;
                    }
                }
            }
        }
    }
}

named_op!(Conv2d, "FaerConv2d");

impl EvalOp for Conv2d {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.convolve(&inputs, TILE_ENTRIES)?.into_tvalue()))
    }
}

impl Conv2d {
    /// The output, in tiles of about `tile_entries` patch-matrix entries.
    fn convolve(&self, inputs: &[TValue], tile_entries: usize) -> TractResult<Tensor> {
        let (input, filters, bias) = (&inputs[0], &inputs[1], &inputs[2]);
        let &[n, c_in, h, w] = input.shape() else { bail!("FaerConv2d: input {:?} is not NCHW", input.shape()) };
        let c_out = filters.shape()[0];
        let (out_h, out_w) = self.output_size(h, w).context("FaerConv2d: the kernel is larger than the input")?;
        let (image, filters, bias) = (input.try_as_plain_ram()?, filters.try_as_plain_ram()?, bias.try_as_plain_ram()?);
        let (image, filters, bias) = (image.as_slice::<f32>()?, filters.as_slice::<f32>()?, bias.as_slice::<f32>()?);
        let depth = c_in * self.kernel[0] * self.kernel[1];
        let plane = out_h * out_w;
        // SAFETY: every element is written below (each belongs to one tile, which fills it
        // with the bias before adding the product).
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        let tile = (tile_entries / depth).max(16).min(plane);
        let tiles = plane.div_ceil(tile);
        // An address, not a pointer, so the tiles can go to tract's pool (Send); each writes
        // only its own columns of the output.
        let output = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let lhs = faer::MatRef::from_row_major_slice(filters, c_out, depth);
        let run_tile = |index: usize, patches: &mut Vec<f32>| {
            let (batch, first) = (index / tiles, index % tiles * tile);
            let pixels = tile.min(plane - first);
            patches.resize(depth * pixels, 0.0);
            let image = &image[batch * c_in * h * w..(batch + 1) * c_in * h * w];
            self.patches(image, (h, w), out_w, first, patches);
            let rhs = faer::MatRef::from_row_major_slice(patches, depth, pixels);
            // SAFETY: rows of `c_out` channels, `pixels` columns from `first` of this batch's
            // output planes: inside the output, and disjoint from every other tile's.
            let start = unsafe { (output as *mut f32).add(batch * c_out * plane + first) };
            for channel in 0..c_out {
                let row = unsafe { std::slice::from_raw_parts_mut(start.add(channel * plane), pixels) };
                row.fill(bias[if bias.len() == 1 { 0 } else { channel }]);
            }
            let dst = unsafe { faer::MatMut::<f32>::from_raw_parts_mut(start, c_out, pixels, plane as isize, 1) };
            faer::linalg::matmul::matmul(dst, faer::Accum::Add, lhs, rhs, 1.0, faer::Par::Seq);
        };
        on_tract_pool(|threads| {
            use rayon::iter::{IndexedParallelIterator, IntoParallelIterator, ParallelIterator};
            let per_task = (n * tiles).div_ceil(4 * threads).max(1);
            (0..n * tiles)
                .into_par_iter()
                .with_min_len(per_task)
                .for_each_init(Vec::new, |patches, index| run_tile(index, patches));
        });
        Ok(out)
    }
}

impl TypedOp for Conv2d {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let (input, filters) = (inputs[0].shape.as_concrete(), inputs[1].shape.as_concrete());
        let (Some(&[n, _, h, w]), Some(&[c_out, ..])) = (input, filters) else {
            bail!("FaerConv2d needs concrete NCHW shapes, not {:?}", inputs[0].shape)
        };
        let (out_h, out_w) = self.output_size(h, w).context("FaerConv2d: the kernel is larger than the input")?;
        Ok(tvec!(f32::fact([n, c_out, out_h, out_w])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The patches and product against the convolution's definition, summed directly, at a
    /// size where tiles split output rows, with uneven padding and a non-square kernel.
    #[test]
    fn conv2d_is_the_convolution() {
        let (n, c_in, h, w, c_out) = (2, 3, 7, 9, 5);
        let op = Conv2d { kernel: [3, 2], padding: [1, 1, 0, 1] };
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        let image: Vec<f32> = (0..n * c_in * h * w).map(|i| value(i, 1)).collect();
        let filters: Vec<f32> = (0..c_out * c_in * 6).map(|i| value(i, 2)).collect();
        let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
        let inputs = tvec!(
            Tensor::from_shape(&[n, c_in, h, w], &image).unwrap().into_tvalue(),
            Tensor::from_shape(&[c_out, c_in, 3, 2], &filters).unwrap().into_tvalue(),
            Tensor::from_shape(&[c_out], &bias).unwrap().into_tvalue(),
        );
        // 16 pixels a tile: tiles that start and end inside output rows.
        let out = op.convolve(&inputs, 16 * c_in * 6).unwrap();
        let (out_h, out_w) = (h + 2 - 3 + 1, w + 1 - 2 + 1);
        assert_eq!(out.shape(), &[n, c_out, out_h, out_w]);
        let out = out.try_as_plain_ram().unwrap();
        let out = out.as_slice::<f32>().unwrap();
        for (b, o, y, x) in (0..n).flat_map(|b| {
            (0..c_out).flat_map(move |o| (0..out_h).flat_map(move |y| (0..out_w).map(move |x| (b, o, y, x))))
        }) {
            let mut sum = bias[o];
            for c in 0..c_in {
                for dy in 0..3 {
                    for dx in 0..2 {
                        let (iy, ix) = (y as i64 + dy as i64 - 1, x as i64 + dx as i64);
                        if (0..h as i64).contains(&iy) && (0..w as i64).contains(&ix) {
                            let pixel = image[((b * c_in + c) * h + iy as usize) * w + ix as usize];
                            sum += filters[((o * c_in + c) * 3 + dy) * 2 + dx] * pixel;
                        }
                    }
                }
            }
            let got = out[((b * c_out + o) * out_h + y) * out_w + x];
            assert!((got - sum).abs() < 1e-5, "({b}, {o}, {y}, {x}): {got} against {sum}");
        }
    }
}
