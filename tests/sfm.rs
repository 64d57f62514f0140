//! Whole collections: `man pairs` → `extract` → `match-pairs` → `colmap --verify`, read by
//! hloc's readers (h5py) and reconstructed by COLMAP (pycolmap's incremental mapper) against
//! the ground-truth cameras of a generated multi-view scene; resuming after a kill, shards
//! and their merge.

mod common;

use std::path::Path;
use std::process::Command;

use man::train::holdout::write_views;
use man::train::scene::{SceneParams, TexturePool};
use man::vision::synthetic::texture;

use common::ok;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `count` views of one generated scene in `dir` (images/, cameras.json). The textures are
/// large procedural ones, so a plane shows no repeats that would match wrongly.
fn scene(dir: &Path, count: usize, seed: u64) {
    let textures = TexturePool::new((0..8).map(|i| texture(1024, 1024, seed * 100 + i)).collect(), 0, 0);
    write_views(dir, &SceneParams { width: 320, height: 240 }, &textures, seed, count).unwrap();
}

/// `man colmap`'s arguments for a database from features, matches and pairs.
fn colmap<'a>(database: &'a Path, features: &'a Path, matches: &'a Path, pairs: &'a Path) -> Vec<&'a str> {
    vec!["colmap", "--database", s(database), "--features", s(features), "--matches", s(matches), "--pairs", s(pairs)]
}

/// The hidden files in `dir`: where an output's lock file and temporaries would be.
fn hidden(dir: &Path) -> Vec<String> {
    let names = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned());
    names.filter(|name| name.starts_with('.')).collect()
}

fn last_json_line(text: &str) -> serde_json::Value {
    let line = text.lines().rev().find(|l| l.starts_with('{')).expect("a JSON line");
    serde_json::from_str(line).unwrap()
}

#[test]
fn hloc_reads_and_colmap_reconstructs_what_the_collection_commands_write() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 10, 13);
    let (images, pairs, features, matches) =
        (d.join("images"), d.join("pairs.txt"), d.join("features.h5"), d.join("matches.h5"));
    ok(&["pairs", "sequential", "--images", s(&images), "--window", "3", "-o", s(&pairs)]);
    ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    let text = ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&matches)]);
    assert!(text.contains("24 pairs done, 0 skipped"), "{text}");
    // hloc's readers: dtypes, shapes, unit descriptors, and the same matches `man match`
    // finds for the pair on its own.
    let read = last_json_line(&common::run_python(&[
        common::script("hloc_check.py").as_os_str(),
        features.as_os_str(),
        matches.as_os_str(),
        pairs.as_os_str(),
    ]));
    let first = &read["images"]["000.png"];
    assert_eq!(first["dtypes"], serde_json::json!(["float32", "float32", "float32", "int64"]));
    assert_eq!(first["image_size"], serde_json::json!([320, 240]));
    let n = first["keypoints"].as_array().unwrap().len();
    assert!(n > 100, "{n} keypoints");
    let dim = man::weights::Weights::from_safetensors(man::pipeline::DEFAULT_WEIGHTS, "default")
        .unwrap()
        .config
        .descriptor_dim;
    assert_eq!(first["descriptor_shape"], serde_json::json!([dim, n]));
    assert!(first["descriptor_norms"].as_array().unwrap().iter().all(|v| (v.as_f64().unwrap() - 1.0).abs() < 1e-4));
    // --half writes hloc's float16 features.
    let half = d.join("half.h5");
    ok(&["extract", "--images", s(&images), "--half", "-o", s(&half)]);
    let dtypes = common::run_python(&[
        "-c".as_ref(),
        "import h5py, sys; g = h5py.File(sys.argv[1])['003.png']; print([str(g[k].dtype) for k in sorted(g)])".as_ref(),
        half.as_os_str(),
    ]);
    assert!(dtypes.contains("['float16', 'int64', 'float16', 'float16']"), "{dtypes}");
    let report = d.join("pair.json");
    ok(&["match", s(&images.join("000.png")), s(&images.join("001.png")), "-o", s(&report)]);
    let direct: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let coordinates = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|p| p.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect()
    };
    assert_eq!(coordinates(&direct["keypoints0"]), coordinates(&first["keypoints"]), "extract and match detect alike");
    let pair = &read["pairs"][0];
    assert_eq!(pair["names"], serde_json::json!(["000.png", "001.png"]));
    assert_eq!(pair["dtypes"], serde_json::json!(["int16", "float16"]));
    assert!(pair["matches"].as_array().unwrap().len() > 50);
    assert_eq!(pair["matches"], direct["matches"], "stored features match as the pair does");
    // COLMAP: every image registered, camera centres where the scene put them.
    let database = d.join("database.db");
    let text = ok(&[
        "colmap",
        "--database",
        s(&database),
        "--features",
        s(&features),
        "--matches",
        s(&matches),
        "--pairs",
        s(&pairs),
        "--verify",
        "--single-camera",
    ]);
    assert!(text.contains("10 images, 24 matched pairs, 24 verified"), "{text}");
    let rec = d.join("rec");
    std::fs::create_dir(&rec).unwrap();
    let result = last_json_line(&common::run_python(&[
        common::script("colmap_check.py").as_os_str(),
        database.as_os_str(),
        images.as_os_str(),
        d.join("cameras.json").as_os_str(),
        rec.as_os_str(),
    ]));
    eprintln!("COLMAP on 10 generated views: {result}");
    assert_eq!(result["registered"], 10, "{result}");
    // The bound, 5 % of the cameras' extent, leaves a margin over what seeds 13-16 gave.
    assert!(result["max_centre_error"].as_f64().unwrap() < 0.05, "{result}");
    assert!(result["mean_reprojection_error_px"].as_f64().unwrap() < 1.5, "{result}");
}

