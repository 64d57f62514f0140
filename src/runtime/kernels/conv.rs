//! `Conv2d`: a k×k convolution (NCHW, one group, stride 1, no dilation, f32), the backbones'
//! 3×3 convolutions, computed directly (`man_simd::conv_row`: four output channels by 16
//! pixels in registers, each input value loaded once for the four). tract gathers the patches
//! of such a convolution lazily inside its matrix kernel after padding the whole input; a
//! patch matrix on faer's GEMM spends more on writing and packing the patches than on the
//! products when there are few output channels (ALIKE's 16 and 32) and is only level with the
//! direct form at VGG's 64. Blocks of output rows are independent and run on tract's pool,
//! each with its input rows zero-padded into a buffer small enough to stay in cache.
//! `Conv2dPair` is two such convolutions one after the other (ALIKE's block1), the first's
//! output computed block by block straight into the second's padded window: it never goes
//! to memory, and the second packs nothing.
//! 1×1 convolutions are matrix products as they lie: tract turns them into EinSums, which
//! `pointwise::Pointwise` takes.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;

use std::sync::Arc;

use super::{fused_patch, on_tract_pool, relu_after, sole_consumer, Prepared};

/// Values of the transformed inputs and products of one run of Winograd blocks (36 positions
/// × (c_in + c_out) × tiles), 768 KB, with the filters in a core's L2 (VGG's 64 → 64: 590 KB).
/// Runs half this long were slower at 64 and 128 channels.
const WINOGRAD_ENTRIES: usize = 192 * 1024;

/// Tiles of a Winograd run at least: 128 → 128's transformed filters (2.4 MB) do not stay in
/// L2 and are read again by every run, so longer runs read them less often; of the lengths
/// tried (16 to 96 tiles, 128 → 128 and 64 → 64), 48 ran fastest.
const WINOGRAD_RUN: usize = 48;

/// `WINOGRAD_ENTRIES`, or `WINOGRAD_RUN` tiles' values where that is more.
fn winograd_entries(c_in: usize, c_out: usize) -> usize {
    WINOGRAD_ENTRIES.max(WINOGRAD_RUN * man_simd::WINOGRAD_POSITIONS * (c_in + c_out))
}

/// Whether a 3×3 convolution of `c_in` → `c_out` channels goes through Winograd's F(4×4, 3×3)
/// rather than the direct form: the products it saves grow as c_in · c_out, its transforms as
/// c_in + c_out (one per input and per output value), and it pays from c_in · c_out / (c_in +
/// c_out) = 10 on: timed side by side, 16 → 32 (10.7) and wider were faster by Winograd,
/// 16 → 16 (8) and 8 → 16 (5.3) were not.
fn by_winograd(c_in: usize, c_out: usize) -> bool {
    c_in * c_out >= 10 * (c_in + c_out)
}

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
    /// By Winograd's F(4×4, 3×3) (`man_simd::winograd_tiles`) with these filters instead of
    /// directly.
    winograd: Option<Transformed>,
}

/// A convolution's filters transformed for Winograd's F(4×4, 3×3) when the plan is built
/// (they are the model's constants): transforming them on every run cost a visible share of
/// a `man match` run's CPU time.
type Transformed = Prepared<man_simd::WinogradFilters>;

impl std::fmt::Debug for Transformed {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("filters transformed for F(4×4, 3×3)")
    }
}

pub fn rule(_: &(), model: &TypedModel, node: &TypedNode, _: &str, op: &Conv) -> TractResult<Option<TypedModelPatch>> {
    let Some(PlainConv { input, filters }) = PlainConv::of(model, node, op)? else { return Ok(None) };
    if filters[2] * filters[3] == 1 {
        return Ok(None);
    }
    let padding = op.pool_spec.computed_padding(&input[2..]);
    let relu = relu_after(model, node)?;
    let mut kernel = Conv2d {
        kernel: [filters[2], filters[3]],
        padding: [padding[0].pad_before, padding[0].pad_after, padding[1].pad_before, padding[1].pad_after],
        rectified: relu.is_some(),
        winograd: None,
    };
    if kernel.output_size(input[2], input[3]).is_none() {
        return Ok(None);
    }
    let facts = model.node_input_facts(node.id)?;
    let winograd = filters[2..] == [3, 3] && by_winograd(filters[1], filters[0]);
    if let (true, Some(weights), Some(bias)) = (winograd, &facts[1].konst, &facts[2].konst) {
        let [weights, bias] = [weights, bias].map(|t| t.try_as_plain_ram());
        kernel.winograd = Some(kernel.transformed(weights?.as_slice()?, bias?.as_slice()?, filters[0], filters[1]));
    }
    match relu {
        None => Ok(Some(TypedModelPatch::replace_single_op(model, node, &node.inputs, kernel)?)),
        Some(relu) => {
            let name = format!("{}.relu", node.name);
            Ok(Some(fused_patch(model, name, kernel, &node.inputs, &[OutletId::new(relu.id, 0)])?.0))
        }
    }
}

