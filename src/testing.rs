//! Helpers of the unit tests (the integration tests have theirs in `tests/common`).

/// The largest elementwise |a − b| of two equally long slices, NaN where any is NaN (not
/// f32::max, which drops a NaN: NaN fails every bound put on the result).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "slices of different lengths");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |m, d| if m.is_nan() || d <= m { m } else { d })
}

/// A deformable conv of a random ALIKED-t16-wide model whose offsets are constant: dx =
/// `shift` columns on every tap, dy = 0. Such a conv of a map is the plain conv of the map
/// shifted by `shift` columns, which the eager and graph tests hold both forms to.
pub struct ConstantOffsets {
    pub weights: crate::Weights,
    /// block4's second conv, deformable.
    pub conv: crate::layout::AlikedConv,
    /// An input [1, C, h, w] for it, and the same shifted one column left (zeros coming in).
    pub shape: [usize; 4],
    pub input: Vec<f32>,
    pub shifted: Vec<f32>,
}

impl ConstantOffsets {
    pub fn new(shift: f32, (h, w): (usize, usize)) -> Self {
        use crate::config::{BackboneConfig, BackboneKind, SddhConfig};
        let mut config = crate::ModelConfig::preset("tiny").unwrap();
        let sddh = Some(SddhConfig { kernel: 3, samples: 16 });
        config.backbone = BackboneConfig { kind: BackboneKind::Aliked, widths: [8, 16, 32, 64], head_width: 0, sddh };
        let mut weights = crate::Weights::init(&config, 2).unwrap();
        let crate::layout::BackboneLayout::Aliked(layout) = weights.layout.backbone.clone() else {
            panic!("an aliked layout")
        };
        let conv = layout.blocks[2].conv2.clone();
        let offset = conv.offset.as_ref().expect("block4 is deformable");
        weights.get_mut(&format!("{}.weight", offset.name)).data.fill(0.0);
        weights.get_mut(&format!("{}.bias", offset.name)).data =
            (0..18).map(|ch| if ch % 2 == 1 { shift } else { 0.0 }).collect();
        let inp = conv.conv.inp;
        let n = inp * h * w;
        let input: Vec<f32> = (0..n).map(|i| ((i * 104_729) % 97) as f32 / 97.0 - 0.5).collect();
        let shifted = (0..n).map(|i| if i % w + 1 < w { input[i + 1] } else { 0.0 }).collect();
        Self { weights, conv, shape: [1, inp, h, w], input, shifted }
    }

    /// What the plain conv must see to give what the deformable one gives on `input`.
    pub fn plain_input(&self, shift: f32) -> &[f32] {
        if shift == 0.0 {
            &self.input
        } else {
            &self.shifted
        }
    }

    /// Holds `deformable` to `plain` but in column 0 for a shift, whose left taps read column
    /// 0 where the shifted map's zero padding holds 0.
    pub fn assert_agree(&self, deformable: &[f32], plain: &[f32], shift: f32) {
        let (w, first_column) = (self.shape[3], if shift == 0.0 { 0 } else { 1 });
        for (i, (a, b)) in deformable.iter().zip(plain).enumerate() {
            if i % w >= first_column {
                assert!((a - b).abs() < 1e-5, "shift {shift}, value {i}: {a} vs {b}");
            }
        }
    }
}
