//! Helpers shared by the integration tests: models, inputs, and the Python of the test venv.
#![allow(dead_code)] // each test binary uses a different subset

use std::path::PathBuf;
use std::process::Command;

use man::image::Image;
use man::{ModelConfig, Weights};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn weights(preset: &str, seed: u64) -> Weights {
    Weights::init(&ModelConfig::preset(preset).unwrap(), seed).unwrap()
}

/// A smooth random image with some texture, so descriptors differ across the image.
pub fn image(width: usize, height: usize, seed: u64) -> Image {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let waves: Vec<(f32, f32, f32)> = (0..6)
        .map(|_| (rng.random_range(0.02..0.4), rng.random_range(0.02..0.4), rng.random_range(0.0..6.3)))
        .collect();
    let data = (0..width * height)
        .map(|i| {
            let (x, y) = ((i % width) as f32, (i / width) as f32);
            let v: f32 = waves.iter().map(|(a, b, p)| (a * x + b * y + p).sin()).sum();
            0.5 + v / 12.0
        })
        .collect();
    Image::new(width, height, data).unwrap()
}

/// `count` keypoints inside a width×height image, sub-pixel, including the borders.
pub fn keypoints(count: usize, width: usize, height: usize, seed: u64) -> Vec<[f32; 2]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| [rng.random_range(-0.5..width as f32 - 0.5), rng.random_range(-0.5..height as f32 - 0.5)])
        .collect()
}

/// Runs the `man` binary of this build.
pub fn man(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_man")).args(args).output().expect("man runs")
}

/// Runs `man`, which must succeed; returns stdout and stderr.
pub fn ok(args: &[&str]) -> String {
    let out = man(args);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "man {args:?} failed:\n{text}");
    text
}

/// The Python of the test venv (set by tests/run-all.sh), with onnx and onnxruntime.
pub fn python() -> PathBuf {
    let from_env = std::env::var_os("MAN_PYTHON").map(PathBuf::from);
    let local = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    from_env.or_else(|| local.exists().then_some(local)).unwrap_or_else(|| {
        panic!("this test needs the test venv's Python: run `bash tests/run-all.sh`, which installs it in .venv")
    })
}

pub fn run_python(args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new(python()).args(args).output().expect("python runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "python {args:?} failed:\n{text}");
    text
}

pub fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python").join(name)
}

/// A file of ALIKE's checkpoints shipped in `weights/alike/`.
pub fn alike_file(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/alike").join(name)
}

/// The largest elementwise |a − b| of two equally long slices, NaN where any is NaN.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "slices of different lengths");
    // Not f32::max, which drops a NaN: NaN fails every bound put on the result.
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |m, d| if m.is_nan() || d <= m { m } else { d })
}
