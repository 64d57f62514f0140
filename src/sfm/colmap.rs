//! `man colmap`: a COLMAP database (the current schema, with its trivial rigs and frames: one
//! rig and one frame per camera and image) from hloc-style features and matches, and with
//! `verify` our own two-view geometry for every pair, since COLMAP's mapper only uses
//! verified pairs. COLMAP's conventions: keypoints are float32 with (0, 0) the corner of the
//! top-left pixel (ours is its centre: +0.5), matches uint32, `pair_id = id1 · 2147483647 +
//! id2` with id1 < id2 (the match columns swap otherwise).

use std::path::Path;

use rusqlite::{params, Connection};

use super::features::Features;
use super::h5::H5File;
use super::matching::pair_key;
use crate::choice::named_choices;
use crate::error::{Error, Result};
use crate::geometry::essential::ransac_essential;
use crate::geometry::homography::ransac_homography;
use crate::geometry::linalg::mul;
use crate::geometry::Mat3;

/// COLMAP's camera models we write, with their ids and the parameters from a focal prior.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraModel {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    Opencv,
}

named_choices!(CameraModel, "camera model", {
    SimplePinhole => "SIMPLE_PINHOLE",
    Pinhole => "PINHOLE",
    SimpleRadial => "SIMPLE_RADIAL",
    Radial => "RADIAL",
    Opencv => "OPENCV",
});

impl CameraModel {
    fn id(self) -> i64 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::Opencv => 4,
        }
    }

    /// COLMAP's order: f or fx, fy; cx, cy; distortion at zero.
    fn params(self, f: f64, cx: f64, cy: f64) -> Vec<f64> {
        match self {
            CameraModel::SimplePinhole => vec![f, cx, cy],
            CameraModel::Pinhole => vec![f, f, cx, cy],
            CameraModel::SimpleRadial => vec![f, cx, cy, 0.0],
            CameraModel::Radial => vec![f, cx, cy, 0.0, 0.0],
            CameraModel::Opencv => vec![f, f, cx, cy, 0.0, 0.0, 0.0, 0.0],
        }
    }
}

/// How the database is made.
#[derive(Clone, Copy, Debug)]
pub struct DatabaseOptions {
    pub camera_model: CameraModel,
    /// The focal length prior is this times the longest image side (COLMAP's default 1.2).
    pub focal_factor: f64,
    /// One camera for every image (all taken with the same camera and size).
    pub single_camera: bool,
    /// Fill `two_view_geometries` with verified inliers.
    pub verify: bool,
    /// Also store every image's descriptors as COLMAP 4 stores ALIKED's (`descriptors`: float32
    /// rows, `cols` in bytes, type `ALIKED_N16ROT`), which its ONNX LightGlue matcher slot
    /// reads, so that `man export --graph colmap` runs there.
    pub descriptors: bool,
}

/// What went into the database.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DatabaseSummary {
    pub images: usize,
    pub pairs: usize,
    pub verified: usize,
}

/// COLMAP's `pair_id` of two image ids, and whether the match columns must be swapped.
pub fn pair_id(id0: i64, id1: i64) -> (i64, bool) {
    let (a, b) = (id0.min(id1), id0.max(id1));
    (a * 2_147_483_647 + b, id0 > id1)
}

