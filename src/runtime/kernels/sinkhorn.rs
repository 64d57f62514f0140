//! `SinkhornSweep`: iterations of the scaling-form Sinkhorn's two matrix-vector products,
//! a = μ ⊙ 1 / (K·b) and then aᵀ·K, each in one pass over the kernel K [A, M+1, N+1]. As
//! separate products each reads all of K (50 MB at 2048 keypoints, beyond any cache): here
//! each row of K gives its dot product with b and then, still in L1, its share of aᵀ·K, so K
//! crosses memory once per iteration instead of twice. The graph has an iteration as an
//! EinSum, a Recip, a Mul by μ and a second EinSum (as tract declutters `a = mu / (K·b)`,
//! `aᵀ·K`); `rule` takes all four. Consecutive iterations on the same K (the next b =
//! ν ⊙ 1 / (aᵀ·K), a Recip and a Mul by ν) then become one sweep (`chain_rule`), which takes
//! a K too large for the last-level cache arm by arm: each arm's part of K (17 MB at 2048)
//! stays in cache from one iteration to the next, where all three cross memory every time.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Mul, Recip};

use super::matmul::{BatchedMatMul, MatrixAxes};
use super::{for_each_task, fused_patch, is_binary, is_unary, sole_consumer};

/// Rows of K a task sums into its own part of aᵀ·K: a fixed number, not one per thread, so
/// the order of the sums (and the result) does not depend on the pool.
const TASK_ROWS: usize = 256;

/// A K of more bytes than this is swept arm by arm: about half a server CPU's last-level
/// cache (32 MB on an AMD EPYC), so that one arm's part stays there.
/// Below it all arms are swept at once, in more tasks per pass than one arm gives.
const ARM_BY_ARM_BYTES: usize = 16 << 20;

/// `iterations` of the sweep. Inputs K [A, R, C], b [A, 1, C] (or [A, C]) and μ [1, R, 1] or
/// [A, R, 1], and after one iteration ν (C values, or A · C); each iteration after the first
/// starts from b = ν ⊙ 1 / (aᵀ·K) of the one before. Outputs the last iteration's a
/// [A, R, 1] and aᵀ·K [A, 1, C].
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct SinkhornSweep {
    pub iterations: usize,
}

/// The node feeding `node`'s input `slot`, if `node` alone reads it.
fn sole_producer<'m>(model: &'m TypedModel, node: &TypedNode, slot: usize) -> Option<&'m TypedNode> {
    let producer = model.node(node.inputs[slot].node);
    (sole_consumer(model, producer).map(|n| n.id) == Some(node.id)).then_some(producer)
}

/// `axes` are those of a plain [batch, rows, cols] operand of rank 3.
fn is_batch_rows_cols(axes: &MatrixAxes) -> bool {
    axes.batch == [0] && axes.rows == Some(1) && axes.cols == Some(2)
}

/// `axes` are those of a row per batch, [batch, 1, cols] or, its axis of one squeezed away
/// (as tract declutters a graph of concrete shapes), [batch, cols].
fn is_batch_row(axes: &MatrixAxes) -> bool {
    is_batch_rows_cols(axes) || (axes.batch == [0] && axes.rows.is_none() && axes.cols == Some(1))
}

