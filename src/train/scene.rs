//! Piecewise-planar worlds with exact geometry, the training data of MAN (design §6).
//!
//! A world is a few textured rectangles: a far background wall (with sky above it, the region
//! without depth), often a ground plane, and near pieces that occlude the background. Two
//! pinhole cameras look at it from random poses. Everything is analytic, so the ground truth
//! of any sub-pixel keypoint (where it lands in the other view, whether it is seen there, its
//! depth) comes from ray casting rather than from interpolated depth maps.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::linalg::{dot, mul, mul_vec, norm, rotation_from_vector, transpose};
use crate::geometry::Mat3;
use crate::image::Image;

type Vec3 = [f64; 3];

fn sub(a: &Vec3, b: &Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: &Vec3, b: &Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn scaled(a: &Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn add(a: &Vec3, b: &Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// A texture and its box-filtered mip levels, so far planes are not aliased.
pub struct Texture {
    levels: Vec<Image>,
}

impl Texture {
    pub fn new(image: Image) -> Self {
        let mut levels = vec![image];
        while let Some(last) = levels.last().filter(|l| l.width >= 16 && l.height >= 16) {
            let (w, h) = (last.width / 2, last.height / 2);
            let at = |x: usize, y: usize| last.data[y * last.width + x];
            let data = (0..w * h)
                .map(|i| {
                    let (x, y) = (2 * (i % w), 2 * (i / w));
                    0.25 * (at(x, y) + at(x + 1, y) + at(x, y + 1) + at(x + 1, y + 1))
                })
                .collect();
            levels.push(Image { width: w, height: h, channels: 1, data });
        }
        Self { levels }
    }

    /// Bilinear lookup at texel (x, y) of level 0, tiled, on the level where one screen pixel
    /// covers about one texel (`footprint` = level-0 texels per pixel).
    fn sample(&self, x: f64, y: f64, footprint: f64) -> f32 {
        let level = (footprint.max(1.0).log2().floor() as usize).min(self.levels.len() - 1);
        let image = &self.levels[level];
        let scale = (1u64 << level) as f64;
        let (x, y) = (x / scale - 0.5, y / scale - 0.5);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (w, h) = (image.width as i64, image.height as i64);
        let at = |xi: f64, yi: f64| {
            let (xi, yi) = ((xi as i64).rem_euclid(w), (yi as i64).rem_euclid(h));
            image.data[(yi * w + xi) as usize]
        };
        let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1.0, y0) * fx;
        let bottom = at(x0, y0 + 1.0) * (1.0 - fx) + at(x0 + 1.0, y0 + 1.0) * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

/// A textured rectangle `origin + a·edge_u + b·edge_v`, a, b ∈ [0, 1], edges orthogonal.
pub struct Plane {
    pub origin: Vec3,
    pub edge_u: Vec3,
    pub edge_v: Vec3,
    pub texture: Arc<Texture>,
    /// Level-0 texels per metre along both edges.
    pub texels_per_metre: f64,
    pub texture_offset: [f64; 2],
    /// Surface brightness and contrast: a property of the world, the same in both views.
    pub gain: f32,
    pub bias: f32,
}

/// A ray's first hit: the plane, the ray parameter (camera depth for rays with z_cam = 1)
/// and the point.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub plane: usize,
    pub depth: f64,
    pub point: Vec3,
}

impl Plane {
    fn normal(&self) -> Vec3 {
        cross(&self.edge_u, &self.edge_v)
    }

    /// Ray parameter s > 0 where `centre + s·direction` meets the rectangle, and (a, b) there.
    fn intersect(&self, centre: &Vec3, direction: &Vec3) -> Option<(f64, [f64; 2])> {
        let n = self.normal();
        let denominator = dot(&n, direction);
        if denominator.abs() < 1e-12 {
            return None;
        }
        let s = dot(&n, &sub(&self.origin, centre)) / denominator;
        if s <= 1e-6 {
            return None;
        }
        let local = sub(&add(centre, &scaled(direction, s)), &self.origin);
        let a = dot(&local, &self.edge_u) / dot(&self.edge_u, &self.edge_u);
        let b = dot(&local, &self.edge_v) / dot(&self.edge_v, &self.edge_v);
        ((0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b)).then_some((s, [a, b]))
    }
}

/// A pinhole camera: pixel ~ K·(R·X + t), pixel (0, 0) the centre of the top-left pixel.
#[derive(Clone, Debug)]
pub struct Camera {
    pub k: Mat3,
    pub r: Mat3,
    pub t: Vec3,
    pub width: usize,
    pub height: usize,
}

impl Camera {
    pub fn centre(&self) -> Vec3 {
        scaled(&mul_vec(&transpose(&self.r), &self.t), -1.0)
    }

    /// World direction of the ray through pixel (x, y), scaled so its camera z is 1.
    pub fn ray(&self, x: f64, y: f64) -> Vec3 {
        let k = &self.k;
        let yc = (y - k[1][2]) / k[1][1];
        let xc = (x - k[0][2] - k[0][1] * yc) / k[0][0];
        mul_vec(&transpose(&self.r), &[xc, yc, 1.0])
    }

    /// Pixel and camera depth of a world point; `None` behind the camera.
    pub fn project(&self, point: &Vec3) -> Option<([f64; 2], f64)> {
        let c = add(&mul_vec(&self.r, point), &self.t);
        if c[2] <= 1e-6 {
            return None;
        }
        let p = mul_vec(&self.k, &c);
        Some(([p[0] / p[2], p[1] / p[2]], c[2]))
    }

    pub fn contains(&self, [x, y]: [f64; 2]) -> bool {
        x >= -0.5 && y >= -0.5 && x <= self.width as f64 - 0.5 && y <= self.height as f64 - 0.5
    }
}

/// Relative pose T_0to1 of two cameras: X1 = R·X0 + t.
pub fn relative_pose(a: &Camera, b: &Camera) -> (Mat3, Vec3) {
    let r = mul(&b.r, &transpose(&a.r));
    let t = sub(&b.t, &mul_vec(&r, &a.t));
    (r, t)
}

pub struct World {
    pub planes: Vec<Plane>,
}

impl World {
    /// The first plane hit by the ray `centre + s·direction`, s > 0.
    pub fn cast(&self, centre: &Vec3, direction: &Vec3) -> Option<Hit> {
        self.planes
            .iter()
            .enumerate()
            .filter_map(|(plane, p)| p.intersect(centre, direction).map(|(s, _)| (plane, s)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(plane, depth)| Hit { plane, depth, point: add(centre, &scaled(direction, depth)) })
    }

    /// What camera `camera` sees at pixel (x, y).
    pub fn cast_pixel(&self, camera: &Camera, x: f64, y: f64) -> Option<Hit> {
        self.cast(&camera.centre(), &camera.ray(x, y))
    }

    /// Radiance along a ray: the plane's texture, or the sky, which depends on the direction
    /// only (it is at infinity), so both views agree on it.
    fn shade(&self, centre: &Vec3, direction: &Vec3, pixel_focal: f64) -> f32 {
        let Some(hit) = self.cast(centre, direction) else {
            let d = scaled(direction, 1.0 / norm(direction));
            return (0.75 - 0.35 * d[1] as f32 + 0.03 * (7.0 * d[0] + 3.0 * d[1]).sin() as f32).clamp(0.0, 1.0);
        };
        let plane = &self.planes[hit.plane];
        let local = sub(&hit.point, &plane.origin);
        let (lu, lv) = (norm(&plane.edge_u), norm(&plane.edge_v));
        let a = dot(&local, &plane.edge_u) / lu;
        let b = dot(&local, &plane.edge_v) / lv;
        // Metres covered by one pixel, grown by the obliqueness of the view.
        let cosine = (dot(&plane.normal(), direction).abs() / (norm(&plane.normal()) * norm(direction))).max(0.2);
        let footprint = plane.texels_per_metre * hit.depth / pixel_focal / cosine;
        let texel = plane.texture.sample(
            a * plane.texels_per_metre + plane.texture_offset[0],
            b * plane.texels_per_metre + plane.texture_offset[1],
            footprint,
        );
        (plane.gain * texel + plane.bias).clamp(0.0, 1.0)
    }
}

/// One rendered view: the image and its depth map (camera z, NaN where there is no depth).
pub struct View {
    pub camera: Camera,
    pub image: Image,
    pub depth: Vec<f32>,
}

impl View {
    /// Renders with 2×2 supersampling; depth is cast at pixel centres.
    pub fn render(world: &World, camera: Camera) -> Self {
        let (w, h) = (camera.width, camera.height);
        let centre = camera.centre();
        let focal = 0.5 * (camera.k[0][0] + camera.k[1][1]);
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let mut sum = 0.0;
                for (dx, dy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                    sum += world.shade(&centre, &camera.ray(x as f64 + dx, y as f64 + dy), 2.0 * focal);
                }
                data.push(0.25 * sum);
            }
        }
        let depth = Self::depth_map(world, &camera);
        Self { camera, image: Image { width: w, height: h, channels: 1, data }, depth }
    }

    /// The camera's depth map (NaN on the sky) without the image: what the labels need of a
    /// view whose image is not looked at again.
    pub fn depth_map(world: &World, camera: &Camera) -> Vec<f32> {
        let centre = camera.centre();
        (0..camera.height)
            .flat_map(|y| (0..camera.width).map(move |x| (x, y)))
            .map(|(x, y)| world.cast(&centre, &camera.ray(x as f64, y as f64)).map_or(f32::NAN, |hit| hit.depth as f32))
            .collect()
    }
}

/// Ranges of the random worlds and poses.
#[derive(Clone, Debug)]
pub struct SceneParams {
    pub width: usize,
    pub height: usize,
}

/// A random world and two cameras looking at it, both views rendered.
pub struct ScenePair {
    pub world: World,
    pub views: [View; 2],
}

/// The texture pool the generator draws from: photos and procedural textures.
pub struct TexturePool {
    pub textures: Vec<Arc<Texture>>,
}

impl TexturePool {
    /// `photos` plus `procedural` generated textures of 256×256.
    pub fn new(photos: Vec<Image>, procedural: usize, seed: u64) -> Self {
        let generated = (0..procedural as u64).map(|i| crate::vision::synthetic::texture(256, 256, seed ^ (i << 20)));
        let textures = photos.into_iter().chain(generated).map(|t| Arc::new(Texture::new(t))).collect();
        Self { textures }
    }

    fn pick(&self, rng: &mut ChaCha8Rng) -> Arc<Texture> {
        self.textures[rng.random_range(0..self.textures.len())].clone()
    }
}

/// How far the second camera of a pair moves from the first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Motion {
    /// Training's: up to 0.9 m sideways, a roll of at most ±0.15 rad, similar focal lengths.
    Small,
    /// A hold-out's large viewpoint changes: up to 4 m sideways and 3 m forward, a roll of up
    /// to ±1 rad and 0.5–2× zoom (scale changes), so that nearby positions are no hint of a
    /// match.
    Wide,
}

impl ScenePair {
    pub fn generate(params: &SceneParams, textures: &TexturePool, seed: u64) -> Self {
        Self::generate_with(params, textures, seed, Motion::Small)
    }

    pub fn generate_with(params: &SceneParams, textures: &TexturePool, seed: u64, motion: Motion) -> Self {
        let (world, [camera0, camera1]) = Self::stage(params, textures, seed, motion);
        let views = [View::render(&world, camera0), View::render(&world, camera1)];
        Self { world, views }
    }

    /// The world and the two cameras of pair `seed`, not rendered: what its ground truth
    /// needs once its images have been seen.
    pub fn stage(params: &SceneParams, textures: &TexturePool, seed: u64, motion: Motion) -> (World, [Camera; 2]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let world = random_world(textures, &mut rng);
        let camera0 = random_camera(params, &mut rng, [0.0; 3], [0.0, 0.0, 1.0]);
        let camera1 = match motion {
            Motion::Small => {
                let centre = [rng.random_range(-0.9..0.9), rng.random_range(-0.35..0.35), rng.random_range(-0.8..0.8)];
                let target = [rng.random_range(-1.2..1.2), rng.random_range(-0.6..0.6), rng.random_range(5.0..9.0)];
                random_camera(params, &mut rng, centre, target)
            }
            Motion::Wide => {
                let centre = [rng.random_range(-4.0..4.0), rng.random_range(-0.8..0.8), rng.random_range(-1.0..3.0)];
                let target = [rng.random_range(-1.5..1.5), rng.random_range(-0.8..0.8), rng.random_range(5.0..9.0)];
                let mut camera = random_camera_with(params, &mut rng, centre, target, 1.0);
                let zoom = rng.random_range(0.5..2.0);
                (camera.k[0][0], camera.k[1][1]) = (camera.k[0][0] * zoom, camera.k[1][1] * zoom);
                camera
            }
        };
        (world, [camera0, camera1])
    }
}

/// A random world seen by several cameras on a sideways arc in front of it, all looking at
/// one point of it: the multi-view scenes of the structure-from-motion test.
pub struct SceneViews {
    pub world: World,
    pub views: Vec<View>,
}

impl SceneViews {
    pub fn generate(params: &SceneParams, textures: &TexturePool, seed: u64, count: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let world = random_world(textures, &mut rng);
        let target = [0.0, 0.0, 7.0];
        // One camera (the same intrinsics) takes every view, as in most collections.
        let mut k = None;
        let views = (0..count)
            .map(|i| {
                // -0.5 … 0.5 along the arc: 2.4 m of baseline at 7-14 m from the scene.
                let s = i as f64 / (count.max(2) - 1) as f64 - 0.5;
                let centre = [2.4 * s, rng.random_range(-0.15..0.15), 0.6 * (1.0 - 4.0 * s * s)];
                let mut camera = random_camera(params, &mut rng, centre, target);
                camera.k = *k.get_or_insert(camera.k);
                View::render(&world, camera)
            })
            .collect();
        Self { world, views }
    }
}

/// Looks from `centre` towards `target`, with a small
/// roll and random intrinsics.
fn random_camera(params: &SceneParams, rng: &mut ChaCha8Rng, centre: Vec3, target: Vec3) -> Camera {
    random_camera_with(params, rng, centre, target, 0.15)
}

/// As `random_camera`, with a roll of up to ±`max_roll` radians.
fn random_camera_with(params: &SceneParams, rng: &mut ChaCha8Rng, centre: Vec3, target: Vec3, max_roll: f64) -> Camera {
    let (w, h) = (params.width as f64, params.height as f64);
    let focal = w * rng.random_range(0.8..1.25);
    let k = [
        [focal * rng.random_range(0.97..1.03), 0.0, (w - 1.0) / 2.0 + rng.random_range(-0.03..0.03) * w],
        [0.0, focal, (h - 1.0) / 2.0 + rng.random_range(-0.03..0.03) * h],
        [0.0, 0.0, 1.0],
    ];
    let forward = sub(&target, &centre);
    let z = scaled(&forward, 1.0 / norm(&forward));
    let x = cross(&[0.0, 1.0, 0.0], &z);
    let x = scaled(&x, 1.0 / norm(&x));
    let y = cross(&z, &x);
    let look = [x, y, z]; // rows: camera axes in world coordinates
    let roll = rotation_from_vector(&[0.0, 0.0, rng.random_range(-max_roll..max_roll)]);
    let r = mul(&roll, &look);
    let t = scaled(&mul_vec(&r, &centre), -1.0);
    Camera { k, r, t, width: params.width, height: params.height }
}

fn random_world(textures: &TexturePool, rng: &mut ChaCha8Rng) -> World {
    let plane = |rng: &mut ChaCha8Rng, origin: Vec3, edge_u: Vec3, edge_v: Vec3| Plane {
        origin,
        edge_u,
        edge_v,
        texture: textures.pick(rng),
        texels_per_metre: rng.random_range(40.0..140.0),
        texture_offset: [rng.random_range(0.0..1000.0), rng.random_range(0.0..1000.0)],
        gain: rng.random_range(0.6..1.2),
        bias: rng.random_range(-0.15..0.2),
    };
    let mut planes = Vec::new();
    // Far wall, its top edge somewhere in the upper part of the view: sky above it.
    let far = rng.random_range(9.0..14.0);
    let top = -far * rng.random_range(0.05..0.35);
    let half_width = far * 1.6;
    planes.push(plane(rng, [-half_width, top, far], [2.0 * half_width, 0.0, 0.0], [0.0, far * 1.5, 0.0]));
    // Ground, half of the time: a depth gradient from near to far.
    if rng.random_bool(0.5) {
        let ground = rng.random_range(1.2..2.0);
        planes.push(plane(rng, [-half_width, ground, 0.5], [2.0 * half_width, 0.0, 0.0], [0.0, 0.0, far - 0.5]));
    }
    // Near pieces, tilted, in front of the wall.
    for _ in 0..rng.random_range(2..=4) {
        let (width, height) = (rng.random_range(0.8..2.5), rng.random_range(0.8..2.5));
        let depth = rng.random_range(2.5..6.0);
        let centre = [rng.random_range(-1.8..1.8), rng.random_range(-1.0..1.0), depth];
        let tilt = rotation_from_vector(&[
            rng.random_range(-0.4..0.4),
            rng.random_range(-0.6..0.6),
            rng.random_range(-0.3..0.3),
        ]);
        let edge_u = mul_vec(&tilt, &[width, 0.0, 0.0]);
        let edge_v = mul_vec(&tilt, &[0.0, height, 0.0]);
        let origin = sub(&centre, &add(&scaled(&edge_u, 0.5), &scaled(&edge_v, 0.5)));
        planes.push(plane(rng, origin, edge_u, edge_v));
    }
    World { planes }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat_texture() -> Arc<Texture> {
        Arc::new(Texture::new(Image { width: 16, height: 16, channels: 1, data: vec![0.5; 256] }))
    }

    fn camera(centre: Vec3) -> Camera {
        let k = [[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]];
        let r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        Camera { k, r, t: scaled(&centre, -1.0), width: 100, height: 80 }
    }

    /// The median image displacement of the wall and pieces seen from view 0 into view 1, in
    /// pixels at 80 px width, over pairs of a motion.
    fn median_displacement(motion: Motion) -> f64 {
        let params = SceneParams { width: 80, height: 60 };
        let textures = TexturePool::new(Vec::new(), 1, 0);
        let mut moved = Vec::new();
        for seed in 0..12 {
            let pair = ScenePair::generate_with(&params, &textures, seed, motion);
            let [a, b] = [&pair.views[0].camera, &pair.views[1].camera];
            for (x, y) in (0..80).step_by(8).flat_map(|x| (0..60).step_by(8).map(move |y| (x as f64, y as f64))) {
                let Some(hit) = pair.world.cast(&a.centre(), &a.ray(x, y)) else { continue };
                let point = add(&a.centre(), &scaled(&a.ray(x, y), hit.depth));
                if let Some((p, _)) =
                    b.project(&point).filter(|(p, _)| (0.0..80.0).contains(&p[0]) && (0.0..60.0).contains(&p[1]))
                {
                    moved.push(((p[0] - x).powi(2) + (p[1] - y).powi(2)).sqrt());
                }
            }
        }
        moved.sort_by(f64::total_cmp);
        moved[moved.len() / 2]
    }

    #[test]
    fn wide_pairs_move_points_much_further_than_training_pairs() {
        let (small, wide) = (median_displacement(Motion::Small), median_displacement(Motion::Wide));
        assert!(wide > 2.0 * small, "median displacement {wide:.1} px (wide) against {small:.1} px (small)");
    }

    #[test]
    fn rays_project_back_to_their_pixel() {
        let cam = random_camera(
            &SceneParams { width: 160, height: 120 },
            &mut ChaCha8Rng::seed_from_u64(3),
            [0.3, -0.1, 0.2],
            [0.5, 0.2, 7.0],
        );
        let point = add(&cam.centre(), &scaled(&cam.ray(17.25, 93.5), 4.0));
        let (pixel, depth) = cam.project(&point).unwrap();
        assert!((pixel[0] - 17.25).abs() < 1e-9 && (pixel[1] - 93.5).abs() < 1e-9);
        assert!((depth - 4.0).abs() < 1e-9, "a ray with camera z = 1 reaches depth s at parameter s");
    }

    #[test]
    fn the_nearest_plane_occludes_and_sky_has_no_depth() {
        let plane = |z: f64| Plane {
            origin: [-1.0, -1.0, z],
            edge_u: [2.0, 0.0, 0.0],
            edge_v: [0.0, 2.0, 0.0],
            texture: flat_texture(),
            texels_per_metre: 10.0,
            texture_offset: [0.0; 2],
            gain: 1.0,
            bias: 0.0,
        };
        let world = World { planes: vec![plane(8.0), plane(3.0)] };
        let view = View::render(&world, camera([0.0; 3]));
        let at = |x: usize, y: usize| view.depth[y * 100 + x];
        // The near square spans ±1 m at 3 m: ±33 px around the principal point.
        assert!((at(50, 40) - 3.0).abs() < 1e-5);
        // Outside it, the far square (±12.5 px at 8 m) is hidden everywhere, so the rest is sky.
        assert!(at(5, 5).is_nan() && at(95, 75).is_nan());
        let hit = world.cast_pixel(&view.camera, 49.5, 39.5).unwrap();
        assert_eq!((hit.plane, hit.depth), (1, 3.0));
    }
}
