//! The `alike` backbone on the real ALIKE-t and ALIKE-n weights: the eager model, the
//! exported backbone graph in tract (and onnxruntime with `--features ort`) against an
//! independent numpy implementation of design §3a (tests/python/alike_reference.py, which runs
//! the unfolded BatchNorms), and BN folding layer by layer.

mod common;

use man::eager::man::image_tensor;
use man::eager::Man;
use man::graph::{build_graph, encode, ExportOptions, GraphKind};
use man::image::Image;
use man::import::alike::{self, MatcherSource};
use man::import::pth::read_pth;
use man::runtime::{BackboneGraph, DescriptorGraph, Model, RuntimeKind, RuntimeOptions};
use man::{ModelConfig, Weights};

fn import(variant: &str) -> Weights {
    let pth = common::alike_file(&format!("alike-{variant}.pth"));
    let tiny = ModelConfig::preset("tiny").unwrap();
    alike::import(&pth, None, MatcherSource::Init { config: &tiny, seed: 0 }).unwrap().weights
}

/// An RGB test image: three differently textured planes.
fn rgb(width: usize, height: usize, seed: u64) -> Image {
    let planes: Vec<f32> = (0..3).flat_map(|c| common::image(width, height, seed + c).data).collect();
    Image::with_channels(width, height, 3, planes).unwrap()
}

/// dense and score of the numpy reference on the unfolded weights.
fn reference(variant: &str, image: &Image) -> (Vec<f32>, Vec<f32>) {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("image.npy");
    let array = ndarray::Array4::from_shape_vec((1, 3, image.height, image.width), image.data.clone()).unwrap();
    ndarray_npy::write_npy(&input, &array).unwrap();
    let output = dir.path().join("out.npz");
    let weights = common::alike_file(&format!("alike-{variant}.safetensors"));
    let script = common::script("alike_reference.py");
    common::run_python(&[script.as_os_str(), weights.as_os_str(), input.as_os_str(), output.as_os_str()]);
    let mut npz = ndarray_npy::NpzReader::new(std::fs::File::open(&output).unwrap()).unwrap();
    let dense: ndarray::Array4<f32> = npz.by_name("dense").unwrap();
    let score: ndarray::Array4<f32> = npz.by_name("score").unwrap();
    (dense.into_raw_vec_and_offset().0, score.into_raw_vec_and_offset().0)
}

