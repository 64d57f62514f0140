//! The structure of the model, derived once from a `ModelConfig`: every layer with its
//! parameter name, widths and wiring (SPEC §3, §5), and the graphs' input and output names
//! (SPEC §4). The weights table, the graph builder, the eager model and the FLOP counter all
//! read this; the numerics are written twice (graph/, eager/), the structure only here.

use crate::config::{ArmMode, BackboneKind, LayerKind, ModelConfig};

/// Input and output names of the graphs (SPEC §4); `[image 0, image 1]` where there are two.
pub mod io {
    pub const IMAGE: &str = "image";
    pub const IMAGES: [&str; 2] = ["image0", "image1"];
    pub const KEYPOINTS: [&str; 2] = ["keypoints0", "keypoints1"];
    pub const DESCRIPTORS: [&str; 2] = ["descriptors0", "descriptors1"];
    pub const IMAGE_SIZES: [&str; 2] = ["image_size0", "image_size1"];
    /// The descriptors graph's keypoints in and descriptors out (one image).
    pub const KEYPOINT_SET: &str = "keypoints";
    pub const DESCRIPTOR_SET: &str = "descriptors";
    pub const DENSE: &str = "dense";
    /// The keypoint score map of backbones that have one (`alike`).
    pub const SCORE: &str = "score";
    pub const MATCHES: [&str; 2] = ["matches0", "matches1"];
    pub const MATCHING_SCORES: [&str; 2] = ["matching_scores0", "matching_scores1"];
    pub const LOG_ASSIGNMENT: &str = "log_assignment";
}

/// A 2D convolution, stride 1, "same" zero padding (kernel / 2).
#[derive(Clone, Debug, PartialEq)]
pub struct Conv {
    /// Parameter prefix: `<name>.weight` [out, in, k, k] and, with `bias`, `<name>.bias` [out].
    pub name: String,
    pub inp: usize,
    pub out: usize,
    pub kernel: usize,
    pub bias: bool,
    /// ReLU after the convolution.
    pub relu: bool,
}

/// A stack of Linear layers `<name>.0 …`, ReLU between them and none after the last.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub name: String,
    /// Widths [in, hidden…, out]; layer i maps dims[i] → dims[i + 1].
    pub dims: Vec<usize>,
}

impl Mlp {
    fn new(name: impl Into<String>, dims: Vec<usize>) -> Self {
        Self { name: name.into(), dims }
    }

    pub fn depth(&self) -> usize {
        self.dims.len() - 1
    }

    /// (parameter prefix, in, out) of each layer.
    pub fn layers(&self) -> impl Iterator<Item = (String, usize, usize)> + '_ {
        self.dims.windows(2).enumerate().map(|(i, w)| (format!("{}.{i}", self.name), w[0], w[1]))
    }
}

