//! `Conv2d`: a k×k convolution (NCHW, one group, stride 1, no dilation, f32), the backbones'
//! 3×3 convolutions, computed directly (`man_simd::conv_row`: four output channels by 16
//! pixels in registers, each input value loaded once for the four). tract gathers the patches
//! of such a convolution lazily inside its matrix kernel after padding the whole input; a
//! patch matrix on faer's GEMM (this kernel's first form) spent more on writing and packing
//! the patches than on the products when there are few output channels (ALIKE's 16 and 32:
//! its full-resolution 16→16 convolution ran at a quarter of sgemm's rate) and was level with
//! the direct form at VGG's 64. Blocks of output rows are independent and run on tract's
//! pool, each with its input rows zero-padded into a buffer small enough to stay in cache.
//! 1×1 convolutions are matrix products as they lie: tract turns them into EinSums, which
//! `pointwise::Pointwise` takes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

use super::{fused_patch, is_binary, on_tract_pool, sole_consumer};

/// Values of the transformed inputs and products of one run of Winograd blocks (16 positions
/// × (c_in + c_out) × tiles), 768 KB: each position's part in a core's L2 while its product
/// runs (runs half this long were 4–30 % slower at 64 and 128 channels).
const WINOGRAD_ENTRIES: usize = 192 * 1024;

/// Channels (in and out) from which a 3×3 convolution goes through Winograd's F(2×2, 3×3)
/// rather than the direct form. Timed side by side on 2 threads: 1.5–1.8× faster at 64 and
/// 128 channels, 1.0–1.17× at 32, level at 16 → 32 and 0.76–0.85× at 16 → 16, where the
/// products are too short for the transforms to pay.
const WINOGRAD_CHANNELS: usize = 32;

/// Padded input entries of one block of output: 32 K floats, 128 KB, so that the input a block
/// reads stays in a core's L2 beside the packed filters (VGG's 64→64: 147 KB).
const WINDOW_ENTRIES: usize = 32 * 1024;

/// The convolution of an input [N, C_in, H, W] with filters [C_out, C_in, kh, kw] and a bias
/// ([C_out], or one value for all) into [N, C_out, H + pad_top + pad_bottom − kh + 1, …],
/// zero padding.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Conv2d {
    kernel: [usize; 2],
    /// Top, bottom, left, right.
    padding: [usize; 4],
    /// With the ReLU that follows it (max(x, 0)) taken in: the convolutions of both backbones
    /// are each followed by one, which tract ran as a pass of its own over the output.
    rectified: bool,
    /// By Winograd's F(2×2, 3×3) (`man_simd::winograd_tiles`) instead of directly.
    winograd: bool,
}

pub fn rule(_: &(), model: &TypedModel, node: &TypedNode, _: &str, op: &Conv) -> TractResult<Option<TypedModelPatch>> {
    let Some(PlainConv { input, filters }) = PlainConv::of(model, node, op)? else { return Ok(None) };
    if filters[2] * filters[3] == 1 {
        return Ok(None);
    }
    let padding = op.pool_spec.computed_padding(&input[2..]);
    let mut kernel = Conv2d {
        kernel: [filters[2], filters[3]],
        padding: [padding[0].pad_before, padding[0].pad_after, padding[1].pad_before, padding[1].pad_after],
        rectified: false,
        winograd: filters[2..] == [3, 3] && filters[0].min(filters[1]) >= WINOGRAD_CHANNELS,
    };
    if kernel.output_size(input[2], input[3]).is_none() {
        return Ok(None);
    }
    let Some(relu) = relu_after(model, node)? else {
        return Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?));
    };
    kernel.rectified = true;
    let name = format!("{}.relu", node.name);
    Ok(Some(fused_patch(model, name, kernel, &node.inputs, &[OutletId::new(relu.id, 0)])?.0))
}

/// The node that alone reads the convolution and is max(x, 0) (ONNX's Relu as tract
/// declutters it: a Max with a constant zero), with an output of the convolution's shape.
fn relu_after<'m>(model: &'m TypedModel, node: &TypedNode) -> TractResult<Option<&'m TypedNode>> {
    let Some(next) = sole_consumer(model, node) else { return Ok(None) };
    if !is_binary::<Max>(next) {
        return Ok(None);
    }
    let conv = OutletId::new(node.id, 0);
    let Some(&other) = next.inputs.iter().find(|&&i| i != conv) else { return Ok(None) };
    let zero = model.outlet_fact(other)?.konst.as_ref().is_some_and(|k| {
        k.datum_type() == f32::datum_type()
            && k.len() == 1
            && k.try_as_plain_ram().ok().and_then(|k| k.as_slice::<f32>().ok().map(|v| v[0] == 0.0)) == Some(true)
    });
    let same_shape = model.outlet_fact(OutletId::new(next.id, 0))?.shape == model.outlet_fact(conv)?.shape;
    Ok((zero && same_shape).then_some(next))
}