/// Two direct convolutions one after the other, the second alone reading the first (its ReLU
/// taken in already), as one `Conv2dPair`.
pub fn pair_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    first: &Conv2d,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(next) = sole_consumer(model, node) else { return Ok(None) };
    let Some(second) = next.op_as::<Conv2d>() else { return Ok(None) };
    let Some(channels) = model.outlet_fact(next.inputs[1])?.shape.as_concrete().map(|s| s[1]) else {
        return Ok(None);
    };
    let [kh, kw] = second.kernel;
    // The second's window of PAIR_ROWS rows of 16 columns has to fit.
    let fits = channels * (PAIR_ROWS + kh - 1) * (16 + kw - 1) <= WINDOW_ENTRIES;
    let direct = first.winograd.is_none() && second.winograd.is_none();
    if !direct || next.inputs[0] != OutletId::new(node.id, 0) || !fits {
        return Ok(None);
    }
    let pair = Conv2dPair { first: first.clone(), second: second.clone() };
    let inputs = [node.inputs[0], node.inputs[1], node.inputs[2], next.inputs[1], next.inputs[2]];
    let name = format!("{}+{}", node.name, next.name);
    Ok(Some(fused_patch(model, name, pair, &inputs, &[OutletId::new(next.id, 0)])?.0))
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
        if self.winograd.is_some() { "WinogradConv2d" } else { "DirectConv2d" }.into()
    }

    op_as_typed_op!();
}

impl EvalOp for Conv2d {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = if let Some(filters) = &self.winograd {
            self.convolve_winograd(&inputs, &filters.0, winograd_entries)?
        } else {
            self.convolve(&inputs, WINDOW_ENTRIES)?
        };
        Ok(tvec!(out.into_tvalue()))
    }
}

