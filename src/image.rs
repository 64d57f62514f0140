//! A grayscale image as the model takes it: f32 in [0, 1], row-major.

use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// The smallest side the stride-8 backbone accepts (its map must be at least 1×1).
pub const MIN_SIDE: usize = 8;

impl GrayImage {
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != width * height {
            return Err(Error::Input(format!(
                "image data has {} values, {width}x{height} needs {}",
                data.len(),
                width * height
            )));
        }
        Ok(Self { width, height, data })
    }

    /// Checks what the graphs need: at least 8×8 pixels, finite values. `name` names the image.
    pub fn validate(&self, name: &str) -> Result<()> {
        if self.width < MIN_SIDE || self.height < MIN_SIDE {
            return Err(Error::Input(format!(
                "{name}: {}x{} is too small, the backbone needs at least {MIN_SIDE}x{MIN_SIDE} pixels",
                self.width, self.height
            )));
        }
        if let Some(i) = self.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!("{name}: non-finite pixel at ({}, {})", i % self.width, i / self.width)));
        }
        Ok(())
    }

    /// (W, H) as floats, the form keypoint normalisation uses.
    pub fn size(&self) -> (f32, f32) {
        (self.width as f32, self.height as f32)
    }
}

/// Checks keypoints for non-finite coordinates; `name` names the set in the error.
pub fn validate_keypoints(keypoints: &[[f32; 2]], name: &str) -> Result<()> {
    match keypoints.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
        Some(i) => Err(Error::Input(format!(
            "{name}: keypoint {i} has a non-finite coordinate ({}, {})",
            keypoints[i][0], keypoints[i][1]
        ))),
        None => Ok(()),
    }
}