/// The concrete shapes of a convolution our kernels can take: f32, one group, NCHW input,
/// OIHW filters, stride 1, no dilation, and a bias of C_out values or one (this kernel's k×k
/// ones, and `pointwise::conv_rule`'s 1×1 ones).
pub(super) struct PlainConv {
    pub input: [usize; 4],
    pub filters: [usize; 4],
}

impl PlainConv {
    pub fn of(model: &TypedModel, node: &TypedNode, op: &Conv) -> TractResult<Option<Self>> {
        let spec = &op.pool_spec;
        let plain = op.q_params.is_none()
            && op.group == 1
            && op.kernel_fmt == KernelFormat::OIHW
            && spec.data_format == DataFormat::NCHW
            && spec.rank() == 2
            && spec.strides().iter().all(|&s| s == 1)
            && spec.dilations().iter().all(|&d| d == 1)
            && node.inputs.len() == 3;
        let facts = model.node_input_facts(node.id)?;
        if !plain || facts.iter().any(|f| f.datum_type != f32::datum_type()) {
            return Ok(None);
        }
        let shape = |i: usize| facts[i].shape.as_concrete().map(|s| s.to_vec());
        let (Some(input), Some(filters), Some(bias)) = (shape(0), shape(1), shape(2)) else { return Ok(None) };
        let (Ok(input), Ok(filters)) = (<[usize; 4]>::try_from(input), <[usize; 4]>::try_from(filters)) else {
            return Ok(None);
        };
        let bias_len: usize = bias.iter().product();
        let fits = filters[1] == input[1] && (bias_len == 1 || bias_len == filters[0]);
        Ok(fits.then_some(Self { input, filters }))
    }
}

impl Conv2d {
    /// Output height and width for an input of `h`×`w`, when the kernel fits.
    fn output_size(&self, h: usize, w: usize) -> Option<(usize, usize)> {
        let [top, bottom, left, right] = self.padding;
        let out_h = (h + top + bottom + 1).checked_sub(self.kernel[0]).filter(|&v| v > 0)?;
        let out_w = (w + left + right + 1).checked_sub(self.kernel[1]).filter(|&v| v > 0)?;
        Some((out_h, out_w))
    }
}

impl Op for Conv2d {
    fn name(&self) -> StaticName {
        if self.winograd { "WinogradConv2d" } else { "DirectConv2d" }.into()
    }

    op_as_typed_op!();
}

impl EvalOp for Conv2d {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = if self.winograd {
            self.convolve_winograd(&inputs, WINOGRAD_ENTRIES)?
        } else {
            self.convolve(&inputs, WINDOW_ENTRIES)?
        };
        Ok(tvec!(out.into_tvalue()))
    }
}

/// A convolution's input [N, C_in, H, W], filters and bias as values, and its output size.
struct Operands<'a> {
    shape: [usize; 4],
    c_out: usize,
    out: (usize, usize),
    image: &'a [f32],
    filters: &'a [f32],
    bias: &'a [f32],
}