/// A tensor's f32 values.
fn values(t: &TValue) -> TractResult<&[f32]> {
    t.try_as_plain_ram()?.as_slice::<f32>()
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
    /// Filters [c_out, c_in, 3, 3] and bias transformed for Winograd's F(4×4, 3×3), with this
    /// op's ReLU.
    fn transformed(&self, filters: &[f32], bias: &[f32], c_out: usize, c_in: usize) -> Transformed {
        Prepared(Arc::new(man_simd::WinogradFilters::new(filters, bias, c_out, c_in).rectified(self.rectified)))
    }

    /// Filters [c_out, c_in, kh, kw] and bias packed for the direct form, with this op's ReLU.
    fn packed(&self, filters: &[f32], bias: &[f32], c_out: usize, c_in: usize) -> man_simd::PackedFilters {
        man_simd::PackedFilters::new(filters, bias, c_out, c_in, self.kernel).rectified(self.rectified)
    }

    fn operands<'a>(&self, inputs: &'a [TValue]) -> TractResult<Operands<'a>> {
        let (input, filters, bias) = (&inputs[0], &inputs[1], &inputs[2]);
        let &[n, c_in, h, w] = input.shape() else { bail!("{}: input {:?} is not NCHW", self.name(), input.shape()) };
        let c_out = filters.shape()[0];
        let out =
            self.output_size(h, w).with_context(|| format!("{}: the kernel is larger than the input", self.name()))?;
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
    /// `window_entries` floats (`BlockGrid`).
    fn convolve(&self, inputs: &[TValue], window_entries: usize) -> TractResult<Tensor> {
        let Operands { shape: [n, c_in, h, w], c_out, out: (out_h, out_w), image, filters, bias } =
            self.operands(inputs)?;
        let packed = self.packed(filters, bias, c_out, c_in);
        let [kh, kw] = self.kernel;
        let [top, _, left, _] = self.padding;
        let grid = BlockGrid::new(c_in, self.kernel, (out_h, out_w), 4, window_entries);
        let padded_w = grid.columns + kw - 1;
        // SAFETY: every element is written below: each output row segment by the block
        // holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        let output = OutputPlanes::of(&mut out)?;
        let run_block = |index: usize, window: &mut Vec<f32>| {
            let block = grid.block(index);
            let window_rows = block.count + kh - 1;
            let image = &image[block.batch * c_in * h * w..][..c_in * h * w];
            pack_window(window, image, [h, w], (block.first, block.x0), [window_rows, padded_w], [top, left]);
            let window =
                man_simd::Window { data: window, channel_stride: window_rows * padded_w, row_stride: padded_w };
            // SAFETY: the block's rows and columns of this batch's output planes: inside the
            // output, and written by this block only.
            unsafe { convolve_rows(&packed, window, block.count, output.at(&block), output.strides(), block.width) };
        };
        for_each_with_scratch(grid.len(n), run_block);
        Ok(out)
    }

    /// The output by Winograd's F(4×4, 3×3) with `packed` (the inputs' filters and bias,
    /// transformed), in runs of 4×4 blocks along four output rows, of about equal length, none
    /// longer than `entries(c_in, c_out)` values of transformed inputs and products allow (a
    /// multiple of the products' 16 columns).
    fn convolve_winograd(
        &self,
        inputs: &[TValue],
        packed: &man_simd::WinogradFilters,
        entries: fn(usize, usize) -> usize,
    ) -> TractResult<Tensor> {
        let Operands { shape: [n, c_in, h, w], c_out, out: (out_h, out_w), image, .. } = self.operands(inputs)?;
        let (side, positions) = (man_simd::WINOGRAD_BLOCK, man_simd::WINOGRAD_POSITIONS);
        let tiles = out_w.div_ceil(side);
        let longest =
            (entries(c_in, c_out) / (positions * (c_in + c_out)) / 16 * 16).clamp(16, tiles.next_multiple_of(16));
        // Runs of about equal length rather than a short last one (e.g. 112 + 101 tiles rather
        // than 192 + 21), which measured faster.
        let run = tiles.div_ceil(tiles.div_ceil(longest)).next_multiple_of(16);
        let (tile_rows, runs) = (out_h.div_ceil(side), tiles.div_ceil(run));
        let [top, _, left, _] = self.padding;
        // SAFETY: every element is written below: each four output rows' columns by the run
        // holding them.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        let planes = OutputPlanes::of(&mut out)?;
        let run_tiles = |index: usize, scratch: &mut man_simd::WinogradScratch| {
            let (batch, block) = (index / (tile_rows * runs), index % (tile_rows * runs));
            let (tile_row, first) = (block / runs, block % runs * run);
            let image =
                man_simd::PaddedImage { data: &image[batch * c_in * h * w..][..c_in * h * w], c_in, h, w, top, left };
            let output = man_simd::Output { out: planes.batch(batch), plane: planes.strides()[0], out_h, out_w };
            // SAFETY: output rows 4·tile_row .. 4·tile_row + 4 and the run's columns of this
            // batch's planes: inside the output, and written by this run only.
            unsafe {
                man_simd::winograd_tiles(packed, scratch, image, tile_row, first..(first + run).min(tiles), output)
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

/// Output rows the pair's blocks aim at: the first convolution's output is computed for a
/// block's rows and the second's padding rows above and below them, so the taller the block
/// the less of it is computed twice (8 rows at 3×3: 1.25×).
const PAIR_ROWS: usize = 8;

/// A convolution's output in blocks of `rows` output rows by `columns` output columns (the
/// last ones shorter), whose padded input (`channels` of it) fills about `entries` floats: all
/// the columns, unless a window of `aim` output rows of them would not fit (VGG's 64 channels
/// at 640 columns: then one row, whose window of three input rows would leave L2 and be read
/// from memory); then columns in multiples of the row kernel's 16 for `aim` rows.
#[derive(Debug, Clone, Copy)]
struct BlockGrid {
    rows: usize,
    columns: usize,
    out: (usize, usize),
}

/// One block of a `BlockGrid`: output rows first..first + count and columns x0..x0 + width
/// of batch `batch`.
struct Block {
    batch: usize,
    first: usize,
    count: usize,
    x0: usize,
    width: usize,
}

impl BlockGrid {
    fn new(channels: usize, [kh, kw]: [usize; 2], (out_h, out_w): (usize, usize), aim: usize, entries: usize) -> Self {
        let few_rows = (aim + kh - 1).min(out_h + kh - 1);
        let columns = if channels * few_rows * (out_w + kw - 1) <= entries {
            out_w
        } else {
            ((entries / (channels * few_rows)).saturating_sub(kw - 1) / 16 * 16).clamp(16.min(out_w), out_w)
        };
        let rows = (entries / (channels * (columns + kw - 1))).saturating_sub(kh - 1).clamp(1, out_h);
        Self { rows, columns, out: (out_h, out_w) }
    }

    fn per_batch(&self) -> (usize, usize) {
        (self.out.0.div_ceil(self.rows), self.out.1.div_ceil(self.columns))
    }

    /// Blocks of `batches` images.
    fn len(&self, batches: usize) -> usize {
        let (row_blocks, column_blocks) = self.per_batch();
        batches * row_blocks * column_blocks
    }

    fn block(&self, index: usize) -> Block {
        let (row_blocks, column_blocks) = self.per_batch();
        let (batch, block) = (index / (row_blocks * column_blocks), index % (row_blocks * column_blocks));
        let (first, x0) = (block / column_blocks * self.rows, block % column_blocks * self.columns);
        Block { batch, first, count: self.rows.min(self.out.0 - first), x0, width: self.columns.min(self.out.1 - x0) }
    }
}

/// A convolution's output [N, C, out_h, out_w] as an address (so that blocks can go to
/// tract's pool, Send; each writes only its own part of it).
struct OutputPlanes {
    address: usize,
    channels: usize,
    out: (usize, usize),
}

impl OutputPlanes {
    fn of(out: &mut Tensor) -> TractResult<Self> {
        let &[_, channels, out_h, out_w] = out.shape() else { bail!("an output of NCHW") };
        let address = out.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?.as_mut_ptr() as usize;
        Ok(Self { address, channels, out: (out_h, out_w) })
    }

    /// Where batch `batch`'s first plane starts.
    fn batch(&self, batch: usize) -> *mut f32 {
        (self.address as *mut f32).wrapping_add(batch * self.channels * self.out.0 * self.out.1)
    }

    /// Where `block`'s first row and column lie in its batch's first plane.
    fn at(&self, block: &Block) -> *mut f32 {
        self.batch(block.batch).wrapping_add(block.first * self.out.1 + block.x0)
    }

    /// Channel and row strides.
    fn strides(&self) -> [usize; 2] {
        [self.out.0 * self.out.1, self.out.1]
    }
}

/// `window` := the rows and columns of `image` ([C, h, w], zero-padded by `top` rows above
/// and `left` columns to the left) that a block reads: for each channel, `rows` rows of
/// `columns` entries from padded row `first` and padded column `x0` on, channel after
/// channel. Each entry is written once (zeroing the whole buffer first cost as much as
/// copying).
fn pack_window(
    window: &mut Vec<f32>,
    image: &[f32],
    [h, w]: [usize; 2],
    (first, x0): (usize, usize),
    [rows, columns]: [usize; 2],
    [top, left]: [usize; 2],
) {
    window.resize(image.len() / (h * w) * rows * columns, 0.0);
    for (channel, window) in image.chunks_exact(h * w).zip(window.chunks_exact_mut(rows * columns)) {
        for (r, row) in window.chunks_exact_mut(columns).enumerate() {
            let input_row = (first + r).checked_sub(top).filter(|&y| y < h).map(|y| &channel[y * w..][..w]);
            man_simd::pad_row(row, input_row, x0, left);
        }
    }
}

/// `count` rows of `width` outputs by `man_simd::conv_row`: row r from the window's rows r
/// on, written at `out + r * row_stride`, channels `channel_stride` apart.
///
/// # Safety
/// As `conv_row`, for each of the rows.
unsafe fn convolve_rows(
    packed: &man_simd::PackedFilters,
    window: man_simd::Window,
    count: usize,
    out: *mut f32,
    [channel_stride, row_stride]: [usize; 2],
    width: usize,
) {
    for r in 0..count {
        let row = man_simd::Window { data: &window.data[r * window.row_stride..], ..window };
        man_simd::conv_row(packed, row, out.wrapping_add(r * row_stride), channel_stride, width);
    }
}

/// Two direct convolutions, the second reading the first's output (ALIKE's block1: 3 → 16 →
/// 16 at full resolution), in blocks of the second's output: the first's output rows and
/// columns a block reads, padding included, are computed into the second's window (zeros
/// where the padding is), so they stay in cache, and the first's output is never written
/// to memory nor packed from it. Inputs: image, filters and bias of each.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Conv2dPair {
    first: Conv2d,
    second: Conv2d,
}

named_op!(Conv2dPair, "DirectConv2dPair");

impl EvalOp for Conv2dPair {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.convolve(&inputs, WINDOW_ENTRIES)?.into_tvalue()))
    }
}

