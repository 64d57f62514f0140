//! Assembles the three graphs of design §4 (full, matcher, backbone) from the components, in
//! the order of design §3.

use tract_onnx::pb;

use super::builder::{Dim, Elem, GraphBuilder, Value, DEFAULT_OPSET};
use super::sinkhorn::SinkhornForm;
use super::{arms, aux, backbone, gnn, kenc, matcher, sinkhorn};
use crate::choice::{named_choices, Choice};
use crate::config::ArmMode;
use crate::error::{Error, Result};
use crate::layout::{io, ArmFeatures};
use crate::weights::{Weights, CONFIG_KEY};

/// Which graph of design §4 to emit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GraphKind {
    /// Images and keypoints in, matches out.
    Full,
    /// Keypoints and descriptors in, matches out.
    Matcher,
    /// Image in, dense descriptor map out.
    Backbone,
    /// Image and keypoints in, γ's descriptors there out: what the nearest-neighbour
    /// baselines, feature extraction and the frozen-γ pool need, without the dense map
    /// (for `alike`, whose full-resolution head is most of its cost, much cheaper).
    Descriptors,
    /// The matcher graph with the signature of COLMAP 4's ONNX matcher slot (LightGlue's):
    /// `kpts0`, `kpts1` [1, N, 2], `desc0`, `desc1` [1, N, D], `image_size0`, `image_size1`
    /// [1, 2] in, `matches0` [M] and `mscores0` [M] out.
    Colmap,
}

named_choices!(GraphKind, "graph kind", {
    Full => "full", Matcher => "matcher", Backbone => "backbone", Descriptors => "descriptors", Colmap => "colmap"
});

#[derive(Clone, Debug)]
pub struct ExportOptions {
    pub graph: GraphKind,
    pub opset: i64,
    /// Overrides the config's Sinkhorn iteration count.
    pub sinkhorn_iterations: Option<usize>,
    pub with_log_assignment: bool,
    pub with_aux: bool,
    pub sinkhorn_form: SinkhornForm,
}

impl ExportOptions {
    pub fn new(graph: GraphKind) -> Self {
        Self {
            graph,
            opset: DEFAULT_OPSET,
            sinkhorn_iterations: None,
            with_log_assignment: false,
            with_aux: false,
            sinkhorn_form: SinkhornForm::Scaling { block: SinkhornForm::DEFAULT_BLOCK },
        }
    }
}

/// Metadata keys besides the config.
pub const GRAPH_KEY: &str = "man.graph";
pub const ITERATIONS_KEY: &str = "man.sinkhorn_iterations";
pub const FORM_KEY: &str = "man.sinkhorn_form";

