//! The geometry against OpenCV on the same correspondences, and the evaluation commands end to
//! end on data the test makes itself.

mod common;

use std::process::Command;

use man::geometry::essential::{angle_error_rotation, angle_error_translation, ransac_essential, recover_pose};
use man::geometry::homography::{mean_corner_error, ransac_homography};
use man::geometry::Mat3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const FOCAL: f64 = 600.0;
const K: Mat3 = [[FOCAL, 0.0, 320.0], [0.0, FOCAL, 240.0], [0.0, 0.0, 1.0]];

fn rotation(axis: [f64; 3], degrees: f64) -> Mat3 {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|a| a / n);
    let (s, c) = degrees.to_radians().sin_cos();
    let v = 1.0 - c;
    [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ]
}

fn project(p: [f64; 3]) -> [f64; 2] {
    [K[0][0] * p[0] / p[2] + K[0][2], K[1][1] * p[1] / p[2] + K[1][2]]
}

/// Pixel correspondences of random 3D points seen from two cameras (X1 = R X0 + t), with
/// uniform pixel noise of ±`noise` and one outlier in `outlier_every` points.
fn scene(r: &Mat3, t: &[f64; 3], noise: f64, outlier_every: usize, seed: u64) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut p0, mut p1) = (Vec::new(), Vec::new());
    while p0.len() < 300 {
        let x = [rng.random_range(-2.0..2.0), rng.random_range(-1.5..1.5), rng.random_range(4.0..10.0)];
        let y: [f64; 3] = std::array::from_fn(|i| (0..3).map(|k| r[i][k] * x[k]).sum::<f64>() + t[i]);
        if y[2] <= 0.5 {
            continue;
        }
        let noise = |rng: &mut ChaCha8Rng| rng.random_range(-noise..noise);
        let (a, b) = (project(x), project(y));
        p0.push([a[0] + noise(&mut rng), a[1] + noise(&mut rng)]);
        if p0.len() % outlier_every == 0 {
            p1.push([rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)]);
        } else {
            p1.push([b[0] + noise(&mut rng), b[1] + noise(&mut rng)]);
        }
    }
    (p0, p1)
}

fn normalised(p: &[[f64; 2]]) -> Vec<[f64; 2]> {
    p.iter().map(|q| [(q[0] - K[0][2]) / FOCAL, (q[1] - K[1][2]) / FOCAL]).collect()
}

fn opencv(p0: &[[f64; 2]], p1: &[[f64; 2]]) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.json");
    std::fs::write(&input, serde_json::json!({"p0": p0, "p1": p1, "K0": K, "K1": K}).to_string()).unwrap();
    let out = Command::new(common::python()).arg(common::script("opencv_check.py")).arg(&input).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn mat3(v: &serde_json::Value) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| v[i][j].as_f64().unwrap()))
}

#[test]
fn relative_pose_agrees_with_opencv() {
    for (seed, (axis, degrees, t)) in
        [([0.1, 1.0, 0.0], 15.0, [1.0, 0.1, 0.2]), ([1.0, 0.3, -0.2], 25.0, [-0.3, 0.5, 1.0])].into_iter().enumerate()
    {
        let r_true = rotation(axis, degrees);
        // Low noise and 5% outliers: OpenCV refines nothing after its minimal samples, so with
        // more noise or outliers leaking into its inlier set its own error would dominate the
        // comparison.
        let (p0, p1) = scene(&r_true, &t, 0.002, 20, seed as u64);
        let (n0, n1) = (normalised(&p0), normalised(&p1));
        let est = ransac_essential(&n0, &n1, 1.0 / FOCAL, 0.99999, 10_000, 0).unwrap();
        let (r, t_est, _) = recover_pose(&est.e, &n0, &n1, Some(&est.inliers)).unwrap();
        let cv = opencv(&p0, &p1);
        let r_cv = mat3(&cv["R"]);
        let t_cv: [f64; 3] = std::array::from_fn(|i| cv["t"][i].as_f64().unwrap());
        let (dr, dt) = (angle_error_rotation(&r, &r_cv), angle_error_translation(&t_est, &t_cv));
        assert!(dr < 0.1 && dt < 0.1, "seed {seed}: ours vs OpenCV differ by R {dr}°, t {dt}°");
        assert!(
            angle_error_rotation(&r, &r_true) < 0.25 && angle_error_translation(&t_est, &t) < 0.25,
            "pose far from the truth"
        );
    }
}

