//! The `aliked` backbone on the real ALIKED checkpoints (t16, n16, n16rot, n32): the eager
//! model and the exported backbone and descriptors graphs in tract (and onnxruntime with
//! `--features ort`), held to each other and to an independent numpy implementation of
//! design §3b (tests/python/aliked_reference.py, which runs the unfolded BatchNorms); DKD
//! against the reference's; BN folding; the import's variant naming and files.

mod common;

use std::path::PathBuf;

use candle_core::Tensor;
use man::eager::man::image_tensor;
use man::eager::Man;
use man::graph::{build_graph, encode, ExportOptions, GraphKind};
use man::image::Image;
use man::import::aliked::{self, AlikedImport, MatcherSource};
use man::import::pth::read_pth;
use man::runtime::{Model, RuntimeKind, RuntimeOptions};
use man::vision::dkd::{dkd_keypoints, ScoredKeypoint};
use man::{ModelConfig, Weights};

const VARIANTS: [&str; 4] = ["t16", "n16", "n16rot", "n32"];
/// Sides that are not multiples of 32: padded to 128 × 128, and to 32 × 32, where block4's
/// map is a single pixel and DKD finds fewer maxima than its top-k.
const SIZES: [(usize, usize); 2] = [(123, 97), (24, 20)];
/// DKD's top-k in the comparisons.
const TOP_K: usize = 60;

fn checkpoint(variant: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/aliked").join(format!("aliked-{variant}.pth"))
}

fn import(variant: &str) -> Weights {
    let tiny = ModelConfig::preset("tiny").unwrap();
    let matcher = MatcherSource::Init { config: &tiny, seed: 0 };
    aliked::import(&checkpoint(variant), Some(variant), matcher).unwrap().weights
}

/// An RGB test image: three differently textured planes.
fn rgb(width: usize, height: usize, seed: u64) -> Image {
    let planes: Vec<f32> = (0..3).flat_map(|c| common::image(width, height, seed + c).data).collect();
    Image::with_channels(width, height, 3, planes).unwrap()
}

/// Keypoints on every corner and edge, at integer positions (where SDDH's truncation of the
/// round-tripped keypoint can drop by one) and at random sub-pixel ones.
fn test_keypoints(w: usize, h: usize) -> Vec<[f32; 2]> {
    let (right, bottom) = ((w - 1) as f32, (h - 1) as f32);
    let mut keypoints = vec![[0.0, 0.0], [right, bottom], [right, 0.0], [0.0, bottom], [0.4, bottom - 1.5]];
    keypoints.extend([[1.0, 1.0], [right - 1.0, 2.0], [right - 0.3, 5.5], [2.0, bottom - 0.6]]);
    keypoints.extend((0..w).step_by(7).map(|x| [x as f32, (x % h) as f32]));
    keypoints.extend(common::keypoints(30, w, h, 5));
    keypoints
}

/// What the numpy reference gives for one image.
struct Reference {
    /// [D, H, W], [H, W], [N, D].
    dense: Vec<f32>,
    score: Vec<f32>,
    descriptors: Vec<f32>,
    /// DKD's, top-k.
    keypoints: Vec<ScoredKeypoint>,
}

fn write_npy<D: ndarray::Dimension>(path: &std::path::Path, shape: D, data: Vec<f32>) {
    ndarray_npy::write_npy(path, &ndarray::Array::from_shape_vec(shape, data).unwrap()).unwrap();
}

/// The reference on the unfolded checkpoint of `variant`.
fn reference(variant: &str, image: &Image, keypoints: &[[f32; 2]]) -> Reference {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (image.width, image.height);
    let (image_npy, keypoints_npy) = (dir.path().join("image.npy"), dir.path().join("keypoints.npy"));
    write_npy(&image_npy, ndarray::IxDyn(&[1, 3, h, w]), image.data.clone());
    let flat: Vec<f32> = keypoints.iter().flatten().copied().collect();
    write_npy(&keypoints_npy, ndarray::IxDyn(&[keypoints.len(), 2]), flat);
    let output = dir.path().join("out.npz");
    let (pth, top_k, script) = (checkpoint(variant), TOP_K.to_string(), common::script("aliked_reference.py"));
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), "--pth".into(), pth.into(), "--image".into()];
    args.extend([image_npy.into(), "--keypoints".into(), keypoints_npy.into(), "--out".into()]);
    args.extend([output.clone().into(), "--top-k".into(), top_k.into()]);
    common::run_python(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    let mut npz = ndarray_npy::NpzReader::new(std::fs::File::open(&output).unwrap()).unwrap();
    let keypoints = scored_keypoints(&mut npz);
    let mut array = |name: &str| npz_array(&mut npz, name);
    Reference { dense: array("dense"), score: array("score"), descriptors: array("descriptors"), keypoints }
}

