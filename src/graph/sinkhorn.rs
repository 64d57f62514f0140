//! Dustbins and the unrolled Sinkhorn (design §3), all arms at once on the stacked
//! [arms, M+1, N+1] tensor, in one of two equal forms:
//! - log form, as the spec writes it; both half-steps reduce over the last axis (one on Z,
//!   one on Zᵀ), since tract is much slower on other axes (RUNTIME-NOTES);
//! - scaling form, stabilised: in blocks of k iterations, one exp per block and then only
//!   matrix-vector products, the scalings absorbed into the log potentials after each block.

use super::builder::{GraphBuilder, Value};

/// The transport problem of one pair: the score matrix with dustbins and its marginals.
pub struct Transport {
    /// The arms' scores [A, M, N], Z without its dustbins.
    pub scores: Value,
    /// Z [A, M+1, N+1].
    pub z: Value,
    /// log_mu [1, M+1, 1] = [−log(M+N)]×M ++ [log N − log(M+N)].
    pub log_mu: Value,
    /// log_nu [1, N+1, 1] = [−log(M+N)]×N ++ [log M − log(M+N)].
    pub log_nu: Value,
    /// −log(M+N) [1, 1, 1].
    pub norm: Value,
}

/// scores [A, M, N] → Z [A, M+1, N+1] with each arm's `bin_score` in the extra row, column
/// and corner, and the marginals.
pub fn add_dustbins(g: &mut GraphBuilder, scores: &Value) -> Transport {
    let arms = &g.layout().arms;
    g.scoped("dustbins", |g| {
        let bins: Vec<Value> = arms
            .iter()
            .map(|arm| {
                let bin = g.param(&arm.bin_score());
                g.reshape(&bin, &[1, 1, 1])
            })
            .collect();
        let bins = g.concat(&bins.iter().collect::<Vec<_>>(), 0); // [A, 1, 1]
        let am = g.dims(scores, 0, 2);
        let one = g.const_i64(&[1]);
        let column_shape = g.concat(&[&am, &one], 0);
        let column = g.expand(&bins, &column_shape);
        let with_column = g.concat(&[scores, &column], 2); // [A, M, N+1]
        let a = g.dims(&with_column, 0, 1);
        let n1 = g.dims(&with_column, 2, 3);
        let row_shape = g.concat(&[&a, &one, &n1], 0);
        let row = g.expand(&bins, &row_shape);
        let z = g.concat(&[&with_column, &row], 1);

        let dims = g.shape_f32(scores);
        let m_idx = g.const_i64(&[1]);
        let n_idx = g.const_i64(&[2]);
        let m = g.gather(&dims, &m_idx, 0);
        let n = g.gather(&dims, &n_idx, 0);
        let total = g.add(&m, &n);
        let log_total = g.unary("Log", &total);
        let norm = g.unary("Neg", &log_total);
        let norm = g.reshape(&norm, &[1, 1, 1]);
        let m_dim = g.dims(scores, 1, 2);
        let n_dim = g.dims(scores, 2, 3);
        let log_mu = marginal(g, &norm, &m_dim, &n);
        let log_nu = marginal(g, &norm, &n_dim, &m);
        Transport { scores: scores.clone(), z, log_mu, log_nu, norm }
    })
}

/// [norm]×count ++ [log(other) + norm], as a column [1, count+1, 1].
fn marginal(g: &mut GraphBuilder, norm: &Value, count: &Value, other: &Value) -> Value {
    let one = g.const_i64(&[1]);
    let shape = g.concat(&[&one, count, &one], 0);
    let inner = g.expand(norm, &shape);
    let log_other = g.unary("Log", other);
    let log_other = g.reshape(&log_other, &[1, 1, 1]);
    let bin = g.add(&log_other, norm);
    g.concat(&[&inner, &bin], 1)
}

/// How the Sinkhorn iterations are written into the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SinkhornForm {
    /// Two max-shifted log-sum-exp passes per iteration.
    Log,
    /// Blocks of `block` iterations on exp(Z + v − rowmax): one exp per block, then matrix-vector
    /// products. A single global shift breaks in f32 once logits pass ~40; the per-row shift with
    /// absorption every 10 iterations stayed within 4e-5 of the log form at logits of 80
    /// (RUNTIME-NOTES).
    Scaling { block: usize },
}

impl std::fmt::Display for SinkhornForm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SinkhornForm::Log => f.pad("log"),
            SinkhornForm::Scaling { block } => f.pad(&format!("scaling/{block}")),
        }
    }
}