#[test]
fn an_interrupted_run_resumes_to_the_same_file_and_shards_merge_to_the_whole() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 8, 5);
    let (images, pairs, features) = (d.join("images"), d.join("pairs.txt"), d.join("features.h5"));
    ok(&["pairs", "exhaustive", "--images", s(&images), "-o", s(&pairs)]);
    ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    // Shards of the extraction merge into what one run writes.
    let parts: Vec<_> = (1..=3).map(|k| d.join(format!("features-{k}.h5"))).collect();
    for (k, part) in parts.iter().enumerate() {
        ok(&["extract", "--images", s(&images), "--shard", &format!("{}/3", k + 1), "-o", s(part)]);
    }
    let merged = d.join("merged.h5");
    ok(&["merge", s(&parts[0]), s(&parts[1]), s(&parts[2]), "-o", s(&merged)]);
    assert_eq!(std::fs::read(&merged).unwrap(), std::fs::read(&features).unwrap());
    let again = ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    assert!(again.contains("0 images done, 8 skipped"), "{again}");
    // An uninterrupted run, and one killed after its first save and then rerun.
    let whole = d.join("whole.h5");
    ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&whole)]);
    let cut = d.join("cut.h5");
    let args = [
        "match-pairs",
        "--pairs",
        s(&pairs),
        "--features",
        s(&features),
        "--save-every",
        "3",
        "--threads",
        "1",
        "-o",
        s(&cut),
    ];
    let mut child = Command::new(env!("CARGO_BIN_EXE_man")).args(args).spawn().unwrap();
    while !cut.exists() {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let partial = man::sfm::h5::H5File::open(&cut).unwrap().entries.len();
    assert!((3..28).contains(&partial), "killed after {partial} of 28 pairs");
    // A kill at the rename leaves the temporary beside the old file.
    let temporary = d.join(".cut.h5.tmp12345");
    std::fs::write(&temporary, b"half a file").unwrap();
    let rerun = ok(&args);
    assert!(rerun.contains(&format!("{} pairs done, {partial} skipped", 28 - partial)), "{rerun}");
    assert_eq!(std::fs::read(&cut).unwrap(), std::fs::read(&whole).unwrap());
    assert_eq!(hidden(d), Vec::<String>::new(), "the killed run's lock or temporary stayed");
}

