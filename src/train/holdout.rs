//! Held-out generated pairs in SuperGlue's pairs format, so `man eval` scores them like any
//! relative-pose benchmark.

use std::fmt::Write as _;
use std::path::Path;

use super::frozen::validation_photos;
use super::homographic::{PhotoPair, PhotoPairParams};
use super::scene::{relative_pose, Motion, ScenePair, SceneParams, SceneViews, TexturePool, View};
use super::trainer::TrainConfig;
use crate::error::{Error, Result};
use crate::image::Image;
use crate::output::write_atomic;
use crate::vision::load::{to_rgb8, to_u8};
use crate::vision::viz::save_png;

/// A generated view as an 8-bit gray PNG.
pub(crate) fn write_png(view: &View, path: &Path) -> Result<()> {
    save_png(&to_u8(&view.image), path)
}

/// The seed of pair `index` of hold-out stream `seed`.
fn pair_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ index as u64
}

/// Writes `count` homographic pairs of `photos` (as training draws them, stream `seed`) as
/// Oxford-style sequences `NNNN/{img1,img2}.png` with `H1to2p`, for `man eval-homography`.
pub fn write_homographic(
    dir: &Path,
    photos: &[Image],
    params: &PhotoPairParams,
    seed: u64,
    count: usize,
) -> Result<()> {
    for index in 0..count {
        let pair = PhotoPair::generate(photos, params, pair_seed(seed, index));
        let sequence = dir.join(format!("{index:04}"));
        std::fs::create_dir_all(&sequence).map_err(|e| Error::io(&sequence, e))?;
        for (image, name) in pair.images.iter().zip(["img1.png", "img2.png"]) {
            save_png(&to_rgb8(image), &sequence.join(name))?;
        }
        let rows: Vec<String> =
            pair.h01.0.iter().map(|row| row.iter().map(|v| format!("{v:e}")).collect::<Vec<_>>().join(" ")).collect();
        write_atomic(&sequence.join("H1to2p"), (rows.join("\n") + "\n").as_bytes())?;
    }
    Ok(())
}

/// Writes `count` views of one scene of stream `seed` as `images/NNN.png` and their cameras
/// (`cameras.json`: per image name K, R and t with x_cam = R·X + t, and the centre).
pub fn write_views(dir: &Path, params: &SceneParams, textures: &TexturePool, seed: u64, count: usize) -> Result<()> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).map_err(|e| Error::io(&images, e))?;
    let scene = SceneViews::generate(params, textures, seed, count);
    let mut cameras = serde_json::Map::new();
    for (index, view) in scene.views.iter().enumerate() {
        let name = format!("{index:03}.png");
        write_png(view, &images.join(&name))?;
        let c = &view.camera;
        cameras.insert(name, serde_json::json!({ "K": c.k, "R": c.r, "t": c.t, "centre": c.centre() }));
    }
    let json = serde_json::to_string_pretty(&cameras).expect("serialisable");
    write_atomic(&dir.join("cameras.json"), json.as_bytes())
}

/// Writes `count` pairs of stream `seed` as `images/NNNN_{0,1}.png` and `pairs.txt` under `dir`.
pub fn write_holdout(
    dir: &Path,
    params: &SceneParams,
    textures: &TexturePool,
    seed: u64,
    count: usize,
    motion: Motion,
) -> Result<()> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).map_err(|e| Error::io(&images, e))?;
    let mut lines = String::new();
    for index in 0..count {
        let pair = ScenePair::generate_with(params, textures, pair_seed(seed, index), motion);
        let names = [0, 1].map(|v| format!("{index:04}_{v}.png"));
        for (view, name) in pair.views.iter().zip(&names) {
            write_png(view, &images.join(name))?;
        }
        let (r, t) = relative_pose(&pair.views[0].camera, &pair.views[1].camera);
        let mut line = format!("{} {} 0 0", names[0], names[1]);
        for k in [&pair.views[0].camera.k, &pair.views[1].camera.k] {
            k.iter().flatten().for_each(|v| write!(line, " {v}").expect("string"));
        }
        for row in 0..3 {
            (0..3).for_each(|c| write!(line, " {}", r[row][c]).expect("string"));
            write!(line, " {}", t[row]).expect("string");
        }
        lines += &(line + " 0 0 0 1\n");
    }
    write_atomic(&dir.join("pairs.txt"), lines.as_bytes())
}