/// The rule, on the iteration's second product aᵀ·K.
pub fn rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &EinSum,
) -> TractResult<Option<TypedModelPatch>> {
    // aᵀ·K: a [A, R, 1] read as rows of one, K [A, R, C], the result [A, 1, C] (or [A, C]).
    let Some(transposed) = BatchedMatMul::for_node(model, node, op)? else { return Ok(None) };
    // The last iteration's product may read only K's first columns (tract slices K when the
    // rest of the result goes unused): the sweep then takes all of K and slices its result,
    // which saves copying K.
    let (kernel, kept_cols) = match model.node(node.inputs[1].node).op_as::<Slice>() {
        Some(slice) if slice.axis == 2 && slice.start == TDim::Val(0) => {
            (model.node(node.inputs[1].node).inputs[0], slice.end.to_usize().ok())
        }
        _ => (node.inputs[1], None),
    };
    let Some(k_shape) = model.outlet_fact(kernel)?.shape.as_concrete().map(|s| s.to_vec()) else { return Ok(None) };
    let &[arms, rows, cols] = k_shape.as_slice() else { return Ok(None) };
    let a_reads = transposed.a.batch == [0] && transposed.a.rows.is_none() && transposed.a.cols == Some(1);
    if !a_reads || !is_batch_rows_cols(&transposed.b) || !is_batch_row(&transposed.c) {
        return Ok(None);
    }
    let result_cols = kept_cols.unwrap_or(cols);
    let squeezed = transposed.c.rows.is_none();
    let result_shape: &[usize] = if squeezed { &[arms, result_cols] } else { &[arms, 1, result_cols] };
    let result_fits = model.outlet_fact(OutletId::new(node.id, 0))?.shape.as_concrete() == Some(result_shape);
    if rows == 0 || cols == 0 || result_cols > cols || !result_fits {
        return Ok(None);
    }
    // a = μ · recip(K·b): a Mul of μ and a Recip of the first product, each read by the next
    // alone.
    let scale = model.node(node.inputs[0].node);
    let Some((recip, mu)) = scaled_recip(model, scale) else { return Ok(None) };
    let Some(product) = sole_producer(model, recip, 0) else { return Ok(None) };
    let Some(product_op) = product.op_as::<EinSum>() else { return Ok(None) };
    let Some(forward) = BatchedMatMul::for_node(model, product, product_op)? else { return Ok(None) };
    // K·b: K as is, b [A, 1, C] (or [A, C]) read as columns of one, the result [A, R, 1].
    let b = product.inputs[1];
    let b_rank = model.outlet_fact(b)?.rank();
    let b_reads = forward.b.batch == [0] && forward.b.rows == Some(b_rank - 1) && forward.b.cols.is_none();
    if product.inputs[0] != kernel || !is_batch_rows_cols(&forward.a) || !b_reads || !is_batch_rows_cols(&forward.c) {
        return Ok(None);
    }
    let shape = |outlet: OutletId| model.outlet_fact(outlet).map(|f| f.shape.as_concrete().map(|s| s.to_vec()));
    let mu_shape = shape(mu)?;
    let mu_fits = mu_shape == Some(vec![1, rows, 1]) || mu_shape == Some(vec![arms, rows, 1]);
    let b_fits = [vec![arms, 1, cols], vec![arms, cols]].map(Some).contains(&shape(b)?);
    let facts_fit = b_fits
        && shape(OutletId::new(scale.id, 0))? == Some(vec![arms, rows, 1])
        && model.outlet_fact(mu)?.datum_type == f32::datum_type();
    if !mu_fits || !facts_fit {
        return Ok(None);
    }
    let name = format!("{}.sweep", node.name);
    let (mut patch, fused) =
        fused_patch(model, name, SinkhornSweep { iterations: 1 }, &[kernel, b, mu], &[OutletId::new(scale.id, 0)])?;
    let result = match kept_cols {
        Some(end) => patch.wire_node(format!("{}.sweep.columns", node.name), Slice::new(2, 0, end), &[fused[1]])?[0],
        None => fused[1],
    };
    let result = if squeezed {
        patch.wire_node(format!("{}.sweep.row", node.name), AxisOp::Rm(1), &[result])?[0]
    } else {
        result
    };
    patch.shunt_outside(model, OutletId::new(node.id, 0), result)?;
    Ok(Some(patch))
}

/// `node` as x · recip(y), tract's decluttered x / y: a Mul with a Recip that only it reads;
/// that Recip and x.
fn scaled_recip<'m>(model: &'m TypedModel, node: &TypedNode) -> Option<(&'m TypedNode, OutletId)> {
    if !is_binary::<Mul>(node) || node.inputs.len() != 2 {
        return None;
    }
    let slot = (0..2).find(|&slot| sole_producer(model, node, slot).is_some_and(is_unary::<Recip>))?;
    Some((model.node(node.inputs[slot].node), node.inputs[1 - slot]))
}

/// Whether `outlet` is read by the node `reader` alone and is not a model output (for the
/// outputs of a node of several, which `sole_consumer` does not take).
fn read_alone_by(model: &TypedModel, outlet: OutletId, reader: usize) -> bool {
    let successors = &model.node(outlet.node).outputs[outlet.slot].successors;
    !model.outputs.contains(&outlet) && successors.len() == 1 && successors[0].node == reader
}