#[test]
fn collection_commands_refuse_bad_input_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 3, 2);
    let (images, pairs, features) = (d.join("images"), d.join("pairs.txt"), d.join("features.h5"));
    ok(&["pairs", "exhaustive", "--images", s(&images), "-o", s(&pairs)]);
    ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    let list = d.join("list.txt");
    std::fs::write(&list, "000.png\nmissing.png\n").unwrap();
    let ghost = d.join("ghost-pairs.txt");
    std::fs::write(&ghost, "000.png ghost.png\n").unwrap();
    // Features with more keypoints than int16 indexes.
    let many = d.join("many.h5");
    let n = 40_000;
    let mut file = man::sfm::h5::H5File::open(&features).unwrap();
    let entry = file.entries.get_mut("001.png").unwrap();
    let keypoints: Vec<f32> = (0..n).flat_map(|i| [(i % 320) as f32, (i / 320 % 240) as f32]).collect();
    entry.insert("keypoints".into(), man::sfm::h5::Array::f32(vec![n, 2], &keypoints, false));
    let dim = man::weights::Weights::from_safetensors(man::pipeline::DEFAULT_WEIGHTS, "default")
        .unwrap()
        .config
        .descriptor_dim;
    entry.insert("descriptors".into(), man::sfm::h5::Array::f32(vec![dim, n], &vec![0.125; dim * n], false));
    entry.insert("scores".into(), man::sfm::h5::Array::f32(vec![n], &vec![1.0; n], false));
    file.save(&many).unwrap();
    let wide = d.join("wide");
    ok(&["init", "--preset", "superglue-size", "-o", s(&wide)]);
    // Features a careless or hostile hand changed: one keypoint far outside the image, one
    // non-finite.
    let edited = |name: &str, point: [f32; 2]| {
        let mut file = man::sfm::h5::H5File::open(&features).unwrap();
        let entry = file.entries.get_mut("001.png").unwrap();
        let mut keypoints = entry["keypoints"].to_f32().unwrap();
        keypoints[2..4].copy_from_slice(&point);
        let n = keypoints.len() / 2;
        entry.insert("keypoints".into(), man::sfm::h5::Array::f32(vec![n, 2], &keypoints, false));
        let path = d.join(name);
        file.save(&path).unwrap();
        path
    };
    let (far, nan) = (edited("far.h5", [1e9, 1e9]), edited("nan.h5", [f32::NAN, 3.0]));
    // Matches of every pair, and a copy whose first pair maps two keypoints to one.
    let made = d.join("made.h5");
    ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&made)]);
    let mut file = man::sfm::h5::H5File::open(&made).unwrap();
    let entry = file.entries.get_mut("000.png/001.png").unwrap();
    let mut matches0 = entry["matches0"].to_i64().unwrap();
    let matched: Vec<usize> = (0..matches0.len()).filter(|&i| matches0[i] >= 0).take(2).collect();
    matches0[matched[1]] = matches0[matched[0]];
    entry.insert("matches0".into(), man::sfm::h5::Array::i16(&matches0.iter().map(|&j| j as i16).collect::<Vec<_>>()));
    let many_to_one = d.join("many-to-one.h5");
    file.save(&many_to_one).unwrap();
    // Features made otherwise (fewer keypoints), an existing file, a FIFO, an escaping list.
    let fewer = d.join("fewer.h5");
    ok(&["extract", "--images", s(&images), "--max-keypoints", "100", "-o", s(&fewer)]);
    let existing = d.join("existing.h5");
    std::fs::write(&existing, "not to be lost").unwrap();
    let fifo = d.join("fifo.h5");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let escaping = d.join("escaping.txt");
    std::fs::write(&escaping, "000.png\n../images/001.png\n").unwrap();
    let absolute = d.join("absolute.txt");
    std::fs::write(&absolute, format!("000.png\n{}\n", s(&images.join("001.png")))).unwrap();
    let matches = d.join("matches.h5");
    let [f2, f3, f4, none, m, db] = ["f2.h5", "f3.h5", "f4.h5", "none.h5", "m.h5", "db.db"].map(|n| d.join(n));
    let rows: Vec<(Vec<&str>, &str)> = vec![
        (vec!["extract", "--images", s(&images), "--image-list", s(&list), "-o", s(&f2)], "missing.png: no such image"),
        (
            vec!["match-pairs", "--pairs", s(&ghost), "--features", s(&features), "-o", s(&matches)],
            "no features for `ghost.png`",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&many), "-o", s(&matches)],
            "more than matches.h5's int16",
        ),
        (
            vec![
                "match-pairs",
                "--pairs",
                s(&pairs),
                "--features",
                s(&features),
                "--model",
                s(&wide),
                "-o",
                s(&matches),
            ],
            "features from a model with another D",
        ),
        (
            vec!["extract", "--images", s(&images), "--model", s(&wide), "-o", s(&features)],
            "features.h5: -o: its entries were made otherwise (model: weights ",
        ),
        (
            vec!["extract", "--images", s(&images), "--detector", "fast", "-o", s(&features)],
            "(keypoints: harris there, fast in this run)",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&fewer), "-o", s(&made)],
            "made.h5: -o: its entries were made otherwise (features.max_keypoints: 1024 there, 100 in this run)",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&far), "-o", s(&matches)],
            "far.h5: `001.png`: keypoint 2 at (1000000000, 1000000000) is outside the 320x240 image",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&nan), "-o", s(&matches)],
            "nan.h5: `001.png`: keypoint 2 has a non-finite coordinate",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&made), "-o", s(&matches)],
            "made.h5: --features: holds matches (from man match-pairs), not features",
        ),
        (
            vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&fewer), "-o", s(&features)],
            "features.h5: -o: holds features (from man extract), not matches",
        ),
        (vec!["extract", "--images", s(&images), "-o", s(&made)], "made.h5: -o: holds matches"),
        (
            vec!["extract", "--images", s(&images), "--resize", "8", "-o", s(&f4)],
            "--resize 8 makes its 320x240 pixels 8x6",
        ),
        (vec!["extract", "--images", s(&images), "-o", s(&fifo)], "fifo.h5: -o: is a FIFO"),
        (
            vec!["extract", "--images", s(&images), "--image-list", s(&escaping), "-o", s(&f4)],
            "`../images/001.png`: image names",
        ),
        (vec!["extract", "--images", s(&images), "--image-list", s(&absolute), "-o", s(&f4)], "stay inside it"),
        (
            vec!["merge", s(&features), s(&made), "-o", s(&m)],
            "made.h5: merge: holds matches (from man match-pairs), not features",
        ),
        (
            vec!["merge", s(&features), s(&fewer), "-o", s(&m)],
            "fewer.h5: merge: its entries were made otherwise (max_keypoints: 100 there, 1024 in",
        ),
        (vec!["merge", s(&features), "-o", s(&existing)], "existing.h5: -o: exists, and merge writes a new file"),
        (colmap(&db, &features, &many_to_one, &pairs), "000.png/001.png: matches0 matches keypoints"),
        (colmap(&db, &made, &made, &pairs), "made.h5: --features: holds matches"),
        (
            colmap(&db, &fewer, &made, &pairs),
            "fewer.h5: --features: its entries were made otherwise (max_keypoints: 100 there, 1024 in the features",
        ),
        (vec!["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&features)], "is also an input"),
        (vec!["extract", "--images", s(&images), "--shard", "3/2", "-o", s(&f3)], "not a shard"),
        (vec!["merge", s(&none), "-o", s(&m)], "no such file"),
        (colmap(&db, &features, &none, &pairs), "no matches for the pair"),
    ];
    for (args, expected) in rows {
        let out = common::man(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(expected), "man {args:?}: expected `{expected}` in:\n{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    assert!(!matches.exists() && !db.exists() && !f4.exists() && !m.exists(), "a failed run left an output behind");
    assert_eq!(hidden(d), Vec::<String>::new(), "lock files or temporaries left");
    assert_eq!(std::fs::read(&existing).unwrap(), b"not to be lost");
    ok(&["merge", s(&features), "--force", "-o", s(&existing)]);
    assert_eq!(std::fs::read(&existing).unwrap(), std::fs::read(&features).unwrap());
}

/// A folder with links in it: a loop to itself and a second name of a file. Each real image
/// is listed once and the walk ends; a pairs file listing a pair again, either way, matches it
/// once.
#[test]
fn links_and_repeats_count_each_image_and_pair_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 3, 2);
    let [images, pairs, features, matches] = ["images", "pairs.txt", "features.h5", "matches.h5"].map(|n| d.join(n));
    std::os::unix::fs::symlink(".", images.join("self")).unwrap();
    std::os::unix::fs::symlink("000.png", images.join("again.png")).unwrap();
    let text = ok(&["pairs", "exhaustive", "--images", s(&images), "-o", s(&pairs)]);
    assert!(text.contains("wrote 3 pairs"), "{text}");
    let text = ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    assert!(text.contains("3 images done, 0 skipped"), "{text}");
    let listed = std::fs::read_to_string(&pairs).unwrap();
    std::fs::write(&pairs, format!("{listed}{listed}001.png 000.png\n")).unwrap();
    let text = ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&matches)]);
    assert!(text.contains("3 pairs done, 0 skipped"), "{text}");
}

