//! PyTorch checkpoints read without executing anything, and ALIKE imported as the `alike`
//! backbone: small checkpoints written torch-free by tests/python/pth_fixtures.py, hostile
//! files, and the real ALIKE checkpoints shipped in weights/alike.

mod common;

use std::path::{Path, PathBuf};

use man::error::report;
use man::import::alike::{self, MatcherSource};
use man::import::pth::{read_pth, Values};
use man::ModelConfig;

/// Writes the fixtures into a fresh folder and returns it with their expectations.
fn fixtures() -> (tempfile::TempDir, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let script = common::script("pth_fixtures.py");
    common::run_python(&[script.as_os_str(), dir.path().as_os_str()]);
    let expected = std::fs::read_to_string(dir.path().join("expected.json")).unwrap();
    (dir, serde_json::from_str(&expected).unwrap())
}

#[test]
fn both_zip_layouts_strided_views_and_memo_heavy_pickles_read_exactly() {
    let (dir, expected) = fixtures();
    for file in ["good-archive.pth", "good-legacy.pth", "transposed.pth", "many.pth"] {
        let tensors = read_pth(&dir.path().join(file)).unwrap();
        let want = expected[file].as_object().unwrap();
        assert_eq!(tensors.len(), want.len(), "{file}");
        for (name, spec) in want {
            let t = &tensors[name];
            let shape: Vec<usize> = serde_json::from_value(spec["shape"].clone()).unwrap();
            assert_eq!(t.shape, shape, "{file}: {name}");
            let values: Vec<f64> = serde_json::from_value(spec["values"].clone()).unwrap();
            let got: Vec<f64> = match &t.values {
                Values::F32(v) => v.iter().map(|&x| x as f64).collect(),
                Values::I64(v) => v.iter().map(|&x| x as f64).collect(),
            };
            assert_eq!(got, values, "{file}: {name}");
            let is_int = matches!(t.values, Values::I64(_));
            assert_eq!(is_int, spec["dtype"] == "int64", "{file}: {name}");
        }
    }
}

#[test]
fn hostile_and_broken_checkpoints_are_refused_by_name() {
    let (dir, expected) = fixtures();
    let err = |file: &str| report(&read_pth(&dir.path().join(file)).unwrap_err());
    let e = err("hostile-os-system.pth");
    assert!(e.contains("refused global `os.system`"), "{e}");
    let e = err("hostile-eval.pth");
    assert!(e.contains("refused global `builtins.eval`"), "{e}");
    let marker = PathBuf::from(expected["pwned_marker"].as_str().unwrap());
    assert!(!marker.exists(), "a hostile payload ran");
    let e = err("truncated.pth");
    assert!(e.contains("truncated.pth") && e.contains("not a PyTorch zip checkpoint"), "{e}");
    let e = err("not-a-zip.pth");
    assert!(e.contains("not a PyTorch zip checkpoint"), "{e}");
    let e = err("short-storage.pth");
    assert!(e.contains("tensor `w`") && e.contains("reach past its storage of 8 elements"), "{e}");
    let e = err("absurd-shape.pth");
    assert!(e.contains("tensor `w`") && e.contains("absurd"), "{e}");
    let e = report(&read_pth(Path::new("/nonexistent/alike.pth")).unwrap_err());
    assert!(e.contains("/nonexistent/alike.pth"), "{e}");
}

#[test]
fn a_checkpoint_that_is_not_alike_is_refused_naming_the_tensor() {
    let (dir, _) = fixtures();
    let tiny = ModelConfig::preset("tiny").unwrap();
    let matcher = MatcherSource::Init { config: &tiny, seed: 0 };
    let e = report(&alike::import(&dir.path().join("good-archive.pth"), None, matcher).err().unwrap());
    assert!(e.contains("not an ALIKE checkpoint") && e.contains("missing tensor `block1.conv1.weight`"), "{e}");
}

#[test]
fn real_alike_checkpoints_read_bit_exactly_and_import() {
    for variant in ["t", "n"] {
        let pth = common::alike_file(&format!("alike-{variant}.pth"));
        let tensors = read_pth(&pth).unwrap();
        // The safetensors conversion beside it holds the same float tensors.
        let bytes = std::fs::read(pth.with_extension("safetensors")).unwrap();
        let reference = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut compared = 0;
        for (name, view) in reference.tensors() {
            if view.dtype() != safetensors::Dtype::F32 {
                continue;
            }
            let expected: Vec<f32> =
                view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
            let Values::F32(values) = &tensors[&name].values else { panic!("{name} is not f32") };
            assert_eq!(values, &expected, "{variant}: {name}");
            assert_eq!(tensors[&name].shape, view.shape(), "{variant}: {name}");
            compared += 1;
        }
        assert_eq!((compared, tensors.len()), (51, 59), "51 float tensors and 8 BN counters");

        let tiny = ModelConfig::preset("tiny").unwrap();
        let imported = alike::import(&pth, None, MatcherSource::Init { config: &tiny, seed: 0 }).unwrap();
        assert_eq!(imported.variant.name, variant);
        assert_eq!(imported.weights.config.descriptor_dim, imported.variant.dim);
        let e = report(&alike::import(&pth, Some("l"), MatcherSource::Init { config: &tiny, seed: 0 }).err().unwrap());
        assert!(e.contains(&format!("shapes are those of ALIKE-{variant}")), "{e}");
    }
}