/// The keypoint blob COLMAP reads: float32 (x, y) rows with its pixel-corner origin.
pub fn keypoint_blob(keypoints: &[[f32; 2]]) -> Vec<u8> {
    keypoints.iter().flat_map(|&[x, y]| [x + 0.5, y + 0.5]).flat_map(f32::to_le_bytes).collect()
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS rigs (rig_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    ref_sensor_id INTEGER NOT NULL, ref_sensor_type INTEGER NOT NULL);
CREATE UNIQUE INDEX IF NOT EXISTS rig_ref_sensor_assignment ON rigs(ref_sensor_id, ref_sensor_type);
CREATE TABLE IF NOT EXISTS rig_sensors (rig_id INTEGER NOT NULL, sensor_id INTEGER NOT NULL,
    sensor_type INTEGER NOT NULL, sensor_from_rig BLOB,
    FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE);
CREATE UNIQUE INDEX IF NOT EXISTS rig_sensor_assignment ON rig_sensors(sensor_id, sensor_type);
CREATE TABLE IF NOT EXISTS cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB,
    prior_focal_length INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS frames (frame_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    rig_id INTEGER NOT NULL, FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS frame_data (frame_id INTEGER NOT NULL, data_id INTEGER NOT NULL,
    sensor_id INTEGER NOT NULL, sensor_type INTEGER NOT NULL,
    FOREIGN KEY(frame_id) REFERENCES frames(frame_id) ON DELETE CASCADE);
CREATE UNIQUE INDEX IF NOT EXISTS frame_sensor_assignment ON frame_data(data_id, sensor_type);
CREATE TABLE IF NOT EXISTS images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
    name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL,
    CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647),
    FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE UNIQUE INDEX IF NOT EXISTS index_name ON images(name);
CREATE TABLE IF NOT EXISTS pose_priors (pose_prior_id INTEGER PRIMARY KEY NOT NULL,
    corr_data_id INTEGER NOT NULL, corr_sensor_id INTEGER NOT NULL, corr_sensor_type INTEGER NOT NULL,
    position BLOB, position_covariance BLOB, gravity BLOB, coordinate_system INTEGER NOT NULL);
CREATE UNIQUE INDEX IF NOT EXISTS pose_prior_data_assignment ON pose_priors(corr_data_id, corr_sensor_id, corr_sensor_type);
CREATE TABLE IF NOT EXISTS keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
    cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS descriptors (image_id INTEGER PRIMARY KEY NOT NULL, type INTEGER NOT NULL,
    rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB,
    FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE IF NOT EXISTS matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
    cols INTEGER NOT NULL, data BLOB);
CREATE TABLE IF NOT EXISTS two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL,
    rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL,
    F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB, camera1 BLOB, camera2 BLOB);
";

/// COLMAP 4's `FeatureExtractorType` of descriptors that its ALIKED LightGlue slot accepts.
const ALIKED_N16ROT: i64 = 1;

/// COLMAP's two-view configurations we give.
const DEGENERATE: i64 = 1;
const CALIBRATED: i64 = 2;
const PLANAR_OR_PANORAMIC: i64 = 6;
/// COLMAP's verification defaults: 4 px, 15 inliers, planar when H explains 80 % of E's inliers.
const MAX_ERROR_PX: f64 = 4.0;
const MIN_INLIERS: usize = 15;
const PLANAR_RATIO: f64 = 0.8;

fn sql(path: &Path) -> impl Fn(rusqlite::Error) -> Error + '_ {
    move |e| Error::output(path.display(), "the COLMAP database").caused_by(e)
}