/// Two jobs on one output: while one holds it, the other is refused by name; started at once,
/// one does the work and the other is refused or finds it done, never both writing.
#[test]
fn two_writers_of_one_output_never_both_write() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let [images, pairs, features, matches] = ["images", "pairs.txt", "features.h5", "matches.h5"].map(|n| d.join(n));
    scene(d, 6, 3);
    ok(&["extract", "--images", s(&images), "-o", s(&features)]);
    ok(&["pairs", "exhaustive", "--images", s(&images), "-o", s(&pairs)]);
    let args = ["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "--threads", "1", "-o", s(&matches)];
    let held = man::output::OutputLock::take(&matches, "-o").unwrap();
    let out = common::man(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("matches.h5: -o: another job is writing it"), "{err}");
    assert!(!matches.exists());
    drop(held);
    let jobs: Vec<_> = (0..2)
        .map(|_| {
            Command::new(env!("CARGO_BIN_EXE_man"))
                .args(args)
                .stderr(std::process::Stdio::piped())
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outputs: Vec<_> = jobs.into_iter().map(|job| job.wait_with_output().unwrap()).collect();
    let mut done = 0;
    for out in &outputs {
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        if out.status.success() {
            let line = text.lines().find(|l| l.contains("pairs done")).unwrap_or_else(|| panic!("{text}"));
            done += line.split_whitespace().next().unwrap().parse::<usize>().unwrap();
        } else {
            assert!(text.contains("another job is writing it"), "{text}");
        }
    }
    eprintln!("two writers at once: {:?}", outputs.iter().map(|o| o.status.success()).collect::<Vec<_>>());
    assert_eq!(done, 15, "the 15 pairs were matched {done} times");
    assert_eq!(man::sfm::h5::H5File::open(&matches).unwrap().entries.len(), 15);
}

/// The library's collection functions, called without the CLI, write what the commands write.
#[test]
fn the_library_runs_a_collection_as_the_commands_do() {
    use man::pipeline::{LoadOptions, ModelSource};
    use man::runtime::RuntimeOptions;
    use man::sfm::collection::{self, CollectionOptions, Extraction, FeatureSource, ImageNames, PairPlan};
    use man::sfm::h5::H5File;

    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 4, 5);
    let images = d.join("images");
    let pairs = d.join("pairs.txt");
    assert_eq!(collection::write_pair_list(ImageNames::Below(&images), PairPlan::Exhaustive, &pairs).unwrap(), 6);
    // A pairs file must not replace one of the images it lists.
    let e = collection::write_pair_list(ImageNames::Below(&images), PairPlan::Exhaustive, &images.join("001.png"))
        .unwrap_err();
    assert!(e.to_string().contains("is also an input"), "{e}");
    assert!(man::vision::load::load_gray(&images.join("001.png")).is_ok(), "the image is intact");

    let options = CollectionOptions {
        model: LoadOptions::new(ModelSource::Default, RuntimeOptions::tract(1)),
        detector: man::vision::detect::Detector::Harris,
        max_keypoints: 256,
        resize: None,
        jobs: 2,
        shard: "1/1".parse().unwrap(),
        save_every: 50,
        rotation_search: false,
    };
    let extraction =
        Extraction { images: &images, names: ImageNames::Below(&images), keypoint_files: None, half: false };
    let (features, matches) = (d.join("features.h5"), d.join("matches.h5"));
    let summary = collection::extract(&extraction, &options, &features).unwrap();
    assert_eq!((summary.done, summary.skipped), (4, 0));
    let summary = collection::match_pairs(&pairs, FeatureSource::File(&features), &options, &matches).unwrap();
    assert_eq!((summary.done, summary.skipped), (6, 0));

    let (cli_features, cli_matches) = (d.join("cli-features.h5"), d.join("cli-matches.h5"));
    ok(&["extract", "--images", s(&images), "--max-keypoints", "256", "-o", s(&cli_features)]);
    ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&cli_features), "-o", s(&cli_matches)]);
    assert_eq!(H5File::open(&features).unwrap(), H5File::open(&cli_features).unwrap());
    assert_eq!(H5File::open(&matches).unwrap(), H5File::open(&cli_matches).unwrap());
}

