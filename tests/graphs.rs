//! The exported graphs: valid ONNX (official checker, strict shape inference), runnable in
//! tract, and equal to the eager model of design §3.

mod common;

use std::ffi::OsStr;

use man::choice::Choice;
use man::eager::man::image_tensor;
use man::eager::Man;
use man::graph::sinkhorn::SinkhornForm;
use man::graph::{build_graph, encode, ExportOptions, GraphKind};
use man::image::Image;
use man::layout::Feature;
use man::runtime::{GraphOutputs, Model, RuntimeKind, RuntimeOptions};
use man::Weights;

fn export(weights: &Weights, graph: GraphKind, opset: i64, extras: bool, iterations: usize) -> Vec<u8> {
    export_form(weights, graph, opset, extras, iterations, ExportOptions::new(graph).sinkhorn_form)
}

fn export_form(
    weights: &Weights,
    graph: GraphKind,
    opset: i64,
    extras: bool,
    iterations: usize,
    sinkhorn_form: SinkhornForm,
) -> Vec<u8> {
    let options = ExportOptions {
        sinkhorn_form,
        graph,
        opset,
        sinkhorn_iterations: Some(iterations),
        with_log_assignment: extras,
        with_aux: extras,
    };
    encode(&build_graph(weights, &options).unwrap())
}

fn tract(bytes: &[u8]) -> Model {
    Model::from_bytes(bytes, "test graph", &RuntimeOptions::tract(2)).unwrap()
}

/// In tract, with or without our kernels.
fn tract_with(bytes: &[u8], kernels: bool) -> Model {
    Model::from_bytes(bytes, "test graph", &RuntimeOptions::tract(2).with_tract_kernels(kernels)).unwrap()
}

fn check_matches_in_range(out: &GraphOutputs, m: usize, n: usize) {
    let matches = &out.matches;
    assert_eq!((matches.matches0.len(), matches.matches1.len()), (m, n));
    assert_eq!((matches.scores0.len(), matches.scores1.len()), (m, n));
    for (i, &j) in matches.matches0.iter().enumerate() {
        assert!(j >= -1 && j < n as i64);
        if j >= 0 {
            assert_eq!(matches.matches1[j as usize], i as i64, "matches must be mutual");
            assert!(matches.scores0[i] > 0.0 && matches.scores0[i] <= 1.0);
        } else {
            assert_eq!(matches.scores0[i], 0.0);
        }
    }
}

#[test]
fn every_graph_passes_the_onnx_checker_and_runs_in_tract() {
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    let (w0, h0, w1, h1) = (64, 48, 40, 56);
    let images = [common::image(w0, h0, 1), common::image(w1, h1, 2)];
    let (kp0, kp1) = (common::keypoints(20, w0, h0, 3), common::keypoints(30, w1, h1, 4));
    for preset in ["tiny", "tiny-single"] {
        let weights = common::weights(preset, 7);
        let d = weights.config.descriptor_dim;
        for &graph in GraphKind::ALL {
            for opset in [17, 20] {
                for extras in [false, true] {
                    if matches!(graph, GraphKind::Backbone | GraphKind::Descriptors | GraphKind::Colmap) && extras {
                        continue;
                    }
                    let bytes = export(&weights, graph, opset, extras, 3);
                    let path = dir.path().join(format!("{preset}-{graph}-{opset}-{extras}.onnx"));
                    std::fs::write(&path, &bytes).unwrap();
                    files.push(path);

                    let model = tract(&bytes);
                    match graph {
                        GraphKind::Full => {
                            let model = model.into_full().unwrap();
                            let out = model.match_images([&images[0], &images[1]], [&kp0, &kp1]).unwrap();
                            check_matches_in_range(&out, 20, 30);
                            let arms = weights.layout.arms.len();
                            let la = out.log_assignment.as_ref().map(|(shape, _)| shape.clone());
                            assert_eq!(la, extras.then(|| vec![1, arms, 21, 31]));
                            let expected_aux = if !extras {
                                0
                            } else if preset == "tiny" {
                                6
                            } else {
                                2
                            };
                            assert_eq!(out.aux.len(), expected_aux);
                        }
                        GraphKind::Matcher => {
                            let (d0, d1) = (vec![0.1; 20 * d], vec![0.2; 30 * d]);
                            let sizes = [images[0].size(), images[1].size()];
                            let out = model
                                .into_matcher()
                                .unwrap()
                                .match_descriptors([&kp0, &kp1], [&d0, &d1], sizes)
                                .unwrap();
                            check_matches_in_range(&out, 20, 30);
                        }
                        GraphKind::Colmap => {
                            // COLMAP runs it (tests/sfm.rs runs it as COLMAP does); man runs the matcher graph.
                            assert!(model.into_matcher().is_err(), "a colmap graph is not a matcher graph");
                        }
                        GraphKind::Backbone => {
                            let maps = model.into_backbone().unwrap().dense(&images[0]).unwrap();
                            assert!(maps.score.is_none(), "a vgg backbone has no score map");
                            let shape = maps.shape;
                            assert_eq!(shape, vec![1, d, h0 / 8, w0 / 8]);
                        }
                        GraphKind::Descriptors => {
                            let desc = model.into_descriptors().unwrap().describe(&images[0], &kp0).unwrap();
                            assert_eq!(desc.len(), kp0.len() * d);
                            for row in desc.chunks(d) {
                                let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
                                assert!((norm - 1.0).abs() < 1e-4, "descriptors are unit vectors, not {norm}");
                            }
                        }
                    }
                }
            }
        }
    }
    let script = common::script("check_onnx.py");
    let mut args: Vec<&OsStr> = vec![script.as_os_str()];
    args.extend(files.iter().map(|f| f.as_os_str()));
    let report = common::run_python(&args);
    assert_eq!(report.lines().filter(|l| l.starts_with("ok ")).count(), files.len(), "{report}");
}

