//! `man match-pairs`: the matcher graph on stored features, in hloc's `matches.h5` layout: a
//! group per pair, `name0.replace('/', '-')` holding `name1.replace('/', '-')`, with
//! `matches0` (int16, −1 unmatched) and `matching_scores0` (float16).

use std::path::Path;

use super::features::{Features, TURNED};
use super::h5::{Array, Entry, H5File};
use crate::error::{Error, Result};
use crate::pipeline::best_turn;
use crate::runtime::MatcherGraph;
use crate::vision::rotation::Turn;

/// hloc's `names_to_pair`.
pub fn pair_key(name0: &str, name1: &str) -> String {
    format!("{}/{}", name0.replace('/', "-"), name1.replace('/', "-"))
}

/// The most keypoints an image may have: `matches0` is int16.
pub const MAX_KEYPOINTS: usize = i16::MAX as usize;

/// Matches pairs on the features of one file.
pub struct FeatureMatcher<'a> {
    pub matcher: &'a MatcherGraph,
    pub features: &'a H5File,
    /// Names the features' origin in errors.
    pub origin: &'a Path,
    /// Also match image 1's turned descriptors (`extract --rotation-search`) and keep the best
    /// turn (`pipeline::best_turn`).
    pub rotation_search: bool,
}

impl FeatureMatcher<'_> {
    fn features(&self, name: &str) -> Result<Features> {
        let entry = self.features.entries.get(name).ok_or_else(|| {
            Error::data(self.origin.display(), format!("no features for `{name}`, which the pairs file names"))
        })?;
        let features = Features::read(entry, name, self.matcher.config.descriptor_dim, self.origin)?;
        if features.keypoints.len() > MAX_KEYPOINTS {
            return Err(Error::data(
                self.origin.display(),
                format!(
                    "`{name}` has {} keypoints, more than matches.h5's int16 indices can address ({MAX_KEYPOINTS}); extract fewer (--max-keypoints)",
                    features.keypoints.len()
                ),
            ));
        }
        Ok(features)
    }

    /// Checks that every image the pairs name has usable features, before any matching.
    pub fn check(&self, pairs: &[(String, String)]) -> Result<()> {
        super::pairs::images_of(pairs).into_iter().try_for_each(|name| self.features(name).map(|_| ()))
    }

    /// The matches entry of one pair.
    pub fn match_pair(&self, name0: &str, name1: &str) -> Result<Entry> {
        let (a, b) = (self.features(name0)?, self.features(name1)?);
        let out = match (self.rotation_search, &b.turned) {
            (false, _) => self.matcher.match_descriptors(
                [&a.keypoints, &b.keypoints],
                [&a.descriptors, &b.descriptors],
                [a.image_size, b.image_size],
            )?,
            (true, None) => {
                return Err(Error::data(
                    self.origin.display(),
                    format!(
                        "`{name1}` has no {TURNED}: extract with --rotation-search for match-pairs --rotation-search"
                    ),
                ))
            }
            (true, Some(turned)) => {
                let pixels = |(w, h): (f32, f32)| (w.round() as usize, h.round() as usize);
                let (size0, size1) = (pixels(a.image_size), pixels(b.image_size));
                let descriptors = std::iter::once(&b.descriptors).chain(turned);
                let outputs = Turn::ALL
                    .iter()
                    .zip(descriptors)
                    .map(|(turn, d1)| {
                        let kp1: Vec<[f32; 2]> = b.keypoints.iter().map(|&p| turn.point(p, size1)).collect();
                        let (w, h) = turn.size(size1);
                        self.matcher.match_descriptors(
                            [&a.keypoints, &kp1],
                            [&a.descriptors, d1],
                            [a.image_size, (w as f32, h as f32)],
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                best_turn(outputs, [&a.keypoints, &b.keypoints], [size0, size1]).0
            }
        };
        let matches0: Vec<i16> = out.matches.matches0.iter().map(|&j| j as i16).collect();
        let scores: Vec<f32> = out.matches.scores0.clone();
        Ok([
            ("matches0".to_string(), Array::i16(&matches0)),
            ("matching_scores0".to_string(), Array::f32(vec![scores.len()], &scores, true)),
        ]
        .into())
    }
}