#[test]
fn homography_agrees_with_opencv() {
    let h_true: Mat3 = [[0.9, 0.12, 20.0], [-0.08, 1.05, 10.0], [2e-4, -1e-4, 1.0]];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut p0, mut p1) = (Vec::new(), Vec::new());
    for i in 0..200 {
        let p = [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)];
        let w = h_true[2][0] * p[0] + h_true[2][1] * p[1] + h_true[2][2];
        let q = [
            (h_true[0][0] * p[0] + h_true[0][1] * p[1] + h_true[0][2]) / w + rng.random_range(-0.3..0.3),
            (h_true[1][0] * p[0] + h_true[1][1] * p[1] + h_true[1][2]) / w + rng.random_range(-0.3..0.3),
        ];
        p0.push(p);
        p1.push(if i % 4 == 0 { [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)] } else { q });
    }
    let ours = ransac_homography(&p0, &p1, 3.0, 0.99999, 10_000, 0).unwrap().h;
    let cv = mat3(&opencv(&p0, &p1)["H"]);
    let between = mean_corner_error(&ours, &cv, 640.0, 480.0);
    assert!(between < 0.5, "ours and OpenCV's homographies differ by {between} px at the corners");
    assert!(mean_corner_error(&ours, &h_true, 640.0, 480.0) < 1.0);
}

#[test]
fn eval_homography_reports_a_table_and_json() {
    use man::geometry::homography::Homography;
    use man::vision::synthetic::{texture, warp};
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    std::fs::create_dir(&seq).unwrap();
    let source = texture(200, 150, 11);
    let save = |image: &man::image::Image, name: &str| {
        let data = image.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
        image::GrayImage::from_raw(image.width as u32, image.height as u32, data)
            .unwrap()
            .save(seq.join(name))
            .unwrap();
    };
    save(&source, "img1.png");
    for (k, shift) in [(2, 4.0), (3, -6.0)] {
        let h = Homography([[1.0, 0.02, shift], [-0.01, 1.0, 3.0], [0.0, 0.0, 1.0]]);
        save(&warp(&source, &h, 200, 150), &format!("img{k}.png"));
        let text: Vec<String> = h.0.iter().map(|r| r.map(|v| v.to_string()).join(" ")).collect();
        std::fs::write(seq.join(format!("H1to{k}p")), text.join("\n")).unwrap();
    }
    let out = dir.path().join("report.json");
    let run = Command::new(env!("CARGO_BIN_EXE_man"))
        .args([
            "eval-homography",
            seq.to_str().unwrap(),
            "--matcher",
            "man,nn-mutual,nn-ratio",
            "-o",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{printed}{}", String::from_utf8_lossy(&run.stderr));
    assert!(printed.starts_with("matcher      pairs  acc@1"), "{printed}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let summaries = report["summaries"].as_array().unwrap();
    assert_eq!(summaries.len(), 3);
    for s in summaries {
        assert_eq!(s["pairs"], 2);
        assert!(s["auc"].as_array().unwrap().iter().all(|a| (0.0..=100.0).contains(&a.as_f64().unwrap())));
    }
    assert_eq!(report["pairs"]["nn-mutual"].as_array().unwrap().len(), 2);
    // Descriptors of even a random backbone match a 4–6 px shift: the baseline finds it.
    let nn = &summaries[1];
    assert!(nn["accuracy"][2].as_f64().unwrap() > 0.0, "nn-mutual found no homography: {nn}");

    // Another detector's keypoints, given as match files: points of img1 and where each
    // homography takes them (every fifth dropped, so counts differ), in a subfolder per sequence.
    let given = dir.path().join("given");
    std::fs::create_dir_all(given.join("seq")).unwrap();
    let points: Vec<[f64; 2]> =
        (0..90).map(|i| [20.0 + (i % 10) as f64 * 16.0, 15.0 + (i / 10) as f64 * 13.0]).collect();
    let mut counts = Vec::new();
    for (k, shift) in [(2, 4.0), (3, -6.0)] {
        let h = Homography([[1.0, 0.02, shift], [-0.01, 1.0, 3.0], [0.0, 0.0, 1.0]]);
        let moved: Vec<[f64; 2]> =
            points.iter().enumerate().filter(|(i, _)| i % 5 != 0).map(|(_, p)| h.map(*p).unwrap()).collect();
        let array = |p: &[[f64; 2]]| ndarray::Array2::from_shape_fn((p.len(), 2), |(r, c)| p[r][c] as f32);
        let path = given.join(format!("seq/img1_img{k}_matches.npz"));
        let mut npz = ndarray_npy::NpzWriter::new(std::fs::File::create(path).unwrap());
        npz.add_array("keypoints0", &array(&points)).unwrap();
        npz.add_array("keypoints1", &array(&moved)).unwrap();
        npz.add_array("matches", &ndarray::Array1::<i64>::from_elem(points.len(), -1)).unwrap();
        npz.finish().unwrap();
        counts.push(serde_json::json!([points.len(), moved.len()]));
    }
    let run = Command::new(env!("CARGO_BIN_EXE_man"))
        .args(["eval-homography", seq.to_str().unwrap(), "--matcher", "nn-mutual", "-o", out.to_str().unwrap()])
        .args(["--keypoints-from", given.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let pairs = report["pairs"]["nn-mutual"].as_array().unwrap();
    let used: Vec<serde_json::Value> = pairs.iter().map(|p| p["keypoints"].clone()).collect();
    assert_eq!(used, counts, "the given keypoints, not a detector's");
    let correct: u64 = pairs.iter().map(|p| p["correct"].as_u64().unwrap()).sum();
    assert!(correct >= 60, "nn-mutual on exactly corresponding keypoints: only {correct} correct");
}
