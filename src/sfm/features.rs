//! `man extract`: keypoints and MAN's own γ descriptors of every image of a collection, one
//! backbone run per image, in hloc's `features.h5` layout: a group per image name with
//! `keypoints` (N, 2) in original pixels ((0, 0) the centre of the top-left pixel),
//! `descriptors` (D, N), `scores` (N) and `image_size` (W, H).

use std::path::{Path, PathBuf};

use super::h5::{Array, Entry};
use crate::error::{Error, Result};
use crate::limits::Limits;
use crate::pipeline::{prepare_image, Given, KeypointSource};
use crate::runtime::DescriptorGraph;
use crate::vision::keypoints::check_within;
use crate::vision::rotation::Turn;

/// Where an image's keypoints come from besides a detector: `DIR/<image name>.{json,csv,npy}`.
#[derive(Clone, Debug)]
pub struct KeypointFiles(pub PathBuf);

impl KeypointFiles {
    fn for_image(&self, name: &str) -> Result<PathBuf> {
        ["json", "csv", "txt", "npy"]
            .iter()
            .map(|ext| self.0.join(format!("{name}.{ext}")))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                Error::keypoints(self.0.display(), format!("no {name}.json, .csv or .npy for image `{name}`"))
            })
    }
}

/// How features are extracted.
pub struct Extractor<'a> {
    pub describer: &'a DescriptorGraph,
    pub images: &'a Path,
    pub keypoints: KeypointSource<'a>,
    pub keypoint_files: Option<KeypointFiles>,
    pub resize: Option<usize>,
    pub limits: Limits,
    /// hloc's `as_half`: every float dataset in float16.
    pub half: bool,
    /// Also the descriptors of the image turned by 90°, 180° and 270° at the turned keypoints
    /// (`descriptors_turned`, (3, D, N)), for `match-pairs --rotation-search`.
    pub rotation_search: bool,
}

impl Extractor<'_> {
    /// The features entry of image `name` (relative to the images folder).
    pub fn extract(&self, name: &str) -> Result<Entry> {
        let path = self.images.join(name);
        if !path.is_file() {
            return Err(Error::data(path.display(), "no such image"));
        }
        let file = self.keypoint_files.as_ref().map(|f| f.for_image(name)).transpose()?;
        let channels = self.describer.layout.backbone.input_channels();
        let image = prepare_image(
            &path,
            file.as_deref().map(Given::File),
            channels,
            &self.keypoints,
            self.resize,
            &self.limits,
        )?;
        let n = image.keypoints.len();
        let d = self.describer.config.descriptor_dim;
        let describe = |turn: Turn| -> Result<Vec<f32>> {
            if n == 0 {
                return Ok(Vec::new());
            }
            let resized = &image.resized.image;
            let size = (resized.width, resized.height);
            let keypoints: Vec<[f32; 2]> = image.model_keypoints.iter().map(|&p| turn.point(p, size)).collect();
            Ok(columns(&self.describer.describe(&turn.image(resized), &keypoints)?, d))
        };
        let keypoints: Vec<f32> = image.keypoints.iter().flatten().copied().collect();
        let scores = image.scores.clone().unwrap_or_else(|| vec![1.0; n]);
        let size = [image.original.width as i64, image.original.height as i64];
        let mut entry: Entry = [
            ("keypoints".to_string(), Array::f32(vec![n, 2], &keypoints, self.half)),
            ("descriptors".to_string(), Array::f32(vec![d, n], &describe(Turn::NONE)?, self.half)),
            ("scores".to_string(), Array::f32(vec![n], &scores, self.half)),
            ("image_size".to_string(), Array::i64(&size)),
        ]
        .into();
        if self.rotation_search {
            let turned: Vec<f32> = Turn::ALL[1..].iter().map(|&t| describe(t)).collect::<Result<Vec<_>>>()?.concat();
            entry.insert(TURNED.to_string(), Array::f32(vec![3, d, n], &turned, self.half));
        }
        Ok(entry)
    }
}

/// The dataset of the descriptors of the image turned by 90°, 180° and 270°, (3, D, N).
pub const TURNED: &str = "descriptors_turned";