/// Runs eager and tract (log and scaling Sinkhorn) on the same pair and holds them to the
/// parity tolerances. Returns (largest |score|, number of matches) so callers can check the
/// case means something.
fn assert_parity(weights: &Weights, images: [&Image; 2], kp: [&[[f32; 2]]; 2], iterations: usize) -> (f32, usize) {
    let eager = Man::from_weights(weights).unwrap();
    let (matches, forward, aux) = eager.match_images(images, kp, iterations).unwrap();
    for form in [SinkhornForm::Log, SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK }] {
        let graph = tract(&export_form(weights, GraphKind::Full, 17, true, iterations, form)).into_full().unwrap();
        let out = graph.match_images(images, kp).unwrap();
        assert_same_as_eager(&out, &matches, &forward, &aux, form);
    }
    let max_score = forward.scores.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
    (max_score, matches.pairs().len())
}

fn assert_same_as_eager(
    out: &GraphOutputs,
    matches: &man::matches::Matches,
    forward: &man::eager::man::Forward,
    aux: &man::eager::man::AuxByName,
    form: SinkhornForm,
) {
    let expected: Vec<f32> = forward.log_assignment.flatten_all().unwrap().to_vec1().unwrap();
    let (shape, got) = out.log_assignment.as_ref().unwrap();
    assert_eq!(shape[1..], forward.log_assignment.dims()[..]);
    let worst = expected.iter().zip(got).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-4, "{form:?}: log_assignment differs by {worst}");
    assert!(got.iter().all(|v| v.is_finite()), "non-finite log assignment");
    assert_eq!(out.matches.matches0, matches.matches0, "{form:?}");
    assert_eq!(out.matches.matches1, matches.matches1, "{form:?}");
    for (a, b) in [(&out.matches.scores0, &matches.scores0), (&out.matches.scores1, &matches.scores1)] {
        let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "{form:?}: scores differ by {worst}");
    }
    assert_eq!(out.aux.len(), aux.len());
    for (name, values) in aux {
        let worst = values.iter().zip(&out.aux[*name]).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "{name} differs by {worst}");
    }
}

#[test]
fn eager_and_tract_agree_across_sizes() {
    // Random weights on unrelated images match little: what this holds to eager at every size
    // is the log assignment (compared value by value). The tests below use weights that do
    // match, so that their match indices are compared on real matches.
    let weights = common::weights("tiny", 11);
    for (case, (m, n)) in [(1, 1), (7, 300), (300, 7), (512, 512)].into_iter().enumerate() {
        let seed = 100 * case as u64;
        let (im0, im1) = (common::image(96, 64, seed), common::image(72, 120, seed + 1));
        let kp0 = common::keypoints(m, 96, 64, seed + 2);
        let kp1 = common::keypoints(n, 72, 120, seed + 3);
        assert_parity(&weights, [&im0, &im1], [&kp0, &kp1], 20);
    }
}

