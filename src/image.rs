//! An image as the model takes it: f32 in [0, 1], one channel (gray) or three (RGB), each
//! channel a row-major plane (the [C, H, W] layout of the graphs).

use std::borrow::Cow;

use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    /// 1 (gray) or 3 (RGB).
    pub channels: usize,
    pub data: Vec<f32>,
}

/// ITU-R BT.601 luma weights, as the `image` crate's grayscale conversion uses them.
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

/// The smallest side the stride-8 backbone accepts (its map must be at least 1×1).
pub const MIN_SIDE: usize = 8;

impl Image {
    /// A grayscale image.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        Self::with_channels(width, height, 1, data)
    }

    /// An image of 1 or 3 channel planes.
    pub fn with_channels(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Result<Self> {
        if channels != 1 && channels != 3 {
            return Err(Error::image(format!("{channels} channels"), "an image has 1 (gray) or 3 (RGB)"));
        }
        if data.len() != width * height * channels {
            return Err(Error::image(
                "",
                format!(
                    "image data has {} values, {width}x{height}x{channels} needs {}",
                    data.len(),
                    width * height * channels
                ),
            ));
        }
        Ok(Self { width, height, channels, data })
    }

    /// The image in gray (luma of an RGB image).
    pub fn gray(&self) -> Cow<'_, Image> {
        if self.channels == 1 {
            return Cow::Borrowed(self);
        }
        let plane = self.width * self.height;
        let data = (0..plane)
            .map(|i| LUMA[0] * self.data[i] + LUMA[1] * self.data[plane + i] + LUMA[2] * self.data[2 * plane + i])
            .collect();
        Cow::Owned(Image { width: self.width, height: self.height, channels: 1, data })
    }

    /// The planes a backbone of `channels` inputs takes: gray replicated for RGB, luma of
    /// RGB for gray.
    pub fn planes(&self, channels: usize) -> Cow<'_, [f32]> {
        match (self.channels, channels) {
            (a, b) if a == b => Cow::Borrowed(&self.data),
            (1, c) => Cow::Owned(self.data.repeat(c)),
            _ => Cow::Owned(self.gray().into_owned().data),
        }
    }

    /// Checks what the graphs need: at least 8×8 pixels, finite values. `name` names the image.
    pub fn validate(&self, name: &str) -> Result<()> {
        if self.width < MIN_SIDE || self.height < MIN_SIDE {
            return Err(Error::image(
                name,
                format!(
                    "{}x{} is too small, the backbone needs at least {MIN_SIDE}x{MIN_SIDE} pixels",
                    self.width, self.height
                ),
            ));
        }
        if let Some(i) = self.data.iter().position(|v| !v.is_finite()) {
            let (plane, i) = (i / (self.width * self.height), i % (self.width * self.height));
            return Err(Error::image(
                name,
                format!("non-finite pixel at ({}, {}) in channel {plane}", i % self.width, i / self.width),
            ));
        }
        Ok(())
    }

    /// (W, H) as floats, the form keypoint normalisation uses.
    pub fn size(&self) -> (f32, f32) {
        (self.width as f32, self.height as f32)
    }
}

/// Checks keypoints for non-finite coordinates; `name` names the set in the error, and the
/// keypoints are numbered from 1 there.
pub fn validate_keypoints(keypoints: &[[f32; 2]], name: &str) -> Result<()> {
    match keypoints.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
        Some(i) => Err(Error::keypoints(
            name,
            format!("keypoint {} has a non-finite coordinate ({}, {})", i + 1, keypoints[i][0], keypoints[i][1]),
        )),
        None => Ok(()),
    }
}