/// The reference's DKD alone on `score` [H, W]: top-k (`threshold` None) or threshold mode,
/// at most `TOP_K`.
fn reference_dkd(score: &[f32], (w, h): (usize, usize), threshold: Option<f32>) -> Vec<ScoredKeypoint> {
    let dir = tempfile::tempdir().unwrap();
    let (map, output) = (dir.path().join("score.npy"), dir.path().join("out.npz"));
    write_npy(&map, ndarray::IxDyn(&[h, w]), score.to_vec());
    let script = common::script("aliked_reference.py");
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), "--score-map".into(), map.into()];
    args.extend(["--out".into(), output.clone().into()]);
    match threshold {
        None => args.extend(["--top-k".into(), TOP_K.to_string().into()]),
        Some(t) => {
            args.extend(["--threshold".into(), t.to_string().into(), "--n-limit".into(), TOP_K.to_string().into()])
        }
    }
    common::run_python(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    scored_keypoints(&mut ndarray_npy::NpzReader::new(std::fs::File::open(&output).unwrap()).unwrap())
}

fn npz_array(npz: &mut ndarray_npy::NpzReader<std::fs::File>, name: &str) -> Vec<f32> {
    let a: ndarray::ArrayD<f32> = npz.by_name(name).unwrap();
    a.into_raw_vec_and_offset().0
}

/// The DKD keypoints and scores of a reference output.
fn scored_keypoints(npz: &mut ndarray_npy::NpzReader<std::fs::File>) -> Vec<ScoredKeypoint> {
    let (positions, scores) = (npz_array(npz, "keypoints"), npz_array(npz, "scores"));
    positions.chunks_exact(2).zip(scores).map(|(p, score)| ScoredKeypoint { position: [p[0], p[1]], score }).collect()
}

/// The largest position and score differences of two DKD results, which must hold the
/// same keypoints in the same order.
fn dkd_differences(got: &[ScoredKeypoint], expected: &[ScoredKeypoint], what: &str) -> (f32, f32) {
    assert_eq!(got.len(), expected.len(), "{what}: keypoint counts");
    let mut worst = (0f32, 0f32);
    for (i, (a, b)) in got.iter().zip(expected).enumerate() {
        let dp = (a.position[0] - b.position[0]).abs().max((a.position[1] - b.position[1]).abs());
        assert!(dp <= 1e-3, "{what}: keypoint {i} at {:?}, the reference's at {:?}", a.position, b.position);
        worst = (worst.0.max(dp), worst.1.max((a.score - b.score).abs()));
    }
    worst
}

#[test]
fn aliked_matches_an_independent_numpy_implementation_in_every_runtime() {
    let mut runtimes = vec![RuntimeKind::Tract];
    if cfg!(feature = "ort") {
        runtimes.push(RuntimeKind::Ort);
    }
    for (seed, variant) in VARIANTS.into_iter().enumerate() {
        let weights = import(variant);
        let eager = Man::from_weights(&weights).unwrap();
        let graph = |kind| encode(&build_graph(&weights, &ExportOptions::new(kind)).unwrap());
        let graphs = [graph(GraphKind::Backbone), graph(GraphKind::Descriptors)];
        for (w, h) in SIZES {
            let image = rgb(w, h, 10 * seed as u64);
            check_image(variant, &eager, &graphs, &runtimes, &image);
        }
    }
}