#[test]
fn eager_and_tract_agree_for_single_arm_and_superglue_size() {
    let image = common::image(160, 128, 5);
    let kp0 = common::keypoints(200, 160, 128, 7);
    let kp1 = jittered(&kp0);
    for (preset, iterations) in [("tiny-single", 50), ("superglue-size", 100)] {
        let weights = matching_weights(preset, 3, [&image, &image], [&kp0, &kp1], 120.0);
        let (_, matched) = assert_parity(&weights, [&image, &image], [&kp0, &kp1], iterations);
        assert!(matched > 10, "{preset}: near-identical keypoints should match, got {matched}");
    }
}

/// The keypoints moved by (0.3, −0.2) px.
fn jittered(kp: &[[f32; 2]]) -> Vec<[f32; 2]> {
    kp.iter().map(|p| [p[0] + 0.3, p[1] - 0.2]).collect()
}

/// Random weights that match a pair of near-identical keypoint sets: own = cross, so the
/// alpha and beta arms also favour a keypoint's own twin and the arms agree, and final_proj
/// scaled so that the largest logit is `max_logit` (scaling final_proj by k scales every score
/// matrix by k², as the arms are positively homogeneous with zero biases at init).
fn matching_weights(preset: &str, seed: u64, images: [&Image; 2], kp: [&[[f32; 2]]; 2], max_logit: f32) -> Weights {
    let mut weights = common::weights(preset, seed);
    if weights.layout.arms.len() == 3 {
        for layer in 0..weights.layout.arm_mlp(Feature::Own).unwrap().depth() {
            for part in ["weight", "bias"] {
                let copy = weights.get(&format!("arm.own.{layer}.{part}")).clone();
                *weights.get_mut(&format!("arm.cross.{layer}.{part}")) = copy;
            }
        }
    }
    let k = (max_logit / max_score(&weights, images, kp)).sqrt();
    for v in &mut weights.get_mut("final_proj.weight").data {
        *v *= k;
    }
    weights
}

/// Largest |score| of the eager model on a pair, before the dustbins.
fn max_score(weights: &Weights, images: [&Image; 2], kp: [&[[f32; 2]]; 2]) -> f32 {
    let eager = Man::from_weights(weights).unwrap();
    let (_, forward, _) = eager.match_images(images, kp, 1).unwrap();
    forward.scores.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn eager_and_tract_agree_when_logits_exceed_80() {
    let (im0, im1) = (common::image(96, 64, 1), common::image(96, 64, 1));
    let kp0 = common::keypoints(256, 96, 64, 2);
    let kp1: Vec<[f32; 2]> = kp0.iter().map(|p| [p[0] + 0.3, p[1] - 0.2]).collect();
    for preset in ["tiny", "tiny-single"] {
        let weights = matching_weights(preset, 12, [&im0, &im1], [&kp0, &kp1], 120.0);
        let (max_score, matched) = assert_parity(&weights, [&im0, &im1], [&kp0, &kp1], 100);
        assert!(max_score > 80.0, "{preset}: logits must exceed 80, got {max_score}");
        assert!(matched > 10, "{preset}: near-identical keypoints should match, got {matched}");
    }
}

#[test]
fn one_tract_model_serves_many_shapes_in_any_order() {
    // tract plans are optimised per concrete shape and the cache is emptied when full: one
    // loaded model must give the eager answer for every shape, new or seen before.
    let weights = common::weights("tiny", 21);
    let eager = Man::from_weights(&weights).unwrap();
    let form = SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK };
    let graph = tract(&export_form(&weights, GraphKind::Full, 17, true, 20, form)).into_full().unwrap();
    let small = [common::image(96, 64, 1), common::image(72, 120, 2)];
    let large = [common::image(128, 96, 3), common::image(96, 128, 4)];
    let cases = [(&small, 5, 9), (&small, 9, 5), (&large, 30, 30), (&small, 1, 40), (&large, 40, 1), (&small, 5, 9)];
    for (case, (images, m, n)) in cases.into_iter().enumerate() {
        let kp0 = common::keypoints(m, images[0].width, images[0].height, 10 + case as u64);
        let kp1 = common::keypoints(n, images[1].width, images[1].height, 20 + case as u64);
        let (matches, forward, aux) = eager.match_images([&images[0], &images[1]], [&kp0, &kp1], 20).unwrap();
        let out = graph.match_images([&images[0], &images[1]], [&kp0, &kp1]).unwrap();
        assert_same_as_eager(&out, &matches, &forward, &aux, form);
    }
}

