//! tract against onnxruntime on the same exported files: full, matcher, backbone and
//! descriptors graphs, single and multi arm, several keypoint counts and image sizes.
#![cfg(feature = "ort")]

mod common;

use man::graph::sinkhorn::SinkhornForm;
use man::graph::{build_graph, encode, ExportOptions, GraphKind};
use man::runtime::{FullGraph, GraphOutputs, MatcherGraph, Model, RuntimeKind, RuntimeOptions};
use man::Weights;

fn both(weights: &Weights, graph: GraphKind, iterations: usize) -> [Model; 2] {
    both_form(weights, graph, iterations, ExportOptions::new(graph).sinkhorn_form)
}

fn both_form(weights: &Weights, graph: GraphKind, iterations: usize, sinkhorn_form: SinkhornForm) -> [Model; 2] {
    both_in(weights, graph, iterations, sinkhorn_form, RuntimeOptions::tract(2))
}

/// The graph in tract as `tract` says and in onnxruntime.
fn both_in(
    weights: &Weights,
    graph: GraphKind,
    iterations: usize,
    sinkhorn_form: SinkhornForm,
    tract: RuntimeOptions,
) -> [Model; 2] {
    let options = ExportOptions {
        sinkhorn_form,
        graph,
        opset: 17,
        sinkhorn_iterations: Some(iterations),
        with_log_assignment: matches!(graph, GraphKind::Full | GraphKind::Matcher),
        with_aux: false,
    };
    let bytes = encode(&build_graph(weights, &options).unwrap());
    [tract, RuntimeOptions::new(RuntimeKind::Ort, 2)].map(|r| Model::from_bytes(&bytes, "parity graph", &r).unwrap())
}

fn assert_same(tract: &GraphOutputs, ort: &GraphOutputs, case: &str) {
    let (shape_t, la_t) = tract.log_assignment.as_ref().unwrap();
    let (shape_o, la_o) = ort.log_assignment.as_ref().unwrap();
    assert_eq!(shape_t, shape_o, "{case}");
    let worst = la_t.iter().zip(la_o).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-4, "{case}: log_assignment differs by {worst}");
    assert_eq!(tract.matches.matches0, ort.matches.matches0, "{case}");
    assert_eq!(tract.matches.matches1, ort.matches.matches1, "{case}");
    let worst =
        tract.matches.scores0.iter().zip(&ort.matches.scores0).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-5, "{case}: scores differ by {worst}");
}

#[test]
fn full_graph_agrees_across_runtimes() {
    let forms = [SinkhornForm::Log, SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK }];
    for (preset, form) in ["tiny", "tiny-single"].into_iter().flat_map(|p| forms.map(|f| (p, f))) {
        let weights = common::weights(preset, 4);
        let [tract, ort] = both_form(&weights, GraphKind::Full, 20, form).map(|m| m.into_full().unwrap());
        for (case, (m, n, w0, h0, w1, h1)) in
            [(1, 1, 32, 32, 32, 32), (7, 300, 96, 64, 72, 120), (300, 7, 64, 96, 120, 72), (400, 350, 128, 96, 96, 128)]
                .into_iter()
                .enumerate()
        {
            let seed = 10 * case as u64;
            let images = [common::image(w0, h0, seed), common::image(w1, h1, seed + 1)];
            let kp = [common::keypoints(m, w0, h0, seed + 2), common::keypoints(n, w1, h1, seed + 3)];
            let run = |model: &FullGraph| model.match_images([&images[0], &images[1]], [&kp[0], &kp[1]]).unwrap();
            assert_same(&run(&tract), &run(&ort), &format!("{preset} {form:?} full ({m}, {n})"));
        }
    }
}