/// `man export --graph colmap`, run as COLMAP 4's ONNX matcher slot runs it (names, order and
/// ranks checked, keypoints − 0.5, the length check, min_score) in onnxruntime on a database
/// `man colmap --descriptors` wrote, keeps the matches `man match-pairs` finds.
#[test]
fn colmaps_matcher_slot_runs_the_exported_graph_as_man_matches() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d, 4, 21);
    let (images, pairs, features, matches, database, graph) = (
        d.join("images"),
        d.join("pairs.txt"),
        d.join("features.h5"),
        d.join("matches.h5"),
        d.join("database.db"),
        d.join("colmap.onnx"),
    );
    ok(&["pairs", "exhaustive", "--images", s(&images), "-o", s(&pairs)]);
    ok(&["extract", "--images", s(&images), "--max-keypoints", "512", "-o", s(&features)]);
    ok(&["match-pairs", "--pairs", s(&pairs), "--features", s(&features), "-o", s(&matches)]);
    let args = ["--features", s(&features), "--matches", s(&matches), "--pairs", s(&pairs), "--descriptors"];
    ok(&[&["colmap", "--database", s(&database)][..], &args[..]].concat());
    ok(&["export", "model/man-default", "--graph", "colmap", "-o", s(&graph)]);
    let printed = common::run_python(&[
        common::script("colmap_matcher_check.py").as_os_str(),
        graph.as_os_str(),
        database.as_os_str(),
        pairs.as_os_str(),
    ]);
    let colmap = last_json_line(&printed);
    let ours = man::sfm::h5::H5File::open(&matches).unwrap();
    let mut compared = 0;
    for (pair, kept) in colmap.as_object().unwrap() {
        let (a, b) = pair.split_once(' ').unwrap();
        let entry = &ours.entries[&man::sfm::matching::pair_key(a, b)];
        let matches0 = entry["matches0"].to_i64().unwrap();
        let scores0 = entry["matching_scores0"].to_f32().unwrap();
        let theirs: Vec<(i64, i64)> =
            kept.as_array().unwrap().iter().map(|m| (m[0].as_i64().unwrap(), m[1].as_i64().unwrap())).collect();
        let mine: Vec<(i64, i64)> =
            matches0.iter().enumerate().filter(|(_, &j)| j >= 0).map(|(i, &j)| (i as i64, j)).collect();
        assert_eq!(theirs, mine, "{pair}: COLMAP's slot keeps other matches");
        for m in kept.as_array().unwrap() {
            let i = m[0].as_u64().unwrap() as usize;
            // matches.h5 stores scores in float16, as hloc does.
            assert!((m[2].as_f64().unwrap() as f32 - scores0[i]).abs() < 1e-3, "{pair}: score of {i}");
        }
        compared += mine.len();
    }
    assert_eq!(colmap.as_object().unwrap().len(), 6);
    assert!(compared > 100, "only {compared} matches compared");
}
