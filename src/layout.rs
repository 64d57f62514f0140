//! The structure of the model, derived once from a `ModelConfig`: every layer with its
//! parameter name, widths and wiring (design §3, §5), and the graphs' input and output names
//! (design §4). The weights table, the graph builder, the eager model and the FLOP counter all
//! read this; the numerics are written twice (graph/, eager/), the structure only here.

use crate::config::{ArmMode, BackboneKind, LayerKind, ModelConfig, SddhConfig};

/// Input and output names of the graphs (design §4); `[image 0, image 1]` where there are two.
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
    /// The keypoint score map of backbones that have one (`alike`, `aliked`).
    pub const SCORE: &str = "score";
    pub const MATCHES: [&str; 2] = ["matches0", "matches1"];
    pub const MATCHING_SCORES: [&str; 2] = ["matching_scores0", "matching_scores1"];
    pub const LOG_ASSIGNMENT: &str = "log_assignment";
    /// The matcher as COLMAP 4's ONNX LightGlue slot runs it (`onnx_matchers.cc`).
    pub mod colmap {
        pub const KEYPOINTS: [&str; 2] = ["kpts0", "kpts1"];
        pub const DESCRIPTORS: [&str; 2] = ["desc0", "desc1"];
        pub const IMAGE_SIZES: [&str; 2] = ["image_size0", "image_size1"];
        pub const MATCHES: &str = "matches0";
        pub const SCORES: &str = "mscores0";
    }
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
    /// ALIKE's ALNet (design §3a).
    Alike(Box<AlikeLayout>),
    /// ALIKED (design §3b).
    Aliked(Box<AlikedLayout>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct VggLayer {
    pub conv: Conv,
    /// A 2×2 max-pool, stride 2, floor rounding, after this layer.
    pub pool_after: bool,
}

/// design §3a: block1, three residual blocks behind max-pools, four 1×1 aggregation convs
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

/// Widths of ALIKED's score head: 1×1 dim → 8, then 3×3 8 → 4 → 4 → 1.
pub const ALIKED_SCORE_WIDTHS: [usize; 3] = [8, 4, 4];

/// ALIKED's gate, SELU(x) = λ·x for x > 0 and λ·α·(eˣ − 1) otherwise (torch's constants).
pub const SELU_SCALE: f32 = 1.050_701;
pub const SELU_ALPHA: f32 = 1.673_263_2;

/// design §3b: ALIKE's four-block structure with SELU for ReLU, average pools, deformable 3×3
/// convolutions in block3 and block4, a score head of its own and the SDDH descriptor head.
/// No conv here has `relu` set: SELU follows where the structure says (each field's doc).
#[derive(Clone, Debug, PartialEq)]
pub struct AlikedLayout {
    /// [3×3 conv → SELU] × 2 (3 → c1 → c1), BN folded.
    pub block1: [Conv; 2],
    /// block2 (plain 3×3), block3 and block4 (deformable 3×3).
    pub blocks: [AlikedBlock; 3],
    /// `conv1` … `conv4` (1×1, no bias), each followed by SELU, in concatenation order.
    pub aggregation: [Aggregation; 4],
    /// `score_head.{0,2,4,6}`: 1×1 and three 3×3 (zero padding 1), no bias; SELU after each
    /// but the last, which has a sigmoid. Runs on the padded map.
    pub score_head: [Conv; 4],
    pub descriptor_head: SddhLayout,
    /// The image is padded by edge replication to multiples of this, half before (rounded
    /// down) and the rest after, on each axis.
    pub pad_multiple: usize,
}

/// A residual block of ALIKED: x → conv1 → SELU → conv2, plus `downsample` of x, then SELU.
#[derive(Clone, Debug, PartialEq)]
pub struct AlikedBlock {
    /// Average-pool (kernel = stride) applied to the block's input.
    pub pool: usize,
    pub conv1: AlikedConv,
    pub conv2: AlikedConv,
    /// 1×1 with bias.
    pub downsample: Conv,
}

/// A 3×3 convolution of an ALIKED block, BN folded (so with bias): plain, or deformable.
#[derive(Clone, Debug, PartialEq)]
pub struct AlikedConv {
    /// The 3×3 weights (`regular_conv` in a deformable one).
    pub conv: Conv,
    /// A deformable one's `offset_conv` (3×3 with bias, 18 channels: dy, dx of each tap).
    pub offset: Option<Conv>,
}

impl AlikedConv {
    /// The convolutions in parameter order.
    pub fn convs(&self) -> impl Iterator<Item = &Conv> {
        self.offset.iter().chain([&self.conv])
    }
}

/// SDDH, ALIKED's descriptor head at the keypoints (`desc_head.*`).
#[derive(Clone, Debug, PartialEq)]
pub struct SddhLayout {
    /// K, the side of the patch of the dense map the offsets are predicted from.
    pub kernel: usize,
    /// M, the samples per keypoint.
    pub samples: usize,
    /// `offset_conv.0`: K×K (valid, on the patch) dim → 2M with bias, then SELU.
    pub patch_conv: Conv,
    /// `offset_conv.2`: 1×1 2M → 2M with bias: the M offsets, all x then all y.
    pub offset_conv: Conv,
    /// `sf_conv`: 1×1 dim → dim without bias on each sample, then SELU.
    pub sample_conv: Conv,
    /// `agg_weights` [M, dim, dim]: descriptor[d] = Σ_m Σ_c feature[c, m] · agg[m, c, d].
    pub agg_weights: String,
    pub dim: usize,
}

impl SddhLayout {
    pub fn agg_shape(&self) -> [usize; 3] {
        [self.samples, self.dim, self.dim]
    }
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
            BackboneKind::Aliked => {
                let sddh = b.sddh.expect("a validated aliked config has its SDDH head");
                BackboneLayout::Aliked(Box::new(AlikedLayout::new(b.widths, d, sddh)))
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
                let blocks = a.blocks.iter().map(|b| (b.pool, vec![&b.conv1, &b.conv2, &b.downsample]));
                four_blocks(&a.block1, blocks, &a.aggregation, &a.head)
            }
            BackboneLayout::Aliked(a) => {
                let blocks = a
                    .blocks
                    .iter()
                    .map(|b| (b.pool, b.conv1.convs().chain(b.conv2.convs()).chain([&b.downsample]).collect()));
                four_blocks(&a.block1, blocks, &a.aggregation, &a.score_head)
            }
        }
    }

    /// The descriptor head that runs at the keypoints rather than on the map (`aliked`'s
    /// SDDH), whose parameters `convs` does not list.
    pub fn descriptor_head(&self) -> Option<&SddhLayout> {
        match self {
            BackboneLayout::Aliked(a) => Some(&a.descriptor_head),
            _ => None,
        }
    }

    /// Image channels: grayscale for `vgg`, RGB for `alike` and `aliked`.
    pub fn input_channels(&self) -> usize {
        match self {
            BackboneLayout::Vgg(_) => 1,
            BackboneLayout::Alike(_) | BackboneLayout::Aliked(_) => 3,
        }
    }

    /// Output stride of the dense map.
    pub fn stride(&self) -> usize {
        match self {
            BackboneLayout::Vgg(layers) => 1 << layers.iter().filter(|l| l.pool_after).count(),
            BackboneLayout::Alike(_) | BackboneLayout::Aliked(_) => 1,
        }
    }

    /// Whether the backbone also gives a keypoint score map (graph output `score`).
    pub fn has_score(&self) -> bool {
        matches!(self, BackboneLayout::Alike(_) | BackboneLayout::Aliked(_))
    }

    /// The size (w, h) the backbone's convolutions run at for a w×h image.
    pub fn padded_size(&self, (w, h): (usize, usize)) -> (usize, usize) {
        match self {
            BackboneLayout::Vgg(_) => (w, h),
            BackboneLayout::Alike(a) => (w.next_multiple_of(a.pad_multiple), h.next_multiple_of(a.pad_multiple)),
            BackboneLayout::Aliked(a) => (w.next_multiple_of(a.pad_multiple), h.next_multiple_of(a.pad_multiple)),
        }
    }
}

