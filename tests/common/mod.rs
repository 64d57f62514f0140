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

/// Holds the folded conv `backbone.<conv>` of `weights` to the checkpoint's `conv` followed
/// by its BatchNorm `bn` (eval mode), in candle on a random input.
pub fn assert_batch_norm_folded(
    tensors: &std::collections::BTreeMap<String, man::import::pth::PthTensor>,
    weights: &Weights,
    conv: &str,
    bn: &str,
) {
    use candle_core::{Device, Tensor};
    let f32s = |name: &str| match &tensors[name].values {
        man::import::pth::Values::F32(v) => v.clone(),
        man::import::pth::Values::I64(_) => panic!("{name} is not f32"),
    };
    let cpu = &Device::Cpu;
    let shape = tensors[&format!("{conv}.weight")].shape.clone();
    let (out, inp) = (shape[0], shape[1]);
    let raw = Tensor::from_vec(f32s(&format!("{conv}.weight")), shape.as_slice(), cpu).unwrap();
    let x = Tensor::randn(0f32, 1.0, (1, inp, 12, 10), cpu).unwrap();
    let per_channel = |name: &str| Tensor::from_vec(f32s(&format!("{bn}.{name}")), (1, out, 1, 1), cpu).unwrap();
    let y = x.conv2d(&raw, 1, 1, 1, 1).unwrap();
    let eps = man::import::backbone::BN_EPS as f64;
    let explicit = y
        .broadcast_sub(&per_channel("running_mean"))
        .unwrap()
        .broadcast_div(&(per_channel("running_var") + eps).unwrap().sqrt().unwrap())
        .unwrap()
        .broadcast_mul(&per_channel("weight"))
        .unwrap()
        .broadcast_add(&per_channel("bias"))
        .unwrap();
    let folded_w = weights.get(&format!("backbone.{conv}.weight"));
    let folded_b = weights.get(&format!("backbone.{conv}.bias"));
    let w = Tensor::from_vec(folded_w.data.clone(), folded_w.shape.as_slice(), cpu).unwrap();
    let b = Tensor::from_vec(folded_b.data.clone(), (1, out, 1, 1), cpu).unwrap();
    let folded = x.conv2d(&w, 1, 1, 1, 1).unwrap().broadcast_add(&b).unwrap();
    let scale = explicit.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1.0);
    let diff = (explicit - folded).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff <= 1e-5 * scale, "{conv}: folded differs by {diff} (scale {scale})");
}