/// What `man generate` writes.
#[derive(Clone, Copy, Debug)]
pub enum HoldOut {
    /// Scene pairs with this camera motion, a SuperGlue pairs file.
    ScenePairs(usize, Motion),
    /// Views of one scene, for structure from motion.
    Views(usize),
    /// Homographic pairs of a frozen-γ config's validation photographs, as Oxford-style sequences.
    Homographic(usize),
}

/// `man generate`: the hold-out `what` of the training config at `config`, stream `seed`,
/// into `dir`; returns what was written, in words.
pub fn generate(config: &Path, what: HoldOut, seed: u64, dir: &Path) -> Result<String> {
    let train = TrainConfig::load(config)?;
    let params = SceneParams { width: train.image_width, height: train.image_height };
    // A frozen-γ config trains on photographs, not scenes: its scenes are textured with its
    // validation photographs, which training never sees.
    let validation_photos = train.frozen.as_ref().map(validation_photos).transpose()?;
    if let HoldOut::Homographic(count) = what {
        let photos = validation_photos.ok_or_else(|| {
            Error::config(config.display(), "--homographic draws from a frozen-γ config's photographs")
        })?;
        let params = PhotoPairParams::new(train.image_width, train.image_height);
        write_homographic(dir, &photos, &params, seed, count)?;
        return Ok(format!("{count} homographic pairs (NNNN/img1, img2, H1to2p)"));
    }
    let textures = match validation_photos {
        Some(photos) => TexturePool::new(photos.iter().map(|p| p.gray().into_owned()).collect(), 0, train.seed),
        None => train.texture_pool()?,
    };
    match what {
        HoldOut::Views(count) => {
            write_views(dir, &params, &textures, seed, count)?;
            Ok(format!("{count} views of one scene (images/, cameras.json)"))
        }
        HoldOut::ScenePairs(count, motion) => {
            write_holdout(dir, &params, &textures, seed, count, motion)?;
            Ok(format!("{count} pairs (pairs.txt, images/)"))
        }
        HoldOut::Homographic(_) => unreachable!("written above"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::pairs::read_pairs;

    #[test]
    fn holdout_pairs_read_back_with_their_pose() {
        let dir = std::env::temp_dir().join(format!("man-holdout-{}", std::process::id()));
        let params = SceneParams { width: 64, height: 48 };
        let textures = TexturePool::new(Vec::new(), 2, 0);
        write_holdout(&dir, &params, &textures, 3, 2, Motion::Small).unwrap();
        let pairs = read_pairs(&dir.join("pairs.txt")).unwrap();
        let scene = ScenePair::generate(&params, &textures, 3u64.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ 1);
        let (r, t) = relative_pose(&scene.views[0].camera, &scene.views[1].camera);
        assert_eq!((pairs.len(), pairs[1].r, pairs[1].t, pairs[1].k0), (2, r, t, scene.views[0].camera.k));
        assert!(dir.join("images/0001_1.png").is_file());
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// Homographic pairs read back as `man eval-homography` reads a sequence: the pair's
    /// images (RGB, at the view size) and its homography as written.
    #[test]
    fn homographic_pairs_read_back_as_oxford_sequences() {
        let dir = tempfile::tempdir().unwrap();
        let gray = crate::vision::synthetic::texture(200, 150, 5);
        let photo = Image { channels: 3, data: gray.data.repeat(3), ..gray };
        let params = PhotoPairParams::new(64, 48);
        write_homographic(dir.path(), std::slice::from_ref(&photo), &params, 9, 2).unwrap();
        let sequences = crate::eval::run::sequence_pairs(&dir.path().join("0001")).unwrap();
        let (img1, img2, h) = &sequences[0];
        let expected =
            PhotoPair::generate(std::slice::from_ref(&photo), &params, 9u64.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ 1);
        let read = crate::geometry::homography::Homography::read(h).unwrap();
        for (row, want) in read.0.iter().zip(&expected.h01.0) {
            for (a, b) in row.iter().zip(want) {
                assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
            }
        }
        for (path, view) in [img1, img2].into_iter().zip(&expected.images) {
            let image = crate::vision::load::load_image(path, 3).unwrap();
            assert_eq!((image.width, image.height), (64, 48));
            let clamped: Vec<f32> = view.planes(3).iter().map(|b| b.clamp(0.0, 1.0)).collect();
            let worst = crate::testing::max_abs_diff(&image.data, &clamped);
            assert!(worst <= 0.5 / 255.0 + 1e-6, "{}: off by {worst}", path.display());
        }
    }
}