impl Conv2d {
    fn operands<'a>(&self, inputs: &'a [TValue]) -> TractResult<Operands<'a>> {
        let (input, filters, bias) = (&inputs[0], &inputs[1], &inputs[2]);
        let &[n, c_in, h, w] = input.shape() else { bail!("{}: input {:?} is not NCHW", self.name(), input.shape()) };
        let c_out = filters.shape()[0];
        let out =
            self.output_size(h, w).with_context(|| format!("{}: the kernel is larger than the input", self.name()))?;
        let values = |t: &'a TValue| -> TractResult<&'a [f32]> { t.try_as_plain_ram()?.as_slice::<f32>() };
        Ok(Operands {
            shape: [n, c_in, h, w],
            c_out,
            out,
            image: values(input)?,
            filters: values(filters)?,
            bias: values(bias)?,
        })
    }

    /// The output in blocks of output rows by output columns whose padded input fills about
    /// `window_entries` floats: all the columns, unless a window of four output rows of them
    /// would not fit (VGG's 64 channels at 640 columns: then one row, whose window of three
    /// input rows left L2 and was read from memory).
    fn convolve(&self, inputs: &[TValue], window_entries: usize) -> TractResult<Tensor> {
        let Operands { shape: [n, c_in, h, w], c_out, out: (out_h, out_w), image, filters, bias } =
            self.operands(inputs)?;
        let packed = man_simd::PackedFilters::new(filters, bias, c_out, c_in, self.kernel).rectified(self.rectified);
        let [kh, kw] = self.kernel;
        let [top, _, left, _] = self.padding;
        let few_rows = (4 + kh - 1).min(out_h + kh - 1);
        let columns = if c_in * few_rows * (out_w + kw - 1) <= window_entries {
            out_w
        } else {
            ((window_entries / (c_in * few_rows)).saturating_sub(kw - 1) / 16 * 16).clamp(16.min(out_w), out_w)
        };
        let padded_w = columns + kw - 1;
        let rows = (window_entries / (c_in * padded_w)).saturating_sub(kh - 1).clamp(1, out_h);
        let (row_blocks, column_blocks) = (out_h.div_ceil(rows), out_w.div_ceil(columns));
        let blocks = row_blocks * column_blocks;
        let plane = out_h * out_w;
        // SAFETY: every element is written below: each output row segment by the block
        // holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        // An address, not a pointer, so the blocks can go to tract's pool (Send); each writes
        // only its own part of the output.
        let output = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let run_block = |index: usize, window: &mut Vec<f32>| {
            let (batch, block) = (index / blocks, index % blocks);
            let (first, x0) = (block / column_blocks * rows, block % column_blocks * columns);
            let (count, width) = (rows.min(out_h - first), columns.min(out_w - x0));
            let window_rows = count + kh - 1;
            // The input the block reads, zero-padded: channel c's row first + r − top, from
            // column x0 − left, at window[(c * window_rows + r) * padded_w ..].
            // Each entry written once (zeroing the whole buffer first cost as much as copying).
            window.resize(c_in * window_rows * padded_w, 0.0);
            let image = &image[batch * c_in * h * w..(batch + 1) * c_in * h * w];
            for (channel, rows) in image.chunks_exact(h * w).zip(window.chunks_exact_mut(window_rows * padded_w)) {
                for (r, row) in rows.chunks_exact_mut(padded_w).enumerate() {
                    // Window column j is input column x0 + j − left, where inside.
                    let input_row = (first + r).checked_sub(top).filter(|&y| y < h).map(|y| &channel[y * w..][..w]);
                    man_simd::pad_row(row, input_row, x0, left);
                }
            }
            for r in 0..count {
                let window = man_simd::Window {
                    data: &window[r * padded_w..],
                    channel_stride: window_rows * padded_w,
                    row_stride: padded_w,
                };
                // SAFETY: columns x0..x0 + width of row first + r of each of this batch's
                // output planes: inside the output, and written by this block only.
                unsafe {
                    let start = (output as *mut f32).add(batch * c_out * plane + (first + r) * out_w + x0);
                    man_simd::conv_row(&packed, window, start, plane, width);
                }
            }
        };
        for_each_with_scratch(n * blocks, run_block);
        Ok(out)
    }

    /// The output by Winograd's F(2×2, 3×3), in runs of 2×2 blocks along a pair of output
    /// rows, as many as `entries` values of transformed inputs and products allow (a multiple
    /// of the products' 16 columns).
    fn convolve_winograd(&self, inputs: &[TValue], entries: usize) -> TractResult<Tensor> {
        let Operands { shape: [n, c_in, h, w], c_out, out: (out_h, out_w), image, filters, bias } =
            self.operands(inputs)?;
        let packed = man_simd::WinogradFilters::new(filters, bias, c_out, c_in).rectified(self.rectified);
        let tiles = out_w.div_ceil(2);
        let run = (entries / (16 * (c_in + c_out)) / 16 * 16).clamp(16, tiles.next_multiple_of(16));
        let (tile_rows, runs) = (out_h.div_ceil(2), tiles.div_ceil(run));
        let [top, _, left, _] = self.padding;
        let plane = out_h * out_w;
        // SAFETY: every element is written below: each pair of output rows' columns by the
        // run holding them.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        // An address, not a pointer, so the runs can go to tract's pool (Send); each writes
        // only its own part of the output.
        let output = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        let run_tiles = |index: usize, scratch: &mut man_simd::WinogradScratch| {
            let (batch, block) = (index / (tile_rows * runs), index % (tile_rows * runs));
            let (tile_row, first) = (block / runs, block % runs * run);
            let image =
                man_simd::PaddedImage { data: &image[batch * c_in * h * w..][..c_in * h * w], c_in, h, w, top, left };
            let output =
                man_simd::Output { out: (output as *mut f32).wrapping_add(batch * c_out * plane), plane, out_h, out_w };
            // SAFETY: output rows 2·tile_row, 2·tile_row + 1 and the run's columns of this
            // batch's planes: inside the output, and written by this run only.
            unsafe {
                man_simd::winograd_tiles(&packed, scratch, image, tile_row, first..(first + run).min(tiles), output)
            };
        };
        for_each_with_scratch(n * tile_rows * runs, run_tiles);
        Ok(out)
    }
}