#[test]
fn alike_backbone_matches_an_independent_numpy_implementation() {
    for variant in ["t", "n"] {
        let weights = import(variant);
        let eager = Man::from_weights(&weights).unwrap();
        let bytes = encode(&build_graph(&weights, &ExportOptions::new(GraphKind::Backbone)).unwrap());
        let mut runtimes = vec![RuntimeKind::Tract];
        if cfg!(feature = "ort") {
            runtimes.push(RuntimeKind::Ort);
        }
        let describe_bytes = encode(&build_graph(&weights, &ExportOptions::new(GraphKind::Descriptors)).unwrap());
        let describers: Vec<(RuntimeKind, DescriptorGraph)> = runtimes
            .iter()
            .map(|&r| {
                (
                    r,
                    Model::from_bytes(&describe_bytes, "alike descriptors", &RuntimeOptions::new(r, 2))
                        .unwrap()
                        .into_descriptors()
                        .unwrap(),
                )
            })
            .collect();
        let runtimes: Vec<(RuntimeKind, BackboneGraph)> = runtimes
            .into_iter()
            .map(|r| {
                (
                    r,
                    Model::from_bytes(&bytes, "alike backbone", &RuntimeOptions::new(r, 2))
                        .unwrap()
                        .into_backbone()
                        .unwrap(),
                )
            })
            .collect();
        // A multiple of 32, one that is not, and one smaller than 32.
        for (case, (w, h)) in [(96, 64), (70, 50), (24, 20)].into_iter().enumerate() {
            let image = rgb(w, h, 10 * case as u64);
            let (dense, score) = reference(variant, &image);
            let out = eager.backbone(&image_tensor(&image, 3).unwrap()).unwrap();
            let eager_dense: Vec<f32> = out.dense.flatten_all().unwrap().to_vec1().unwrap();
            let eager_score: Vec<f32> = out.score.unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let (dd, ds) = (common::max_abs_diff(&eager_dense, &dense), common::max_abs_diff(&eager_score, &score));
            eprintln!("alike-{variant} {w}x{h} eager: max |Δ dense| {dd:.2e}, max |Δ score| {ds:.2e}");
            assert!(dd <= 1e-4 && ds <= 1e-4, "alike-{variant} {w}x{h} eager: {dd}, {ds}");
            for (runtime, model) in &runtimes {
                if *runtime == RuntimeKind::Tract {
                    // The head's 1×1 convolution is one product (tract's declutter would split
                    // it over the concatenated parts and the two output slices).
                    let times = model.profile_dense(&image).unwrap();
                    let head: Vec<_> = times.iter().filter(|t| t.node.contains("convhead")).collect();
                    assert!(head.iter().all(|t| !t.node.contains("split")), "alike-{variant}: the head was split");
                    assert!(head.iter().any(|t| t.op == "FaerPointwise"), "alike-{variant}: the head is not ours");
                    // It reads the four upsampled parts where they lie (cropped to the image)
                    // and normalises the map itself (the Slices, Square, Sum, … taken in).
                    assert!(times.iter().all(|t| t.op != "Concat"), "alike-{variant}: the parts were concatenated");
                    let normalized = head.iter().any(|t| t.node.ends_with(".of-concat.normalized"));
                    let apart = times.iter().any(|t| ["Square", "L2Normalize"].contains(&t.op.as_str()));
                    assert!(normalized && !apart, "alike-{variant} {w}x{h}: the map is normalised apart from the head");
                }
                let maps = model.dense(&image).unwrap();
                assert_eq!(maps.shape, vec![1, weights.config.descriptor_dim, h, w]);
                let (dd, ds) =
                    (common::max_abs_diff(&maps.dense, &dense), common::max_abs_diff(&maps.score.unwrap(), &score));
                eprintln!("alike-{variant} {w}x{h} {runtime}: max |Δ dense| {dd:.2e}, max |Δ score| {ds:.2e}");
                assert!(dd <= 1e-4 && ds <= 1e-4, "alike-{variant} {w}x{h} {runtime}: {dd}, {ds}");
            }
            // The descriptors graph (the head at the keypoints' taps) against sampling eager's
            // dense map, at keypoints on every edge and corner and inside.
            let (right, bottom) = ((w - 1) as f32, (h - 1) as f32);
            let mut keypoints = vec![[0.0, 0.0], [right, bottom], [right, 0.0], [0.0, bottom], [right - 0.3, 5.5]];
            keypoints.extend(common::keypoints(40, w, h, case as u64));
            let expected: Vec<f32> = eager
                .describe(&image_tensor(&image, 3).unwrap(), &keypoints)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for (runtime, describer) in &describers {
                let dd = common::max_abs_diff(&describer.describe(&image, &keypoints).unwrap(), &expected);
                eprintln!("alike-{variant} {w}x{h} {runtime} descriptors graph: max |Δ| {dd:.2e}");
                assert!(dd <= 1e-4, "alike-{variant} {w}x{h} {runtime} descriptors graph: {dd}");
                if *runtime == RuntimeKind::Tract {
                    // Held above with our kernels in the plan (tract's default here).
                    let nodes = describer.profile_at(&image, &keypoints).unwrap();
                    for op in ["DirectConv2dPair", "WinogradConv2d", "GatherPixels", "MaxPool2d", "FaerPointwise"] {
                        assert!(
                            nodes.iter().any(|t| t.op == op),
                            "alike-{variant} descriptors graph: {op} did not run"
                        );
                    }
                    // The ReLU after each of block1's convolutions and after each residual
                    // block's first taken into it (at least five), in every form of the 3×3
                    // convolution (a pair's node is named after both of its convolutions).
                    let convolutions = ["DirectConv2d", "WinogradConv2d", "DirectConv2dPair"];
                    let rectified: usize = nodes
                        .iter()
                        .filter(|t| convolutions.contains(&t.op.as_str()))
                        .map(|t| t.node.split('+').filter(|conv| conv.ends_with(".relu")).count())
                        .sum();
                    assert!(
                        rectified >= 5,
                        "alike-{variant} descriptors graph: {rectified} convolutions took their ReLU"
                    );
                    // Each block whose two 3×3 convolutions are both direct (c_in · c_out /
                    // (c_in + c_out) under 10, as for 16 → 16) as one pair: block1 of both
                    // variants, ALIKE-t's block2 (8 → 16 → 16).
                    let man::layout::BackboneLayout::Alike(layout) = &weights.layout.backbone else {
                        panic!("an ALIKE layout")
                    };
                    let direct = |c: &man::layout::Conv| c.inp * c.out < 10 * (c.inp + c.out);
                    let blocks = std::iter::once([&layout.block1[0], &layout.block1[1]])
                        .chain(layout.blocks.iter().map(|b| [&b.conv1, &b.conv2]));
                    let want = blocks.filter(|[a, b]| direct(a) && direct(b)).count();
                    let pairs = nodes.iter().filter(|t| t.op == "DirectConv2dPair").count();
                    assert_eq!(pairs, want, "alike-{variant}: blocks as pairs");
                    assert!(pairs > 0, "alike-{variant}: block1 as a pair");
                }
            }
        }
    }
}

/// Every folded conv against conv-then-BatchNorm in candle, on a random input.
#[test]
fn batch_norm_folding_is_exact() {
    let pth = common::alike_file("alike-n.pth");
    let tensors = read_pth(&pth).unwrap();
    let weights = import("n");
    let mut checked = 0;
    for block in 1..=4 {
        for j in 1..=2 {
            common::assert_batch_norm_folded(
                &tensors,
                &weights,
                &format!("block{block}.conv{j}"),
                &format!("block{block}.bn{j}"),
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 8, "block1..4 × conv1, conv2 (block1's first conv included)");
}

/// The full graph on ALIKE is planned per image size (its padding depends on it), so tract
/// declutters it with concrete shapes, which squeezes the Sinkhorn's vectors to [A, C]: the
/// iterations after the block start still go to one sweep, as in the matcher graph.
#[test]
fn the_full_graph_sweeps_its_sinkhorn() {
    let weights = import("t");
    let mut options = ExportOptions::new(GraphKind::Full);
    options.sinkhorn_iterations = Some(20);
    let bytes = encode(&build_graph(&weights, &options).unwrap());
    let full = Model::from_bytes(&bytes, "alike full", &RuntimeOptions::tract(2)).unwrap().into_full().unwrap();
    let images = [rgb(70, 50, 1), rgb(64, 48, 2)];
    let kp = [common::keypoints(30, 70, 50, 3), common::keypoints(21, 64, 48, 4)];
    let times = full.profile_images([&images[0], &images[1]], [&kp[0], &kp[1]]).unwrap();
    let count = |op: &str| times.iter().filter(|t| t.op == op).count();
    assert_eq!(count("SinkhornSweep"), 1, "the block's iterations after its start in one sweep");
    let recips = times.iter().filter(|t| t.op == "Recip" && t.node.starts_with("sinkhorn")).count();
    assert_eq!(recips, 3, "every iteration swept but the block start's (its a and b) and the last b");
    assert_eq!(count("OptMatMul"), 0, "no product left to tract's matmul");
}
