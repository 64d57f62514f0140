//! Ground truth of a generated pair (design §6): for every keypoint its correspondence in the
//! other view, its visibility there (the overlap label), its depth region, and the match
//! targets built from them.

use super::scene::{Camera, ScenePair, World};

/// design §6: a positive needs mutual nearest reprojections within this distance (pixels) …
pub const POSITIVE_RADIUS: f64 = 3.0;
/// … and a keypoint goes to the dustbin when nothing lies within this one.
pub const DUSTBIN_RADIUS: f64 = 5.0;

/// Depth regions of design §6, as the ψ heads see them: 0 near, 1 far (invalid is never a
/// target, since L_dee uses only keypoints with valid depth in both images).
pub type Region = f32;

/// What one keypoint is, geometrically.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeypointTruth {
    /// Camera depth in its own view; `None` on the sky.
    pub depth: Option<f64>,
    /// Where it lands in the other view and at which depth there, when it is seen there
    /// (inside the image, in front of the camera, not occluded).
    pub seen_at: Option<([f64; 2], f64)>,
}

impl KeypointTruth {
    pub fn overlap(&self) -> bool {
        self.seen_at.is_some()
    }
}

/// Ground truth of both keypoint sets of a pair.
#[derive(Clone, Debug)]
pub struct PairTruth {
    pub keypoints: [Vec<KeypointTruth>; 2],
    /// Otsu depth thresholds ε of view 0 and view 1; `None` for a planar pair, which has no
    /// depth regions (L_dee is skipped on it).
    pub thresholds: Option<[f64; 2]>,
    pub targets: MatchTargets,
}

/// The assignments L_match scores: positives i↔j and keypoints of either image that belong
/// in the dustbin. Everything else is ignored.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MatchTargets {
    pub positives: Vec<(usize, usize)>,
    pub unmatched0: Vec<usize>,
    pub unmatched1: Vec<usize>,
}

impl PairTruth {
    pub fn new(pair: &ScenePair, keypoints: [&[[f32; 2]]; 2]) -> Self {
        let [v0, v1] = &pair.views;
        Self::of_scene(&pair.world, [&v0.camera, &v1.camera], [&v0.depth, &v1.depth], keypoints)
    }

    /// The truth of keypoints in two views of `world` by `cameras`, whose depth maps give the
    /// depth regions' thresholds.
    pub fn of_scene(world: &World, cameras: [&Camera; 2], depths: [&[f32]; 2], keypoints: [&[[f32; 2]]; 2]) -> Self {
        let truth0 = truths(world, cameras[0], cameras[1], keypoints[0]);
        let truth1 = truths(world, cameras[1], cameras[0], keypoints[1]);
        let targets = match_targets(keypoints, [&truth0, &truth1]);
        Self {
            keypoints: [truth0, truth1],
            thresholds: Some([otsu_threshold(depths[0]), otsu_threshold(depths[1])]),
            targets,
        }
    }

    /// The truth of a planar pair (a homography): correspondences and visibility, no depth.
    pub fn planar(keypoints: [Vec<KeypointTruth>; 2], targets: MatchTargets) -> Self {
        Self { keypoints, thresholds: None, targets }
    }