/// Builds the ONNX model of `options.graph` for these weights.
pub fn build_graph(weights: &Weights, options: &ExportOptions) -> Result<pb::ModelProto> {
    let config = &weights.config;
    let iterations = options.sinkhorn_iterations.unwrap_or(config.sinkhorn_iterations);
    if !(1..=crate::limits::MAX_SINKHORN_ITERATIONS).contains(&iterations) {
        return Err(Error::Argument(format!(
            "sinkhorn iterations = {iterations} must be in 1..={} (the graph unrolls every iteration)",
            crate::limits::MAX_SINKHORN_ITERATIONS
        )));
    }
    let extra_outputs = matches!(options.graph, GraphKind::Full | GraphKind::Matcher);
    if !extra_outputs && (options.with_aux || options.with_log_assignment) {
        return Err(Error::graph(
            "",
            format!("the {} graph has no log_assignment or auxiliary outputs", options.graph.name()),
        ));
    }
    if options.with_aux && weights.layout.aux.is_empty() {
        return Err(Error::graph("--with-aux", "this model has no auxiliary heads"));
    }
    let mut g = GraphBuilder::new(weights, options.opset)?;
    let d = config.descriptor_dim as i64;
    let backbone_layout = &weights.layout.backbone;
    let channels = backbone_layout.input_channels() as i64;
    let stride = backbone_layout.stride();
    let image_dims = |h, w| [Dim::Fixed(1), Dim::Fixed(channels), Dim::Named(h), Dim::Named(w)];
    let keypoint_doc = "keypoint coordinates (x, y) in pixels, (0, 0) the centre of the top-left pixel";
    let image_doc = if channels == 1 { "grayscale image in [0, 1]" } else { "RGB image in [0, 1]" };
    let min_side = stride.max(1);
    let doc = match options.graph {
        GraphKind::Backbone => {
            let image = g.input(io::IMAGE, Elem::F32, &image_dims("H", "W"), image_doc);
            let out = backbone::backbone(&mut g, &image);
            let dims = [Dim::Fixed(1), Dim::Fixed(d), Dim::Named("Hs"), Dim::Named("Ws")];
            g.output(&out.dense, io::DENSE, Elem::F32, &dims, "dense descriptors, L2-normalised per pixel");
            if let Some(score) = &out.score {
                let dims = [Dim::Fixed(1), Dim::Fixed(1), Dim::Named("H"), Dim::Named("W")];
                g.output(score, io::SCORE, Elem::F32, &dims, "keypoint score map in [0, 1]");
            }
            format!(
                "MAN backbone graph: image [1, {channels}, H, W] -> dense [1, D, H/{stride}, W/{stride}]{}. \
                 Needs H, W >= {min_side}.",
                if out.score.is_some() { " and score [1, 1, H, W]" } else { "" }
            )
        }
        GraphKind::Descriptors => {
            let image = g.input(io::IMAGE, Elem::F32, &image_dims("H", "W"), image_doc);
            let keypoints = keypoints_input(&mut g, io::KEYPOINT_SET, "K", keypoint_doc);
            let descriptors = backbone::descriptors_at(&mut g, &image, &keypoints);
            let descriptors = g.unsqueeze(&descriptors, &[0]);
            let dims = [Dim::Fixed(1), Dim::Named("K"), Dim::Fixed(d)];
            let out_doc = "descriptors at the keypoints, sampled from the dense map, L2-normalised";
            g.output(&descriptors, io::DESCRIPTOR_SET, Elem::F32, &dims, out_doc);
            format!(
                "MAN descriptors graph: image [1, {channels}, H, W] and keypoints [1, K, 2] -> \
                 descriptors [1, K, D]. Needs K >= 1 and H, W >= {min_side}."
            )
        }
        GraphKind::Full => {
            let image0 = g.input(io::IMAGES[0], Elem::F32, &image_dims("H0", "W0"), image_doc);
            let image1 = g.input(io::IMAGES[1], Elem::F32, &image_dims("H1", "W1"), image_doc);
            let kp0 = keypoints_input(&mut g, io::KEYPOINTS[0], "M", keypoint_doc);
            let kp1 = keypoints_input(&mut g, io::KEYPOINTS[1], "N", keypoint_doc);
            let sides = [(&image0, &kp0), (&image1, &kp1)].map(|(image, kp)| {
                let descriptors = backbone::descriptors_at(&mut g, image, kp);
                (descriptors, image_size(&mut g, image))
            });
            let [(desc0, size0), (desc1, size1)] = sides;
            let sides = Sides { keypoints: [kp0, kp1], descriptors: [desc0, desc1], sizes: [size0, size1] };
            matcher_core(&mut g, &sides, iterations, options);
            format!(
                "MAN full graph ({iterations} Sinkhorn iterations): images and keypoints in, \
                 matches out. Needs M >= 1 and N >= 1 keypoints (ArgMax over an empty axis fails \
                 in ONNX runtimes; the man runtime answers M = 0 or N = 0 itself) and images of \
                 at least {min_side}x{min_side} pixels."
            )
        }
        GraphKind::Matcher => {
            let names =
                MatcherInputs { keypoints: io::KEYPOINTS, descriptors: io::DESCRIPTORS, sizes: io::IMAGE_SIZES };
            let sides = matcher_inputs(&mut g, &names, keypoint_doc);
            matcher_core(&mut g, &sides, iterations, options);
            format!(
                "MAN matcher graph ({iterations} Sinkhorn iterations): keypoints and descriptors \
                 in, matches out. Needs M >= 1 and N >= 1 keypoints (ArgMax over an empty axis \
                 fails in ONNX runtimes; the man runtime answers M = 0 or N = 0 itself)."
            )
        }
        GraphKind::Colmap => {
            use io::colmap;
            let names = MatcherInputs {
                keypoints: colmap::KEYPOINTS,
                descriptors: colmap::DESCRIPTORS,
                sizes: colmap::IMAGE_SIZES,
            };
            let sides = matcher_inputs(&mut g, &names, keypoint_doc);
            let matches = match_values(&mut g, &sides, iterations, options);
            let m = [Dim::Named("M")];
            let matches0 = g.reshape(&matches.matches.matches0, &[-1]);
            let scores0 = g.reshape(&matches.matches.scores0, &[-1]);
            g.output(&matches0, colmap::MATCHES, Elem::I64, &m, "index of the match in image 1, -1 if unmatched");
            g.output(
                &scores0,
                colmap::SCORES,
                Elem::F32,
                &m,
                "match confidence (minimum over the arms), 0 if unmatched",
            );
            format!(
                "MAN matcher graph ({iterations} Sinkhorn iterations) for COLMAP 4's ONNX matcher slot \
                 (--FeatureMatching.type ALIKED_LIGHTGLUE --AlikedMatching.lightglue_model_path FILE): \
                 kpts [1, K, 2] with (0, 0) the centre of the top-left pixel, desc [1, K, D], \
                 image_size [1, 2] as (W, H) in; matches0 [M] (-1 for none) and mscores0 [M] out. \
                 Needs M >= 1 and N >= 1 keypoints."
            )
        }
    };
    let metadata = vec![
        (CONFIG_KEY.to_string(), serde_json::to_string(config).expect("serialisable")),
        (GRAPH_KEY.to_string(), options.graph.name().to_string()),
        (ITERATIONS_KEY.to_string(), iterations.to_string()),
        (FORM_KEY.to_string(), serde_json::to_string(&options.sinkhorn_form).expect("serialisable")),
    ];
    Ok(g.finish(&format!("man_{}", options.graph.name()), &doc, metadata))
}

