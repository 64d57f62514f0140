//! Essential-matrix estimation and relative pose.
//!
//! Points are normalised camera coordinates (`K⁻¹ · pixel`). Conventions:
//! `x1ᵀ E x0 = 0` and `X1 = R X0 + t`, hence `E = [t]× R`.

use crate::geometry::error::{GeometryError, Result};
use crate::geometry::linalg::{
    det, dot, frobenius, hartley_normalise, homogeneous, mul, mul_vec, norm, orthonormal_complement,
    right_singular_vectors, rotation_from_vector, scale, skew, svd3, transpose, Mat3,
};
use crate::geometry::ransac::{self, check_correspondences, select, Params};
use faer::linalg::solvers::Solve;
use faer::Mat;

/// Singular values below this share of the largest count as zero when
/// checking that a linear system has the expected null-space dimension.
const RANK_TOLERANCE: f64 = 1e-10;

/// Triangulated points farther than this (in units of the baseline) are too
/// close to infinity to vote on cheirality, as in OpenCV's `recoverPose`.
const MAX_DEPTH: f64 = 50.0;

/// Result of [`ransac_essential`].
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Essential matrix with unit Frobenius norm.
    pub e: Mat3,
    pub inliers: Vec<bool>,
}

/// One row of the epipolar system `a · vec(E) = 0` (row-major `vec`).
fn epipolar_row(x0: &[f64; 2], x1: &[f64; 2]) -> [f64; 9] {
    let (h0, h1) = (homogeneous(x0), homogeneous(x1));
    std::array::from_fn(|k| h1[k / 3] * h0[k % 3])
}

fn unvec(v: impl Fn(usize) -> f64) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| v(3 * i + j)))
}

/// Closest essential matrix (singular values `σ, σ, 0`), unit Frobenius norm.
fn project_to_essential(m: &Mat3) -> Result<Mat3> {
    let (u, s, v) = svd3(m)?;
    if s[1] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::Degenerate("rank < 2".into()));
    }
    // U · diag(1, 1, 0) · Vᵀ, scaled so that ‖E‖_F = 1.
    let k = std::f64::consts::FRAC_1_SQRT_2;
    Ok(std::array::from_fn(|i| std::array::from_fn(|j| k * (u[i][0] * v[j][0] + u[i][1] * v[j][1]))))
}

/// Normalised eight-point algorithm (Hartley), least squares for more than
/// eight points, followed by projection onto the essential manifold.
pub fn eight_point(p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Result<Mat3> {
    check_correspondences(p0, p1, 8)?;
    let n0 = hartley_normalise(p0)?;
    let n1 = hartley_normalise(p1)?;
    let rows: Vec<[f64; 9]> = n0.points.iter().zip(&n1.points).map(|(a, b)| epipolar_row(a, b)).collect();
    let a = Mat::from_fn(rows.len(), 9, |r, c| rows[r][c]);
    let (s, v) = right_singular_vectors(a.as_ref())?;
    if s[7] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::Degenerate("epipolar system has a null space of dimension > 1".into()));
    }
    let e_normalised = unvec(|k| v[(k, 8)]);
    // x1ᵀ T1ᵀ Ê T0 x0 = 0. The essential structure only holds in camera
    // coordinates, so project after undoing the normalisation.
    let e = mul(&transpose(&n1.transform), &mul(&e_normalised, &n0.transform));
    project_to_essential(&e)
}

// ---------------------------------------------------------------------------
// Five-point solver (Stewénius, Engels, Nistér 2006): E = xX + yY + zZ + W
// over the null space of the 5×9 system; det(E) = 0 and
// 2EEᵀE − tr(EEᵀ)E = 0 give ten cubics in (x, y, z). Gauss–Jordan on their
// 10×20 coefficient matrix (graded order) yields a Gröbner basis, from which
// the 10×10 action matrix of multiplication by x is read off; its
// eigenvectors are the basis monomials evaluated at the solutions.
// ---------------------------------------------------------------------------

