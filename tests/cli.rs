//! The `man` command line end to end: init, export, inspect, match; bad input of every kind;
//! the exported graphs in export/ and the onnxruntime-python script that consumes them.

mod common;

use std::path::{Path, PathBuf};

use man::choice::Choice;
use man::geometry::homography::Homography;
use man::graph::{build_graph, encode, ExportOptions, GraphKind};
use man::image::Image;
use man::vision::synthetic::{texture, warp};

use common::{man, ok};

/// Runs man expecting failure; returns stderr.
fn fails(args: &[&str]) -> String {
    let out = man(args);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "man {args:?} should fail");
    assert!(!err.contains("panicked"), "man {args:?} panicked:\n{err}");
    err
}

fn save_png(image: &Image, path: &Path) {
    let data = image.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::GrayImage::from_raw(image.width as u32, image.height as u32, data).unwrap().save(path).unwrap();
}

/// A textured image and its warp by a known homography, written as PNGs plus H.txt.
fn pair(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let h = Homography([[1.02, 0.08, -6.0], [-0.06, 0.98, 5.0], [1e-4, 5e-5, 1.0]]);
    let source = texture(160, 120, 5);
    let target = warp(&source, &h, 150, 130);
    let (a, b, ht) = (dir.join("a.png"), dir.join("b.png"), dir.join("H.txt"));
    save_png(&source, &a);
    save_png(&target, &b);
    let text: Vec<String> = h.0.iter().map(|r| r.map(|v| v.to_string()).join(" ")).collect();
    std::fs::write(&ht, text.join("\n")).unwrap();
    (a, b, ht)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn init_is_deterministic_and_export_inspect_describe_the_graph() {
    let dir = tempfile::tempdir().unwrap();
    let (d1, d2, d3) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    ok(&["init", "--preset", "tiny", "--seed", "7", "-o", s(&d1)]);
    ok(&["init", "--preset", "tiny", "--seed", "7", "-o", s(&d2)]);
    ok(&["init", "--preset", "tiny", "--seed", "8", "-o", s(&d3)]);
    let read = |d: &Path| std::fs::read(d.join("weights.safetensors")).unwrap();
    assert_eq!(read(&d1), read(&d2));
    assert_ne!(read(&d1), read(&d3));
    assert!(std::fs::read_to_string(d1.join("MODEL_CARD.md")).unwrap().contains("untrained"));

    let onnx = dir.path().join("m.onnx");
    ok(&[
        "export",
        s(&d1),
        "--graph",
        "matcher",
        "--opset",
        "19",
        "--sinkhorn-iters",
        "5",
        "--with-aux",
        "-o",
        s(&onnx),
    ]);
    let summary = ok(&["inspect", s(&onnx)]);
    for expected in [
        "opset      ai.onnx 19",
        "descriptors0",
        "float [1, M, 64]",
        "depth_b1",
        "man.sinkhorn_iterations = 5",
        "man.config",
    ] {
        assert!(summary.contains(expected), "inspect lacks `{expected}`:\n{summary}");
    }
    let e = fails(&["export", s(&d1), "--opset", "12", "-o", s(&onnx)]);
    assert!(e.contains("opset 12 is not supported"), "{e}");
    let e = fails(&["init", "--preset", "enormous", "-o", s(&d3)]);
    assert!(e.contains("preset `enormous`: unknown"), "{e}");
    std::fs::write(dir.path().join("bad.json"), r#"{"descriptor_dim": 64}"#).unwrap();
    let e = fails(&["init", "--config", s(&dir.path().join("bad.json")), "-o", s(&d3)]);
    assert!(e.contains("bad.json") && e.contains("missing field"), "{e}");
    let e = fails(&["inspect", s(&d1.join("MODEL_CARD.md"))]);
    assert!(e.contains("not an ONNX file"), "{e}");
}

#[test]
fn match_writes_json_npz_and_a_picture() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, h) = pair(dir.path());
    let (json, npz, viz) = (dir.path().join("m.json"), dir.path().join("m.npz"), dir.path().join("v.png"));
    let said =
        ok(&["match", s(&a), s(&b), "--max-keypoints", "300", "-o", s(&json), "--viz", s(&viz), "--homography", s(&h)]);
    assert!(said.contains("correct within 3 px"), "{said}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let (k0, k1) = (report["keypoints0"].as_array().unwrap().len(), report["keypoints1"].as_array().unwrap().len());
    assert!(k0 > 50 && k0 <= 300 && k1 > 50 && k1 <= 300, "{k0} {k1}");
    assert_eq!(report["size1"], serde_json::json!([150, 130]));
    for m in report["matches"].as_array().unwrap() {
        let (i, j) = (m[0].as_u64().unwrap() as usize, m[1].as_u64().unwrap() as usize);
        assert!(i < k0 && j < k1);
    }
    let picture = image::open(&viz).unwrap();
    assert_eq!((picture.width(), picture.height()), (310, 130));

    for detector in ["fast", "shi-tomasi", "grid"] {
        ok(&["match", s(&a), s(&b), "--detector", detector, "--resize", "96", "-o", s(&npz)]);
        let mut archive = ndarray_npy::NpzReader::new(std::fs::File::open(&npz).unwrap()).unwrap();
        let kp0: ndarray::Array2<f32> = archive.by_name("keypoints0").unwrap();
        let matches: ndarray::Array1<i64> = archive.by_name("matches").unwrap();
        let conf: ndarray::Array1<f32> = archive.by_name("match_confidence").unwrap();
        assert_eq!((kp0.ncols(), matches.len(), conf.len()), (2, kp0.nrows(), kp0.nrows()));
        // Keypoints are reported in original pixels even though matching ran at 96 px.
        assert!(kp0.column(0).iter().all(|&x| (0.0..160.0).contains(&x)));
        assert!(kp0.column(0).iter().any(|&x| x > 100.0), "{detector}: coordinates look unscaled");
    }
}

/// Matches and scores of `man match` on `pair` with the embedded model at `threshold`.
fn matches_at(dir: &Path, threshold: &str) -> Vec<((u64, u64), f64)> {
    let (a, b, _) = pair(dir);
    let out = dir.join(format!("at-{threshold}.json"));
    ok(&["match", s(&a), s(&b), "--max-keypoints", "300", "--match-threshold", threshold, "-o", s(&out)]);
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let matches =
        report["matches"].as_array().unwrap().iter().map(|m| (m[0].as_u64().unwrap(), m[1].as_u64().unwrap()));
    matches.zip(report["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap())).collect()
}

#[test]
fn match_threshold_keeps_the_matches_whose_lowest_arm_score_exceeds_it() {
    let dir = tempfile::tempdir().unwrap();
    // A match survives when every arm keeps it, with the lowest arm's score, so raising the
    // threshold must keep exactly the mutual matches scored above it.
    let all = matches_at(dir.path(), "0");
    let strict = matches_at(dir.path(), "0.3");
    let expected: Vec<_> = all.iter().filter(|(_, score)| *score > 0.3).collect();
    assert!(!expected.is_empty() && expected.len() < all.len(), "{} of {} above 0.3", expected.len(), all.len());
    assert_eq!(strict.iter().collect::<Vec<_>>(), expected);

    let (a, b, _) = pair(dir.path());
    let e = fails(&["match", s(&a), s(&b), "--match-threshold", "1.5"]);
    assert!(e.contains("match_threshold") && e.contains("1.5"), "{e}");
    let onnx = repo("export/man-default-full.onnx");
    let e = fails(&["match", s(&a), s(&b), "--onnx", s(&onnx), "--match-threshold", "0.1"]);
    assert!(e.contains("man-default-full.onnx") && e.contains("built in"), "{e}");
}

#[test]
fn bad_input_gets_a_clear_error_or_an_empty_result() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, _) = pair(dir.path());
    let file = |name: &str, content: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, content).unwrap();
        p
    };
    let good = file("good.csv", b"10,10\n20,30\n");
    let missing = dir.path().join("missing.png");
    let e = fails(&["match", s(&missing), s(&b)]);
    assert!(e.contains("missing.png"), "{e}");
    let corrupt = file("corrupt.png", b"\x89PNG\r\n\x1a\nthis is not a png");
    let e = fails(&["match", s(&a), s(&corrupt)]);
    assert!(e.contains("corrupt.png") && e.contains("cannot decode"), "{e}");

    let cases: [(&str, &[u8], &str); 6] = [
        ("nan.csv", b"10,10\nnan,3\n", "non-finite"),
        ("negative.csv", b"-3,10\n", "outside the 160x120 image"),
        ("outside.json", b"[[10, 10], [160, 5]]", "keypoint 2 at (160, 5) is outside"),
        ("columns.csv", b"1,2,3\n", "3 values"),
        ("empty.csv", b"", "empty keypoint file"),
        ("text.json", b"{\"points\": []}", "`keypoints` field"),
    ];
    for (name, content, expected) in cases {
        let bad = file(name, content);
        let e = fails(&["match", s(&a), s(&b), "--keypoints0", s(&bad), "--keypoints1", s(&good)]);
        assert!(e.contains(name) && e.contains(expected), "{name}: {e}");
    }
    let zero = file("zero.json", b"[]");
    let out = dir.path().join("zero-out.json");
    ok(&["match", s(&a), s(&b), "--keypoints0", s(&zero), "--keypoints1", s(&good), "-o", s(&out)]);
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(report["matches"], serde_json::json!([]));
    assert_eq!(report["matches0"], serde_json::json!([]));
    assert_eq!(report["keypoints1"].as_array().unwrap().len(), 2);

    let e = fails(&["match", s(&a), s(&b), "--model", s(dir.path())]);
    assert!(e.contains("weights.safetensors"), "{e}");
    let e = fails(&["match", s(&a), s(&b), "--max-keypoints", "0"]);
    assert!(e.contains("--max-keypoints"), "{e}");
}