fn blob_f64(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn flat(m: &Mat3) -> Vec<f64> {
    m.iter().flatten().copied().collect()
}

/// The verified inlier matches of one pair and COLMAP's record of their geometry:
/// (inliers, config, F, E, H).
fn verify(a: &Features, b: &Features, k: [Mat3; 2], matches: &[[u32; 2]]) -> (Vec<[u32; 2]>, i64, [Mat3; 3]) {
    let zero = [[0.0; 3]; 3];
    let px: Vec<([f64; 2], [f64; 2])> = matches
        .iter()
        .map(|&[i, j]| {
            let (p, q) = (a.keypoints[i as usize], b.keypoints[j as usize]);
            ([p[0] as f64, p[1] as f64], [q[0] as f64, q[1] as f64])
        })
        .collect();
    let normalise = |k: &Mat3, p: [f64; 2]| [(p[0] - k[0][2]) / k[0][0], (p[1] - k[1][2]) / k[1][1]];
    let (n0, n1): (Vec<_>, Vec<_>) = px.iter().map(|(p, q)| (normalise(&k[0], *p), normalise(&k[1], *q))).unzip();
    let (p0, p1): (Vec<_>, Vec<_>) = px.iter().copied().unzip();
    let focal = (k[0][0][0] + k[1][0][0]) / 2.0;
    let Ok(essential) = ransac_essential(&n0, &n1, MAX_ERROR_PX / focal, 0.999, 10_000, 0) else {
        return (Vec::new(), DEGENERATE, [zero; 3]);
    };
    let e_inliers = essential.inliers.iter().filter(|&&x| x).count();
    if e_inliers < MIN_INLIERS {
        return (Vec::new(), DEGENERATE, [zero; 3]);
    }
    let homography = ransac_homography(&p0, &p1, MAX_ERROR_PX, 0.999, 10_000, 0).ok();
    let h_inliers = homography.as_ref().map_or(0, |h| h.inliers.iter().filter(|&&x| x).count());
    let config = if h_inliers as f64 > PLANAR_RATIO * e_inliers as f64 { PLANAR_OR_PANORAMIC } else { CALIBRATED };
    let inliers = matches.iter().zip(&essential.inliers).filter(|(_, &ok)| ok).map(|(m, _)| *m).collect();
    // F = K1⁻ᵀ E K0⁻¹.
    let k_inv = |k: &Mat3| {
        [[1.0 / k[0][0], 0.0, -k[0][2] / k[0][0]], [0.0, 1.0 / k[1][1], -k[1][2] / k[1][1]], [0.0, 0.0, 1.0]]
    };
    let k1_inv = k_inv(&k[1]);
    let k1_inv_t = std::array::from_fn(|i| std::array::from_fn(|j| k1_inv[j][i]));
    let f = mul(&mul(&k1_inv_t, &essential.e), &k_inv(&k[0]));
    (inliers, config, [f, essential.e, homography.map_or(zero, |h| h.h)])
}

/// Writes `database` (a new file) from the features of every image the pairs name and the
/// matches of every pair.
pub fn write_database(
    database: &Path,
    features: (&H5File, &Path),
    matches: (&H5File, &Path),
    pairs: &[(String, String)],
    options: &DatabaseOptions,
) -> Result<DatabaseSummary> {
    if database.exists() {
        return Err(Error::output(database.display(), "exists: COLMAP databases are written anew, remove it first"));
    }
    let names = super::pairs::images_of(pairs);
    let read = |name: &str| -> Result<Features> {
        let entry = features.0.entries.get(name).ok_or_else(|| {
            Error::data(features.1.display(), format!("no features for `{name}`, which the pairs file names"))
        })?;
        let d = entry.get("descriptors").and_then(|a| a.shape.first().copied()).unwrap_or(0);
        Features::read(entry, name, d, features.1)
    };
    let all: Vec<Features> = names.iter().map(|n| read(n)).collect::<Result<_>>()?;
    // Written into a temporary file and renamed: an interrupted run leaves no half database,
    // and the next run on it (holding its `OutputLock`) removes the temporary.
    let tmp = crate::output::temporary(database)?;
    let result = (|| -> Result<DatabaseSummary> {
        let mut db = Connection::open(&tmp).map_err(sql(database))?;
        let tx = db.transaction().map_err(sql(database))?;
        tx.execute_batch(SCHEMA).map_err(sql(database))?;
        // Per image: its camera, that camera's (trivial) rig, and the focal prior as K.
        let mut cameras: Vec<(i64, i64, Mat3)> = Vec::new();
        for (index, (name, f)) in names.iter().zip(&all).enumerate() {
            let (w, h) = (f.image_size.0 as f64, f.image_size.1 as f64);
            let focal = options.focal_factor * w.max(h);
            let k = [[focal, 0.0, w / 2.0], [0.0, focal, h / 2.0], [0.0, 0.0, 1.0]];
            let (camera_id, rig_id) = match (options.single_camera, cameras.first()) {
                (true, Some(&(camera, rig, _))) => (camera, rig),
                _ => {
                    let params = options.camera_model.params(focal, w / 2.0, h / 2.0);
                    tx.execute(
                        "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (?1, ?2, ?3, ?4, 0)",
                        params![options.camera_model.id(), w as i64, h as i64, blob_f64(&params)],
                    )
                    .map_err(sql(database))?;
                    let camera = tx.last_insert_rowid();
                    tx.execute("INSERT INTO rigs (ref_sensor_id, ref_sensor_type) VALUES (?1, 0)", params![camera])
                        .map_err(sql(database))?;
                    (camera, tx.last_insert_rowid())
                }
            };
            cameras.push((camera_id, rig_id, k));
            let image_id = index as i64 + 1;
            tx.execute(
                "INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?3)",
                params![image_id, name, camera_id],
            )
            .map_err(sql(database))?;
            tx.execute("INSERT INTO frames (frame_id, rig_id) VALUES (?1, ?2)", params![image_id, rig_id])
                .map_err(sql(database))?;
            tx.execute(
                "INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?1, ?1, ?2, 0)",
                params![image_id, camera_id],
            )
            .map_err(sql(database))?;
            tx.execute(
                "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
                params![image_id, f.keypoints.len() as i64, keypoint_blob(&f.keypoints)],
            )
            .map_err(sql(database))?;
            if options.descriptors {
                let n = f.keypoints.len();
                let bytes: Vec<u8> = f.descriptors.iter().flat_map(|v| v.to_le_bytes()).collect();
                let cols = bytes.len().checked_div(n).unwrap_or(0);
                tx.execute(
                    "INSERT INTO descriptors (image_id, type, rows, cols, data) VALUES (?1, ?2, ?3, ?4, ?5)",
                    params![image_id, ALIKED_N16ROT, n as i64, cols as i64, bytes],
                )
                .map_err(sql(database))?;
            }
        }
        let mut summary = DatabaseSummary { images: names.len(), ..Default::default() };
        let bar = indicatif::ProgressBar::new(pairs.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("database {bar:30} {pos}/{len} pairs ({per_sec}, eta {eta})")
                .expect("a valid template"),
        );
        for (name0, name1) in pairs {
            bar.inc(1);
            let index = |n: &str| names.binary_search(&n).expect("a name of the pairs");
            let (i0, i1) = (index(name0), index(name1));
            let (id, swap) = pair_id(i0 as i64 + 1, i1 as i64 + 1);
            let key = pair_key(name0, name1);
            let entry = matches.0.entries.get(&key).ok_or_else(|| {
                Error::data(matches.1.display(), format!("no matches for the pair `{name0} {name1}` (group {key})"))
            })?;
            let matches0 = entry
                .get("matches0")
                .and_then(|a| a.to_i64())
                .ok_or_else(|| Error::data(matches.1.display(), format!("{key}: no integer `matches0`")))?;
            let (n0, n1) = (all[i0].keypoints.len(), all[i1].keypoints.len());
            if matches0.len() != n0 || matches0.iter().any(|&j| j >= n1 as i64 || j < -1) {
                return Err(Error::data(
                    matches.1.display(),
                    format!("{key}: matches0 does not fit the features ({n0} and {n1} keypoints)"),
                ));
            }
            let pairs_ij: Vec<[u32; 2]> =
                matches0.iter().enumerate().filter(|(_, &j)| j >= 0).map(|(i, &j)| [i as u32, j as u32]).collect();
            // MAN's matches are mutual, so each keypoint of image 1 is matched at most once; a
            // file that says otherwise was not made by it, or is damaged.
            let mut first_of = vec![None; n1];
            for &[i, j] in &pairs_ij {
                if let Some(earlier) = first_of[j as usize].replace(i) {
                    return Err(Error::data(
                        matches.1.display(),
                        format!(
                            "{key}: matches0 matches keypoints {earlier} and {i} of `{name0}` both to keypoint {j} \
                             of `{name1}`: not one-to-one"
                        ),
                    ));
                }
            }
            let oriented = |m: &[[u32; 2]]| -> Vec<u8> {
                m.iter().flat_map(|&[i, j]| if swap { [j, i] } else { [i, j] }).flat_map(u32::to_le_bytes).collect()
            };
            tx.execute(
                "INSERT INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
                params![id, pairs_ij.len() as i64, oriented(&pairs_ij)],
            )
            .map_err(sql(database))?;
            summary.pairs += 1;
            if options.verify {
                let (first, second) = if swap { (i1, i0) } else { (i0, i1) };
                let swapped: Vec<[u32; 2]> =
                    pairs_ij.iter().map(|&[i, j]| if swap { [j, i] } else { [i, j] }).collect();
                let (inliers, config, [f, e, h]) =
                    verify(&all[first], &all[second], [cameras[first].2, cameras[second].2], &swapped);
                let identity = [1.0, 0.0, 0.0, 0.0];
                let data: Vec<u8> = inliers.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
                tx.execute(
                    "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec) \
                     VALUES (?1, ?2, 2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                    params![
                        id,
                        inliers.len() as i64,
                        data,
                        config,
                        blob_f64(&flat(&f)),
                        blob_f64(&flat(&e)),
                        blob_f64(&flat(&h)),
                        blob_f64(&identity),
                        blob_f64(&[0.0; 3])
                    ],
                )
                .map_err(sql(database))?;
                summary.verified += (config != DEGENERATE) as usize;
            }
        }
        bar.finish_and_clear();
        tx.commit().map_err(sql(database))?;
        Ok(summary)
    })();
    match result {
        Ok(summary) => {
            std::fs::rename(&tmp, database).map_err(|e| Error::io(database, e))?;
            Ok(summary)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// COLMAP's origin is the corner of the top-left pixel, ours its centre.
    #[test]
    fn keypoints_move_by_half_a_pixel_and_pair_ids_follow_colmap() {
        let blob = keypoint_blob(&[[0.0, 0.0], [10.0, 4.5]]);
        let values: Vec<f32> = blob.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        assert_eq!(values, [0.5, 0.5, 10.5, 5.0]);
        assert_eq!(pair_id(1, 2), (2_147_483_649, false));
        assert_eq!(pair_id(5, 3), (3 * 2_147_483_647 + 5, true));
    }
}
