//! Dustbins and the unrolled log-domain Sinkhorn (SPEC §3), all arms at once on the stacked
//! [arms, M+1, N+1] tensor. Both half-steps reduce over the last axis (one on Z, one on Zᵀ):
//! tract is much slower on other axes (RUNTIME-NOTES).

use super::builder::{GraphBuilder, Value};

/// The transport problem of one pair: the score matrix with dustbins and its marginals.
pub struct Transport {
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
    let arms = g.weights().config.arm_names();
    g.scoped("dustbins", |g| {
        let bins: Vec<Value> = arms
            .iter()
            .map(|arm| {
                let bin = g.param(&format!("sinkhorn.{arm}.bin_score"));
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
        Transport { z, log_mu, log_nu, norm }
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

/// Transport → log assignment P = Z + u + v + log(M+N) [A, M+1, N+1] after `iterations`
/// updates `u = log_mu − LSE_j(Z + v)`, `v = log_nu − LSE_i(Z + u)` from u = v = 0.
pub fn log_sinkhorn(g: &mut GraphBuilder, transport: &Transport, iterations: usize) -> Value {
    let arms = g.weights().config.arm_names().len() as i64;
    let Transport { z, log_mu, log_nu, norm } = transport;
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
        let v_row = v_row.expect("at least one iteration (validated)");
        let p = g.add(z, &u);
        let p = g.add(&p, &v_row);
        g.sub(&p, norm)
    })
}