fn repo(path: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(path)
}

#[test]
fn export_folder_holds_the_shipped_models_current_graphs() {
    let weights = man::weights::load_model_dir(&repo("model/man-default")).unwrap();
    for &graph in GraphKind::ALL {
        let path = repo(&format!("export/man-default-{graph}.onnx"));
        let shipped = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let current = encode(&build_graph(&weights, &ExportOptions::new(graph)).unwrap());
        assert!(shipped == current, "{} is stale: re-export with `bash export/export.sh`", path.display());
    }
}

#[test]
fn onnxruntime_python_script_prints_what_man_match_prints() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, _) = pair(dir.path());
    let (k0, k1) = (dir.path().join("k0.json"), dir.path().join("k1.json"));
    let detect = |image: &Path, out: &Path| {
        let json = dir.path().join("detect.json");
        ok(&["match", s(image), s(image), "--max-keypoints", "200", "-o", s(&json)]);
        let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        std::fs::write(out, report["keypoints0"].to_string()).unwrap();
    };
    detect(&a, &k0);
    detect(&b, &k1);
    // A model whose match logits are large (single arm, final_proj scaled) gives many
    // confident matches, so the comparison has something to compare.
    let mut weights = common::weights("tiny-single", 3);
    for v in &mut weights.get_mut("final_proj.weight").data {
        *v *= 4.0;
    }
    let onnx = dir.path().join("full.onnx");
    std::fs::write(&onnx, encode(&build_graph(&weights, &ExportOptions::new(GraphKind::Full)).unwrap())).unwrap();
    // A grayscale graph (VGG γ) and the shipped default's RGB one (ALIKE γ).
    for onnx in [onnx, repo("export/man-default-full.onnx")] {
        let ours = dir.path().join("ours.json");
        ok(&[
            "match",
            s(&a),
            s(&b),
            "--onnx",
            s(&onnx),
            "--keypoints0",
            s(&k0),
            "--keypoints1",
            s(&k1),
            "-o",
            s(&ours),
        ]);
        let script = repo("export/run_onnxruntime.py");
        let printed = common::run_python(&[
            script.as_os_str(),
            onnx.as_os_str(),
            a.as_os_str(),
            b.as_os_str(),
            k0.as_os_str(),
            k1.as_os_str(),
        ]);
        let theirs: serde_json::Value = serde_json::from_str(&printed).unwrap();
        let ours: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&ours).unwrap()).unwrap();
        let name = onnx.display();
        assert!(
            ours["matches"].as_array().unwrap().len() >= 10,
            "{name}: too few matches to compare: {}",
            ours["matches"]
        );
        for key in ["size0", "size1", "matches", "matches0"] {
            assert_eq!(theirs[key], ours[key], "{name}: {key} differs");
        }
        let scores = |v: &serde_json::Value| -> Vec<f64> {
            v["matching_scores0"].as_array().unwrap().iter().map(|s| s.as_f64().unwrap()).collect()
        };
        for (x, y) in scores(&theirs).iter().zip(scores(&ours)) {
            assert!((x - y).abs() < 1e-5, "{name}: scores differ: {x} vs {y}");
        }
    }
}