#[test]
fn tract_profiles_account_for_every_component() {
    let options = man::bench::BenchOptions {
        presets: vec!["tiny".into()],
        keypoints: vec![24],
        images: vec![(40, 32)],
        iterations: 20,
        repeats: 1,
        threads: 2,
        runtimes: vec![RuntimeKind::Tract],
        alike: vec![],
        backbones_only: false,
        model: None,
        memory: None,
    };
    let profiles = man::bench::profile(&options, &|_| {}).unwrap();
    assert_eq!(profiles.len(), 3, "one matcher, one backbone and one full-graph profile");
    let components = |i: usize| profiles[i].by_component.iter().map(|(c, _)| c.as_str()).collect::<Vec<_>>();
    for component in ["kenc", "gnn", "arm.own", "arm.cross", "arm.match", "dustbins", "sinkhorn", "intersection"] {
        assert!(components(0).contains(&component), "matcher profile lacks {component}: {:?}", components(0));
    }
    assert!(components(1).contains(&"backbone"), "{:?}", components(1));
    // The full graph is both, in one plan.
    for component in ["backbone", "gnn", "sinkhorn", "intersection"] {
        assert!(components(2).contains(&component), "full-graph profile lacks {component}: {:?}", components(2));
    }
    // The GNN's matmuls and the Sinkhorn's iterations take measurable time; a profile that
    // lost their nodes (or timed nothing) would not.
    let ms = |component: &str| profiles[0].by_component.iter().find(|(c, _)| c == component).map_or(0.0, |c| c.1);
    assert!(ms("gnn") > 0.0 && ms("sinkhorn") > 0.0, "{:?}", profiles[0].by_component);

    // A model directory's graphs instead: the shipped default's matcher, its ALIKE backbone,
    // the descriptors graph `man match` runs and the full graph.
    let options = man::bench::BenchOptions { model: Some("model/man-default".into()), ..options };
    let profiles = man::bench::profile(&options, &|_| {}).unwrap();
    let cases: Vec<_> = profiles.iter().map(|p| p.case.as_str()).collect();
    let expected = ["matcher, 24 kp", "backbone, 40x32", "descriptors, 40x32, 1024 kp", "full graph, 40x32, 1024 kp"];
    assert_eq!(cases, expected);
    assert!(profiles.iter().all(|p| p.total_ms > 0.0 && p.preset == "model/man-default"));
}

/// `man bench` times every case at every size, with more keypoint counts than tract keeps
/// plans for (timed in two parts) and with no memory to spare (each case loaded alone), and
/// derives the goals' ratios from them.
#[test]
fn bench_times_every_case_at_every_size() {
    let counts = vec![8, 12, 16, 20, 24];
    let options = man::bench::BenchOptions {
        presets: vec!["tiny".into()],
        keypoints: counts.clone(),
        images: vec![(40, 32), (24, 16)],
        iterations: 5,
        repeats: 2,
        threads: 2,
        runtimes: vec![RuntimeKind::Tract],
        alike: vec!["t".into()],
        backbones_only: false,
        model: None,
        memory: Some(0),
    };
    let report = man::bench::run(&options, &|_| {}).unwrap();
    let count =
        |graph: GraphKind, preset: &str| report.rows.iter().filter(|r| r.graph == graph && r.preset == preset).count();
    // Per arm mode: scaling at T and at 1 iteration, kernels off and on, and log at T.
    for preset in ["tiny", "tiny-single"] {
        assert_eq!(count(GraphKind::Matcher, preset), 5 * counts.len(), "{preset} matchers");
        assert_eq!(count(GraphKind::Full, preset), 2 * 2, "{preset} full graphs");
    }
    for preset in ["tiny", "alike-t"] {
        assert_eq!(count(GraphKind::Backbone, preset), 2 * 2, "{preset} backbones");
    }
    for &k in &counts {
        let at_k = report.rows.iter().filter(|r| r.graph == GraphKind::Matcher && r.keypoints == k).count();
        assert_eq!(at_k, 10, "matchers at {k} keypoints");
    }
    for r in &report.rows {
        let t = r.time;
        assert!(t.first_ms > 0.0 && 0.0 < t.min_ms && t.min_ms <= t.median_ms && t.median_ms <= t.max_ms, "{r:?}");
    }
    let ratio = |name: &str| report.ratios.iter().find(|r| r.name == name);
    for k in [8, 24] {
        // Of the medians and of the fastest runs, each from the two rows' times.
        let multi_single = ratio(&format!("tiny multi/single arm, tract with faer kernels, scaling, {k} kp")).unwrap();
        let time = |preset: &str| {
            let row = report.rows.iter().find(|r| {
                r.graph == GraphKind::Matcher
                    && r.preset == preset
                    && r.kernels
                    && r.iterations == 5
                    && r.keypoints == k
            });
            row.unwrap().time
        };
        let (multi, single) = (time("tiny"), time("tiny-single"));
        assert_eq!(multi_single.value, multi.median_ms / single.median_ms);
        assert_eq!(multi_single.fastest, multi.min_ms / single.min_ms);
    }
    assert!(ratio("alike-t backbone tract with faer kernels/ort, 40x32").is_none(), "no onnxruntime, no ratio to it");
    assert!(report.ratios.iter().all(|r| r.value.is_finite() && r.fastest.is_finite()), "{:?}", report.ratios);
    // Memory for one case at a time: every round robin ran in groups of one, and says so.
    for title in ["matchers tiny (part 1 of 2)", "matchers tiny (part 2 of 2)", "full graphs tiny", "backbones"] {
        assert!(report.notes.iter().any(|n| n.starts_with(&format!("{title} timed in groups"))), "{:?}", report.notes);
    }
}