/// Runs `task` for the indices 0..count on tract's pool in about four tasks per thread, each
/// thread with buffers of its own that its tasks reuse.
fn for_each_with_scratch<S: Default>(count: usize, task: impl Fn(usize, &mut S) + Sync + Send) {
    on_tract_pool(|threads| {
        use rayon::iter::{IndexedParallelIterator, IntoParallelIterator, ParallelIterator};
        (0..count)
            .into_par_iter()
            .with_min_len(count.div_ceil(4 * threads).max(1))
            .for_each_init(S::default, |scratch, index| task(index, scratch));
    });
}

impl TypedOp for Conv2d {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let (input, filters) = (inputs[0].shape.as_concrete(), inputs[1].shape.as_concrete());
        let (Some(&[n, _, h, w]), Some(&[c_out, ..])) = (input, filters) else {
            bail!("DirectConv2d needs concrete NCHW shapes, not {:?}", inputs[0].shape)
        };
        let (out_h, out_w) = self.output_size(h, w).context("DirectConv2d: the kernel is larger than the input")?;
        Ok(tvec!(f32::fact([n, c_out, out_h, out_w])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the convolution's definition, summed here, with uneven padding and a
    /// non-square kernel and with a padded 3×3 one and its ReLU, in blocks of rows, of rows
    /// and columns (the padding at a block's edge), and in one; the 3×3 one also by
    /// Winograd's F(2×2, 3×3), in runs of tiles and in one per pair of rows.
    #[test]
    fn conv2d_is_the_convolution() {
        let (n, c_in, h, w, c_out) = (2, 3, 7, 37, 5);
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        let image: Vec<f32> = (0..n * c_in * h * w).map(|i| value(i, 1)).collect();
        let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
        for op in [
            Conv2d { kernel: [3, 2], padding: [1, 1, 0, 1], rectified: false, winograd: false },
            Conv2d { kernel: [3, 3], padding: [1, 1, 1, 1], rectified: true, winograd: false },
        ] {
            let ([kh, kw], [top, _, left, _]) = (op.kernel, op.padding);
            let filters: Vec<f32> = (0..c_out * c_in * kh * kw).map(|i| value(i, 2)).collect();
            let inputs = tvec!(
                Tensor::from_shape(&[n, c_in, h, w], &image).unwrap().into_tvalue(),
                Tensor::from_shape(&[c_out, c_in, kh, kw], &filters).unwrap().into_tvalue(),
                Tensor::from_shape(&[c_out], &bias).unwrap().into_tvalue(),
            );
            let (out_h, out_w) = op.output_size(h, w).unwrap();
            // Windows of four padded input rows: blocks of two output rows, the last one
            // short; windows too small for four rows of every column: blocks of 16 columns
            // and of the last 4; and the whole image in one block.
            // And for the 3×3 kernel by Winograd's F(2×2, 3×3): runs of one panel of tiles
            // (16 of them, and the rest), and each pair of rows in one run.
            let winograd = [16 * 16 * (c_in + c_out), 1 << 20].map(|entries| (true, entries));
            let direct = [4 * c_in * (out_w + kw - 1), 6 * c_in * (16 + kw - 1), 1 << 20].map(|window| (false, window));
            let forms = direct.iter().chain(if op.kernel == [3, 3] { &winograd[..] } else { &[] });
            for &(by_winograd, window) in forms {
                let out = if by_winograd {
                    op.convolve_winograd(&inputs, window).unwrap()
                } else {
                    op.convolve(&inputs, window).unwrap()
                };
                assert_eq!(out.shape(), &[n, c_out, out_h, out_w]);
                let out = out.try_as_plain_ram().unwrap();
                let out = out.as_slice::<f32>().unwrap();
                for (b, o, y, x) in (0..n).flat_map(|b| {
                    (0..c_out).flat_map(move |o| (0..out_h).flat_map(move |y| (0..out_w).map(move |x| (b, o, y, x))))
                }) {
                    let mut sum = bias[o];
                    for c in 0..c_in {
                        for dy in 0..kh {
                            for dx in 0..kw {
                                let (iy, ix) = ((y + dy) as i64 - top as i64, (x + dx) as i64 - left as i64);
                                if (0..h as i64).contains(&iy) && (0..w as i64).contains(&ix) {
                                    let pixel = image[((b * c_in + c) * h + iy as usize) * w + ix as usize];
                                    sum += filters[((o * c_in + c) * kh + dy) * kw + dx] * pixel;
                                }
                            }
                        }
                    }
                    if op.rectified {
                        sum = sum.max(0.0);
                    }
                    let got = out[((b * c_out + o) * out_h + y) * out_w + x];
                    assert!(
                        (got - sum).abs() < 1e-5,
                        "{:?} winograd {by_winograd} window {window} ({b}, {o}, {y}, {x}): {got} against {sum}",
                        op.kernel
                    );
                }
            }
        }
    }
}