#[test]
fn train_generate_and_eval_from_the_command_line() {
    let dir = std::env::temp_dir().join(format!("man-cli-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo("model/train/man-tiny-generated.json")).unwrap()).unwrap();
    for (key, value) in [
        ("image_width", serde_json::json!(64)),
        ("image_height", serde_json::json!(48)),
        ("keypoints", serde_json::json!(32)),
        ("validation_pairs", serde_json::json!(2)),
        ("textures", serde_json::Value::Null),
        ("procedural_textures", serde_json::json!(2)),
    ] {
        config[key] = value;
    }
    let path = dir.join("train.json");
    std::fs::write(&path, config.to_string()).unwrap();
    let out = dir.join("model");
    let text = ok(&["train", "--config", s(&path), "--steps", "2", "--out", s(&out)]);
    assert!(text.contains("validation loss"), "{text}");
    for file in ["weights.safetensors", "config.json", "TRAINING.md", "MODEL_CARD.md", "checkpoint.safetensors"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let err = fails(&["train", "--config", s(&path), "--steps", "3", "--out", s(&out)]);
    assert!(err.contains("checkpoint.safetensors: exists") && err.contains("resume"), "{err}");
    ok(&["train", "--config", s(&path), "--steps", "3", "--out", s(&out), "--resume"]);
    assert!(std::fs::read_to_string(out.join("TRAINING.md")).unwrap().contains("steps: 3"));

    let holdout = dir.join("holdout");
    ok(&["generate", "--config", s(&path), "--pairs", "2", "-o", s(&holdout)]);
    let pairs = holdout.join("pairs.txt");
    let images = holdout.join("images");
    let table =
        ok(&["eval", "--pairs", s(&pairs), "--images", s(&images), "--model", s(&out), "--matcher", "nn-mutual"]);
    assert!(table.contains("nn-mutual") && table.contains("AUC@10"), "{table}");

    // Bad configs are named with the field or folder at fault.
    config["learning_rat"] = serde_json::json!(1.0);
    std::fs::write(&path, config.to_string()).unwrap();
    let err = fails(&["train", "--config", s(&path), "--steps", "1", "--out", s(&dir.join("m2"))]);
    assert!(err.contains("train.json") && err.contains("learning_rat"), "{err}");
    config.as_object_mut().unwrap().remove("learning_rat");
    config["textures"] = serde_json::json!(s(&dir.join("no-such-folder")));
    std::fs::write(&path, config.to_string()).unwrap();
    let err = fails(&["train", "--config", s(&path), "--steps", "1", "--out", s(&dir.join("m3"))]);
    assert!(err.contains("no-such-folder") && err.contains("fetch-textures.sh"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A table of hostile and careless inputs (broken files, absurd sizes, non-finite numbers,
/// outputs that would overwrite inputs), each with the message it must produce: a clear error
/// naming the culprit (and the flag that changes it), no panic, and no file is lost.
#[test]
fn hostile_and_careless_inputs_fail_clearly_and_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, _) = pair(dir.path());
    let before = std::fs::read(&a).unwrap();
    let kp = dir.path().join("kp.json");
    std::fs::write(&kp, "[[10, 10], [20, 30]]").unwrap();
    let kp_text = std::fs::read(&kp).unwrap();
    let many = dir.path().join("many.json");
    let points: Vec<String> = (0..100_000).map(|i| format!("[{}, {}]", i % 150, (i / 150) % 110)).collect();
    std::fs::write(&many, format!("[{}]", points.join(","))).unwrap();
    let model = dir.path().join("model");
    ok(&["init", "--preset", "tiny", "-o", s(&model)]);
    let weights = std::fs::read(model.join("weights.safetensors")).unwrap();
    let out = dir.path().join("keep.json");
    std::fs::write(&out, "keep").unwrap();
    let (txt, jpg, model_weights) =
        (dir.path().join("o.txt"), dir.path().join("v.jpg"), model.join("weights.safetensors"));
    let jpeg = dir.path().join("cut.jpg");
    image::GrayImage::from_fn(64, 48, |x, y| image::Luma([(x * 3 + y * 5) as u8])).save(&jpeg).unwrap();
    let bytes = std::fs::read(&jpeg).unwrap();
    std::fs::write(&jpeg, &bytes[..bytes.len() / 2]).unwrap();
    let (empty_onnx, nan_h, no_pairs) =
        (dir.path().join("empty.onnx"), dir.path().join("nan.txt"), dir.path().join("pairs.txt"));
    std::fs::write(&empty_onnx, b"").unwrap();
    std::fs::write(&nan_h, "nan 0 0 0 1 0 0 0 1").unwrap();
    std::fs::write(&no_pairs, "").unwrap();
    let (huge, huge_model) = (dir.path().join("huge.json"), dir.path().join("huge-model"));
    let mut config: serde_json::Value =
        serde_json::from_str(&man::ModelConfig::preset("tiny").unwrap().to_json()).unwrap();
    config["sinkhorn_iterations"] = serde_json::json!(1_000_000_000u64);
    std::fs::write(&huge, config.to_string()).unwrap();
    let typo = dir.path().join("typo.csv");
    std::fs::write(&typo, "1O,10\n").unwrap();
    let mut huge_scene: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(repo("model/train/man-tiny-generated.json")).unwrap()).unwrap();
    huge_scene["image_width"] = serde_json::json!(100_000);
    huge_scene["image_height"] = serde_json::json!(100_000);
    let huge_scene_path = dir.path().join("huge-scene.json");
    std::fs::write(&huge_scene_path, huge_scene.to_string()).unwrap();
    let corpus = |path: &str| repo(&format!("tests/fuzz-corpus/{path}")).display().to_string();
    let (huge_npy, nan_k) = (corpus("keypoints/huge-shape.npy"), corpus("pairs/nan-intrinsics.txt"));
    let (zero_t, bent) = (corpus("pairs/zero-translation.txt"), corpus("pairs/non-rigid.txt"));
    let (zero_h, garbage_onnx) = (corpus("homography/zero.txt"), corpus("onnx/garbage.onnx"));
    let orphan_onnx = corpus("onnx/orphan-output.onnx");
    // Sizes that would abort on allocation, each in a config of its own.
    let absurd: Vec<(PathBuf, PathBuf)> = [
        ("descriptor_dim", serde_json::json!(1_000_000)),
        ("kenc_widths", serde_json::json!([32, 1u64 << 31])),
        ("layers", serde_json::json!(vec!["self"; 10_000])),
    ]
    .into_iter()
    .map(|(field, value)| {
        let mut config: serde_json::Value =
            serde_json::from_str(&man::ModelConfig::preset("tiny").unwrap().to_json()).unwrap();
        config[field] = value;
        let path = dir.path().join(format!("absurd-{field}.json"));
        std::fs::write(&path, config.to_string()).unwrap();
        (path, dir.path().join(format!("absurd-{field}-model")))
    })
    .collect();
    let huge_image = corpus("image/huge-header.png");
    let (singular, half_npy) = (corpus("homography/singular.txt"), corpus("keypoints/float16.npy"));
    let (fifo, zero_link) = (dir.path().join("fifo.json"), dir.path().join("zero.json"));
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    std::os::unix::fs::symlink("/dev/zero", &zero_link).unwrap();
    let missing_img = dir.path().join("sequence");
    std::fs::create_dir(&missing_img).unwrap();
    for name in ["img1.png", "img2.png", "img4.png"] {
        std::fs::copy(&a, missing_img.join(name)).unwrap();
    }
    for name in ["H1to2p", "H1to3p", "H1to4p"] {
        std::fs::write(missing_img.join(name), "1 0 0 0 1 0 0 0 1").unwrap();
    }
    let (a, b) = (s(&a), s(&b));
    let rows: Vec<(Vec<&str>, &str)> = vec![
        (vec!["match", s(&jpeg), b], "truncated JPEG"),
        (vec!["inspect", s(&empty_onnx)], "not an ONNX model"),
        (vec!["init", "--config", s(&huge), "-o", s(&huge_model)], "sinkhorn_iterations: 1000000000 must be in"),
        (
            vec!["train", "--config", s(&huge), "--steps", "1", "--minutes=-1", "--out", "x"],
            "positive number of minutes",
        ),
        (vec!["match", a, b, "--homography", s(&nan_h)], "not finite"),
        (vec!["eval", "--pairs", s(&no_pairs), "--images", s(dir.path())], "no pairs to evaluate"),
        (vec!["match", a, b, "--keypoints0", s(&typo), "--keypoints1", s(&kp)], "line 1"),
        (vec!["match", a, b, "--keypoints0", s(&many), "--keypoints1", s(&many)], "--max-memory-gb"),
        (vec!["match", a, b, "--detector", "grid", "--max-keypoints", "100000"], "--max-memory-gb"),
        (vec!["match", a, b, "--resize", "100000"], "--max-megapixels"),
        (vec!["match", a, b, "--threads", "0"], "thread count"),
        (vec!["match", a, b, "--threads", "99999999"], "thread count"),
        (vec!["match", a, b, "-o", a], "is also an input"),
        (vec!["match", a, b, "--viz", a], "is also an input"),
        (vec!["match", a, b, "--keypoints0", s(&kp), "--keypoints1", s(&kp), "-o", s(&kp)], "is also an input"),
        (vec!["match", a, b, "-o", "same.png", "--viz", "same.png"], "same file"),
        (vec!["match", a, b, "-o", s(&out), "--viz", s(dir.path())], "is a folder"),
        (vec!["match", a, b, "-o", "no/such/dir/out.json"], "does not exist"),
        (vec!["match", a, b, "-o", s(&txt)], ".json or .npz"),
        (vec!["match", a, b, "--viz", s(&jpg)], ".png"),
        (vec!["export", s(&model), "-o", s(&model_weights)], "is also an input"),
        (vec!["export", s(&model), "--sinkhorn-iters", "1000000000", "-o", "x.onnx"], "sinkhorn iterations"),
        (vec!["export", s(&model), "--sinkhorn-block", "0", "-o", "x.onnx"], "sinkhorn-block"),
        (vec!["init", "--preset", "tiny", "-o", s(&model)], "already holds a model"),
        (vec!["generate", "--config", s(&huge_scene_path), "-o", "x"], "megapixels"),
        (vec!["match", a, b, "--keypoints0", &huge_npy, "--keypoints1", s(&kp)], "needs more data than the 17 bytes"),
        (vec!["eval", "--pairs", &nan_k, "--images", s(dir.path())], "not a finite number"),
        (vec!["eval", "--pairs", &zero_t, "--images", s(dir.path())], "no translation"),
        (vec!["eval", "--pairs", &bent, "--images", s(dir.path())], "not a rigid motion"),
        (vec!["eval", "--pairs", s(&no_pairs), "--images", s(dir.path()), "--max-pairs", "0"], "no pairs"),
        (vec!["eval-homography", "no/such/folder"], "no such folder"),
        (vec!["eval-homography", s(&missing_img)], "img3.* is missing"),
        (vec!["match", a, b, "--homography", &zero_h], "homography"),
        (vec!["inspect", &garbage_onnx], "not an ONNX"),
        (vec!["match", a, b, "--onnx", &orphan_onnx], "graph output `no_such_value` is produced by no node"),
        (vec!["init", "--config", s(&absurd[0].0), "-o", s(&absurd[0].1)], "descriptor_dim: 1000000 is more than 4096"),
        (vec!["init", "--config", s(&absurd[1].0), "-o", s(&absurd[1].1)], "kenc_widths: 2147483648 is more"),
        (vec!["init", "--config", s(&absurd[2].0), "-o", s(&absurd[2].1)], "layers: 10000 layers, more than"),
        (vec!["match", &huge_image, b], "huge-header.png: 20000x20000 is 400.0 megapixels"),
        (vec!["match", &huge_image, b, "--resize", "640"], "decoding its 20000x20000 pixels would take"),
        (vec!["match", a, b, "--resize", "9"], "a.png: --resize 9 makes its 160x120 pixels 9x7"),
        (vec!["match", a, b, "--max-megapixels", "nan"], "`nan` is not a positive number of megapixels"),
        (vec!["match", a, b, "--max-megapixels", "inf"], "'--max-megapixels <MAX_MEGAPIXELS>'"),
        (vec!["match", a, b, "--max-memory-gb", "0"], "`0` is not a positive number of GiB"),
        (vec!["match", a, b, "--max-memory-gb=-1"], "'--max-memory-gb <MAX_MEMORY_GB>'"),
        (vec!["match", a, b, "--homography", &singular], "singular.txt: a singular matrix"),
        (vec!["match", a, b, "--keypoints0", &half_npy, "--keypoints1", s(&kp)], "float16.npy: dtype '<f2'"),
        (vec!["match", a, b, "-o", s(&fifo)], "fifo.json: -o: is a FIFO, not a regular file"),
        (vec!["match", a, b, "-o", s(&zero_link)], "zero.json: -o: is a device, not a regular file"),
    ];
    for (args, expected) in rows {
        let err = fails(&args);
        assert!(err.contains(expected), "man {args:?}: expected `{expected}` in:\n{err}");
    }
    assert_eq!(std::fs::read(dir.path().join("a.png")).unwrap(), before, "an input image was overwritten");
    assert_eq!(std::fs::read(&kp).unwrap(), kp_text, "a keypoint file was overwritten");
    assert_eq!(std::fs::read(&out).unwrap(), b"keep", "an output was written before all could be");
    assert_eq!(std::fs::read(model.join("weights.safetensors")).unwrap(), weights, "a model was replaced");
    assert!(absurd.iter().all(|(_, out)| !out.exists()), "a refused init left its output folder");
}

/// Without onnxruntime's library, `man bench` (both kinds) says so before it times anything,
/// not after its tract half.
#[test]
fn bench_without_onnxruntime_fails_first() {
    for pipeline in [true, false] {
        let mut args = vec!["bench", "--images", "96x64", "--keypoints", "40", "--repeats", "1", "--presets", "tiny"];
        if pipeline {
            args.extend(["--pipeline", "--pipeline-keypoints", "40"]);
        }
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_man"))
            .args(&args)
            .env_remove("ORT_DYLIB_PATH")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("ORT_DYLIB_PATH"), "man {args:?}:\n{err}");
        assert!(!err.contains("bench:") && !err.contains("panicked"), "man {args:?} timed before failing:\n{err}");
    }
}

/// `man bench --pipeline` times every stage of the main job for every runtime variant (tract
/// with and without our kernels, onnxruntime at ALL and EXTENDED) and relates them.
#[test]
fn bench_pipeline_times_every_stage_for_every_runtime() {
    let model = repo("model/man-tiny-generated");
    let out = man(&[
        "bench",
        "--pipeline",
        "--images",
        "96x64",
        "--repeats",
        "1",
        "--model",
        s(&model),
        "--pipeline-keypoints",
        "40",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = report["rows"].as_array().unwrap();
    let median = |runtime: &str, stage: &str| {
        let row = rows.iter().find(|r| r["runtime"] == runtime && r["stage"] == stage);
        row.unwrap_or_else(|| panic!("no {runtime} row for {stage}"))["time"]["median_ms"].as_f64().unwrap()
    };
    for stage in ["decode + check", "detect x2"] {
        assert!(median("-", stage) > 0.0, "{stage}");
    }
    for runtime in ["tract", "tract+faer", "ort", "ort-ext"] {
        for stage in [
            "plan: load the model (fresh process)",
            "backbone x2 (dense maps)",
            "descriptors x2 (γ at the keypoints)",
            "matcher",
            "man match's match stage",
            "full graph (one ONNX graph, as exported)",
            "end to end (decode, detect, match stage, report)",
        ] {
            assert!(median(runtime, stage) > 0.0, "{runtime} {stage}");
        }
        let first_run = median(runtime, "plan: optimise for this size (first run)");
        assert!(first_run.is_finite() && first_run >= 0.0, "{runtime}: a first run's extra cost of {first_run} ms");
    }
    let ratios = report["ratios"].as_array().unwrap();
    let finite = |r: &serde_json::Value, key: &str| r[key].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0);
    assert!(ratios.iter().all(|r| finite(r, "value") && finite(r, "fastest")), "{ratios:?}");
    let ratio = ratios.iter().find(|r| r["name"] == "96x64 matcher: tract/ort");
    assert!(ratio.unwrap()["value"].as_f64().unwrap() > 0.0);
}

/// `--rotation-search` recovers a pair whose second image is turned by a quarter: without it
/// the descriptors do not survive the turn; with it the matches are those of the upright
/// pair, reported in the turned image's own pixels.
#[test]
fn rotation_search_finds_a_quarter_turned_pair() {
    let dir = tempfile::tempdir().unwrap();
    let example = repo("examples/pair");
    let b = image::open(example.join("b.png")).unwrap().to_luma8();
    let (w, h) = (b.width() as f64, b.height() as f64);
    let turned = dir.path().join("b-turned.png");
    image::imageops::rotate90(&b).save(&turned).unwrap();
    let homography = Homography::read(&example.join("H.txt")).unwrap();
    // A point of the upright b at (x, y) lies at (h − 1 − y, x) in b turned clockwise.
    let correct = |report: &serde_json::Value| {
        let point = |v: &serde_json::Value| [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()];
        let matches = report["matches"].as_array().unwrap();
        let good = matches
            .iter()
            .filter(|m| {
                let p = point(&report["keypoints0"][m[0].as_u64().unwrap() as usize]);
                let q = point(&report["keypoints1"][m[1].as_u64().unwrap() as usize]);
                let [x, y] = homography.map(p).unwrap();
                ((h - 1.0 - y) - q[0]).hypot(x - q[1]) < 3.0
            })
            .count();
        (good, matches.len())
    };
    let run = |search: bool| -> serde_json::Value {
        let out = dir.path().join(format!("search-{search}.json"));
        let a = example.join("a.png");
        let mut args = vec!["match", s(&a), s(&turned), "-o", s(&out)];
        if search {
            args.push("--rotation-search");
        }
        ok(&args);
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
    };
    let (plain, searched) = (run(false), run(true));
    assert_eq!(searched["rotation"], 270, "b is turned by 90°, so it is matched turned by 270° more");
    assert_eq!(plain["rotation"], 0);
    assert_eq!(searched["size1"], serde_json::json!([h as u64, w as u64]), "reported in the turned image's pixels");
    let ((good, all), (plain_good, _)) = (correct(&searched), correct(&plain));
    assert!(good >= 100 && good * 10 >= all * 9, "with the search: {good} of {all} correct");
    assert!(plain_good * 4 < good, "without the search: {plain_good} correct, with it {good}");

    // A collection: extract stores the turned descriptors, match-pairs searches the turns and
    // finds what `man match` finds.
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    std::fs::copy(example.join("a.png"), images.join("a.png")).unwrap();
    std::fs::copy(&turned, images.join("b.png")).unwrap();
    let (pairs, features, matches) =
        (dir.path().join("pairs.txt"), dir.path().join("features.h5"), dir.path().join("matches.h5"));
    std::fs::write(&pairs, "a.png b.png\n").unwrap();
    ok(&["extract", "--images", s(&images), "--rotation-search", "-o", s(&features)]);
    let text =
        man(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "--rotation-search", "-o", s(&matches)]);
    assert!(text.status.success(), "{}", String::from_utf8_lossy(&text.stderr));
    let stored = man::sfm::h5::H5File::open(&matches).unwrap();
    let matches0 = stored.entries["a.png/b.png"]["matches0"].to_i64().unwrap();
    let expected: Vec<i64> = searched["matches0"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
    assert_eq!(matches0, expected, "match-pairs --rotation-search and match --rotation-search differ");
    // Features without the turned descriptors are refused by name.
    let plain_features = dir.path().join("plain.h5");
    ok(&["extract", "--images", s(&images), "-o", s(&plain_features)]);
    let refused = man(&[
        "match-pairs",
        "--pairs",
        s(&pairs),
        "--features",
        s(&plain_features),
        "--rotation-search",
        "-o",
        s(&dir.path().join("m2.h5")),
    ]);
    let e = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && e.contains("descriptors_turned") && e.contains("b.png"), "{e}");
}