/// The chain rule, on a sweep whose b is ν ⊙ recip(aᵀ·K) of a sweep before it on the same K
/// and μ (its aᵀ·K perhaps squeezed to [A, C] first), each step read by the next alone and
/// the earlier sweep's a unread: the two become one sweep of all their iterations.
pub fn chain_rule(
    _: &(),
    model: &TypedModel,
    node: &TypedNode,
    _: &str,
    op: &SinkhornSweep,
) -> TractResult<Option<TypedModelPatch>> {
    let Some(scale) = sole_producer(model, node, 1) else { return Ok(None) };
    let Some((recip, nu)) = scaled_recip(model, scale) else { return Ok(None) };
    let squeeze = sole_producer(model, recip, 0).filter(|n| n.op_as::<AxisOp>() == Some(&AxisOp::Rm(1)));
    let (kta, kta_reader) = match squeeze {
        Some(squeeze) => (squeeze.inputs[0], squeeze.id),
        None => (recip.inputs[0], recip.id),
    };
    let earlier = model.node(kta.node);
    let Some(earlier_op) = earlier.op_as::<SinkhornSweep>() else { return Ok(None) };
    let same_problem = earlier.inputs[0] == node.inputs[0] && earlier.inputs[2] == node.inputs[2];
    let chained = kta.slot == 1 && read_alone_by(model, kta, kta_reader);
    let a = OutletId::new(earlier.id, 0);
    let a_unread = earlier.outputs[0].successors.is_empty() && !model.outputs.contains(&a);
    // Every sweep of more than one iteration has its ν as input 3: the same one throughout.
    let same_nu = [(earlier, earlier_op), (node, op)].iter().all(|(n, o)| o.iterations == 1 || n.inputs[3] == nu);
    if !same_problem || !chained || !a_unread || !same_nu {
        return Ok(None);
    }
    // ν: a row shared by the arms (its C values last) or one per arm, as b.
    let Some(k_shape) = model.outlet_fact(node.inputs[0])?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let (nu_fact, b_fact) = (model.outlet_fact(nu)?, model.outlet_fact(node.inputs[1])?);
    let Some(nu_shape) = nu_fact.shape.as_concrete() else { return Ok(None) };
    let shared = nu_shape.last() == Some(&k_shape[2]) && nu_shape.iter().product::<usize>() == k_shape[2];
    if nu_fact.datum_type != f32::datum_type() || !(shared || nu_fact.shape == b_fact.shape) {
        return Ok(None);
    }
    let merged = SinkhornSweep { iterations: earlier_op.iterations + op.iterations };
    let inputs = [earlier.inputs[0], earlier.inputs[1], earlier.inputs[2], nu];
    let replaced = [OutletId::new(node.id, 0), OutletId::new(node.id, 1)];
    Ok(Some(fused_patch(model, node.name.clone(), merged, &inputs, &replaced)?.0))
}

impl SinkhornSweep {
    /// The last iteration's a and aᵀ·K of K [arms, rows, cols], from b [arms, cols], with μ
    /// (`rows` or `arms · rows` values) and ν (`cols` or `arms · cols`, after one iteration);
    /// the arms one at a time or all at once (the same sums either way).
    fn sweep(
        &self,
        k: &[f32],
        b: &[f32],
        mu: &[f32],
        nu: &[f32],
        [arms, rows, cols]: [usize; 3],
        arm_by_arm: bool,
    ) -> TractResult<(Tensor, Tensor)> {
        let mut a = Tensor::zero::<f32>(&[arms, rows, 1])?;
        let mut kta = Tensor::zero::<f32>(&[arms, 1, cols])?;
        if arms == 0 || rows == 0 || cols == 0 {
            return Ok((a, kta));
        }
        let mut b = b.to_vec();
        {
            let mut plain = [a.try_as_plain_ram_mut()?, kta.try_as_plain_ram_mut()?];
            let [a, kta] = plain.each_mut().map(|t| t.as_slice_mut::<f32>());
            let (a, kta) = (a?, kta?);
            let group = if arm_by_arm { 1 } else { arms };
            let mut parts = vec![0f32; group * rows.div_ceil(TASK_ROWS) * cols];
            let row_sweep = man_simd::row_sweep_kernel();
            for first_arm in (0..arms).step_by(group) {
                let arms = first_arm..first_arm + group;
                for iteration in 0..self.iterations {
                    if iteration > 0 {
                        // b = ν ⊙ recip(aᵀ·K), as tract's Recip and Mul compute it.
                        for arm in arms.clone() {
                            let nu = if nu.len() == cols { nu } else { &nu[arm * cols..][..cols] };
                            let (b, kta) = (&mut b[arm * cols..][..cols], &kta[arm * cols..][..cols]);
                            b.iter_mut().zip(kta).zip(nu).for_each(|((b, kta), nu)| *b = nu * kta.recip());
                        }
                    }
                    let (a, kta) =
                        (&mut a[arms.start * rows..arms.end * rows], &mut kta[arms.start * cols..arms.end * cols]);
                    Self::pass(row_sweep, k, &b, mu, (a, kta, &mut parts), first_arm, [rows, cols]);
                }
            }
        }
        Ok((a, kta))
    }