    /// ψ targets of design §6 for the keypoints of `image` (0 or 1): the region in the
    /// keypoint's own view (`own`) and the region of its correspondence in the other view
    /// (`cross`), with the keypoint indices they apply to (in the overlap, valid depth in both).
    pub fn depth_targets(&self, image: usize) -> DepthTargets {
        let mut out = DepthTargets::default();
        let Some(thresholds) = self.thresholds else { return out };
        let (own_threshold, other_threshold) = (thresholds[image], thresholds[1 - image]);
        for (i, truth) in self.keypoints[image].iter().enumerate() {
            if let (Some(depth), Some((_, other_depth))) = (truth.depth, truth.seen_at) {
                out.indices.push(i as u32);
                out.own.push(region(depth, own_threshold));
                out.cross.push(region(other_depth, other_threshold));
            }
        }
        out
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct DepthTargets {
    pub indices: Vec<u32>,
    pub own: Vec<Region>,
    pub cross: Vec<Region>,
}

fn region(depth: f64, threshold: f64) -> Region {
    if depth < threshold {
        0.0
    } else {
        1.0
    }
}

fn truths(world: &World, own: &Camera, other: &Camera, keypoints: &[[f32; 2]]) -> Vec<KeypointTruth> {
    keypoints
        .iter()
        .map(|&[x, y]| {
            let Some(hit) = world.cast_pixel(own, x as f64, y as f64) else {
                return KeypointTruth { depth: None, seen_at: None };
            };
            let seen_at =
                other.project(&hit.point).filter(|(pixel, _)| other.contains(*pixel)).filter(|(pixel, depth)| {
                    // Seen unless something nearer lies on the other camera's ray.
                    world.cast_pixel(other, pixel[0], pixel[1]).is_some_and(|h| h.depth > depth * (1.0 - 1e-6) - 1e-6)
                });
            KeypointTruth { depth: Some(hit.depth), seen_at }
        })
        .collect()
}

/// SuperGlue's rule (design §6) on symmetric reprojection distances: i↔j is positive when each
/// is the other's nearest within 3 px, where the distance of i and j is the larger of
/// |proj(i) − j| (in view 1) and |i − proj(j)| (in view 0). A keypoint with no reprojection
/// (unseen or on the sky) only counts as dustbin when it has depth: a sky point could match.
pub fn match_targets(keypoints: [&[[f32; 2]]; 2], truth: [&[KeypointTruth]; 2]) -> MatchTargets {
    let (m, n) = (keypoints[0].len(), keypoints[1].len());
    let distance = |i: usize, j: usize| -> f64 {
        let one_way = |from: usize, a: usize, b: usize| {
            truth[from][a].seen_at.map_or(f64::INFINITY, |(p, _)| {
                let q = keypoints[1 - from][b];
                (p[0] - q[0] as f64).hypot(p[1] - q[1] as f64)
            })
        };
        one_way(0, i, j).max(one_way(1, j, i))
    };
    let d: Vec<f64> = (0..m * n).map(|k| distance(k / n, k % n)).collect();
    let nearest_in_row = |i: usize| (0..n).min_by(|&a, &b| d[i * n + a].total_cmp(&d[i * n + b]));
    let nearest_in_column = |j: usize| (0..m).min_by(|&a, &b| d[a * n + j].total_cmp(&d[b * n + j]));
    let mut targets = MatchTargets::default();
    for i in 0..m {
        if let Some(j) = nearest_in_row(i) {
            if d[i * n + j] < POSITIVE_RADIUS && nearest_in_column(j) == Some(i) {
                targets.positives.push((i, j));
            }
        }
    }
    let row_min = |i: usize| (0..n).map(|j| d[i * n + j]).fold(f64::INFINITY, f64::min);
    let column_min = |j: usize| (0..m).map(|i| d[i * n + j]).fold(f64::INFINITY, f64::min);
    targets.unmatched0 = (0..m).filter(|&i| truth[0][i].depth.is_some() && row_min(i) > DUSTBIN_RADIUS).collect();
    targets.unmatched1 = (0..n).filter(|&j| truth[1][j].depth.is_some() && column_min(j) > DUSTBIN_RADIUS).collect();
    targets
}

/// Otsu's threshold ε on the valid (finite) depths of a depth map, through imageproc's
/// 8-bit Otsu on depths quantised over their range: ε is the upper edge of the last level
/// of the near class. `INFINITY` (everything near) when no depth or a single depth is valid.
pub fn otsu_threshold(depth: &[f32]) -> f64 {
    let valid: Vec<f64> = depth.iter().filter(|d| d.is_finite()).map(|&d| d as f64).collect();
    let (lo, hi) = valid.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &d| (lo.min(d), hi.max(d)));
    if valid.is_empty() || hi - lo < 1e-9 {
        return f64::INFINITY;
    }
    let levels: Vec<u8> = valid.iter().map(|d| ((d - lo) / (hi - lo) * 255.0).round() as u8).collect();
    let image = image::GrayImage::from_raw(levels.len() as u32, 1, levels).expect("one row of the right length");
    let level = imageproc::contrast::otsu_level(&image) as f64;
    lo + (level + 0.5) / 255.0 * (hi - lo)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::image::Image;
    use crate::train::scene::{Plane, Texture, View};

    fn camera(x: f64) -> Camera {
        Camera {
            k: [[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]],
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t: [-x, 0.0, 0.0],
            width: 101,
            height: 81,
        }
    }

    fn plane(origin: [f64; 3], width: f64, height: f64) -> Plane {
        Plane {
            origin,
            edge_u: [width, 0.0, 0.0],
            edge_v: [0.0, height, 0.0],
            texture: Arc::new(Texture::new(Image { width: 16, height: 16, channels: 1, data: vec![0.5; 256] })),
            texels_per_metre: 10.0,
            texture_offset: [0.0; 2],
            gain: 1.0,
            bias: 0.0,
        }
    }

    /// A far wall at z = 10 from y = −3 m down (image rows below 10 px in view 0), sky above
    /// it, and a near square at z = 2 (±0.25 m, ±12.5 px). Camera 1 is camera 0 moved 1 m to
    /// the right, so a point at depth z appears 100/z px further left in view 1.
    fn scene() -> ScenePair {
        let world = World { planes: vec![plane([-8.0, -3.0, 10.0], 16.0, 9.0), plane([-0.25, -0.25, 2.0], 0.5, 0.5)] };
        let views = [View::render(&world, camera(0.0)), View::render(&world, camera(1.0))];
        ScenePair { world, views }
    }

    #[test]
    fn correspondence_visibility_occlusion_and_region_on_a_known_scene() {
        let pair = scene();
        let kp0 = [
            [50.0, 40.0], // near square, depth 2: at x = 50 − 50 in view 1
            [80.0, 40.0], // wall, depth 10: at x = 80 − 10 in view 1
            [0.0, 40.0],  // wall, but at x = −10 in view 1: outside
            [50.0, 15.0], // wall above the near square: at (40, 15) in view 1, no keypoint near
        ];
        let kp1 = [
            [0.0, 40.0],  // kp0[0]
            [70.0, 40.0], // kp0[1]
            [40.0, 40.0], // wall point (0, 0, 10), which view 0 sees behind the near square
        ];
        let truth = PairTruth::new(&pair, [&kp0, &kp1]);
        let t0 = &truth.keypoints[0];
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9;
        assert_eq!(t0[0].depth, Some(2.0));
        assert!(close(t0[0].seen_at.unwrap().0, [0.0, 40.0]));
        assert!(close(t0[1].seen_at.unwrap().0, [70.0, 40.0]) && t0[1].seen_at.unwrap().1 == 10.0);
        assert_eq!((t0[2].depth, t0[2].seen_at), (Some(10.0), None), "projects outside view 1");
        assert!(close(t0[3].seen_at.unwrap().0, [40.0, 15.0]));
        let t1 = &truth.keypoints[1];
        assert_eq!((t1[2].depth, t1[2].seen_at), (Some(10.0), None), "occluded by the near square in view 0");
        // Otsu separates the near square from the wall in both views.
        assert!(truth.thresholds.unwrap().iter().all(|&e| e > 2.0 && e < 10.0), "{:?}", truth.thresholds);
        assert_eq!(truth.targets.positives, vec![(0, 0), (1, 1)]);
        assert_eq!(truth.targets.unmatched0, vec![2, 3]);
        assert_eq!(truth.targets.unmatched1, vec![2]);
        let d0 = truth.depth_targets(0);
        assert_eq!(d0, DepthTargets { indices: vec![0, 1, 3], own: vec![0.0, 1.0, 1.0], cross: vec![0.0, 1.0, 1.0] });
    }

    #[test]
    fn sky_keypoints_are_neither_positive_nor_dustbin() {
        let pair = scene();
        let sky = [[50.0, 5.0]];
        let truth = PairTruth::new(&pair, [&sky, &sky]);
        assert_eq!(truth.keypoints[0][0], KeypointTruth { depth: None, seen_at: None });
        assert_eq!(truth.targets, MatchTargets::default());
    }

    #[test]
    fn otsu_splits_two_depth_clusters() {
        let depth: Vec<f32> =
            (0..100).map(|i| if i < 30 { 2.0 + i as f32 * 0.01 } else { 9.0 }).chain([f32::NAN]).collect();
        let e = otsu_threshold(&depth);
        assert!(e > 2.3 && e < 9.0, "{e}");
        assert_eq!(otsu_threshold(&[f32::NAN, 3.0]), f64::INFINITY);
    }
}