/// The eager model, and the backbone and descriptors graphs in each runtime, on one image,
/// against each other and the reference.
fn check_image(
    variant: &str,
    eager: &Man,
    [backbone, describe]: &[Vec<u8>; 2],
    runtimes: &[RuntimeKind],
    image: &Image,
) {
    let (w, h, d) = (image.width, image.height, eager.config.descriptor_dim);
    let case = format!("aliked-{variant} {w}x{h}");
    let keypoints = test_keypoints(w, h);
    let tensor = image_tensor(image, 3).unwrap();
    let out = eager.backbone(&tensor).unwrap();
    let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let (eager_dense, eager_score) = (flat(&out.dense), flat(&out.score.unwrap()));
    let eager_descriptors = flat(&eager.describe(&tensor, &keypoints).unwrap());
    let eager_dkd = dkd_keypoints(&eager_score, (w, h), TOP_K, None).unwrap();

    let numpy = reference(variant, image, &keypoints);
    let diff = common::max_abs_diff;
    let (dd, ds, dk) = (
        diff(&eager_dense, &numpy.dense),
        diff(&eager_score, &numpy.score),
        diff(&eager_descriptors, &numpy.descriptors),
    );
    eprintln!("{case} eager vs numpy: dense {dd:.2e}, score {ds:.2e}, descriptors {dk:.2e}");
    assert!(dd <= 1e-4 && ds <= 1e-4 && dk <= 1e-4, "{case} eager vs numpy: {dd}, {ds}, {dk}");
    // DKD on the same map as the reference's: the same keypoints, in every mode; on the
    // reference's own map (float64): the same keypoints too, within the maps' difference.
    let (dp, dsc) = dkd_differences(&eager_dkd, &reference_dkd(&eager_score, (w, h), None), "DKD on our map");
    assert!(dsc <= 1e-5, "{case} DKD scores on our map: {dsc}");
    for threshold in [0.2, 0.0] {
        let ours = dkd_keypoints(&eager_score, (w, h), TOP_K, Some(threshold)).unwrap();
        let theirs = reference_dkd(&eager_score, (w, h), Some(threshold));
        let (p, sc) = dkd_differences(&ours, &theirs, &format!("{case} DKD above {threshold} on our map"));
        eprintln!("{case} DKD above {threshold}: {} keypoints, |Δ position| {p:.2e}, |Δ score| {sc:.2e}", ours.len());
        assert!(sc <= 1e-5, "{case} DKD above {threshold}: scores {sc}");
    }
    let (rp, rsc) = dkd_differences(&eager_dkd, &numpy.keypoints, &format!("{case} DKD vs the reference's map"));
    eprintln!(
        "{case} DKD ({TOP_K}): on our map |Δ position| {dp:.2e}, |Δ score| {dsc:.2e}; \
         vs the reference's map {rp:.2e}, {rsc:.2e}"
    );
    assert!(rsc <= 1e-4, "{case} DKD scores: {rsc}");

    for &runtime in runtimes {
        let options = RuntimeOptions::new(runtime, 2);
        let maps = Model::from_bytes(backbone, "aliked backbone", &options).unwrap().into_backbone().unwrap();
        let maps = maps.dense(image).unwrap();
        assert_eq!(maps.shape, vec![1, d, h, w]);
        let score = maps.score.unwrap();
        let describer = Model::from_bytes(describe, "aliked descriptors", &options).unwrap();
        let descriptors = describer.into_descriptors().unwrap().describe(image, &keypoints).unwrap();
        let against = |expected: [&[f32]; 3]| {
            [diff(&maps.dense, expected[0]), diff(&score, expected[1]), diff(&descriptors, expected[2])]
        };
        let [ed, es, ek] = against([&eager_dense, &eager_score, &eager_descriptors]);
        let [nd, ns, nk] = against([&numpy.dense, &numpy.score, &numpy.descriptors]);
        eprintln!(
            "{case} {runtime}: vs eager dense {ed:.2e}, score {es:.2e}, descriptors {ek:.2e}; \
             vs numpy {nd:.2e}, {ns:.2e}, {nk:.2e}"
        );
        assert!(ed <= 1e-5 && es <= 1e-5 && ek <= 1e-5, "{case} {runtime} vs eager: {ed}, {es}, {ek}");
        assert!(nd <= 1e-4 && ns <= 1e-4 && nk <= 1e-4, "{case} {runtime} vs numpy: {nd}, {ns}, {nk}");
        let dkd = dkd_keypoints(&score, (w, h), TOP_K, None).unwrap();
        let (p, s) = dkd_differences(&dkd, &eager_dkd, &format!("{case} {runtime} DKD on the graph's map"));
        assert!(s <= 1e-5, "{case} {runtime} DKD scores: {s} (positions {p})");
    }
}

/// Every folded conv (block1 … block4, the deformable ones' regular_conv included) against
/// conv-then-BatchNorm in candle, on a random input.
#[test]
fn batch_norm_folding_is_exact() {
    let tensors = read_pth(&checkpoint("n16")).unwrap();
    let weights = import("n16");
    let mut checked = 0;
    for block in 1..=4 {
        for j in 1..=2 {
            let conv = match block {
                1 | 2 => format!("block{block}.conv{j}"),
                _ => format!("block{block}.conv{j}.regular_conv"),
            };
            common::assert_batch_norm_folded(&tensors, &weights, &conv, &format!("block{block}.bn{j}"));
            checked += 1;
        }
    }
    assert_eq!(checked, 8, "block1..4 × conv1, conv2");
}