/// The convs of ALIKE's and ALIKED's structure with their scales: block1's at 1, each later
/// block's (its pool, its convs) at the product of the pools so far, the aggregation's at
/// their upsampling factors, the head's at 1.
fn four_blocks<'a>(
    block1: &'a [Conv],
    blocks: impl Iterator<Item = (usize, Vec<&'a Conv>)>,
    aggregation: &'a [Aggregation],
    head: &'a [Conv],
) -> Vec<(&'a Conv, usize)> {
    let mut out: Vec<(&Conv, usize)> = block1.iter().map(|c| (c, 1)).collect();
    let mut scale = 1;
    for (pool, convs) in blocks {
        scale *= pool;
        out.extend(convs.into_iter().map(|c| (c, scale)));
    }
    out.extend(aggregation.iter().map(|agg| (&agg.conv, agg.upsample)));
    out.extend(head.iter().map(|c| (c, 1)));
    out
}

impl AlikedLayout {
    /// Widths c1..c4 of the blocks, descriptor width `dim`.
    fn new(c: [usize; 4], dim: usize, sddh: SddhConfig) -> Self {
        let conv = |name: &str, inp, out, kernel, bias| Conv {
            name: format!("backbone.{name}"),
            inp,
            out,
            kernel,
            bias,
            relu: false,
        };
        let plain = |name: &str, inp, out| AlikedConv { conv: conv(name, inp, out, 3, true), offset: None };
        let deformable = |name: &str, inp, out| AlikedConv {
            conv: conv(&format!("{name}.regular_conv"), inp, out, 3, true),
            offset: Some(conv(&format!("{name}.offset_conv"), inp, 18, 3, true)),
        };
        let block = |k: usize, pool, conv_of: &dyn Fn(&str, usize, usize) -> AlikedConv| {
            let (inp, out) = (c[k - 2], c[k - 1]);
            AlikedBlock {
                pool,
                conv1: conv_of(&format!("block{k}.conv1"), inp, out),
                conv2: conv_of(&format!("block{k}.conv2"), out, out),
                downsample: conv(&format!("block{k}.downsample"), inp, out, 1, true),
            }
        };
        let aggregation =
            |k: usize, upsample| Aggregation { conv: conv(&format!("conv{k}"), c[k - 1], dim / 4, 1, false), upsample };
        let [s0, s1, s2] = ALIKED_SCORE_WIDTHS;
        let m2 = 2 * sddh.samples;
        AlikedLayout {
            block1: [conv("block1.conv1", 3, c[0], 3, true), conv("block1.conv2", c[0], c[0], 3, true)],
            blocks: [block(2, 2, &plain), block(3, 4, &deformable), block(4, 4, &deformable)],
            aggregation: [aggregation(1, 1), aggregation(2, 2), aggregation(3, 8), aggregation(4, 32)],
            score_head: [
                conv("score_head.0", dim, s0, 1, false),
                conv("score_head.2", s0, s1, 3, false),
                conv("score_head.4", s1, s2, 3, false),
                conv("score_head.6", s2, 1, 3, false),
            ],
            descriptor_head: SddhLayout {
                kernel: sddh.kernel,
                samples: sddh.samples,
                patch_conv: conv("desc_head.offset_conv.0", dim, m2, sddh.kernel, true),
                offset_conv: conv("desc_head.offset_conv.2", m2, m2, 1, true),
                sample_conv: conv("desc_head.sf_conv", dim, dim, 1, false),
                agg_weights: "backbone.desc_head.agg_weights".into(),
                dim,
            },
            pad_multiple: 32,
        }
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
/// arm.match is the identity), and for multi-arm models `own` and `cross` (design §3).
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

/// The whole model's structure in the design's order.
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
    fn aliked_lists_its_map_convs_at_their_scales_and_sddh_apart() {
        let mut config = ModelConfig::preset("tiny").unwrap();
        let sddh = Some(SddhConfig { kernel: 3, samples: 32 });
        config.backbone = crate::config::BackboneConfig {
            kind: BackboneKind::Aliked,
            widths: [16, 32, 64, 128],
            head_width: 0,
            sddh,
        };
        config.descriptor_dim = 128;
        let backbone = Layout::new(&config).backbone;
        let convs = backbone.convs();
        // block1 2, block2 2 + downsample, block3 and block4 2 × (offset + regular) + downsample,
        // conv1..4, the score head's 4.
        assert_eq!(convs.len(), 2 + 3 + 5 + 5 + 4 + 4);
        let scale = |name: &str| convs.iter().find(|(c, _)| c.name == format!("backbone.{name}")).unwrap().1;
        assert_eq!(scale("block2.conv2"), 2);
        assert_eq!(scale("block3.conv2.offset_conv"), 8);
        assert_eq!((scale("block4.conv1.regular_conv"), scale("conv4")), (32, 32));
        assert_eq!(scale("score_head.6"), 1);
        assert!(convs.iter().all(|(c, _)| !c.relu && !c.name.contains("desc_head")));
        let head = backbone.descriptor_head().unwrap();
        assert_eq!((head.patch_conv.inp, head.patch_conv.out, head.patch_conv.kernel), (128, 64, 3));
        assert_eq!(head.agg_shape(), [32, 128, 128]);
        assert_eq!((backbone.input_channels(), backbone.stride(), backbone.has_score()), (3, 1, true));
        assert_eq!(backbone.padded_size((123, 97)), (128, 128));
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
