//! Planar homographies, `x1 ~ H x0` in pixel coordinates: estimation (normalised DLT,
//! RANSAC), corner error, and reading Oxford/HPatches-style ground-truth files.

use crate::geometry::error::{GeometryError, Result};
use crate::geometry::linalg::{det, frobenius, hartley_normalise, mul, project, right_singular_vectors, scale, Mat3};
use crate::geometry::ransac::{self, check_correspondences, select, Params};
use faer::Mat;

/// Singular values below this share of the largest count as zero.
const RANK_TOLERANCE: f64 = 1e-10;

/// Three sample points whose spanned triangle has a sine of angle below this
/// are treated as collinear: the homography they give is unstable.
const MIN_SINE: f64 = 1e-3;

/// Result of [`ransac_homography`].
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Homography with `h[2][2] = 1` (unit Frobenius norm if that entry is 0).
    pub h: Mat3,
    pub inliers: Vec<bool>,
}

/// Normalised direct linear transform from four or more correspondences.
pub fn dlt(p0: &[[f64; 2]], p1: &[[f64; 2]]) -> Result<Mat3> {
    check_correspondences(p0, p1, 4)?;
    let n0 = hartley_normalise(p0)?;
    let n1 = hartley_normalise(p1)?;
    // Two rows per correspondence from x1 × (H x0) = 0.
    let a = Mat::from_fn(2 * p0.len(), 9, |r, c| {
        let ([u, v], [u1, v1]) = (n0.points[r / 2], n1.points[r / 2]);
        let x = [u, v, 1.0];
        let (block, k) = (c / 3, c % 3);
        match (r % 2, block) {
            (0, 1) => -x[k],
            (0, 2) => v1 * x[k],
            (1, 0) => x[k],
            (1, 2) => -u1 * x[k],
            _ => 0.0,
        }
    });
    let (s, v) = right_singular_vectors(a.as_ref())?;
    if s[7] <= RANK_TOLERANCE * s[0] {
        return Err(GeometryError::Degenerate("homography is not unique (collinear points?)".into()));
    }
    let h_normalised: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| v[(3 * i + j, 8)]));
    if det(&h_normalised).abs() <= RANK_TOLERANCE {
        return Err(GeometryError::Degenerate("homography is singular".into()));
    }
    let h = mul(&n1.inverse, &mul(&h_normalised, &n0.transform));
    Ok(if h[2][2].abs() > RANK_TOLERANCE * frobenius(&h) {
        scale(&h, 1.0 / h[2][2])
    } else {
        scale(&h, 1.0 / frobenius(&h))
    })
}

/// Whether any three of the points are (nearly) collinear.
fn has_collinear_triple(points: &[[f64; 2]]) -> bool {
    let n = points.len();
    (0..n).any(|i| {
        (i + 1..n).any(|j| {
            (j + 1..n).any(|k| {
                let (a, b, c) = (points[i], points[j], points[k]);
                let (u, v) = ([b[0] - a[0], b[1] - a[1]], [c[0] - a[0], c[1] - a[1]]);
                let cross = (u[0] * v[1] - u[1] * v[0]).abs();
                cross <= MIN_SINE * u[0].hypot(u[1]) * v[0].hypot(v[1])
            })
        })
    })
}

/// Distance in image 1 between `H x0` and `x1`; infinite if `H x0` is at
/// infinity.
pub fn transfer_error(h: &Mat3, x0: &[f64; 2], x1: &[f64; 2]) -> f64 {
    project(h, x0).map_or(f64::INFINITY, |q| (q[0] - x1[0]).hypot(q[1] - x1[1]))
}

/// Robust homography: four-point samples (collinear ones skipped), transfer
/// error in image 1 against `threshold_px`, adaptive iteration count,
/// deterministic `seed`, then a DLT refit on the inliers while it lowers
/// the cost.
pub fn ransac_homography(
    p0: &[[f64; 2]],
    p1: &[[f64; 2]],
    threshold_px: f64,
    confidence: f64,
    max_iterations: usize,
    seed: u64,
) -> Result<Estimate> {
    check_correspondences(p0, p1, 4)?;
    let params = Params { threshold: threshold_px, confidence, max_iterations, seed };
    let best = ransac::run(
        p0.len(),
        4,
        &params,
        |sample| {
            let s0: Vec<_> = sample.iter().map(|&i| p0[i]).collect();
            let s1: Vec<_> = sample.iter().map(|&i| p1[i]).collect();
            if has_collinear_triple(&s0) || has_collinear_triple(&s1) {
                return Vec::new();
            }
            dlt(&s0, &s1).into_iter().collect()
        },
        |h, i| transfer_error(h, &p0[i], &p1[i]),
        |_, mask| dlt(&select(p0, mask), &select(p1, mask)).into_iter().collect(),
    )?;
    Ok(Estimate { h: best.model, inliers: best.inliers })
}