/// Graphs run from several threads at once on the process's shared pool give each thread
/// the outputs it gets alone. (A pool thread waiting inside one plan's matmul can take another
/// thread's whole plan as its next job, and that plan's matmul would find tract's thread-local
/// scratch space borrowed: a panic inside rayon, which aborts the test binary.)
#[test]
fn graphs_run_from_several_threads_at_once() {
    let weights = Weights::init(&man::ModelConfig::preset("tiny").unwrap(), 3).unwrap();
    let image = common::image(64, 48, 5);
    let kp = [common::keypoints(30, 64, 48, 6), common::keypoints(25, 64, 48, 7)];
    let full = |kernels: bool| tract_with(&export(&weights, GraphKind::Full, 17, false, 20), kernels);
    let graphs = [full(false).into_full().unwrap(), full(true).into_full().unwrap()];
    let alone: Vec<GraphOutputs> =
        graphs.iter().map(|g| g.match_images([&image, &image], [&kp[0], &kp[1]]).unwrap()).collect();
    std::thread::scope(|scope| {
        for thread in 0..4 {
            let (graph, expected, image, kp) = (&graphs[thread % 2], &alone[thread % 2], &image, &kp);
            scope.spawn(move || {
                for _ in 0..15 {
                    let out = graph.match_images([image, image], [&kp[0], &kp[1]]).unwrap();
                    assert_eq!(out.matches.matches0, expected.matches.matches0, "thread {thread}");
                    assert_eq!(out.matches.scores0, expected.matches.scores0, "thread {thread}");
                }
            });
        }
    });
}

#[test]
fn matcher_and_backbone_graphs_agree_with_eager() {
    let image = common::image(88, 60, 3);
    let kp0 = common::keypoints(40, 88, 60, 5);
    let kp = [kp0.clone(), jittered(&kp0)];
    let weights = matching_weights("tiny", 21, [&image, &image], [&kp[0], &kp[1]], 120.0);
    let eager = Man::from_weights(&weights).unwrap();
    let expected: Vec<f32> =
        eager.backbone(&image_tensor(&image, 1).unwrap()).unwrap().dense.flatten_all().unwrap().to_vec1().unwrap();
    let backbone = tract(&export(&weights, GraphKind::Backbone, 17, false, 1)).into_backbone().unwrap();
    let dense = backbone.dense(&image).unwrap().dense;
    let worst = expected.iter().zip(&dense).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-5, "dense map differs by {worst}");

    let images = [image.clone(), image];
    let (full_matches, _, _) = eager.match_images([&images[0], &images[1]], [&kp[0], &kp[1]], 100).unwrap();
    assert!(full_matches.pairs().len() > 5, "the case must have matches to compare");
    let desc: Vec<Vec<f32>> = (0..2)
        .map(|i| {
            let d = eager.describe(&image_tensor(&images[i], 1).unwrap(), &kp[i]).unwrap();
            d.flatten_all().unwrap().to_vec1().unwrap()
        })
        .collect();
    let describer = tract(&export(&weights, GraphKind::Descriptors, 17, false, 1)).into_descriptors().unwrap();
    for i in 0..2 {
        let worst = common::max_abs_diff(&describer.describe(&images[i], &kp[i]).unwrap(), &desc[i]);
        assert!(worst <= 1e-5, "image {i}: the descriptors graph differs from eager by {worst}");
    }
    assert!(describer.describe(&images[0], &[]).unwrap().is_empty());
    let matcher = tract(&export(&weights, GraphKind::Matcher, 20, false, 100)).into_matcher().unwrap();
    let out = matcher
        .match_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], [images[0].size(), images[1].size()])
        .unwrap();
    assert_eq!(out.matches.matches0, full_matches.matches0);
    assert_eq!(out.matches.matches1, full_matches.matches1);
}