impl SinkhornForm {
    /// In the eager-parity cases of tests/graphs.rs (logits up to 120, 100 iterations) blocks
    /// of 10 to 100 all stayed within 6e-5 of eager; 25 keeps three absorptions per 100
    /// iterations as a margin while paying the block start (a row-broadcast add, a max, an exp
    /// and two packings of the kernel) 4 times, not 10.
    pub const DEFAULT_BLOCK: usize = 25;
}

/// The Sinkhorn's result: the log potentials, from which P = Z + u + v + log(M+N).
pub struct Potentials {
    /// u [A, M+1, 1].
    pub u: Value,
    /// v [A, 1, N+1].
    pub v: Value,
}

/// Transport → potentials after `iterations` updates, in the chosen form.
pub fn sinkhorn(g: &mut GraphBuilder, transport: &Transport, iterations: usize, form: SinkhornForm) -> Potentials {
    match form {
        SinkhornForm::Log => log_sinkhorn(g, transport, iterations),
        SinkhornForm::Scaling { block } => scaling_sinkhorn(g, transport, iterations, block.max(1)),
    }
}

/// The scaling form. With potentials (u, v) and c = rowmax(Z + v0), K = exp(Z + v0 − c), the
/// log updates become a = mu / (K·b), b = nu / (Kᵀ·a) with u = log a − c, v = v0 + log b:
/// the same iterates as the log form, exactly in real arithmetic.
pub fn scaling_sinkhorn(g: &mut GraphBuilder, transport: &Transport, iterations: usize, block: usize) -> Potentials {
    let arms = g.layout().arms.len() as i64;
    let Transport { z, log_mu, log_nu, .. } = transport;
    g.scoped("sinkhorn", |g| {
        let mu = g.unary("Exp", log_mu); // [1, M+1, 1]
        let log_nu_row = g.reshape(log_nu, &[1, 1, -1]);
        let nu_row = g.unary("Exp", &log_nu_row); // [1, 1, N+1]
        let mut v0: Option<Value> = None; // [A, 1, N+1]
        let mut u = None;
        let mut done = 0;
        while done < iterations {
            let steps = block.min(iterations - done);
            let (u_b, v_b) = g.scoped(format!("block{}", done / block), |g| {
                let zv = match &v0 {
                    Some(v) => g.add(z, v),
                    None => z.clone(),
                };
                let c = g.reduce("ReduceMax", &zv, &[-1], true); // [A, M+1, 1]
                let shifted = g.sub(&zv, &c);
                let kernel = g.unary("Exp", &shifted);
                let mut b_row: Option<Value> = None; // [A, 1, N+1], 1 at the block start
                let mut a_col = None;
                for _ in 0..steps {
                    let kb = match &b_row {
                        Some(b) => {
                            let b_col = g.reshape(b, &[arms, -1, 1]);
                            g.matmul(&kernel, &b_col)
                        }
                        None => g.reduce("ReduceSum", &kernel, &[-1], true),
                    };
                    let a = g.div(&mu, &kb); // [A, M+1, 1]
                    let a_row = g.reshape(&a, &[arms, 1, -1]);
                    let kta = g.matmul(&a_row, &kernel); // [A, 1, N+1]
                    b_row = Some(g.div(&nu_row, &kta));
                    a_col = Some(a);
                }
                let log_a = g.unary("Log", &a_col.expect("steps >= 1"));
                let u = g.sub(&log_a, &c);
                let log_b = g.unary("Log", &b_row.expect("steps >= 1"));
                let v = match &v0 {
                    Some(v) => g.add(v, &log_b),
                    None => log_b,
                };
                (u, v)
            });
            u = Some(u_b);
            v0 = Some(v_b);
            done += steps;
        }
        let u = u.expect("at least one iteration (validated)");
        let v = v0.expect("at least one iteration (validated)");
        Potentials { u, v }
    })
}