/// hloc's (D, N) layout of descriptors given as rows [N · D].
fn columns(rows: &[f32], d: usize) -> Vec<f32> {
    let n = rows.len() / d;
    let mut columns = vec![0.0; n * d];
    for (k, row) in rows.chunks_exact(d).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            columns[c * n + k] = v;
        }
    }
    columns
}

/// Rows [N · D] of descriptors stored in hloc's (D, N) layout.
fn rows(columns: &[f32], d: usize) -> Vec<f32> {
    let n = columns.len() / d;
    let mut rows = vec![0.0; n * d];
    for c in 0..d {
        for k in 0..n {
            rows[k * d + c] = columns[c * n + k];
        }
    }
    rows
}

/// One image's features as the matcher takes them.
pub struct Features {
    pub keypoints: Vec<[f32; 2]>,
    /// [N · D], row-major.
    pub descriptors: Vec<f32>,
    /// The descriptors of the image turned by 90°, 180° and 270° at the turned keypoints, each
    /// [N · D], when it was extracted with them.
    pub turned: Option<[Vec<f32>; 3]>,
    pub image_size: (f32, f32),
}

impl Features {
    /// Reads the features entry of `name`, checking it against descriptor width `d`.
    pub fn read(entry: &Entry, name: &str, d: usize, origin: &Path) -> Result<Self> {
        let bad = |what: String| Error::data(origin.display(), format!("`{name}`: {what}"));
        let get = |field: &str| entry.get(field).ok_or_else(|| bad(format!("no `{field}` dataset")));
        let (kp, desc, size) = (get("keypoints")?, get("descriptors")?, get("image_size")?);
        let n = kp.shape.first().copied().unwrap_or(0);
        if kp.shape != [n, 2] {
            return Err(bad(format!("keypoints of shape {:?}, not (N, 2)", kp.shape)));
        }
        if desc.shape != [d, n] {
            return Err(bad(format!(
                "descriptors of shape {:?}; this model needs ({d}, {n}): features from a model with another D?",
                desc.shape
            )));
        }
        let floats = |a: &Array, field: &str| a.to_f32().ok_or_else(|| bad(format!("`{field}` is not float data")));
        let keypoints: Vec<[f32; 2]> = floats(kp, "keypoints")?.chunks_exact(2).map(|p| [p[0], p[1]]).collect();
        let descriptors = floats(desc, "descriptors")?;
        if let Some(i) = descriptors.iter().position(|v| !v.is_finite()) {
            let (channel, keypoint) = (i / n, i % n + 1);
            return Err(bad(format!("the descriptor of keypoint {keypoint} is not finite in channel {channel}")));
        }
        let descriptors = rows(&descriptors, d);
        if let Some(scores) = entry.get("scores") {
            if scores.shape != [n] {
                return Err(bad(format!("scores of shape {:?}, not ({n}): one per keypoint", scores.shape)));
            }
        }
        let turned = match entry.get(TURNED) {
            None => None,
            Some(a) if a.shape == [3, d, n] => {
                let values = floats(a, TURNED)?;
                Some(std::array::from_fn(|t| rows(&values[t * d * n..(t + 1) * d * n], d)))
            }
            Some(a) => return Err(bad(format!("{TURNED} of shape {:?}, not (3, {d}, {n})", a.shape))),
        };
        let size: Vec<f64> = match size.to_i64() {
            Some(v) => v.into_iter().map(|x| x as f64).collect(),
            None => floats(size, "image_size")?.into_iter().map(f64::from).collect(),
        };
        let [w, h] = size[..] else { return Err(bad("image_size is not (W, H)".into())) };
        if !(w >= 1.0 && h >= 1.0 && w.is_finite() && h.is_finite()) {
            return Err(bad(format!("image_size ({w}, {h}) is not an image size")));
        }
        // Keypoints anywhere on the image's extent: a resize that enlarges maps the top-left
        // pixel's centre a little below 0.
        check_within(&keypoints, (w as usize, h as usize), 0.5).map_err(bad)?;
        Ok(Self { keypoints, descriptors, turned, image_size: (w as f32, h as f32) })
    }
}