#[test]
fn zero_keypoints_give_empty_results() {
    let weights = common::weights("tiny", 1);
    let model = tract(&export(&weights, GraphKind::Full, 17, true, 3)).into_full().unwrap();
    let (im0, im1) = (common::image(32, 32, 1), common::image(32, 32, 2));
    let some = common::keypoints(5, 32, 32, 3);
    for (kp0, kp1) in [(&[][..], &some[..]), (&some[..], &[][..]), (&[][..], &[][..])] {
        let out = model.match_images([&im0, &im1], [kp0, kp1]).unwrap();
        assert_eq!(out.matches, man::matches::Matches::unmatched(kp0.len(), kp1.len()));
        assert_eq!(out.aux["overlap1"].len(), kp1.len());
    }
}

#[test]
fn bad_graph_requests_and_inputs_are_named() {
    let weights = common::weights("tiny-single", 1);
    let err = |options: ExportOptions| build_graph(&weights, &options).unwrap_err().to_string();
    let mut options = ExportOptions::new(GraphKind::Full);
    options.opset = 16;
    assert!(err(options.clone()).contains("opset 16"));
    options.opset = 17;
    options.sinkhorn_iterations = Some(0);
    assert!(err(options).contains("sinkhorn iterations = 0"));
    let mut options = ExportOptions::new(GraphKind::Backbone);
    options.with_log_assignment = true;
    assert!(err(options).contains("backbone graph"));

    let model = tract(&export(&weights, GraphKind::Full, 17, false, 3)).into_full().unwrap();
    let (im, small) = (common::image(32, 32, 1), common::image(7, 32, 1));
    let kp = common::keypoints(4, 32, 32, 2);
    let nan = vec![[1.0, f32::NAN]];
    let e = model.match_images([&im, &im], [&kp, &nan]).unwrap_err().to_string();
    assert!(e.contains("keypoints1") && e.contains("keypoint 1 has a non-finite"), "{e}");
    let e = model.match_images([&small, &im], [&kp, &kp]).unwrap_err().to_string();
    assert!(e.contains("image0") && e.contains("7x32"), "{e}");
    let e = tract(&export(&weights, GraphKind::Full, 17, false, 3)).into_backbone().err().unwrap().to_string();
    assert!(e.contains("this is a full graph") && e.contains("needs a backbone graph"), "{e}");
    let e = Model::from_bytes(b"not onnx at all", "junk.onnx", &RuntimeOptions::tract(1)).err().unwrap().to_string();
    assert!(e.contains("junk.onnx"), "{e}");
}

/// The shipped (trained) default model on generated scene pairs with harris keypoints: the
/// exported graph reproduces the candle forward, and the trained model's matches are mostly
/// ground-truth positives.
#[test]
fn shipped_model_exports_matches_eager_and_matches_correctly() {
    use man::train::data::{Sample, SampleParams};
    use man::train::scene::{SceneParams, TexturePool};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("model/man-default");
    let weights = man::weights::load_model_dir(&dir).unwrap();
    let params = SampleParams {
        scene: SceneParams { width: 160, height: 120 },
        keypoints: 160,
        random_fraction: 0.25,
        detector: man::vision::detect::Detector::Harris,
        augment: false,
    };
    let textures = TexturePool::new(Vec::new(), 8, 77);
    let eager = Man::from_weights(&weights).unwrap();
    let (mut correct, mut total) = (0, 0);
    for index in 0..6 {
        let sample = Sample::generate(&params, &textures, 4242, index).unwrap();
        let images = [&sample.images[0], &sample.images[1]];
        let keypoints = [sample.keypoints[0].as_slice(), sample.keypoints[1].as_slice()];
        if index == 0 {
            assert_parity(&weights, images, keypoints, weights.config.sinkhorn_iterations);
        }
        let pairs = eager.match_images(images, keypoints, weights.config.sinkhorn_iterations).unwrap().0.pairs();
        let positives = &sample.truth.targets.positives;
        correct += pairs.iter().filter(|(i, j, _)| positives.contains(&(*i, *j))).count();
        total += pairs.len();
    }
    assert!(total >= 6, "the shipped model found only {total} matches in 6 generated pairs");
    assert!(correct * 2 >= total, "only {correct} of {total} matches are ground-truth positives");
}