/// Mean distance between the image corners (0,0), (w−1,0), (0,h−1),
/// (w−1,h−1) mapped by the estimated and the true homography; infinite if a
/// corner maps to infinity.
pub fn mean_corner_error(h_est: &Mat3, h_gt: &Mat3, width: f64, height: f64) -> f64 {
    let corners = [[0.0, 0.0], [width - 1.0, 0.0], [0.0, height - 1.0], [width - 1.0, height - 1.0]];
    corners
        .iter()
        .map(|c| match (project(h_est, c), project(h_gt, c)) {
            (Some(a), Some(b)) => (a[0] - b[0]).hypot(a[1] - b[1]),
            _ => f64::INFINITY,
        })
        .sum::<f64>()
        / 4.0
}

/// A 3×3 homography, row-major, mapping (x, y, 1) of one image to another.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography(pub [[f64; 3]; 3]);

impl Homography {
    /// Reads nine whitespace-separated numbers (three rows of three).
    pub fn read(path: &std::path::Path) -> crate::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
        let values: Vec<f64> = text
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| crate::Error::data(path.display(), format!("not a 3x3 homography ({e})")))?;
        if values.len() != 9 {
            return Err(crate::Error::data(
                path.display(),
                format!("a homography needs 9 numbers, found {}", values.len()),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(crate::Error::data(
                path.display(),
                format!("number {} of the homography is not finite", i + 1),
            ));
        }
        if values.iter().all(|&v| v == 0.0) {
            return Err(crate::Error::data(path.display(), "an all-zero matrix is not a homography"));
        }
        let mut h = [[0.0; 3]; 3];
        for (i, v) in values.into_iter().enumerate() {
            h[i / 3][i % 3] = v;
        }
        // A singular matrix maps the image onto a line or a point: no match can be correct under
        // it. The determinant is compared at unit scale, as a homography's scale is arbitrary.
        if det(&scale(&h, 1.0 / frobenius(&h))).abs() <= RANK_TOLERANCE {
            return Err(crate::Error::data(
                path.display(),
                "a singular matrix (determinant 0) is not a homography: it maps the image onto a line or a point",
            ));
        }
        Ok(Self(h))
    }

    /// The inverse map, by the adjugate; `None` when singular.
    pub fn inverse(&self) -> Option<Self> {
        let m = &self.0;
        let cof = |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
        let adj = [
            [cof(1, 2, 1, 2), -cof(0, 2, 1, 2), cof(0, 1, 1, 2)],
            [-cof(1, 2, 0, 2), cof(0, 2, 0, 2), -cof(0, 1, 0, 2)],
            [cof(1, 2, 0, 1), -cof(0, 2, 0, 1), cof(0, 1, 0, 1)],
        ];
        let det = m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0];
        if det.abs() < 1e-15 {
            return None;
        }
        Some(Self(adj.map(|row| row.map(|v| v / det))))
    }

    /// Maps a point; `None` where it goes to infinity.
    pub fn map(&self, [x, y]: [f64; 2]) -> Option<[f64; 2]> {
        let h = &self.0;
        let w = h[2][0] * x + h[2][1] * y + h[2][2];
        if w.abs() < 1e-12 {
            return None;
        }
        Some([(h[0][0] * x + h[0][1] * y + h[0][2]) / w, (h[1][0] * x + h[1][1] * y + h[1][2]) / w])
    }

    /// Whether each match (p in image 0, q in image 1) lands within `threshold` px of H·p.
    pub fn correct(&self, pairs: &[([f32; 2], [f32; 2])], threshold: f64) -> Vec<bool> {
        let f = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
        pairs.iter().map(|&(p, q)| transfer_error(&self.0, &f(p), &f(q)) < threshold).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::test_support::{gaussian, rng, HEIGHT, WIDTH};
    use rand::Rng;

    const H_GT: Mat3 = [[0.9, 0.08, 25.0], [-0.05, 1.1, -12.0], [2e-4, -1e-4, 1.0]];

    struct Pairs {
        p0: Vec<[f64; 2]>,
        p1: Vec<[f64; 2]>,
    }

    /// Points spread over the image mapped by `H_GT`, Gaussian noise added
    /// in image 1, the first `n_outliers` replaced by random positions.
    fn pairs(seed: u64, n: usize, noise_px: f64, n_outliers: usize) -> Pairs {
        let mut rng = rng(seed);
        let p0: Vec<[f64; 2]> = (0..n).map(|_| [rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT)]).collect();
        let p1 = p0
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if i < n_outliers {
                    return [rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT)];
                }
                let q = project(&H_GT, p).unwrap();
                [q[0] + noise_px * gaussian(&mut rng), q[1] + noise_px * gaussian(&mut rng)]
            })
            .collect();
        Pairs { p0, p1 }
    }

    fn max_diff(a: &Mat3, b: &Mat3) -> f64 {
        (0..9).map(|k| (a[k / 3][k % 3] - b[k / 3][k % 3]).abs()).fold(0.0, f64::max)
    }

    #[test]
    fn dlt_is_exact_without_noise() {
        for (seed, n) in [(1, 4), (2, 5), (3, 50)] {
            let d = pairs(seed, n, 0.0, 0);
            let h = dlt(&d.p0, &d.p1).unwrap();
            // Entries differ in magnitude; compare relative to each.
            let rel: Mat3 =
                std::array::from_fn(|i| std::array::from_fn(|j| (h[i][j] - H_GT[i][j]) / H_GT[i][j].abs().max(1e-3)));
            assert!(max_diff(&rel, &[[0.0; 3]; 3]) < 1e-6, "n = {n}: {h:?}");
            assert!(mean_corner_error(&h, &H_GT, WIDTH, HEIGHT) < 1e-6);
        }
    }

    #[test]
    fn ransac_with_noise_and_outliers() {
        for seed in 0..10 {
            let (n, n_out) = (200, 60);
            let d = pairs(seed, n, 0.5, n_out);
            let est = ransac_homography(&d.p0, &d.p1, 3.0, 0.999, 2000, seed).unwrap();
            let err = mean_corner_error(&est.h, &H_GT, WIDTH, HEIGHT);
            assert!(err < 1.0, "seed {seed}: corner error {err} px");
            let wrong = est.inliers.iter().enumerate().filter(|(i, &b)| b == (*i < n_out)).count();
            assert!(wrong < n / 20, "seed {seed}: {wrong} misclassified");
        }
    }

    #[test]
    fn degenerate_input_gives_errors() {
        let d = pairs(4, 10, 0.0, 0);
        assert!(matches!(dlt(&d.p0[..3], &d.p1[..3]), Err(GeometryError::TooFewPoints { needed: 4, got: 3 })));
        assert!(ransac_homography(&d.p0[..3], &d.p1[..3], 3.0, 0.99, 100, 0).is_err());
        let line: Vec<[f64; 2]> = (0..30).map(|i| [10.0 * i as f64, 5.0 + 3.0 * i as f64]).collect();
        let line1: Vec<[f64; 2]> = line.iter().map(|p| project(&H_GT, p).unwrap()).collect();
        assert!(matches!(dlt(&line, &line1), Err(GeometryError::Degenerate(_))));
        assert_eq!(ransac_homography(&line, &line1, 3.0, 0.99, 100, 0), Err(GeometryError::NoModel));
        let same = vec![[3.0, 4.0]; 10];
        assert!(dlt(&same, &same).is_err());
        assert!(has_collinear_triple(&[[0.0, 0.0], [1.0, 1.0], [5.0, 0.0], [2.0, 2.0]]));
        assert!(!has_collinear_triple(&[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]));
    }

    #[test]
    fn random_correspondences_find_little_support() {
        let mut rng = rng(9);
        let mut pts = || -> Vec<[f64; 2]> {
            (0..200).map(|_| [rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT)]).collect()
        };
        let (p0, p1) = (pts(), pts());
        match ransac_homography(&p0, &p1, 3.0, 0.999, 1000, 1) {
            Err(_) => {}
            Ok(est) => {
                let share = est.inliers.iter().filter(|&&b| b).count() as f64 / 200.0;
                assert!(share < 0.2, "random data explained by {share}");
            }
        }
    }

    #[test]
    fn corner_error_by_hand() {
        let shifted = [[1.0, 0.0, 3.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]];
        let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!((mean_corner_error(&shifted, &identity, 640.0, 480.0) - 5.0).abs() < 1e-12);
        // Scaling by 2 about the origin moves the corners by 0, 639, 479 and
        // √(639² + 479²).
        let doubled = [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]];
        let expected = (639.0 + 479.0 + 639.0f64.hypot(479.0)) / 4.0;
        assert!((mean_corner_error(&doubled, &identity, 640.0, 480.0) - expected).abs() < 1e-9);
        assert!((transfer_error(&shifted, &[1.0, 1.0], &[4.0, 5.0])).abs() < 1e-12);
    }

    #[test]
    fn inverse_undoes_the_map() {
        let h = Homography([[1.1, 0.05, 3.0], [-0.02, 0.95, -2.0], [1e-4, -2e-4, 1.0]]);
        let p = [17.0, 33.0];
        let back = h.inverse().unwrap().map(h.map(p).unwrap()).unwrap();
        assert!((back[0] - p[0]).abs() < 1e-9 && (back[1] - p[1]).abs() < 1e-9);
        assert!(Homography([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).inverse().is_none());
    }

    #[test]
    fn a_singular_file_is_refused_by_name_at_any_scale() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("H1to2p");
        for text in ["1 2 3 2 4 6 0 0 1", "1e-9 2e-9 3e-9 2e-9 4e-9 6e-9 0 0 1e-9", "1 0 0 0 1 0 0 0 0"] {
            std::fs::write(&path, text).unwrap();
            let e = Homography::read(&path).unwrap_err().to_string();
            assert!(e.contains("H1to2p") && e.contains("singular"), "{text}: {e}");
        }
        // A homography scaled far down is still one.
        std::fs::write(&path, "1e-6 0 3e-6 0 1e-6 0 0 0 1e-6").unwrap();
        assert!(Homography::read(&path).is_ok());
    }
}