    /// One pass over the arms from `first_arm` on whose a and aᵀ·K are given: each arm's rows
    /// in tasks of `TASK_ROWS`, each task's part of aᵀ·K (in `parts`, room for every task of
    /// a group) summed in task order at the end, so that the result does not depend on the
    /// pool.
    fn pass(
        row_sweep: man_simd::RowSweep,
        k: &[f32],
        b: &[f32],
        mu: &[f32],
        (a, kta, parts): (&mut [f32], &mut [f32], &mut [f32]),
        first_arm: usize,
        [rows, cols]: [usize; 2],
    ) {
        let tasks_per_arm = rows.div_ceil(TASK_ROWS);
        let parts = &mut parts[..kta.len() / cols * tasks_per_arm * cols];
        parts.fill(0.0);
        let task_rows = a.chunks_mut(rows).flat_map(|arm| arm.chunks_mut(TASK_ROWS));
        let tasks = task_rows.zip(parts.chunks_mut(cols)).enumerate();
        let task = |(index, (a, part)): (usize, (&mut [f32], &mut [f32]))| {
            let (arm, first) = (first_arm + index / tasks_per_arm, index % tasks_per_arm * TASK_ROWS);
            let b = &b[arm * cols..][..cols];
            let mu = if mu.len() == rows { mu } else { &mu[arm * rows..][..rows] };
            let count = a.len();
            row_sweep(&k[(arm * rows + first) * cols..][..count * cols], b, part, &mu[first..][..count], a);
        };
        for_each_task(tasks, task);
        for (out, parts) in kta.chunks_mut(cols).zip(parts.chunks(tasks_per_arm * cols)) {
            out.fill(0.0);
            for part in parts.chunks(cols) {
                out.iter_mut().zip(part).for_each(|(o, p)| *o += p);
            }
        }
    }
}

named_op!(SinkhornSweep, "SinkhornSweep");

impl EvalOp for SinkhornSweep {
    not_out_of_plan!();

    fn eval(&self, _: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let &[arms, rows, cols] = inputs[0].shape() else { bail!("SinkhornSweep: K must be [A, R, C]") };
        let plain = inputs.iter().map(|t| t.try_as_plain_ram()).collect::<TractResult<TVec<_>>>()?;
        let [k, b, mu] = [0, 1, 2].map(|i| plain[i].as_slice::<f32>());
        let nu = match plain.get(3) {
            Some(nu) => nu.as_slice::<f32>()?,
            None => &[],
        };
        if self.iterations > 1 && nu.len() != cols && nu.len() != arms * cols {
            bail!("SinkhornSweep: ν must have {cols} or {} values, not {}", arms * cols, nu.len());
        }
        let arm_by_arm = arms * rows * cols * size_of::<f32>() > ARM_BY_ARM_BYTES;
        let (a, kta) = self.sweep(k?, b?, mu?, nu, [arms, rows, cols], arm_by_arm)?;
        Ok(tvec!(a.into_tvalue(), kta.into_tvalue()))
    }
}