impl Conv2dPair {
    fn convolve(&self, inputs: &[TValue], window_entries: usize) -> TractResult<Tensor> {
        let Operands { shape: [n, c_in, h, w], c_out: c_mid, out: (mid_h, mid_w), image, filters, bias } =
            self.first.operands(&inputs[..3])?;
        let (filters2, bias2) = (values(&inputs[3])?, values(&inputs[4])?);
        let &[c_out, in2, ..] = inputs[3].shape() else { bail!("DirectConv2dPair: filters of OIHW") };
        ensure!(in2 == c_mid, "DirectConv2dPair: the second convolution reads {in2} channels, not {c_mid}");
        let (out_h, out_w) = self
            .second
            .output_size(mid_h, mid_w)
            .context("DirectConv2dPair: the second kernel is larger than its input")?;
        let ([kh, kw], [kh2, kw2]) = (self.first.kernel, self.second.kernel);
        let (first, second) =
            (self.first.packed(filters, bias, c_mid, c_in), self.second.packed(filters2, bias2, c_out, c_mid));
        let ([top, _, left, _], [top2, _, left2, _]) = (self.first.padding, self.second.padding);
        let grid = BlockGrid::new(c_mid, [kh2, kw2], (out_h, out_w), PAIR_ROWS, window_entries);
        let mid_w_padded = grid.columns + kw2 - 1;
        let in_w_padded = mid_w_padded + kw - 1;
        // SAFETY: every element is written below: each output row segment by the block
        // holding it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&[n, c_out, out_h, out_w])? };
        let output = OutputPlanes::of(&mut out)?;
        let run_block = |index: usize, (mid, input): &mut (Vec<f32>, Vec<f32>)| {
            let block = grid.block(index);
            let mid_rows = block.count + kh2 - 1;
            let in_rows = mid_rows + kh - 1;
            // The input as padded by both convolutions' padding: window row i, column j is
            // input row first + i − (top + top2), column x0 + j − (left + left2).
            let image = &image[block.batch * c_in * h * w..][..c_in * h * w];
            let (corner, padding) = ((block.first, block.x0), [top + top2, left + left2]);
            pack_window(input, image, [h, w], corner, [in_rows, in_w_padded], padding);
            // The second's window: row r, column j the first's output row first + r − top2,
            // column x0 + j − left2, zero outside it.
            mid.resize(c_mid * mid_rows * mid_w_padded, 0.0);
            let inside_rows = top2.saturating_sub(block.first).min(mid_rows)
                ..(mid_h + top2).saturating_sub(block.first).min(mid_rows);
            let lead = left2.saturating_sub(block.x0).min(mid_w_padded);
            let inside_columns = lead..(mid_w + left2).saturating_sub(block.x0).clamp(lead, mid_w_padded);
            for channel in mid.chunks_exact_mut(mid_rows * mid_w_padded) {
                for (r, row) in channel.chunks_exact_mut(mid_w_padded).enumerate() {
                    if inside_rows.contains(&r) {
                        row[..lead].fill(0.0);
                        row[inside_columns.end..].fill(0.0);
                    } else {
                        row.fill(0.0);
                    }
                }
            }
            if !inside_rows.is_empty() && !inside_columns.is_empty() {
                let window = man_simd::Window {
                    data: &input[inside_rows.start * in_w_padded + lead..],
                    channel_stride: in_rows * in_w_padded,
                    row_stride: in_w_padded,
                };
                let start = mid.as_mut_ptr().wrapping_add(inside_rows.start * mid_w_padded + lead);
                // SAFETY: the inside rows and columns of the second's window, in `mid`, which
                // nothing else reads or writes meanwhile.
                unsafe {
                    let strides = [mid_rows * mid_w_padded, mid_w_padded];
                    convolve_rows(&first, window, inside_rows.len(), start, strides, inside_columns.len())
                };
            }
            let window =
                man_simd::Window { data: mid, channel_stride: mid_rows * mid_w_padded, row_stride: mid_w_padded };
            // SAFETY: the block's rows and columns of this batch's output planes: inside the
            // output, and written by this block only.
            unsafe { convolve_rows(&second, window, block.count, output.at(&block), output.strides(), block.width) };
        };
        for_each_with_scratch(grid.len(n), run_block);
        Ok(out)
    }
}