/// γ, the dense description network.
#[derive(Clone, Debug, PartialEq)]
pub enum BackboneLayout {
    /// SuperPoint-style: convolutions in sequence, 2×2 max-pools between stages.
    Vgg(Vec<VggLayer>),
    /// ALIKE's ALNet (SPEC §3a).
    Alike(Box<AlikeLayout>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct VggLayer {
    pub conv: Conv,
    /// A 2×2 max-pool, stride 2, floor rounding, after this layer.
    pub pool_after: bool,
}

/// SPEC §3a: block1, three residual blocks behind max-pools, four 1×1 aggregation convs
/// upsampled to full resolution and concatenated, then the head.
#[derive(Clone, Debug, PartialEq)]
pub struct AlikeLayout {
    pub block1: [Conv; 2],
    pub blocks: [ResidualBlock; 3],
    /// One per block output (block1 … block4), in concatenation order.
    pub aggregation: [Aggregation; 4],
    /// `convhead1` (alike-l only) and `convhead2` (dim → dim + 1: the dense map and the score).
    pub head: Vec<Conv>,
    /// The image is zero-padded at the bottom and right to multiples of this.
    pub pad_multiple: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ResidualBlock {
    /// Max-pool (kernel = stride) applied to the block's input.
    pub pool: usize,
    pub conv1: Conv,
    /// No ReLU of its own: the ReLU follows the sum with the downsample branch.
    pub conv2: Conv,
    pub downsample: Conv,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Aggregation {
    pub conv: Conv,
    /// Bilinear (align_corners) upsampling factor back to the padded full resolution.
    pub upsample: usize,
}

impl BackboneLayout {
    pub fn new(config: &ModelConfig) -> Self {
        let b = &config.backbone;
        let d = config.descriptor_dim;
        let conv = |name: &str, inp, out, kernel, relu| Conv {
            name: format!("backbone.{name}"),
            inp,
            out,
            kernel,
            bias: true,
            relu,
        };
        match b.kind {
            BackboneKind::Vgg => {
                let [c1, c2, c3, c4] = b.widths;
                let h = b.head_width;
                let layer = |name, inp, out, kernel, relu, pool_after| VggLayer {
                    conv: conv(name, inp, out, kernel, relu),
                    pool_after,
                };
                BackboneLayout::Vgg(vec![
                    layer("conv1a", 1, c1, 3, true, false),
                    layer("conv1b", c1, c1, 3, true, true),
                    layer("conv2a", c1, c2, 3, true, false),
                    layer("conv2b", c2, c2, 3, true, true),
                    layer("conv3a", c2, c3, 3, true, false),
                    layer("conv3b", c3, c3, 3, true, true),
                    layer("conv4a", c3, c4, 3, true, false),
                    layer("conv4b", c4, c4, 3, true, false),
                    layer("convDa", c4, h, 3, true, false),
                    layer("convDb", h, d, 1, false, false),
                ])
            }
            BackboneKind::Alike => {
                let c = b.widths;
                let no_bias = |name: &str, inp, out, relu| Conv { bias: false, ..conv(name, inp, out, 1, relu) };
                let block = |k: usize, pool| {
                    let (inp, out) = (c[k - 2], c[k - 1]);
                    ResidualBlock {
                        pool,
                        conv1: conv(&format!("block{k}.conv1"), inp, out, 3, true),
                        conv2: conv(&format!("block{k}.conv2"), out, out, 3, false),
                        downsample: conv(&format!("block{k}.downsample"), inp, out, 1, false),
                    }
                };
                let aggregation = |k: usize, upsample| Aggregation {
                    conv: no_bias(&format!("conv{k}"), c[k - 1], d / 4, true),
                    upsample,
                };
                let mut head = Vec::new();
                if b.head_width > 0 {
                    head.push(no_bias("convhead1", d, b.head_width, true));
                }
                head.push(no_bias("convhead2", if b.head_width > 0 { b.head_width } else { d }, d + 1, false));
                BackboneLayout::Alike(Box::new(AlikeLayout {
                    block1: [conv("block1.conv1", 3, c[0], 3, true), conv("block1.conv2", c[0], c[0], 3, true)],
                    blocks: [block(2, 2), block(3, 4), block(4, 4)],
                    aggregation: [aggregation(1, 1), aggregation(2, 2), aggregation(3, 8), aggregation(4, 32)],
                    head,
                    pad_multiple: 32,
                }))
            }
        }
    }

    /// Every convolution with the factor by which its input is smaller than the (padded)
    /// image, in parameter order.
    pub fn convs(&self) -> Vec<(&Conv, usize)> {
        match self {
            BackboneLayout::Vgg(layers) => {
                let mut scale = 1;
                let mut out = Vec::new();
                for layer in layers {
                    out.push((&layer.conv, scale));
                    if layer.pool_after {
                        scale *= 2;
                    }
                }
                out
            }
            BackboneLayout::Alike(a) => {
                let mut out: Vec<(&Conv, usize)> = a.block1.iter().map(|c| (c, 1)).collect();
                let mut scale = 1;
                for block in &a.blocks {
                    scale *= block.pool;
                    out.extend([(&block.conv1, scale), (&block.conv2, scale), (&block.downsample, scale)]);
                }
                out.extend(a.aggregation.iter().map(|agg| (&agg.conv, agg.upsample)));
                out.extend(a.head.iter().map(|c| (c, 1)));
                out
            }
        }
    }

    /// Image channels: grayscale for `vgg`, RGB for `alike`.
    pub fn input_channels(&self) -> usize {
        match self {
            BackboneLayout::Vgg(_) => 1,
            BackboneLayout::Alike(_) => 3,
        }
    }

    /// Output stride of the dense map.
    pub fn stride(&self) -> usize {
        match self {
            BackboneLayout::Vgg(layers) => 1 << layers.iter().filter(|l| l.pool_after).count(),
            BackboneLayout::Alike(_) => 1,
        }
    }

    /// Whether the backbone also gives a keypoint score map (graph output `score`).
    pub fn has_score(&self) -> bool {
        matches!(self, BackboneLayout::Alike(_))
    }
}

/// One attentional GNN layer: `q`, `k`, `v`, `merge` (D → D) and the update MLP.
#[derive(Clone, Debug, PartialEq)]
pub struct GnnLayer {
    pub name: String,
    pub kind: LayerKind,
    pub mlp: Mlp,
}

impl GnnLayer {
    pub const PROJECTIONS: [&'static str; 4] = ["q", "k", "v", "merge"];

    /// Parameter prefix of one of `PROJECTIONS`.
    pub fn projection(&self, which: &str) -> String {
        format!("{}.{which}", self.name)
    }
}

/// The per-keypoint features the arms give: `matched` = arm.match(f) (f itself where
/// arm.match is the identity), and for multi-arm models `own` and `cross` (SPEC §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feature {
    Matched,
    Own,
    Cross,
}

impl Feature {
    /// The arm MLP that gives this feature.
    pub fn arm_mlp(self) -> &'static str {
        match self {
            Feature::Matched => "arm.match",
            Feature::Own => "arm.own",
            Feature::Cross => "arm.cross",
        }
    }
}

/// The arm features of both images, `[image 0, image 1]` each; graph values or tensors.
pub struct ArmFeatures<T> {
    pub matched: [T; 2],
    pub own: Option<[T; 2]>,
    pub cross: Option<[T; 2]>,
}

impl<T> ArmFeatures<T> {
    /// The feature of one image; `None` only when a single-arm model is asked for own/cross.
    pub fn get(&self, feature: Feature, image: usize) -> Option<&T> {
        match feature {
            Feature::Matched => Some(&self.matched[image]),
            Feature::Own => self.own.as_ref().map(|f| &f[image]),
            Feature::Cross => self.cross.as_ref().map(|f| &f[image]),
        }
    }

    /// The two sides of an arm's score matrix or of an auxiliary head.
    pub fn pair(&self, sides: [Feature; 2]) -> [&T; 2] {
        [0, 1].map(|i| self.get(sides[i], i).expect("the layout only pairs features the model has"))
    }
}

/// One similarity matrix and its Sinkhorn: S = left(image 0) · right(image 1)ᵀ / √D.
#[derive(Clone, Debug, PartialEq)]
pub struct Arm {
    /// `match`, `alpha`, `beta`: names `sinkhorn.<name>.bin_score`.
    pub name: &'static str,
    pub sides: [Feature; 2],
}

impl Arm {
    pub fn bin_score(&self) -> String {
        format!("sinkhorn.{}.bin_score", self.name)
    }
}

/// Which auxiliary head: φ, ψ_A or ψ_B.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AuxKind {
    Overlap,
    DepthA,
    DepthB,
}

/// An auxiliary head: an MLP with a sigmoid, applied to one feature of each image.
#[derive(Clone, Debug, PartialEq)]
pub struct AuxHead {
    pub kind: AuxKind,
    pub mlp: Mlp,
    /// The feature it reads in image 0 and in image 1.
    pub sides: [Feature; 2],
    /// Graph output names for image 0 and image 1.
    pub outputs: [&'static str; 2],
}

/// The whole model's structure in SPEC order.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub backbone: BackboneLayout,
    pub kenc: Mlp,
    pub gnn: Vec<GnnLayer>,
    /// Linear D → D.
    pub final_proj: String,
    /// The arm MLPs the model has (arm.match may be the identity and absent).
    pub arm_mlps: Vec<(Feature, Mlp)>,
    /// The score matrices in graph order (match, alpha, beta).
    pub arms: Vec<Arm>,
    pub aux: Vec<AuxHead>,
}

impl Layout {
    pub fn new(config: &ModelConfig) -> Self {
        let d = config.descriptor_dim;
        let kenc = std::iter::once(2).chain(config.kenc_widths.iter().copied()).chain([d]).collect();
        let gnn = config
            .layers
            .iter()
            .enumerate()
            .map(|(l, &kind)| GnnLayer {
                name: format!("gnn.{l}"),
                kind,
                mlp: Mlp::new(format!("gnn.{l}.mlp"), vec![2 * d, 2 * d, d]),
            })
            .collect();
        let arm_dims: Vec<usize> = std::iter::once(d).chain(config.arm_widths.iter().copied()).chain([d]).collect();
        let mut arm_features = Vec::new();
        if config.match_arm {
            arm_features.push(Feature::Matched);
        }
        let mut arms = vec![Arm { name: "match", sides: [Feature::Matched, Feature::Matched] }];
        if config.arms == ArmMode::Multi {
            arm_features.extend([Feature::Own, Feature::Cross]);
            // alpha targets image A (ownA, crossB); beta targets image B (crossA, ownB).
            arms.push(Arm { name: "alpha", sides: [Feature::Own, Feature::Cross] });
            arms.push(Arm { name: "beta", sides: [Feature::Cross, Feature::Own] });
        }
        let arm_mlps = arm_features.into_iter().map(|f| (f, Mlp::new(f.arm_mlp(), arm_dims.clone()))).collect();
        let head = |kind, name: &str, sides, outputs| AuxHead {
            kind,
            mlp: Mlp::new(format!("aux.{name}"), vec![d, d / 2, d / 4, 1]),
            sides,
            outputs,
        };
        let mut aux = Vec::new();
        if config.aux.overlap {
            aux.push(head(AuxKind::Overlap, "overlap", [Feature::Matched; 2], ["overlap0", "overlap1"]));
        }
        if config.aux.depth {
            // ψ_A reads the alpha features (ownA, crossB), ψ_B the beta features (crossA, ownB).
            aux.push(head(AuxKind::DepthA, "depth_a", [Feature::Own, Feature::Cross], ["depth_a0", "depth_a1"]));
            aux.push(head(AuxKind::DepthB, "depth_b", [Feature::Cross, Feature::Own], ["depth_b0", "depth_b1"]));
        }
        Self {
            backbone: BackboneLayout::new(config),
            kenc: Mlp::new("kenc", kenc),
            gnn,
            final_proj: "final_proj".into(),
            arm_mlps,
            arms,
            aux,
        }
    }

    /// The arm MLP that gives `feature`, or None where it is the identity.
    pub fn arm_mlp(&self, feature: Feature) -> Option<&Mlp> {
        self.arm_mlps.iter().find(|(f, _)| *f == feature).map(|(_, mlp)| mlp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vgg_stride_and_convs_follow_the_pools() {
        let layout = Layout::new(&ModelConfig::preset("tiny").unwrap());
        assert_eq!(layout.backbone.stride(), 8);
        let convs = layout.backbone.convs();
        assert_eq!(convs.len(), 10);
        let scale = |name: &str| convs.iter().find(|(c, _)| c.name == format!("backbone.{name}")).unwrap().1;
        assert_eq!((scale("conv1b"), scale("conv2a"), scale("conv4b"), scale("convDb")), (1, 2, 8, 8));
    }

    #[test]
    fn arms_and_heads_pair_the_spec_features() {
        let layout = Layout::new(&ModelConfig::preset("tiny").unwrap());
        let names: Vec<_> = layout.arms.iter().map(|a| a.name).collect();
        assert_eq!(names, ["match", "alpha", "beta"]);
        assert_eq!(layout.arms[1].sides, [Feature::Own, Feature::Cross]);
        assert_eq!(layout.aux[2].outputs, ["depth_b0", "depth_b1"]);
        let single = Layout::new(&ModelConfig::preset("tiny-single").unwrap());
        assert_eq!(single.arms.len(), 1);
        assert_eq!(single.arm_mlps.len(), 1);
    }
}