impl TypedOp for SinkhornSweep {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let k = inputs[0].shape.to_tvec();
        let [arms, rows, cols] = k.as_slice() else { bail!("SinkhornSweep: K must be [A, R, C]") };
        let one = TDim::Val(1);
        Ok(tvec!(f32::fact([arms.clone(), rows.clone(), one.clone()]), f32::fact([arms.clone(), one, cols.clone()])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::model::Rewriter;
    use tract_onnx::tract_core::ops::math::{mul, recip};

    /// K·b, Recip, Mul by μ and aᵀ·K as the decluttered graph has them; aᵀ·K of K's first
    /// `kept` columns only if given (a slice of K, as in the last iteration); with `squeezed`,
    /// b and aᵀ·K as [A, C], as tract declutters a graph of concrete shapes (the full graph).
    fn iteration(
        arms: usize,
        rows: usize,
        cols: usize,
        mu_per_arm: bool,
        kept: Option<usize>,
        squeezed: bool,
    ) -> TypedModel {
        let mut model = TypedModel::default();
        let k = model.add_source("k", f32::fact([arms, rows, cols])).unwrap();
        let b = if squeezed { f32::fact([arms, cols]) } else { f32::fact([arms, 1, cols]) };
        let b = model.add_source("b", b).unwrap();
        let mu = model.add_source("mu", f32::fact([if mu_per_arm { arms } else { 1 }, rows, 1])).unwrap();
        let [forward, transposed] =
            if squeezed { ["amk,ak->amn", "akb,akn->an"] } else { ["amk,abk->amn", "akb,akn->amn"] };
        let forward = EinSum::new(forward.parse().unwrap(), f32::datum_type());
        let kb = model.wire_node("kb", forward, &[k, b]).unwrap();
        let inverse = model.wire_node("recip", recip(), &kb).unwrap();
        let a = model.wire_node("a", mul(), &[mu, inverse[0]]).unwrap();
        let transposed = EinSum::new(transposed.parse().unwrap(), f32::datum_type());
        let k_read = match kept {
            Some(end) => model.wire_node("k.columns", Slice::new(2, 0, end), &[k]).unwrap()[0],
            None => k,
        };
        let kta = model.wire_node("kta", transposed, &[a[0], k_read]).unwrap();
        model.select_output_outlets(&[a[0], kta[0]]).unwrap();
        model
    }

    /// The fused sweep against the two products by their definitions: one and several
    /// tasks per arm (the last partial), blocks of one row (C above the block size), μ
    /// shared by the arms or per arm, the last iteration's product of a slice of K, and b and
    /// aᵀ·K squeezed to [A, C].
    #[test]
    fn sweep_is_both_products_of_one_iteration() {
        for (arms, rows, cols, mu_per_arm, kept, squeezed) in [
            (3, 38, 54, false, None, false),
            (2, 600, 7, true, None, false),
            (1, 5, 70_000, false, None, false),
            (3, 1, 1, true, None, false),
            (3, 38, 54, false, Some(53), false),
            (3, 38, 54, false, None, true),
            (2, 300, 9, true, Some(8), true),
        ] {
            let value = |seed: usize| move |i: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 + 0.1;
            let data = |len: usize, seed: usize| (0..len).map(value(seed)).collect::<Vec<f32>>();
            let mu_len = if mu_per_arm { arms * rows } else { rows };
            let (k, b, mu) = (data(arms * rows * cols, 1), data(arms * cols, 2), data(mu_len, 3));
            let mut model = iteration(arms, rows, cols, mu_per_arm, kept, squeezed);
            let anchor = model.nodes().iter().find(|n| n.name == "kta").unwrap().clone();
            let patch = rule(&(), &model, &anchor, "kta", anchor.op_as::<EinSum>().unwrap()).unwrap().expect("fuses");
            patch.apply(&mut model).unwrap();
            let model = model.into_compact().unwrap();
            assert_eq!(model.nodes().iter().filter(|n| n.op_is::<SinkhornSweep>()).count(), 1);
            assert!(!model.nodes().iter().any(|n| n.op_is::<EinSum>()), "both products fused away");
            let slices = model.nodes().iter().filter(|n| n.op_is::<Slice>()).count();
            assert_eq!(slices, kept.is_some() as usize, "the result sliced, K not");
            let kept = kept.unwrap_or(cols);
            let b_shape = if squeezed { vec![arms, cols] } else { vec![arms, 1, cols] };
            let inputs = [(&k, vec![arms, rows, cols]), (&b, b_shape), (&mu, vec![mu_len / rows, rows, 1])]
                .map(|(data, shape)| Tensor::from_shape(&shape, data).unwrap().into_tvalue());
            let got = model.into_runnable().unwrap().run(inputs.into_iter().collect()).unwrap();
            let plain = [0, 1].map(|i| got[i].try_as_plain_ram().unwrap());
            let (got_a, got_kta) = (plain[0].as_slice::<f32>().unwrap(), plain[1].as_slice::<f32>().unwrap());
            let kta_shape: &[usize] = if squeezed { &[arms, kept] } else { &[arms, 1, kept] };
            assert_eq!((got[0].shape(), got[1].shape()), (&[arms, rows, 1][..], kta_shape));
            for arm in 0..arms {
                let kernel = |r: usize, c: usize| k[(arm * rows + r) * cols + c] as f64;
                let a: Vec<f64> = (0..rows)
                    .map(|r| {
                        let kb: f64 = (0..cols).map(|c| kernel(r, c) * b[arm * cols + c] as f64).sum();
                        mu[if mu_per_arm { arm * rows + r } else { r }] as f64 / kb
                    })
                    .collect();
                for r in 0..rows {
                    let got = got_a[arm * rows + r] as f64;
                    assert!((got - a[r]).abs() <= 1e-5 * a[r], "({arms}, {rows}, {cols}) a[{arm}, {r}]");
                }
                for c in 0..kept {
                    let want: f64 = (0..rows).map(|r| a[r] * kernel(r, c)).sum();
                    let got = got_kta[arm * kept + c] as f64;
                    assert!((got - want).abs() <= 1e-5 * want, "({arms}, {rows}, {cols}) aᵀK[{arm}, {c}]");
                }
            }
        }
    }

    /// `count` iterations from b as the graph has them (each b = ν ⊙ recip(aᵀ·K) of the one
    /// before), the last a and b its outputs; with `squeezed`, b and aᵀ·K as [A, C].
    fn iterations(arms: usize, rows: usize, cols: usize, count: usize, squeezed: bool) -> TypedModel {
        let mut model = TypedModel::default();
        let k = model.add_source("k", f32::fact([arms, rows, cols])).unwrap();
        let row = |width: usize| if squeezed { f32::fact([width, cols]) } else { f32::fact([width, 1, cols]) };
        let mut b = model.add_source("b", row(arms)).unwrap();
        let mu = model.add_source("mu", f32::fact([1, rows, 1])).unwrap();
        let nu = model.add_source("nu", row(1)).unwrap();
        let [forward, transposed] =
            if squeezed { ["amk,ak->amn", "akb,akn->an"] } else { ["amk,abk->amn", "akb,akn->amn"] };
        let mut a = None;
        for i in 0..count {
            let forward = EinSum::new(forward.parse().unwrap(), f32::datum_type());
            let kb = model.wire_node(format!("kb{i}"), forward, &[k, b]).unwrap();
            let inverse = model.wire_node(format!("recip{i}"), recip(), &kb).unwrap();
            a = Some(model.wire_node(format!("a{i}"), mul(), &[mu, inverse[0]]).unwrap()[0]);
            let transposed = EinSum::new(transposed.parse().unwrap(), f32::datum_type());
            let kta = model.wire_node(format!("kta{i}"), transposed, &[a.unwrap(), k]).unwrap();
            let inverse = model.wire_node(format!("kta{i}.recip"), recip(), &kta).unwrap();
            b = model.wire_node(format!("b{i}"), mul(), &[nu, inverse[0]]).unwrap()[0];
        }
        model.select_output_outlets(&[a.unwrap(), b]).unwrap();
        model
    }

    /// Consecutive sweeps become one of all their iterations, which gives the same a and b,
    /// to the bit, as the sweeps one by one; and the same swept arm by arm as all at once.
    #[test]
    fn chained_sweeps_are_one_sweep_of_the_same_iterations() {
        for (arms, rows, cols, count, squeezed) in [(3, 300, 41, 4, false), (2, 7, 600, 3, true), (3, 1, 1, 2, false)] {
            let value = |seed: usize| move |i: usize| ((i * 7919 + seed * 104_729) % 1009) as f32 / 1009.0 + 0.1;
            let data = |len: usize, seed: usize| (0..len).map(value(seed)).collect::<Vec<f32>>();
            let row = |width: usize| if squeezed { vec![width, cols] } else { vec![width, 1, cols] };
            let inputs = [
                (data(arms * rows * cols, 1), vec![arms, rows, cols]),
                (data(arms * cols, 2), row(arms)),
                (data(rows, 3), vec![1, rows, 1]),
                (data(cols, 4), row(1)),
            ];
            let inputs: TVec<TValue> =
                inputs.iter().map(|(data, shape)| Tensor::from_shape(shape, data).unwrap().into_tvalue()).collect();
            let run = |chained: bool| {
                let mut model = iterations(arms, rows, cols, count, squeezed);
                Rewriter::<()>::default().with_rule_for::<EinSum>("sweep", rule).rewrite(&(), &mut model).unwrap();
                if chained {
                    let chain = Rewriter::<()>::default().with_rule_for::<SinkhornSweep>("chain", chain_rule);
                    chain.rewrite(&(), &mut model).unwrap();
                }
                let model = model.into_compact().unwrap();
                let sweeps: Vec<usize> =
                    model.nodes().iter().filter_map(|n| n.op_as::<SinkhornSweep>()).map(|op| op.iterations).collect();
                assert_eq!(sweeps, if chained { vec![count] } else { vec![1; count] }, "({arms}, {rows}, {cols})");
                let outputs = model.into_runnable().unwrap().run(inputs.clone()).unwrap();
                outputs
                    .iter()
                    .map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec())
                    .collect::<Vec<_>>()
            };
            assert_eq!(run(true), run(false), "({arms}, {rows}, {cols}, {count} iterations)");
            let plain = inputs.iter().map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec());
            let [k, b, mu, nu] = <[Vec<f32>; 4]>::try_from(plain.collect::<Vec<_>>()).unwrap();
            let op = SinkhornSweep { iterations: count };
            let swept = |by_arm| {
                let (a, kta) = op.sweep(&k, &b, &mu, &nu, [arms, rows, cols], by_arm).unwrap();
                [a, kta].map(|t| t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec())
            };
            assert_eq!(swept(true), swept(false), "({arms}, {rows}, {cols}) arm by arm");
        }
    }