/// Exponents (x, y, z) of the 20 monomials of degree ≤ 3: the ten cubics
/// (eliminated by Gauss–Jordan) first, then the quotient-ring basis.
const MONOMIALS: [[u8; 3]; 20] = [
    [3, 0, 0],
    [2, 1, 0],
    [1, 2, 0],
    [0, 3, 0],
    [2, 0, 1],
    [1, 1, 1],
    [0, 2, 1],
    [1, 0, 2],
    [0, 1, 2],
    [0, 0, 3],
    [2, 0, 0],
    [1, 1, 0],
    [0, 2, 0],
    [1, 0, 1],
    [0, 1, 1],
    [0, 0, 2],
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [0, 0, 0],
];
const N_CUBIC: usize = 10;

/// Polynomial of degree ≤ 3 in (x, y, z), coefficients in `MONOMIALS` order.
type Poly = [f64; 20];

fn monomial_index(exponents: [u8; 3]) -> Option<usize> {
    MONOMIALS.iter().position(|&m| m == exponents)
}

fn basis_index(exponents: [u8; 3]) -> usize {
    monomial_index(exponents).expect("degree-0/1 monomial is in the table")
}

/// Product of two polynomials whose degrees add up to at most 3.
fn poly_mul(a: &Poly, b: &Poly) -> Poly {
    let mut out = [0.0; 20];
    for (i, &ca) in a.iter().enumerate().filter(|(_, c)| **c != 0.0) {
        for (j, &cb) in b.iter().enumerate().filter(|(_, c)| **c != 0.0) {
            let e = std::array::from_fn(|k| MONOMIALS[i][k] + MONOMIALS[j][k]);
            let k = monomial_index(e).expect("callers multiply up to degree 3 only");
            out[k] += ca * cb;
        }
    }
    out
}

fn poly_add(a: &Poly, b: &Poly) -> Poly {
    std::array::from_fn(|k| a[k] + b[k])
}

fn poly_scale(a: &Poly, s: f64) -> Poly {
    a.map(|c| c * s)
}

/// The ten cubic constraints on the pencil `E(x, y, z)`.
fn cubic_constraints(e: &[[Poly; 3]; 3]) -> [Poly; 10] {
    let minor = |r0: usize, r1: usize, c0: usize, c1: usize| {
        poly_add(&poly_mul(&e[r0][c0], &e[r1][c1]), &poly_scale(&poly_mul(&e[r0][c1], &e[r1][c0]), -1.0))
    };
    let det = [
        poly_mul(&e[0][0], &minor(1, 2, 1, 2)),
        poly_scale(&poly_mul(&e[0][1], &minor(1, 2, 0, 2)), -1.0),
        poly_mul(&e[0][2], &minor(1, 2, 0, 1)),
    ]
    .iter()
    .fold([0.0; 20], |acc, p| poly_add(&acc, p));

    let eet: [[Poly; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (0..3).fold([0.0; 20], |acc, k| poly_add(&acc, &poly_mul(&e[i][k], &e[j][k]))))
    });
    let trace = poly_add(&poly_add(&eet[0][0], &eet[1][1]), &eet[2][2]);
    let mut out = [[0.0; 20]; 10];
    out[0] = det;
    for i in 0..3 {
        for j in 0..3 {
            let eete = (0..3).fold([0.0; 20], |acc, k| poly_add(&acc, &poly_mul(&eet[i][k], &e[k][j])));
            out[1 + 3 * i + j] = poly_add(&poly_scale(&eete, 2.0), &poly_scale(&poly_mul(&trace, &e[i][j]), -1.0));
        }
    }
    out
}

/// Gauss–Jordan elimination of the cubic columns; returns `C` with
/// `cubic_m = −Σ_k C[m][k] · basis_k` on the solution set.
fn eliminate_cubics(mut rows: [Poly; 10]) -> Result<[[f64; 10]; 10]> {
    let scale = rows.iter().flatten().fold(0.0_f64, |m, c| m.max(c.abs()));
    for col in 0..N_CUBIC {
        let pivot = (col..N_CUBIC).max_by(|&a, &b| rows[a][col].abs().total_cmp(&rows[b][col].abs())).unwrap_or(col);
        if rows[pivot][col].abs() <= 1e-12 * scale {
            return Err(GeometryError::Degenerate("five-point cubic system is singular".into()));
        }
        rows.swap(col, pivot);
        let p = rows[col];
        let normalised = poly_scale(&p, 1.0 / p[col]);
        rows[col] = normalised;
        for (r, row) in rows.iter_mut().enumerate() {
            if r != col && row[col] != 0.0 {
                *row = poly_add(row, &poly_scale(&normalised, -row[col]));
            }
        }
    }
    Ok(rows.map(|r| std::array::from_fn(|k| r[N_CUBIC + k])))
}