#[test]
fn matcher_backbone_and_descriptors_graphs_agree_across_runtimes() {
    for preset in ["tiny", "tiny-single"] {
        let weights = common::weights(preset, 5);
        let d = weights.config.descriptor_dim;
        let [tract, ort] = both(&weights, GraphKind::Matcher, 50).map(|m| m.into_matcher().unwrap());
        for (m, n) in [(1, 5), (128, 200), (512, 512)] {
            let kp = [common::keypoints(m, 100, 80, 1), common::keypoints(n, 80, 100, 2)];
            let desc: Vec<Vec<f32>> = (0..2)
                .map(|i| {
                    let count = kp[i].len();
                    common::image(d, count, 3 + i as u64).data
                })
                .collect();
            let sizes = [(100.0, 80.0), (80.0, 100.0)];
            let run =
                |model: &MatcherGraph| model.match_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], sizes).unwrap();
            assert_same(&run(&tract), &run(&ort), &format!("{preset} matcher ({m}, {n})"));
        }
        let [tract, ort] = both(&weights, GraphKind::Backbone, 1).map(|m| m.into_backbone().unwrap());
        for (w, h) in [(8, 8), (123, 77), (320, 240)] {
            let image = common::image(w, h, 9);
            let (shape_t, dense_t) = tract.dense(&image).map(|m| (m.shape, m.dense)).unwrap();
            let (shape_o, dense_o) = ort.dense(&image).map(|m| (m.shape, m.dense)).unwrap();
            assert_eq!(shape_t, shape_o);
            let worst = dense_t.iter().zip(&dense_o).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst <= 1e-5, "{preset} backbone {w}x{h}: dense differs by {worst}");
        }
        let [tract, ort] = both(&weights, GraphKind::Descriptors, 1).map(|m| m.into_descriptors().unwrap());
        for (k, w, h) in [(1, 8, 8), (33, 123, 77), (600, 320, 240)] {
            let (image, kp) = (common::image(w, h, 9), common::keypoints(k, w, h, 10));
            let worst =
                common::max_abs_diff(&tract.describe(&image, &kp).unwrap(), &ort.describe(&image, &kp).unwrap());
            assert!(worst <= 1e-5, "{preset} descriptors {k} at {w}x{h}: differ by {worst}");
        }
    }
}

#[test]
fn a_missing_onnxruntime_library_says_how_to_install_it() {
    // The environment is per process, so probe the message in a child process.
    if std::env::var_os("MAN_ORT_PROBE").is_some() {
        let weights = common::weights("tiny", 1);
        let bytes = encode(&build_graph(&weights, &ExportOptions::new(GraphKind::Backbone)).unwrap());
        let err = Model::from_bytes(&bytes, "probe", &RuntimeOptions::new(RuntimeKind::Ort, 1))
            .err()
            .expect("no library")
            .to_string();
        println!("PROBE {err}");
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args(["a_missing_onnxruntime_library_says_how_to_install_it", "--exact", "--nocapture"])
        .env("MAN_ORT_PROBE", "1")
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("PROBE") && text.contains("pip install onnxruntime"), "{text}");
}

/// The superglue-size matcher, where tract's attention runs on our faer kernels, against
/// onnxruntime at odd sizes.
#[test]
fn superglue_size_matcher_with_tract_kernels_agrees_with_onnxruntime() {
    let weights = common::weights("superglue-size", 8);
    let d = weights.config.descriptor_dim;
    // Our kernels whatever MAN_TRACT_KERNELS says.
    let kernels = RuntimeOptions::tract(2).with_tract_kernels(true);
    let form = ExportOptions::new(GraphKind::Matcher).sinkhorn_form;
    let [tract, ort] = both_in(&weights, GraphKind::Matcher, 20, form, kernels).map(|m| m.into_matcher().unwrap());
    for (m, n) in [(1, 7), (37, 53), (130, 64)] {
        let kp = [common::keypoints(m, 100, 80, 1), common::keypoints(n, 80, 100, 2)];
        let desc = [common::image(d, m, 3).data, common::image(d, n, 4).data];
        let sizes = [(100.0, 80.0), (80.0, 100.0)];
        let run =
            |model: &MatcherGraph| model.match_descriptors([&kp[0], &kp[1]], [&desc[0], &desc[1]], sizes).unwrap();
        assert_same(&run(&tract), &run(&ort), &format!("superglue-size matcher ({m}, {n})"));
    }
}