impl TypedOp for Conv2dPair {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mid = self.first.output_facts(&inputs[..2])?;
        self.second.output_facts(&[&mid[0], inputs[3]])
    }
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

    /// `op` on x [n, c_in, h, w] by the convolution's definition, summed in f64: the output
    /// and its height and width.
    fn reference(
        op: &Conv2d,
        x: &[f32],
        [n, c_in, h, w]: [usize; 4],
        filters: &[f32],
        bias: &[f32],
        c_out: usize,
    ) -> (Vec<f32>, (usize, usize)) {
        let ([kh, kw], [top, _, left, _]) = (op.kernel, op.padding);
        let (out_h, out_w) = op.output_size(h, w).unwrap();
        let mut out = vec![0.0; n * c_out * out_h * out_w];
        for (b, o, y, x_) in (0..n).flat_map(|b| {
            (0..c_out).flat_map(move |o| (0..out_h).flat_map(move |y| (0..out_w).map(move |x_| (b, o, y, x_))))
        }) {
            let mut sum = bias[o] as f64;
            for c in 0..c_in {
                for dy in 0..kh {
                    for dx in 0..kw {
                        let (iy, ix) = ((y + dy) as i64 - top as i64, (x_ + dx) as i64 - left as i64);
                        if (0..h as i64).contains(&iy) && (0..w as i64).contains(&ix) {
                            let pixel = x[((b * c_in + c) * h + iy as usize) * w + ix as usize] as f64;
                            sum += filters[((o * c_in + c) * kh + dy) * kw + dx] as f64 * pixel;
                        }
                    }
                }
            }
            out[((b * c_out + o) * out_h + y) * out_w + x_] = if op.rectified { sum.max(0.0) } else { sum } as f32;
        }
        (out, (out_h, out_w))
    }

    /// Against the convolution's definition (`reference`), with uneven padding and a
    /// non-square kernel and with a padded 3×3 one and its ReLU, in blocks of rows, of rows
    /// and columns (the padding at a block's edge), and in one; the 3×3 one also by
    /// Winograd's F(4×4, 3×3), in runs of tiles and in one per four rows.
    #[test]
    fn conv2d_is_the_convolution() {
        let (n, c_in, h, w, c_out) = (2, 3, 9, 75, 5);
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        let image: Vec<f32> = (0..n * c_in * h * w).map(|i| value(i, 1)).collect();
        let bias: Vec<f32> = (0..c_out).map(|i| value(i, 3)).collect();
        for op in [
            Conv2d { kernel: [3, 2], padding: [1, 1, 0, 1], rectified: false, winograd: None },
            Conv2d { kernel: [3, 3], padding: [1, 1, 1, 1], rectified: true, winograd: None },
        ] {
            let [kh, kw] = op.kernel;
            let filters: Vec<f32> = (0..c_out * c_in * kh * kw).map(|i| value(i, 2)).collect();
            let (want, _) = reference(&op, &image, [n, c_in, h, w], &filters, &bias, c_out);
            let inputs = tvec!(
                Tensor::from_shape(&[n, c_in, h, w], &image).unwrap().into_tvalue(),
                Tensor::from_shape(&[c_out, c_in, kh, kw], &filters).unwrap().into_tvalue(),
                Tensor::from_shape(&[c_out], &bias).unwrap().into_tvalue(),
            );
            let (out_h, out_w) = op.output_size(h, w).unwrap();
            // Windows of four padded input rows: blocks of two output rows, the last one
            // short; windows too small for four rows of every column: blocks of 16 columns
            // and of the last 4; and the whole image in one block.
            // And for the 3×3 kernel by Winograd's F(4×4, 3×3): runs of one panel of tiles
            // (16 of them, and the rest), and each four rows in one run.
            let winograd: [fn(usize, usize) -> usize; 2] =
                [|c_in, c_out| 16 * man_simd::WINOGRAD_POSITIONS * (c_in + c_out), |_, _| 1 << 20];
            let direct = [4 * c_in * (out_w + kw - 1), 6 * c_in * (16 + kw - 1), 1 << 20];
            let mut outs: Vec<_> = direct
                .iter()
                .map(|&window| (format!("window {window}"), op.convolve(&inputs, window).unwrap()))
                .collect();
            if op.kernel == [3, 3] {
                let transformed = op.transformed(&filters, &bias, c_out, c_in);
                for (form, &entries) in ["runs of 16 tiles", "runs of all tiles"].iter().zip(&winograd) {
                    outs.push((
                        format!("winograd {form}"),
                        op.convolve_winograd(&inputs, &transformed.0, entries).unwrap(),
                    ));
                }
            }
            for (form, out) in outs {
                assert_eq!(out.shape(), &[n, c_out, out_h, out_w]);
                let out = out.try_as_plain_ram().unwrap();
                let out = out.as_slice::<f32>().unwrap();
                for (i, (&got, &sum)) in out.iter().zip(&want).enumerate() {
                    assert!((got - sum).abs() < 1e-5, "{:?} {form} at {i}: {got} against {sum}", op.kernel);
                }
            }
        }
    }

    /// Two convolutions composed, against their definitions (`reference`) one after the
    /// other: the first rectified or not, uneven paddings, non-square kernels, and blocks of
    /// rows (the second's padding rows at a block's edge, inside and outside the image), of
    /// rows and columns, and in one.
    #[test]
    fn conv2d_pair_is_the_two_convolutions() {
        let (n, c_in, h, w, c_mid, c_out) = (2, 3, 13, 41, 6, 5);
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        let image: Vec<f32> = (0..n * c_in * h * w).map(|i| value(i, 1)).collect();
        for (first, second) in [
            (
                Conv2d { kernel: [3, 3], padding: [1, 1, 1, 1], rectified: true, winograd: None },
                Conv2d { kernel: [3, 3], padding: [1, 1, 1, 1], rectified: true, winograd: None },
            ),
            (
                Conv2d { kernel: [3, 2], padding: [0, 2, 1, 0], rectified: false, winograd: None },
                Conv2d { kernel: [2, 3], padding: [2, 0, 0, 2], rectified: false, winograd: None },
            ),
        ] {
            let ([kh, kw], [kh2, kw2]) = (first.kernel, second.kernel);
            let filters: Vec<f32> = (0..c_mid * c_in * kh * kw).map(|i| value(i, 2)).collect();
            let filters2: Vec<f32> = (0..c_out * c_mid * kh2 * kw2).map(|i| value(i, 4)).collect();
            let bias: Vec<f32> = (0..c_mid).map(|i| value(i, 3)).collect();
            let bias2: Vec<f32> = (0..c_out).map(|i| value(i, 5)).collect();
            let tensor = |shape: &[usize], v: &[f32]| Tensor::from_shape(shape, v).unwrap().into_tvalue();
            let inputs = tvec!(
                tensor(&[n, c_in, h, w], &image),
                tensor(&[c_mid, c_in, kh, kw], &filters),
                tensor(&[c_mid], &bias),
                tensor(&[c_out, c_mid, kh2, kw2], &filters2),
                tensor(&[c_out], &bias2),
            );
            let (mid, (mid_h, mid_w)) = reference(&first, &image, [n, c_in, h, w], &filters, &bias, c_mid);
            let (want, (out_h, out_w)) = reference(&second, &mid, [n, c_mid, mid_h, mid_w], &filters2, &bias2, c_out);
            let pair = Conv2dPair { first: first.clone(), second: second.clone() };
            // Blocks of 3 rows of every column (three and more per image, the last short), of
            // 16 columns and the rest, and the whole image in one.
            let rows_of_all = c_mid * (3 + kh2 - 1) * (out_w + kw2 - 1);
            let sixteen_columns = c_mid * (PAIR_ROWS + kh2 - 1) * (16 + kw2 - 1);
            for entries in [rows_of_all, sixteen_columns, 1 << 20] {
                let out = pair.convolve(&inputs, entries).unwrap();
                assert_eq!(out.shape(), &[n, c_out, out_h, out_w]);
                let out = out.try_as_plain_ram().unwrap();
                let out = out.as_slice::<f32>().unwrap();
                for (i, (&got, &want)) in out.iter().zip(&want).enumerate() {
                    assert!(
                        (got - want).abs() < 1e-4,
                        "{:?}/{:?} entries {entries} at {i}: {got} against {want}",
                        first.kernel,
                        second.kernel
                    );
                }
            }
        }
    }
}