/// Minimal five-point solver. Returns every real essential matrix (up to
/// ten, unit Frobenius norm) consistent with the correspondences. More than
/// five points are accepted; the four-dimensional null space is then taken
/// in the least-squares sense.
pub fn five_point(p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Result<Vec<Mat3>> {
    check_correspondences(p0, p1, 5)?;
    let rows: Vec<[f64; 9]> = p0.iter().zip(p1).map(|(a, b)| epipolar_row(a, b)).collect();
    let a = Mat::from_fn(rows.len(), 9, |r, c| rows[r][c]);
    let (s, v) = right_singular_vectors(a.as_ref())?;
    if s[4] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::Degenerate("epipolar system has a null space of dimension > 4".into()));
    }
    // Entry (i, j) of the pencil as a degree-1 polynomial in x, y, z.
    let (ix, iy, iz, i1) =
        (basis_index([1, 0, 0]), basis_index([0, 1, 0]), basis_index([0, 0, 1]), basis_index([0, 0, 0]));
    let pencil: [[Poly; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let mut p = [0.0; 20];
            for (var, col) in [(ix, 5), (iy, 6), (iz, 7), (i1, 8)] {
                p[var] = v[(3 * i + j, col)];
            }
            p
        })
    });
    let reduced = eliminate_cubics(cubic_constraints(&pencil))?;

    // Row k: x · basis_k written in the basis (basis_k ↦ x · basis_k).
    let action = Mat::from_fn(10, 10, |k, l| {
        let [a, b, c] = MONOMIALS[N_CUBIC + k];
        let target = basis_index([a + 1, b, c]);
        if target < N_CUBIC {
            -reduced[target][l]
        } else {
            f64::from(u8::from(target - N_CUBIC == l))
        }
    });
    let eig = action.eigen().map_err(|_| GeometryError::Degenerate("eigen decomposition failed".into()))?;
    let (values, vectors) = (eig.S().column_vector(), eig.U());

    let mut solutions = Vec::new();
    for k in 0..10 {
        let lambda = values[k];
        if lambda.im.abs() > 1e-8 * (1.0 + lambda.re.abs()) {
            continue;
        }
        // The eigenvector holds the basis monomials at the solution; divide
        // by its constant entry to get (x, y, z).
        let one = vectors[(i1 - N_CUBIC, k)];
        if one.norm() < 1e-12 {
            continue;
        }
        let [x, y, z] = [ix, iy, iz].map(|m| (vectors[(m - N_CUBIC, k)] / one).re);
        let e = unvec(|m| x * v[(m, 5)] + y * v[(m, 6)] + z * v[(m, 7)] + v[(m, 8)]);
        solutions.push(scale(&e, 1.0 / frobenius(&e)));
    }
    Ok(solutions)
}

// ---------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------

/// First-order geometric (Sampson) distance of a correspondence to `E`, in
/// normalised coordinates; infinite when undefined.
pub fn sampson_distance(e: &Mat3, x0: &[f64; 2], x1: &[f64; 2]) -> f64 {
    let (h0, h1) = (homogeneous(x0), homogeneous(x1));
    let ex0 = mul_vec(e, &h0);
    let etx1 = mul_vec(&transpose(e), &h1);
    let residual = dot(&h1, &ex0);
    let den = ex0[0].powi(2) + ex0[1].powi(2) + etx1[0].powi(2) + etx1[1].powi(2);
    if den <= f64::MIN_POSITIVE {
        return f64::INFINITY;
    }
    (residual * residual / den).sqrt()
}

/// SuperGlue's `compute_epipolar_error`: the squared residual times the sum
/// of the inverse squared epipolar-line normals in both images.
pub fn symmetric_epipolar_distance(e: &Mat3, x0: &[f64; 2], x1: &[f64; 2]) -> f64 {
    let (h0, h1) = (homogeneous(x0), homogeneous(x1));
    let ex0 = mul_vec(e, &h0);
    let etx1 = mul_vec(&transpose(e), &h1);
    let residual = dot(&h1, &ex0);
    residual.powi(2) * (1.0 / (ex0[0].powi(2) + ex0[1].powi(2)) + 1.0 / (etx1[0].powi(2) + etx1[1].powi(2)))
}