/// Transport → potentials after `iterations` updates `u = log_mu − LSE_j(Z + v)`,
/// `v = log_nu − LSE_i(Z + u)` from u = v = 0.
pub fn log_sinkhorn(g: &mut GraphBuilder, transport: &Transport, iterations: usize) -> Potentials {
    let arms = g.layout().arms.len() as i64;
    let Transport { z, log_mu, log_nu, .. } = transport;
    g.scoped("sinkhorn", |g| {
        let zt = g.transpose(z, &[0, 2, 1]);
        let mut v_row: Option<Value> = None;
        let mut u = None;
        for t in 0..iterations {
            let (u_t, v_t) = g.scoped(format!("iteration{t}"), |g| {
                let zv = match &v_row {
                    Some(v) => g.add(z, v),
                    None => z.clone(),
                };
                let lse = g.log_sum_exp_last(&zv);
                let u = g.sub(log_mu, &lse); // [A, M+1, 1]
                let u_row = g.reshape(&u, &[arms, 1, -1]);
                let zu = g.add(&zt, &u_row);
                let lse = g.log_sum_exp_last(&zu);
                let v = g.sub(log_nu, &lse); // [A, N+1, 1]
                (u, g.reshape(&v, &[arms, 1, -1]))
            });
            u = Some(u_t);
            v_row = Some(v_t);
        }
        let u = u.expect("at least one iteration (validated)");
        let v = v_row.expect("at least one iteration (validated)");
        Potentials { u, v }
    })
}

/// The log assignment P = Z + u + v + log(M+N) [A, M+1, N+1], dustbins included.
pub fn log_assignment(g: &mut GraphBuilder, transport: &Transport, potentials: &Potentials) -> Value {
    g.scoped("sinkhorn", |g| {
        let p = g.add(&transport.z, &potentials.u);
        let p = g.add(&p, &potentials.v);
        g.sub(&p, &transport.norm)
    })
}

/// P's keypoint block P[:, :M, :N] [A, M, N], from the scores rather than by slicing P: what
/// the matches read, without writing out and copying the whole of P (tract otherwise slices
/// Z twice, 50 MB each at 2048 keypoints).
pub fn inner_log_assignment(g: &mut GraphBuilder, transport: &Transport, potentials: &Potentials) -> Value {
    g.scoped("sinkhorn", |g| {
        let u = g.slice(&potentials.u, &[0], &[-1], &[1]); // [A, M, 1]
        let v = g.slice(&potentials.v, &[0], &[-1], &[2]); // [A, 1, N]
        let p = g.add(&transport.scores, &u);
        let p = g.add(&p, &v);
        g.sub(&p, &transport.norm)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::graph::builder::testing::{close, run};
    use crate::weights::Weights;

    /// Rows of exp(P) / (M + N) sum to μ and columns to ν (design §3): 1/(M+N) for keypoints,
    /// N/(M+N) and M/(M+N) for the dustbins.
    #[test]
    fn assignments_have_the_spec_marginals_in_both_forms() {
        let weights = Weights::init(&ModelConfig::preset("tiny-single").unwrap(), 0).unwrap();
        let (m, n) = (3usize, 4usize);
        let scores: Vec<f32> = (0..m * n).map(|k| ((k * 7) % 5) as f32 - 2.0).collect();
        for form in [SinkhornForm::Log, SinkhornForm::Scaling { block: 7 }] {
            let out = run(&weights, &[("scores", &[1, m, n], &scores)], |g, x| {
                let transport = add_dustbins(g, &x[0]);
                let potentials = sinkhorn(g, &transport, 200, form);
                let inner = inner_log_assignment(g, &transport, &potentials);
                vec![(log_assignment(g, &transport, &potentials), 3), (inner, 3)]
            });
            let (shape, p) = &out[0];
            assert_eq!(shape, &[1, m + 1, n + 1]);
            let k = (m + n) as f32;
            let prob = |i: usize, j: usize| p[i * (n + 1) + j].exp() / k;
            let rows: Vec<f32> = (0..=m).map(|i| (0..=n).map(|j| prob(i, j)).sum()).collect();
            let cols: Vec<f32> = (0..=n).map(|j| (0..=m).map(|i| prob(i, j)).sum()).collect();
            let mut mu = vec![1.0 / k; m];
            mu.push(n as f32 / k);
            let mut nu = vec![1.0 / k; n];
            nu.push(m as f32 / k);
            assert!(close(&rows, &mu, 1e-5), "{form:?}: rows {rows:?}, μ {mu:?}");
            assert!(close(&cols, &nu, 1e-5), "{form:?}: columns {cols:?}, ν {nu:?}");
            let (inner_shape, inner) = &out[1];
            assert_eq!(inner_shape, &[1, m, n]);
            let block: Vec<f32> = (0..m).flat_map(|i| (0..n).map(move |j| p[i * (n + 1) + j])).collect();
            assert!(close(inner, &block, 1e-6), "{form:?}: the inner block is P[:M, :N]");
        }
    }
}