/// One loaded model serves several threads at once, each getting what it gets alone.
#[test]
fn one_model_matches_from_several_threads_at_once() {
    fn assert_send_sync<T: Send + Sync>(_: &T) {}
    let image = common::image(96, 64, 31);
    type Keypoints = Vec<[f32; 2]>;
    let cases: Vec<(Keypoints, Keypoints)> = (0..4)
        .map(|i| {
            let kp = common::keypoints(40 + 10 * i, 96, 64, 40 + i as u64);
            let twin = jittered(&kp);
            (kp, twin)
        })
        .collect();
    let weights = matching_weights("tiny", 5, [&image, &image], [&cases[0].0, &cases[0].1], 120.0);
    let graph = tract(&export(&weights, GraphKind::Full, 17, false, 50)).into_full().unwrap();
    assert_send_sync(&graph);
    let alone: Vec<_> =
        cases.iter().map(|(a, b)| graph.match_images([&image, &image], [a, b]).unwrap().matches).collect();
    assert!(alone.iter().any(|m| !m.pairs().is_empty()), "the cases must have matches to compare");
    let together: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = cases
            .iter()
            .map(|(a, b)| scope.spawn(|| graph.match_images([&image, &image], [a, b]).unwrap().matches))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(together, alone);
}

/// tract with our faer kernels (`src/runtime/kernels/`) against tract without them, on the
/// same files: the matcher graphs of three presets, the backbones' convolutions and a full
/// graph, at odd sizes (M ≠ N, M = 1, counts and image sides off the SIMD width), to the
/// compiler-core tolerance; and the kernels do run.
#[test]
fn tract_kernels_on_and_off_agree() {
    let close = |on: &GraphOutputs, off: &GraphOutputs, case: &str| {
        let ((shape_a, a), (shape_b, b)) = (on.log_assignment.as_ref().unwrap(), off.log_assignment.as_ref().unwrap());
        assert_eq!(shape_a, shape_b, "{case}");
        let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-4, "{case}: log_assignment differs by {worst}");
        assert_eq!(on.matches.matches0, off.matches.matches0, "{case}");
    };
    for preset in ["tiny", "tiny-single", "superglue-size"] {
        let weights = common::weights(preset, 6);
        let d = weights.config.descriptor_dim;
        let bytes = export(&weights, GraphKind::Matcher, 17, true, 20);
        let [on, off] = [true, false].map(|k| tract_with(&bytes, k).into_matcher().unwrap());
        for (m, n) in [(1, 7), (37, 53), (130, 64)] {
            let kp = [common::keypoints(m, 100, 80, 1), common::keypoints(n, 80, 100, 2)];
            let desc = [common::image(d, m, 3).data, common::image(d, n, 4).data];
            let sizes = [(100.0, 80.0), (80.0, 100.0)];
            let run = |g: &man::runtime::MatcherGraph| {
                g.match_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], sizes).unwrap()
            };
            close(&run(&on), &run(&off), &format!("{preset} matcher ({m}, {n})"));
            let ops = |g: &man::runtime::MatcherGraph, op: &str| -> usize {
                let times = g.profile_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], sizes).unwrap();
                times.iter().filter(|t| t.op == op).count()
            };
            for op in [
                "FaerBatchedMatMul",
                "FaerPointwise",
                "RowBroadcast",
                "SinkhornSweep",
                "ShiftedExp",
                "ColumnArgMax",
                "Dustbins",
            ] {
                assert!(ops(&on, op) > 0, "{preset}: {op} did not run");
                assert_eq!(ops(&off, op), 0, "{preset}: {op} ran though switched off");
            }
            // Every attention fused: one per GNN layer and image.
            let attentions = 2 * weights.layout.gnn.len();
            assert_eq!(ops(&on, "FaerAttention"), attentions, "{preset} ({m}, {n}): attentions fused");
            assert_eq!(ops(&off, "FaerAttention"), 0, "{preset}: fused though switched off");
            // Each attention reads its q, k and v in the stacked projection, where tract copies
            // them out with a Slice apiece.
            let gnn_slices = |g: &man::runtime::MatcherGraph| -> usize {
                let times = g.profile_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], sizes).unwrap();
                times.iter().filter(|t| t.op == "Slice" && t.node.starts_with("gnn")).count()
            };
            assert_eq!((gnn_slices(&on), gnn_slices(&off)), (0, 3 * attentions), "{preset} ({m}, {n}): q, k, v");
        }
    }
    for preset in ["tiny", "superglue-size"] {
        let weights = common::weights(preset, 5);
        let bytes = export(&weights, GraphKind::Backbone, 17, false, 20);
        let [on, off] = [true, false].map(|k| tract_with(&bytes, k).into_backbone().unwrap());
        for (w, h) in [(67, 45), (33, 70)] {
            let image = common::image(w, h, 9);
            let (a, b) = (on.dense(&image).unwrap(), off.dense(&image).unwrap());
            assert_eq!(a.shape, b.shape, "{preset} {w}x{h}");
            let worst = common::max_abs_diff(&a.dense, &b.dense);
            assert!(worst <= 1e-5, "{preset} backbone {w}x{h}: dense maps differ by {worst}");
            let convs = |g: &man::runtime::BackboneGraph, op: &str| {
                g.profile_dense(&image).unwrap().iter().filter(|t| t.op == op).count()
            };
            let man::layout::BackboneLayout::Vgg(layers) = &weights.layout.backbone else { panic!("a VGG preset") };
            let one_by_one = layers.iter().filter(|l| l.conv.kernel == 1).count();
            // 3×3 convolutions by Winograd's F(4×4, 3×3) where c_in · c_out / (c_in + c_out)
            // ≥ 10 (16 → 32 and up), the others directly.
            let by_winograd = |l: &man::layout::VggLayer| {
                let (i, o) = (l.conv.inp, l.conv.out);
                l.conv.kernel == 3 && i * o >= 10 * (i + o)
            };
            let winograd = layers.iter().filter(|l| by_winograd(l)).count();
            // Two direct ones in a row (no pool between) as one pair, taken from the first on.
            let direct = |l: &man::layout::VggLayer| l.conv.kernel > 1 && !by_winograd(l);
            let (mut pairs, mut i) = (0, 0);
            while i + 1 < layers.len() {
                let pair = direct(&layers[i]) && !layers[i].pool_after && direct(&layers[i + 1]);
                pairs += pair as usize;
                i += if pair { 2 } else { 1 };
            }
            for (op, count) in [
                ("DirectConv2d", layers.len() - one_by_one - winograd - 2 * pairs),
                ("DirectConv2dPair", pairs),
                ("WinogradConv2d", winograd),
                ("FaerPointwise", one_by_one),
            ] {
                assert_eq!(convs(&on, op), count, "{preset}: every convolution ours ({op})");
                assert_eq!(convs(&off, op), 0, "{preset}: kernels ran though switched off");
            }
            if preset == "superglue-size" {
                assert!(winograd > 0, "VGG's 64- and 128-channel convolutions by Winograd");
            } else {
                assert!(pairs > 0, "tiny's conv1a and conv1b (16 channels) as a pair");
            }
            assert!(convs(&on, "MaxPool2d") > 0, "{preset}: the pools are ours");
            assert_eq!(convs(&off, "MaxPool2d"), 0, "{preset}: pools ran though switched off");
        }
    }
    let weights = common::weights("tiny", 7);
    let bytes = export(&weights, GraphKind::Full, 17, true, 20);
    let [on, off] = [true, false].map(|k| tract_with(&bytes, k).into_full().unwrap());
    let images = [common::image(67, 45, 1), common::image(45, 67, 2)];
    let kp = [common::keypoints(33, 67, 45, 3), common::keypoints(17, 45, 67, 4)];
    let run = |g: &man::runtime::FullGraph| g.match_images([&images[0], &images[1]], [&kp[0], &kp[1]]).unwrap();
    close(&run(&on), &run(&off), "tiny full (33, 17)");
    // Planned per image size, the full graph is decluttered with concrete shapes, which
    // squeezes the Sinkhorn's vectors to [A, C]: its products still go to the sweeps.
    let ops = |g: &man::runtime::FullGraph, op: &str| {
        let times = g.profile_images([&images[0], &images[1]], [&kp[0], &kp[1]]).unwrap();
        times.iter().filter(|t| t.op == op).count()
    };
    // 20 iterations, one block: every iteration after the block start's in one sweep, which
    // leaves the Sinkhorn three Recips (the block start's a and b, the last b).
    assert_eq!(ops(&on, "SinkhornSweep"), 1, "tiny full graph: the block's iterations in one sweep");
    let times = on.profile_images([&images[0], &images[1]], [&kp[0], &kp[1]]).unwrap();
    let recips = times.iter().filter(|t| t.op == "Recip" && t.node.starts_with("sinkhorn")).count();
    assert_eq!(recips, 3, "tiny full graph: every iteration after the block start's swept");
    assert_eq!(ops(&off, "SinkhornSweep"), 0, "tiny full graph: swept though switched off");
}