/// Shapes name the variant, except n16rot, which has n16's and is only ever asked for; a
/// variant of other shapes is refused; the model directory holds ALIKED's license and a card
/// that names it.
#[test]
fn the_import_names_its_variant_and_writes_license_and_card() {
    let tiny = ModelConfig::preset("tiny").unwrap();
    let init = || MatcherSource::Init { config: &tiny, seed: 0 };
    for (file, inferred) in [("t16", "t16"), ("n16", "n16"), ("n16rot", "n16"), ("n32", "n32")] {
        let imported = aliked::import(&checkpoint(file), None, init()).unwrap();
        assert_eq!(imported.variant.name, inferred, "aliked-{file}.pth");
    }
    let imported = aliked::import(&checkpoint("n16rot"), Some("n16rot"), init()).unwrap();
    assert_eq!(imported.variant.name, "n16rot");
    let e = man::error::report(&aliked::import(&checkpoint("n16"), Some("n32"), init()).err().unwrap());
    assert!(e.contains("asked for ALIKED-n32, but the shapes are those of ALIKED-n16"), "{e}");
    let e = man::error::report(&aliked::import(&common::alike_file("alike-t.pth"), None, init()).err().unwrap());
    assert!(e.contains("not an ALIKED checkpoint"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let pth = checkpoint("n16rot");
    let import = AlikedImport {
        pth: &pth,
        variant: Some("n16rot"),
        preset: "tiny",
        seed: 3,
        matcher_from: None,
        license: None,
        force: false,
    };
    let made = aliked::import_model_dir(&import, dir.path()).unwrap();
    assert!(made.starts_with("ALIKED-n16rot backbone, matcher `tiny` initialised (seed 3)"), "{made}");
    let license = std::fs::read(dir.path().join("LICENSE")).unwrap();
    assert_eq!(license, std::fs::read(pth.with_file_name("LICENSE")).unwrap());
    let card = std::fs::read_to_string(dir.path().join("MODEL_CARD.md")).unwrap();
    assert!(card.contains("ALIKED-n16rot") && card.contains("IEEE TIM 2023"), "{card}");
    let loaded = man::weights::load_model_dir(dir.path()).unwrap();
    assert_eq!(loaded.config.backbone, aliked::Variant::by_name("n16rot").unwrap().backbone());
    assert!(aliked::import_model_dir(&import, dir.path()).is_err(), "a model already there is kept");
}

/// The full graph (SDDH inside it, on each image's DKD keypoints) against the eager model's
/// forward pass, in every runtime.
#[test]
fn the_full_graph_agrees_with_eager_on_dkd_keypoints() {
    let weights = import("t16");
    let eager = Man::from_weights(&weights).unwrap();
    let images = [rgb(123, 97, 1), rgb(70, 50, 2)];
    let keypoints: Vec<Vec<[f32; 2]>> = images
        .iter()
        .map(|image| {
            let score = eager.backbone(&image_tensor(image, 3).unwrap()).unwrap().score.unwrap();
            let score: Vec<f32> = score.flatten_all().unwrap().to_vec1().unwrap();
            dkd_keypoints(&score, (image.width, image.height), 40, None).unwrap().iter().map(|k| k.position).collect()
        })
        .collect();
    let kp = [keypoints[0].as_slice(), keypoints[1].as_slice()];
    let iterations = 20;
    let (_, forward, _) = eager.match_images([&images[0], &images[1]], kp, iterations).unwrap();
    let expected: Vec<f32> = forward.log_assignment.flatten_all().unwrap().to_vec1().unwrap();
    let mut options = ExportOptions::new(GraphKind::Full);
    (options.sinkhorn_iterations, options.with_log_assignment) = (Some(iterations), true);
    let bytes = encode(&build_graph(&weights, &options).unwrap());
    let mut runtimes = vec![RuntimeKind::Tract];
    if cfg!(feature = "ort") {
        runtimes.push(RuntimeKind::Ort);
    }
    for runtime in runtimes {
        let model = Model::from_bytes(&bytes, "aliked full", &RuntimeOptions::new(runtime, 2)).unwrap();
        let out = model.into_full().unwrap().match_images([&images[0], &images[1]], kp).unwrap();
        let (shape, got) = out.log_assignment.unwrap();
        assert_eq!(shape[1..], forward.log_assignment.dims()[..]);
        let worst = common::max_abs_diff(&got, &expected);
        eprintln!("aliked-t16 full graph {runtime} vs eager: max |Δ log assignment| {worst:.2e}");
        assert!(worst <= 1e-4, "{runtime}: log assignment differs by {worst}");
    }
}
