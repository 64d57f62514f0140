//! The resources a run may take, checked from its inputs before anything is allocated: image
//! sizes, keypoint counts and the memory a graph run needs (the backbone's activations, the
//! attention and Sinkhorn matrices). Defaults suit a workstation; each limit is a flag, and
//! every refusal says what was asked, what it would take, and which flag changes it.

use crate::error::{Error, Result};
use crate::layout::Layout;

/// Largest Sinkhorn iteration count a config or export accepts (the graph is unrolled: each
/// iteration adds nodes).
pub const MAX_SINKHORN_ITERATIONS: usize = 10_000;
/// Largest thread count a runtime accepts.
pub const MAX_THREADS: usize = 256;
/// Widest layer (descriptor width, channel width, hidden width) and largest SDDH kernel side
/// or sample count a model config accepts.
pub const MAX_WIDTH: usize = 4096;
/// Most GNN layers a model config accepts.
pub const MAX_LAYERS: usize = 128;
/// Most hidden layers of one MLP (the keypoint encoder, an arm).
pub const MAX_MLP_LAYERS: usize = 16;
/// Most parameters a model config accepts: 2²⁸, a GiB of float32.
pub const MAX_PARAMETERS: u128 = 1 << 28;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Largest image, in megapixels, after `--resize` (flag `--max-megapixels`).
    pub max_megapixels: f64,
    /// Largest estimated memory of one graph run, in GiB (flag `--max-memory-gb`).
    pub max_memory_gb: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self { max_megapixels: 16.0, max_memory_gb: 8.0 }
    }
}

const GIB: f64 = (1u64 << 30) as f64;

impl Limits {
    /// An image the backbone would see at `width`×`height`, named `name`.
    pub fn check_image(&self, name: &str, width: usize, height: usize) -> Result<()> {
        let megapixels = (width as f64) * (height as f64) / 1e6;
        if megapixels > self.max_megapixels {
            return Err(Error::image(
                name,
                format!(
                    "{width}x{height} is {megapixels:.1} megapixels, more than the limit of {} (--max-megapixels); \
                     scale it down with --resize LONG_SIDE",
                    self.max_megapixels
                ),
            ));
        }
        Ok(())
    }

    /// Decoding image file `name` of `width`×`height` pixels, which takes `bytes` before any
    /// `--resize` shrinks it.
    pub fn check_decode(&self, name: &str, (width, height): (usize, usize), bytes: u64) -> Result<()> {
        if bytes as f64 > self.max_memory_gb * GIB {
            return Err(Error::image(
                name,
                format!(
                    "decoding its {width}x{height} pixels would take about {:.1} GiB, more than the limit of {} GiB \
                     (--max-memory-gb), before any --resize; raise the limit, or scale the file down first",
                    bytes as f64 / GIB,
                    self.max_memory_gb
                ),
            ));
        }
        Ok(())
    }

    /// One run of a graph on images of these sizes (none for the matcher graph) and M, N
    /// keypoints.
    pub fn check_run(
        &self,
        layout: &Layout,
        d: usize,
        heads: usize,
        images: &[(usize, usize)],
        m: usize,
        n: usize,
    ) -> Result<()> {
        let bytes = estimate_bytes(layout, d, heads, images, m, n);
        if bytes > self.max_memory_gb * GIB {
            return Err(Error::Argument(format!(
                "matching {m} and {n} keypoints{} would take about {:.1} GiB, more than the limit of {} GiB \
                 (--max-memory-gb); use fewer keypoints (--max-keypoints, or smaller keypoint files) or smaller images (--resize)",
                if images.is_empty() { String::new() } else { format!(" on {}", sizes(images)) },
                bytes / GIB,
                self.max_memory_gb
            )));
        }
        Ok(())
    }
}

fn sizes(images: &[(usize, usize)]) -> String {
    images.iter().map(|(w, h)| format!("{w}x{h}")).collect::<Vec<_>>().join(" and ")
}

/// Peak bytes of one run, roughly: the largest few activations live at once.
pub fn estimate_bytes(layout: &Layout, d: usize, heads: usize, images: &[(usize, usize)], m: usize, n: usize) -> f64 {
    let f32s = 4.0;
    let backbone = images
        .iter()
        .map(|&(w, h)| {
            let (w, h) = layout.backbone.padded_size((w, h));
            // The widest activation at each resolution, a few of them alive at once (a conv's
            // input, its lazily packed patches and its output), plus the dense map.
            let widest = layout
                .backbone
                .convs()
                .iter()
                .map(|(c, s)| (c.out.max(c.inp) * (w / s) * (h / s)) as f64)
                .fold(0.0, f64::max);
            3.0 * widest + (d * w * h / layout.backbone.stride().pow(2)) as f64
        })
        .fold(0.0, f64::max);
    let (m, n) = (m as f64, n as f64);
    let arms = layout.arms.len() as f64;
    // Attention probabilities of both directions, and the Sinkhorn's stacked matrices (Z, its
    // kernel and the assignment).
    let attention = 2.0 * heads as f64 * m.max(n) * m.max(n);
    let sinkhorn = 4.0 * arms * (m + 1.0) * (n + 1.0);
    f32s * (backbone + attention + sinkhorn)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    #[test]
    fn large_runs_are_refused_with_the_flag_to_change() {
        let c = ModelConfig::preset("tiny").unwrap();
        let layout = Layout::new(&c);
        let limits = Limits::default();
        assert!(limits.check_run(&layout, c.descriptor_dim, c.heads, &[(640, 480); 2], 2048, 2048).is_ok());
        let e = limits.check_run(&layout, c.descriptor_dim, c.heads, &[], 100_000, 100_000).unwrap_err().to_string();
        assert!(e.contains("100000") && e.contains("GiB") && e.contains("--max-memory-gb"), "{e}");
        let e = limits.check_image("big.png", 12_000, 12_000).unwrap_err().to_string();
        assert!(e.contains("144.0 megapixels") && e.contains("--resize"), "{e}");
        let e = limits.check_decode("big.png", (20_000, 20_000), 10 << 30).unwrap_err().to_string();
        assert!(e.contains("big.png") && e.contains("20000x20000") && e.contains("--max-memory-gb"), "{e}");
        assert!(limits.check_decode("small.png", (640, 480), 640 * 480 * 28).is_ok());
        // 100k × 100k Sinkhorn matrices of 3 arms: at least 3·4·10¹⁰ f32.
        assert!(estimate_bytes(&layout, 64, 4, &[], 100_000, 100_000) > 1e11);
    }
}