/// Angle of `R_estᵀ R_gt`, in degrees.
pub fn angle_error_rotation(r_est: &Mat3, r_gt: &Mat3) -> f64 {
    let rel = mul(&transpose(r_est), r_gt);
    let cos = ((rel[0][0] + rel[1][1] + rel[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    cos.acos().to_degrees()
}

/// Angle between translation directions in degrees, folded to [0, 90]
/// because the sign of t from an essential matrix is ambiguous. Infinite if
/// either vector is zero (no direction to compare).
pub fn angle_error_translation(t_est: &[f64; 3], t_gt: &[f64; 3]) -> f64 {
    let n = norm(t_est) * norm(t_gt);
    if n <= f64::MIN_POSITIVE {
        return f64::INFINITY;
    }
    let err = (dot(t_est, t_gt) / n).clamp(-1.0, 1.0).acos().to_degrees();
    err.min(180.0 - err)
}

/// SuperGlue's pose error: the larger of the rotation and translation errors.
pub fn pose_error(r_est: &Mat3, t_est: &[f64; 3], r_gt: &Mat3, t_gt: &[f64; 3]) -> f64 {
    angle_error_rotation(r_est, r_gt).max(angle_error_translation(t_est, t_gt))
}

// ---------------------------------------------------------------------------
// Pose recovery
// ---------------------------------------------------------------------------

/// Depths (d0, d1) with `d1 x1 ≈ R (d0 x0) + t` in the least-squares sense;
/// `None` for (nearly) parallel rays.
fn triangulate_depths(r: &Mat3, t: &[f64; 3], x0: &[f64; 2], x1: &[f64; 2]) -> Option<(f64, f64)> {
    let a = mul_vec(r, &homogeneous(x0));
    let b = homogeneous(x1).map(|c| -c);
    let (aa, ab, bb) = (dot(&a, &a), dot(&a, &b), dot(&b, &b));
    let det = aa * bb - ab * ab;
    if det <= 1e-12 * aa * bb {
        return None;
    }
    let (ra, rb) = (-dot(&a, t), -dot(&b, t));
    Some(((bb * ra - ab * rb) / det, (aa * rb - ab * ra) / det))
}

/// Whether the triangulated point lies in front of both cameras and not
/// (numerically) at infinity.
fn in_front(r: &Mat3, t: &[f64; 3], x0: &[f64; 2], x1: &[f64; 2]) -> bool {
    triangulate_depths(r, t, x0, x1).is_some_and(|(d0, d1)| {
        // d_i are depths because the homogeneous coordinates end in 1.
        d0 > 0.0 && d1 > 0.0 && d0 < MAX_DEPTH && d1 < MAX_DEPTH
    })
}

/// Decomposes `E` into the four (R, t) candidates and keeps the one that
/// puts the most (masked) points in front of both cameras, as OpenCV's
/// `recoverPose`. Returns `(R, t, n_good)` with `|t| = 1`.
pub fn recover_pose(
    e: &Mat3,
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    inlier_mask: Option<&[bool]>,
) -> Result<(Mat3, [f64; 3], usize)> {
    check_correspondences(p0, p1, 1)?;
    if inlier_mask.is_some_and(|m| m.len() != p0.len()) {
        return Err(GeometryError::InvalidParameter("inlier mask length differs from the point count".into()));
    }
    let (mut u, s, mut v) = svd3(e)?;
    if s[1] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::Degenerate("essential matrix has rank < 2".into()));
    }
    // E is defined up to sign, so U and V can be made proper rotations.
    if det(&u) < 0.0 {
        u = u.map(|row| row.map(|x| -x));
    }
    if det(&v) < 0.0 {
        v = v.map(|row| row.map(|x| -x));
    }
    let w = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    let vt = transpose(&v);
    let r_a = mul(&u, &mul(&w, &vt));
    let r_b = mul(&u, &mul(&transpose(&w), &vt));
    let t = [u[0][2], u[1][2], u[2][2]];
    let neg_t = t.map(|c| -c);

    let selected: Vec<usize> = (0..p0.len()).filter(|&i| inlier_mask.is_none_or(|m| m[i])).collect();
    [(r_a, t), (r_a, neg_t), (r_b, t), (r_b, neg_t)]
        .into_iter()
        .map(|(r, t)| {
            let good = selected.iter().filter(|&&i| in_front(&r, &t, &p0[i], &p1[i])).count();
            (r, t, good)
        })
        // Strictly larger wins, so ties keep the earlier candidate.
        .reduce(|best, c| if c.2 > best.2 { c } else { best })
        .ok_or_else(|| GeometryError::Degenerate("no candidate pose".into()))
}

// ---------------------------------------------------------------------------
// Non-linear refinement
// ---------------------------------------------------------------------------

/// Sampson residuals (signed) of all correspondences under `[t]× R`.
fn sampson_residuals(r: &Mat3, t: &[f64; 3], p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Vec<f64> {
    let e = mul(&skew(t), r);
    p0.iter()
        .zip(p1)
        .map(|(a, b)| {
            let residual = dot(&homogeneous(b), &mul_vec(&e, &homogeneous(a)));
            residual.signum() * sampson_distance(&e, a, b)
        })
        .collect()
}

/// Pose perturbed by `d`: rotation `exp([d0, d1, d2]×) · R`, translation
/// moved by `d3 · b0 + d4 · b1` in the tangent plane of the unit sphere.
fn perturb(r: &Mat3, t: &[f64; 3], tangent: &[[f64; 3]; 2], d: &[f64; 5]) -> (Mat3, [f64; 3]) {
    let t: [f64; 3] = std::array::from_fn(|k| t[k] + d[3] * tangent[0][k] + d[4] * tangent[1][k]);
    (mul(&rotation_from_vector(&[d[0], d[1], d[2]]), r), t.map(|c| c / norm(&t)))
}

/// Levenberg–Marquardt on the Sampson error over the five pose parameters.
/// The eight-point fit minimises an algebraic error that weighs points
/// unevenly and is biased for narrow baselines; this fixes that. `None` if
/// the input is too small or degenerate.
fn refine(e: &Mat3, p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Option<Mat3> {
    const ITERATIONS: usize = 10;
    const STEP: f64 = 1e-7;
    if p0.len() < 6 {
        return None;
    }
    let (mut u, _, mut v) = svd3(e).ok()?;
    if det(&u) < 0.0 {
        u = scale(&u, -1.0);
    }
    if det(&v) < 0.0 {
        v = scale(&v, -1.0);
    }
    // Any of the four decompositions reproduces ±E; cheirality is irrelevant.
    let w = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    let (mut r, mut t) = (mul(&u, &mul(&w, &transpose(&v))), [u[0][2], u[1][2], u[2][2]]);
    let cost = |res: &[f64]| res.iter().map(|x| x * x).sum::<f64>();
    let mut residuals = sampson_residuals(&r, &t, p0, p1);
    let mut lambda = 1e-3;
    for _ in 0..ITERATIONS {
        let tangent = orthonormal_complement(&t);
        // Forward-difference Jacobian: five columns, cheap and robust here.
        let jac: Vec<Vec<f64>> = (0..5)
            .map(|k| {
                let mut d = [0.0; 5];
                d[k] = STEP;
                let (rk, tk) = perturb(&r, &t, &tangent, &d);
                let rk = sampson_residuals(&rk, &tk, p0, p1);
                rk.iter().zip(&residuals).map(|(a, b)| (a - b) / STEP).collect()
            })
            .collect();
        let jtj = Mat::from_fn(5, 5, |a, b| dot_slices(&jac[a], &jac[b]));
        let jtr = Mat::from_fn(5, 1, |a, _| -dot_slices(&jac[a], &residuals));
        let mut improved = false;
        while lambda < 1e8 {
            let damped = Mat::from_fn(5, 5, |a, b| jtj[(a, b)] * if a == b { 1.0 + lambda } else { 1.0 });
            let step = damped.llt(faer::Side::Lower).ok()?.solve(&jtr);
            let d: [f64; 5] = std::array::from_fn(|k| step[(k, 0)]);
            let (rn, tn) = perturb(&r, &t, &tangent, &d);
            let rn_res = sampson_residuals(&rn, &tn, p0, p1);
            if cost(&rn_res) < cost(&residuals) {
                (r, t, residuals) = (rn, tn, rn_res);
                lambda = (lambda / 10.0).max(1e-12);
                improved = true;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let e = mul(&skew(&t), &r);
    Some(scale(&e, 1.0 / frobenius(&e)))
}

fn dot_slices(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// ---------------------------------------------------------------------------
// RANSAC
// ---------------------------------------------------------------------------

/// Robust essential matrix: five-point minimal samples scored by Sampson
/// distance (`threshold` in normalised coordinates, e.g. 1 px / focal) with
/// an MSAC cost, adaptive iteration count and a deterministic `seed`. Each
/// new best model is locally optimised: an eight-point refit and a Sampson
/// Levenberg–Marquardt refinement on its inliers, kept while they lower the
/// cost.
pub fn ransac_essential(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold: f64,
    confidence: f64,
    max_iterations: usize,
    seed: u64,
) -> Result<Estimate> {
    check_correspondences(p0, p1, 5)?;
    let params = Params { threshold, confidence, max_iterations, seed };
    let best = ransac::run(
        p0.len(),
        5,
        &params,
        |sample| {
            let s0: Vec<_> = sample.iter().map(|&i| p0[i]).collect();
            let s1: Vec<_> = sample.iter().map(|&i| p1[i]).collect();
            five_point(&s0, &s1).unwrap_or_default()
        },
        |e, i| sampson_distance(e, &p0[i], &p1[i]),
        |e, mask| {
            let (q0, q1) = (select(p0, mask), select(p1, mask));
            eight_point(&q0, &q1).into_iter().chain(refine(e, &q0, &q1)).collect()
        },
    )?;
    Ok(Estimate { e: best.model, inliers: best.inliers })
}

/// How many of the matches `p0[i]` ↔ `p1[i]` (pixels) of two views of unknown calibration
/// one relative pose explains: the inliers of an essential matrix at `max_error_px` on
/// COLMAP's focal prior (1.2 × the longest side, the principal point at the centre); 0 when
/// there are too few matches for one.
pub fn consistent_matches(p0: &[[f32; 2]], p1: &[[f32; 2]], sizes: [(usize, usize); 2], max_error_px: f64) -> usize {
    let prior = |(w, h): (usize, usize)| (1.2 * w.max(h) as f64, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let normalise = |points: &[[f32; 2]], (f, cx, cy): (f64, f64, f64)| -> Vec<[f64; 2]> {
        points.iter().map(|p| [(p[0] as f64 - cx) / f, (p[1] as f64 - cy) / f]).collect()
    };
    let (k0, k1) = (prior(sizes[0]), prior(sizes[1]));
    let focal = (k0.0 + k1.0) / 2.0;
    ransac_essential(&normalise(p0, k0), &normalise(p1, k1), max_error_px / focal, 0.999, 2_000, 0)
        .map_or(0, |e| e.inliers.iter().filter(|&&x| x).count())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::{diff_up_to_scale, rng, scene, FOCAL};
    use rand::Rng;

    fn ground_truth_e(r: &Mat3, t: &[f64; 3]) -> Mat3 {
        mul(&skew(t), r)
    }

    fn max_diff(a: &Mat3, b: &Mat3) -> f64 {
        (0..9).map(|k| (a[k / 3][k % 3] - b[k / 3][k % 3]).abs()).fold(0.0, f64::max)
    }

    fn unit(t: &[f64; 3]) -> [f64; 3] {
        t.map(|c| c / norm(t))
    }

    #[test]
    fn eight_point_recovers_e_exactly() {
        for seed in 0..10 {
            let s = scene(seed, 30, 0.0, 0);
            let e = eight_point(&s.p0, &s.p1).unwrap();
            assert!(diff_up_to_scale(&e, &ground_truth_e(&s.r, &s.t)) < 1e-6, "seed {seed}");
            // Essential structure: equal singular values, the third zero.
            let (_, sv, _) = svd3(&e).unwrap();
            assert!((sv[0] - sv[1]).abs() < 1e-12 && sv[2] < 1e-12);
        }
        let s = scene(99, 8, 0.0, 0);
        let e = eight_point(&s.p0, &s.p1).unwrap();
        assert!(diff_up_to_scale(&e, &ground_truth_e(&s.r, &s.t)) < 1e-6);
    }

    #[test]
    fn five_point_contains_the_true_solution() {
        for seed in 0..20 {
            let s = scene(seed, 5, 0.0, 0);
            let sols = five_point(&s.p0, &s.p1).unwrap();
            assert!(!sols.is_empty() && sols.len() <= 10);
            let gt = ground_truth_e(&s.r, &s.t);
            let best = sols.iter().map(|e| diff_up_to_scale(e, &gt)).fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "seed {seed}: best {best}");
            // Every returned solution satisfies the five epipolar constraints.
            for e in &sols {
                for (a, b) in s.p0.iter().zip(&s.p1) {
                    assert!(dot(&homogeneous(b), &mul_vec(e, &homogeneous(a))).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn recover_pose_is_exact_without_noise() {
        for seed in 0..10 {
            let s = scene(seed, 40, 0.0, 0);
            let e = ground_truth_e(&s.r, &s.t);
            // Sign and scale of E must not matter.
            for sign in [1.0, -3.0] {
                let (r, t, good) = recover_pose(&scale(&e, sign), &s.p0, &s.p1, None).unwrap();
                assert!(max_diff(&r, &s.r) < 1e-6, "seed {seed}");
                let tu = unit(&s.t);
                assert!((0..3).all(|k| (t[k] - tu[k]).abs() < 1e-6), "seed {seed}");
                assert_eq!(good, 40);
            }
            // Pose from the estimated E agrees too.
            let (r, t, _) = recover_pose(&eight_point(&s.p0, &s.p1).unwrap(), &s.p0, &s.p1, None).unwrap();
            let tu = unit(&s.t);
            assert!(max_diff(&r, &s.r) < 1e-6 && (0..3).all(|k| (t[k] - tu[k]).abs() < 1e-6));
        }
    }

    #[test]
    fn recover_pose_counts_only_masked_points() {
        let s = scene(3, 20, 0.0, 0);
        let mask: Vec<bool> = (0..20).map(|i| i % 2 == 0).collect();
        let e = ground_truth_e(&s.r, &s.t);
        let (_, _, good) = recover_pose(&e, &s.p0, &s.p1, Some(&mask)).unwrap();
        assert_eq!(good, 10);
        assert!(recover_pose(&e, &s.p0, &s.p1, Some(&mask[..5])).is_err());
        assert!(recover_pose(&[[0.0; 3]; 3], &s.p0, &s.p1, None).is_err());
    }

    #[test]
    fn ransac_with_noise_and_outliers() {
        for seed in 0..20 {
            let n = 200;
            let n_out = 60;
            let s = scene(100 + seed, n, 0.5, n_out);
            let est = ransac_essential(&s.p0, &s.p1, 1.0 / FOCAL, 0.999, 1000, seed).unwrap();
            let (r, t, good) = recover_pose(&est.e, &s.p0, &s.p1, Some(&est.inliers)).unwrap();
            let (er, et) = (angle_error_rotation(&r, &s.r), angle_error_translation(&t, &s.t));
            assert!(er < 1.0 && et < 3.0, "seed {seed}: rotation {er}°, translation {et}°");
            assert!(good > 100);
            // The first n_out correspondences are the outliers; an outlier
            // can still fall near its epipolar line by chance.
            let wrong = est.inliers.iter().enumerate().filter(|(i, &b)| b == (*i < n_out)).count();
            assert!(wrong < n / 10, "seed {seed}: {wrong} misclassified");
            // Same seed, same answer.
            let again = ransac_essential(&s.p0, &s.p1, 1.0 / FOCAL, 0.999, 1000, seed).unwrap();
            assert_eq!(again, est);
        }
    }

    #[test]
    fn degenerate_input_gives_errors() {
        let s = scene(5, 10, 0.0, 0);
        assert!(matches!(five_point(&s.p0[..4], &s.p1[..4]), Err(GeometryError::TooFewPoints { needed: 5, got: 4 })));
        assert!(matches!(eight_point(&s.p0[..7], &s.p1[..7]), Err(GeometryError::TooFewPoints { needed: 8, got: 7 })));
        assert!(ransac_essential(&s.p0[..4], &s.p1[..4], 1e-3, 0.99, 100, 0).is_err());
        assert!(eight_point(&s.p0, &s.p1[..9]).is_err());

        // All points on one line in each image.
        let line0: Vec<[f64; 2]> = (0..20).map(|i| [0.05 * i as f64, 0.3 - 0.02 * i as f64]).collect();
        let line1: Vec<[f64; 2]> = (0..20).map(|i| [0.1 - 0.03 * i as f64, 0.01 * i as f64]).collect();
        assert!(matches!(eight_point(&line0, &line1), Err(GeometryError::Degenerate(_))));
        assert!(matches!(five_point(&line0[..5], &line1[..5]), Err(GeometryError::Degenerate(_))));
        assert_eq!(ransac_essential(&line0, &line1, 1e-3, 0.99, 100, 0), Err(GeometryError::NoModel));
        // Identical points: no information at all.
        let same = vec![[0.1, 0.2]; 10];
        assert!(eight_point(&same, &same).is_err());
        assert!(five_point(&same, &same).is_err());
        assert!(ransac_essential(&same, &same, 1e-3, 0.99, 100, 0).is_err());
        // Non-finite coordinates.
        let mut nan = s.p0.clone();
        nan[0][0] = f64::NAN;
        assert!(eight_point(&nan, &s.p1).is_err());
        assert!(ransac_essential(&nan, &s.p1, 1e-3, 0.99, 100, 0).is_err());
    }

    #[test]
    fn random_correspondences_find_little_support() {
        let mut rng = rng(11);
        let mut pts = || -> Vec<[f64; 2]> {
            (0..200).map(|_| [rng.random_range(-0.6..0.6), rng.random_range(-0.5..0.5)]).collect()
        };
        let (p0, p1) = (pts(), pts());
        match ransac_essential(&p0, &p1, 1.0 / FOCAL, 0.999, 500, 1) {
            Err(_) => {}
            Ok(est) => {
                let share = est.inliers.iter().filter(|&&b| b).count() as f64 / 200.0;
                assert!(share < 0.2, "random data explained by {share}");
            }
        }
    }

    #[test]
    fn error_measures() {
        let e = ground_truth_e(
            &crate::geometry::linalg::transpose(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
            &[1.0, 0.0, 0.0],
        );
        // Pure x translation: epipolar lines are horizontal, y must match.
        // E = [[0,0,0],[0,0,-1],[0,1,0]]: Ex0 = (0, -1, y0), Eᵀx1 = (0, 1, -y1),
        // residual x1ᵀEx0 = y0 - y1.
        let (x0, x1) = ([0.3, 0.2], [0.1, 0.25]);
        assert!((sampson_distance(&e, &x0, &x1) - 0.05 / 2f64.sqrt()).abs() < 1e-15);
        assert!((symmetric_epipolar_distance(&e, &x0, &x1) - 0.0025 * 2.0).abs() < 1e-15);
        assert_eq!(sampson_distance(&e, &x0, &[0.7, 0.2]), 0.0);

        let rz = |deg: f64| {
            let (s, c) = deg.to_radians().sin_cos();
            [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        };
        assert!((angle_error_rotation(&rz(10.0), &rz(-5.0)) - 15.0).abs() < 1e-9);
        assert!((angle_error_translation(&[1.0, 0.0, 0.0], &[1.0, 1.0, 0.0]) - 45.0).abs() < 1e-9);
        // Opposite direction is not an error.
        assert!(angle_error_translation(&[-2.0, 0.0, 0.0], &[1.0, 0.0, 0.0]).abs() < 1e-9);
        assert!(
            (angle_error_translation(&[-1.0, 0.1, 0.0], &[1.0, 0.0, 0.0]) - 0.1f64.atan().to_degrees()).abs() < 1e-9
        );
        assert_eq!(angle_error_translation(&[0.0; 3], &[1.0, 0.0, 0.0]), f64::INFINITY);
        assert!((pose_error(&rz(2.0), &[1.0, 1.0, 0.0], &rz(0.0), &[1.0, 0.0, 0.0]) - 45.0).abs() < 1e-9);
        assert!((pose_error(&rz(50.0), &[1.0, 1.0, 0.0], &rz(0.0), &[1.0, 0.0, 0.0]) - 50.0).abs() < 1e-9);
    }
}