    /// A sweep whose b is read elsewhere too, or that starts from another sweep's a, is not
    /// chained.
    #[test]
    fn chain_refuses_shared_intermediates() {
        for case in ["b read elsewhere", "a read elsewhere"] {
            let mut model = iterations(2, 5, 6, 2, false);
            let extra =
                model.nodes().iter().find(|n| n.name == if case.starts_with('b') { "b0" } else { "a0" }).unwrap();
            let extra = OutletId::new(extra.id, 0);
            let mut outputs = model.outputs.clone();
            outputs.push(extra);
            model.select_output_outlets(&outputs).unwrap();
            Rewriter::<()>::default().with_rule_for::<EinSum>("sweep", rule).rewrite(&(), &mut model).unwrap();
            let chain = Rewriter::<()>::default().with_rule_for::<SinkhornSweep>("chain", chain_rule);
            chain.rewrite(&(), &mut model).unwrap();
            let sweeps = model.nodes().iter().filter_map(|n| n.op_as::<SinkhornSweep>()).count();
            assert_eq!(sweeps, 2, "{case}");
        }
    }

    /// An iteration whose first product reads another kernel, or whose a is a model output
    /// before its Mul, is left alone.
    #[test]
    fn sweep_refuses_other_kernels_and_shared_intermediates() {
        for case in ["other kernel", "recip read elsewhere"] {
            let (arms, rows, cols) = (2, 6, 5);
            let mut model = TypedModel::default();
            let k = model.add_source("k", f32::fact([arms, rows, cols])).unwrap();
            let other = model.add_source("other", f32::fact([arms, rows, cols])).unwrap();
            let b = model.add_source("b", f32::fact([arms, 1, cols])).unwrap();
            let mu = model.add_source("mu", f32::fact([1, rows, 1])).unwrap();
            let forward = EinSum::new("amk,abk->amn".parse().unwrap(), f32::datum_type());
            let first = if case == "other kernel" { other } else { k };
            let kb = model.wire_node("kb", forward, &[first, b]).unwrap();
            let inverse = model.wire_node("recip", recip(), &kb).unwrap();
            let a = model.wire_node("a", mul(), &[mu, inverse[0]]).unwrap();
            let transposed = EinSum::new("akb,akn->amn".parse().unwrap(), f32::datum_type());
            let kta = model.wire_node("kta", transposed, &[a[0], k]).unwrap();
            let mut outputs = vec![kta[0]];
            if case == "recip read elsewhere" {
                outputs.push(inverse[0]);
            }
            model.select_output_outlets(&outputs).unwrap();
            let anchor = model.nodes().iter().find(|n| n.name == "kta").unwrap();
            assert!(rule(&(), &model, anchor, "kta", anchor.op_as::<EinSum>().unwrap()).unwrap().is_none(), "{case}");
        }
    }
}
