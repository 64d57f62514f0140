//! Synthetic data shared by the unit tests.

use crate::geometry::linalg::{mul_vec, rotation_from_vector, Mat3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const FOCAL: f64 = 500.0;
pub const WIDTH: f64 = 640.0;
pub const HEIGHT: f64 = 480.0;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Standard normal sample (Box–Muller).
pub fn gaussian(rng: &mut impl Rng) -> f64 {
    let u: f64 = 1.0 - rng.random::<f64>();
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

/// Rotation by a random angle in [10°, 30°] about a random axis.
pub fn random_rotation(rng: &mut impl Rng) -> Mat3 {
    let axis = [gaussian(rng), gaussian(rng), gaussian(rng)];
    let angle = rng.random_range(10.0_f64..30.0).to_radians();
    let n = axis.iter().map(|a| a * a).sum::<f64>().sqrt();
    rotation_from_vector(&axis.map(|a| a * angle / n))
}

/// Two calibrated views of random points in front of both cameras.
pub struct Scene {
    pub r: Mat3,
    pub t: [f64; 3],
    pub p0: Vec<[f64; 2]>,
    pub p1: Vec<[f64; 2]>,
}

/// `n` correspondences in normalised coordinates, with Gaussian pixel noise
/// (`noise_px` at focal [`FOCAL`]); the first `n_outliers` of image 1 are
/// replaced by random image positions.
pub fn scene(seed: u64, n: usize, noise_px: f64, n_outliers: usize) -> Scene {
    let mut rng = rng(seed);
    let r = random_rotation(&mut rng);
    let t = [rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)];
    let (mut p0, mut p1) = (Vec::new(), Vec::new());
    while p0.len() < n {
        let x0 = [rng.random_range(-3.0..3.0), rng.random_range(-2.0..2.0), rng.random_range(4.0..10.0)];
        let x1 = mul_vec(&r, &x0).iter().zip(&t).map(|(a, b)| a + b).collect::<Vec<_>>();
        if x1[2] < 1.0 {
            continue;
        }
        let mut noisy = |x: f64, z: f64| x / z + noise_px * gaussian(&mut rng) / FOCAL;
        p0.push([noisy(x0[0], x0[2]), noisy(x0[1], x0[2])]);
        p1.push([noisy(x1[0], x1[2]), noisy(x1[1], x1[2])]);
    }
    for p in p1.iter_mut().take(n_outliers) {
        *p = [
            (rng.random_range(0.0..WIDTH) - WIDTH / 2.0) / FOCAL,
            (rng.random_range(0.0..HEIGHT) - HEIGHT / 2.0) / FOCAL,
        ];
    }
    Scene { r, t, p0, p1 }
}

/// Largest entry-wise difference of two matrices compared up to scale and
/// sign (both normalised to unit Frobenius norm).
pub fn diff_up_to_scale(a: &Mat3, b: &Mat3) -> f64 {
    let na = crate::geometry::linalg::frobenius(a);
    let nb = crate::geometry::linalg::frobenius(b);
    let d = |sign: f64| (0..9).map(|k| (a[k / 3][k % 3] / na - sign * b[k / 3][k % 3] / nb).abs()).fold(0.0, f64::max);
    d(1.0).min(d(-1.0))
}
