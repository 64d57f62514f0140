//! Fixed-size 3×3 helpers on plain arrays; faer does the decompositions.

use crate::geometry::error::{GeometryError, Result};
use faer::{Mat, MatRef};

/// Row-major 3×3 matrix, the type used throughout the public API.
pub type Mat3 = [[f64; 3]; 3];

pub(crate) fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

pub(crate) fn transpose(a: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| a[j][i]))
}

pub(crate) fn mul_vec(a: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| dot(&a[i], v))
}

pub(crate) fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn norm(v: &[f64; 3]) -> f64 {
    dot(v, v).sqrt()
}

pub(crate) fn det(a: &Mat3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

pub(crate) fn scale(a: &Mat3, s: f64) -> Mat3 {
    a.map(|row| row.map(|x| x * s))
}

pub(crate) fn frobenius(a: &Mat3) -> f64 {
    a.iter().flatten().map(|x| x * x).sum::<f64>().sqrt()
}

/// Cross-product matrix: `skew(t) · v = t × v`.
pub(crate) fn skew(t: &[f64; 3]) -> Mat3 {
    [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]
}

/// Rotation `exp([w]×)` (Rodrigues' formula).
pub(crate) fn rotation_from_vector(w: &[f64; 3]) -> Mat3 {
    let angle = norm(w);
    let k = skew(w);
    // sin(θ)/θ and (1 − cos θ)/θ², with their limits for tiny angles.
    let (a, b) = if angle < 1e-8 { (1.0, 0.5) } else { (angle.sin() / angle, (1.0 - angle.cos()) / (angle * angle)) };
    let k2 = mul(&k, &k);
    std::array::from_fn(|i| std::array::from_fn(|j| f64::from(u8::from(i == j)) + a * k[i][j] + b * k2[i][j]))
}

/// Two unit vectors completing the unit vector `t` to an orthonormal basis.
pub(crate) fn orthonormal_complement(t: &[f64; 3]) -> [[f64; 3]; 2] {
    // Cross with the axis least aligned with t to stay well conditioned.
    let axis = if t[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let cross =
        |a: &[f64; 3], b: &[f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let b0 = cross(t, &axis);
    let b0 = b0.map(|c| c / norm(&b0));
    [b0, cross(t, &b0)]
}

pub(crate) fn homogeneous(p: &[f64; 2]) -> [f64; 3] {
    [p[0], p[1], 1.0]
}

/// Applies a projective map to a 2D point; `None` when it lands at infinity.
pub(crate) fn project(h: &Mat3, p: &[f64; 2]) -> Option<[f64; 2]> {
    let q = mul_vec(h, &homogeneous(p));
    (q[2].abs() > f64::EPSILON * (q[0].abs() + q[1].abs())).then(|| [q[0] / q[2], q[1] / q[2]])
}

/// SVD of a 3×3 matrix as (U, singular values descending, V).
pub(crate) fn svd3(a: &Mat3) -> Result<(Mat3, [f64; 3], Mat3)> {
    let m = Mat::from_fn(3, 3, |i, j| a[i][j]);
    let svd = m.svd().map_err(|_| svd_failed())?;
    let (u, s, v) = (svd.U(), svd.S().column_vector(), svd.V());
    Ok((
        std::array::from_fn(|i| std::array::from_fn(|j| u[(i, j)])),
        std::array::from_fn(|i| s[i]),
        std::array::from_fn(|i| std::array::from_fn(|j| v[(i, j)])),
    ))
}

/// Right singular vectors (columns of V) and the singular values, padded
/// with zeros to the column count so that `values[k]` belongs to column `k`
/// of V even for wide systems (the 5×9 and 8×9 minimal cases).
pub(crate) fn right_singular_vectors(a: MatRef<'_, f64>) -> Result<(Vec<f64>, Mat<f64>)> {
    if a.nrows() == 0 || a.ncols() == 0 {
        return Err(GeometryError::Degenerate("empty system".into()));
    }
    let svd = a.svd().map_err(|_| svd_failed())?;
    let s = svd.S().column_vector();
    let values = (0..a.ncols()).map(|k| if k < s.nrows() { s[k] } else { 0.0 }).collect();
    Ok((values, svd.V().to_owned()))
}

fn svd_failed() -> GeometryError {
    GeometryError::Degenerate("SVD did not converge (non-finite input?)".into())
}

/// Hartley normalisation: a similarity moving the centroid to the origin and
/// the mean distance to √2, which keeps the DLT systems well conditioned.
pub(crate) struct Normalisation {
    pub points: Vec<[f64; 2]>,
    pub transform: Mat3,
    pub inverse: Mat3,
}

pub(crate) fn hartley_normalise(points: &[[f64; 2]]) -> Result<Normalisation> {
    let n = points.len() as f64;
    let cx = points.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = points.iter().map(|p| p[1]).sum::<f64>() / n;
    let mean_dist = points.iter().map(|p| (p[0] - cx).hypot(p[1] - cy)).sum::<f64>() / n;
    if !(mean_dist.is_finite() && mean_dist > 1e-12 * (1.0 + cx.abs() + cy.abs())) {
        return Err(GeometryError::Degenerate("points coincide or are not finite".into()));
    }
    let s = std::f64::consts::SQRT_2 / mean_dist;
    Ok(Normalisation {
        points: points.iter().map(|p| [s * (p[0] - cx), s * (p[1] - cy)]).collect(),
        transform: [[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]],
        inverse: [[1.0 / s, 0.0, cx], [0.0, 1.0 / s, cy], [0.0, 0.0, 1.0]],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_diff(a: &Mat3, b: &Mat3) -> f64 {
        a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
    }

    const I3: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    #[test]
    fn svd3_reconstructs_the_matrix() {
        let a = [[2.0, -1.0, 0.5], [0.3, 4.0, 1.0], [-2.0, 0.0, 1.5]];
        let (u, s, v) = svd3(&a).unwrap();
        let us = std::array::from_fn(|i| std::array::from_fn(|j| u[i][j] * s[j]));
        assert!(max_diff(&mul(&us, &transpose(&v)), &a) < 1e-12);
        assert!(s[0] >= s[1] && s[1] >= s[2]);
    }

    #[test]
    fn wide_systems_get_padded_singular_values() {
        let a = Mat::from_fn(2, 4, |i, j| (i * 4 + j) as f64 + if i == j { 1.0 } else { 0.0 });
        let (s, v) = right_singular_vectors(a.as_ref()).unwrap();
        assert_eq!(s.len(), 4);
        assert_eq!((s[2], s[3]), (0.0, 0.0));
        // The last columns of V span the null space.
        for k in 2..4 {
            for i in 0..2 {
                let r: f64 = (0..4).map(|j| a[(i, j)] * v[(j, k)]).sum();
                assert!(r.abs() < 1e-12);
            }
        }
    }

    #[test]
    fn hartley_normalisation_properties() {
        let pts = [[10.0, 20.0], [30.0, 20.0], [10.0, 60.0], [50.0, 50.0]];
        let n = hartley_normalise(&pts).unwrap();
        let mean: f64 = n.points.iter().map(|p| p[0].hypot(p[1])).sum::<f64>() / 4.0;
        assert!((mean - std::f64::consts::SQRT_2).abs() < 1e-12);
        assert!(max_diff(&mul(&n.inverse, &n.transform), &I3) < 1e-12);
        assert!(hartley_normalise(&[[1.0, 1.0]; 4]).is_err());
        assert!(hartley_normalise(&[[f64::NAN, 1.0]; 4]).is_err());
    }

    #[test]
    fn rotation_and_tangent_basis() {
        // 90° about z maps x to y.
        let r = rotation_from_vector(&[0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let expected = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(max_diff(&r, &expected) < 1e-15);
        assert_eq!(rotation_from_vector(&[0.0; 3]), I3);
        let t = [0.6, 0.0, 0.8];
        let [b0, b1] = orthonormal_complement(&t);
        for (a, b) in [(&t, &b0), (&t, &b1), (&b0, &b1)] {
            assert!(dot(a, b).abs() < 1e-15);
        }
        assert!((norm(&b0) - 1.0).abs() < 1e-15 && (norm(&b1) - 1.0).abs() < 1e-15);
    }
}