/// A keypoints input [1, K, 2], returned as [K, 2].
fn keypoints_input(g: &mut GraphBuilder, name: &str, count: &'static str, doc: &str) -> Value {
    let kp = g.input(name, Elem::F32, &[Dim::Fixed(1), Dim::Named(count), Dim::Fixed(2)], doc);
    g.reshape(&kp, &[-1, 2])
}

/// (W, H) of an image [1, C, H, W], as [1, 2].
fn image_size(g: &mut GraphBuilder, image: &Value) -> Value {
    let dims = g.shape_f32(image);
    let wh = g.const_i64(&[3, 2]);
    let wh = g.gather(&dims, &wh, 0);
    g.reshape(&wh, &[1, 2])
}

/// The input names of a matcher graph.
struct MatcherInputs {
    keypoints: [&'static str; 2],
    descriptors: [&'static str; 2],
    sizes: [&'static str; 2],
}

/// What the matcher reads of each image: keypoints [K, 2], descriptors [K, D], (W, H) [1, 2].
struct Sides {
    keypoints: [Value; 2],
    descriptors: [Value; 2],
    sizes: [Value; 2],
}

/// A matcher graph's inputs, declared in their order: the keypoints, descriptors and image
/// sizes of both images.
fn matcher_inputs(g: &mut GraphBuilder, names: &MatcherInputs, keypoint_doc: &str) -> Sides {
    let d = g.weights().config.descriptor_dim as i64;
    let kp0 = keypoints_input(g, names.keypoints[0], "M", keypoint_doc);
    let kp1 = keypoints_input(g, names.keypoints[1], "N", keypoint_doc);
    let desc_doc = "descriptors sampled from the backbone's dense map, L2-normalised";
    let desc_dims = |k| [Dim::Fixed(1), Dim::Named(k), Dim::Fixed(d)];
    let desc0 = g.input(names.descriptors[0], Elem::F32, &desc_dims("M"), desc_doc);
    let desc1 = g.input(names.descriptors[1], Elem::F32, &desc_dims("N"), desc_doc);
    let size_dims = [Dim::Fixed(1), Dim::Fixed(2)];
    let size0 = g.input(names.sizes[0], Elem::F32, &size_dims, "(W, H) of image 0");
    let size1 = g.input(names.sizes[1], Elem::F32, &size_dims, "(W, H) of image 1");
    let descriptors = [g.reshape(&desc0, &[-1, d]), g.reshape(&desc1, &[-1, d])];
    Sides { keypoints: [kp0, kp1], descriptors, sizes: [size0, size1] }
}

/// What the matcher computes that its outputs are made of.
struct MatchValues {
    matches: matcher::Matches,
    transport: sinkhorn::Transport,
    potentials: sinkhorn::Potentials,
    features: ArmFeatures<Value>,
}

/// Everything after the descriptors: kenc, GNN, final_proj, arms, Sinkhorn, matches.
fn match_values(g: &mut GraphBuilder, sides: &Sides, iterations: usize, options: &ExportOptions) -> MatchValues {
    let config = &g.weights().config;
    let [x0, x1] = [0, 1].map(|i| {
        let pn = kenc::normalize_keypoints(g, &sides.keypoints[i], &sides.sizes[i]);
        let encoded = kenc::keypoint_encoder(g, &pn);
        g.add(&sides.descriptors[i], &encoded)
    });
    let (f0, f1) = gnn::gnn(g, &x0, &x1);
    let f0 = arms::final_proj(g, &f0);
    let f1 = arms::final_proj(g, &f1);
    let features = arms::arms(g, &f0, &f1);
    let scores = arms::score_matrices(g, &features);
    let transport = sinkhorn::add_dustbins(g, &scores);
    let potentials = sinkhorn::sinkhorn(g, &transport, iterations, options.sinkhorn_form);
    let inner = sinkhorn::inner_log_assignment(g, &transport, &potentials);
    let per_arm = matcher::mutual_matches(g, &inner);
    let matches = match config.arms {
        ArmMode::Single => per_arm,
        ArmMode::Multi => matcher::intersect(g, &per_arm),
    };
    MatchValues { matches, transport, potentials, features }
}

/// The matcher and the outputs of design §4: matches and scores of both images, and the log
/// assignment and auxiliary heads when asked.
fn matcher_core(g: &mut GraphBuilder, sides: &Sides, iterations: usize, options: &ExportOptions) {
    let MatchValues { matches, transport, potentials, features } = match_values(g, sides, iterations, options);
    let m = |count| [Dim::Fixed(1), Dim::Named(count)];
    let index_doc = "index of the match in the other image, -1 if unmatched";
    let score_doc = "match confidence (minimum over the arms), 0 if unmatched";
    g.output(&matches.matches0, io::MATCHES[0], Elem::I64, &m("M"), index_doc);
    g.output(&matches.matches1, io::MATCHES[1], Elem::I64, &m("N"), index_doc);
    g.output(&matches.scores0, io::MATCHING_SCORES[0], Elem::F32, &m("M"), score_doc);
    g.output(&matches.scores1, io::MATCHING_SCORES[1], Elem::F32, &m("N"), score_doc);
    if options.with_log_assignment {
        let log_assignment = sinkhorn::log_assignment(g, &transport, &potentials);
        let p = g.unsqueeze(&log_assignment, &[0]);
        let arms = Dim::Fixed(g.layout().arms.len() as i64);
        let dims = [Dim::Fixed(1), arms, Dim::Named("M+1"), Dim::Named("N+1")];
        let doc = "log assignment per arm (match, alpha, beta), dustbins last";
        g.output(&p, io::LOG_ASSIGNMENT, Elem::F32, &dims, doc);
    }
    if options.with_aux {
        for (name, value) in aux::aux_heads(g, &features) {
            let count = if name.ends_with('0') { "M" } else { "N" };
            g.output(&value, name, Elem::F32, &m(count), "auxiliary head probability");
        }
    }
}

/// Serialises a model to ONNX bytes.
pub fn encode(model: &pb::ModelProto) -> Vec<u8> {
    prost::Message::encode_to_vec(model)
}
