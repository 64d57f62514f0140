//! Fuzzing of every parser that reads a user's file, on the stable toolchain: proptest draws
//! inputs from the committed seed corpus (`tests/fuzz-corpus/<target>/`: some valid files and
//! malformed ones that a parser must refuse cleanly, such as truncated files, NaNs, absurd
//! shapes and hostile pickles) and from valid files made here, mutated (bit flips,
//! truncations, insertions, spliced chunks, hostile number tokens), or plain random bytes.
//! A parser may refuse any input, but it must return: a panic is a failure that proptest
//! shrinks to a minimal input. The stream is deterministic (`MAN_FUZZ_SEED` changes it),
//! `MAN_FUZZ_SCALE` multiplies the case counts for longer runs, and the executions and CPU
//! time of each target go to `target/fuzz-report.txt`, which tests/run-all.sh prints.

use std::path::{Path, PathBuf};
use std::time::Instant;

use man::config::{ModelConfig, PRESETS};
use man::graph::{build_graph, encode, inspect, ExportOptions, GraphKind};
use man::runtime::{Model, RuntimeOptions};
use man::weights::Weights;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};

/// A change to a seed file; positions are taken modulo its length.
#[derive(Clone, Debug)]
enum Mutation {
    Flip(usize, u8),
    Truncate(usize),
    Insert(usize, Vec<u8>),
    /// Copies `len` bytes from one place to another (repeats fields, shifts lengths).
    Splice {
        from: usize,
        to: usize,
        len: usize,
    },
    Token(usize, usize),
}

/// Values that break careless number handling.
const TOKENS: &[&str] =
    &["NaN", "nan", "-inf", "1e308", "-1", "0", "4294967296", "99999999999999999999", "\u{0}", "[", "{", ",", "\n"];

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(p, b)| Mutation::Flip(p, b)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(p, b)| Mutation::Insert(p, b)),
        (any::<usize>(), any::<usize>(), 1..64usize).prop_map(|(from, to, len)| Mutation::Splice { from, to, len }),
        (any::<usize>(), 0..TOKENS.len()).prop_map(|(p, t)| Mutation::Token(p, t)),
    ]
}

fn mutate(seed: &[u8], mutations: &[Mutation]) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    for m in mutations {
        let at = |p: usize, len: usize| if len == 0 { 0 } else { p % len };
        match m {
            Mutation::Flip(p, b) if !bytes.is_empty() => {
                let i = at(*p, bytes.len());
                bytes[i] ^= b
            }
            Mutation::Truncate(p) => bytes.truncate(at(*p, bytes.len() + 1)),
            Mutation::Insert(p, b) => {
                let i = at(*p, bytes.len() + 1);
                bytes.splice(i..i, b.iter().copied());
            }
            Mutation::Splice { from, to, len } if !bytes.is_empty() => {
                let from = at(*from, bytes.len());
                let chunk: Vec<u8> = bytes[from..(from + len).min(bytes.len())].to_vec();
                let to = at(*to, bytes.len() + 1);
                bytes.splice(to..to, chunk);
            }
            Mutation::Token(p, t) => {
                let i = at(*p, bytes.len() + 1);
                bytes.splice(i..i, TOKENS[*t].bytes());
            }
            _ => {}
        }
    }
    bytes
}

/// A seed: its file name (the extension matters to some parsers) and bytes.
type Seed = (String, Vec<u8>);

fn corpus(target: &str) -> Vec<Seed> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus").join(target);
    let mut seeds: Vec<Seed> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| {
            let path = entry.unwrap().path();
            (path.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&path).unwrap())
        })
        .collect();
    seeds.sort();
    assert!(!seeds.is_empty(), "no seeds in {}", dir.display());
    seeds
}

fn scale() -> u32 {
    std::env::var("MAN_FUZZ_SCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(1)
}

/// Appends a line to the report (one write, so the targets' threads do not interleave).
fn report(line: String) {
    use std::io::Write;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-report.txt");
    let mut file = std::fs::OpenOptions::new().create(true).append(true).open(path).unwrap();
    file.write_all(format!("{line}\n").as_bytes()).unwrap();
    println!("{line}");
}

/// CPU time of this thread (each target runs on its own), from /proc (user + system, in seconds).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// Replays every seed as it is, then runs `cases` mutated or random inputs through `parse`,
/// which returns whether the input was accepted.
fn fuzz(target: &str, seeds: Vec<Seed>, cases: u32, parse: impl Fn(&str, &[u8]) -> bool) {
    let (start, cpu) = (Instant::now(), cpu_seconds());
    let accepted_seeds = seeds.iter().filter(|(name, bytes)| parse(name, bytes)).count();
    let cases = cases * scale();
    let seed = std::env::var("MAN_FUZZ_SEED").ok().and_then(|s| s.parse::<u64>().ok()).unwrap_or(0);
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..8 + target.len().min(24)].copy_from_slice(&target.as_bytes()[..target.len().min(24)]);
    let rng = TestRng::from_seed(RngAlgorithm::ChaCha, &key);
    let config = Config { cases, failure_persistence: None, max_shrink_iters: 2000, ..Config::default() };
    let mut runner = TestRunner::new_with_rng(config, rng);
    let count = seeds.len();
    let inputs = prop_oneof![
        9 => (0..count, proptest::collection::vec(mutation(), 1..6))
            .prop_map(move |(i, m)| (i, m)),
        1 => proptest::collection::vec(any::<u8>(), 0..512).prop_map(move |b| (usize::MAX, vec![Mutation::Insert(0, b)])),
    ];
    let accepted = std::cell::Cell::new(0usize);
    let result = runner.run(&inputs, |(index, mutations)| {
        let (name, bytes) = match seeds.get(index) {
            Some((name, bytes)) => (name.as_str(), mutate(bytes, &mutations)),
            None => ("random.bin", mutate(&[], &mutations)),
        };
        accepted.set(accepted.get() + parse(name, &bytes) as usize);
        Ok(())
    });
    if let Err(failure) = result {
        panic!("{target}: a parser panicked: {failure}");
    }
    report(format!(
        "fuzz {target:12} seeds {count:3} ({accepted_seeds} accepted)  executions {:6} ({} accepted)  wall {:6.1} s  cpu {:6.1} s  crashes 0",
        cases as usize + count,
        accepted.get(),
        start.elapsed().as_secs_f64(),
        cpu_seconds() - cpu,
    ));
}

/// The parsers that read a path get the input as a file of the seed's name.
fn through_file<T>(name: &str, bytes: &[u8], read: impl Fn(&Path) -> man::Result<T>) -> bool {
    let dir = tempfile::tempdir().unwrap();
    let path: PathBuf = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    read(&path).is_ok()
}

#[test]
fn keypoint_files() {
    fuzz("keypoints", corpus("keypoints"), 20000, |name, bytes| {
        through_file(name, bytes, |p| man::vision::keypoints::read_keypoints(p, (160, 120)))
    });
}

#[test]
fn pairs_files() {
    fuzz("pairs", corpus("pairs"), 10000, |name, bytes| through_file(name, bytes, man::eval::pairs::read_pairs));
}

#[test]
fn homography_files() {
    fuzz("homography", corpus("homography"), 10000, |name, bytes| {
        through_file(name, bytes, man::geometry::homography::Homography::read)
    });
}

#[test]
fn collection_pairs_files() {
    fuzz("sfm-pairs", corpus("sfm-pairs"), 5000, |name, bytes| through_file(name, bytes, man::sfm::pairs::read_pairs));
}

/// features.h5 and matches.h5 as `match-pairs` and `colmap` read them: the file, its kind and
/// settings, and each entry's features.
#[test]
fn collection_files() {
    use man::sfm::h5::{Array, H5File, Kind, Settings};
    let dir = tempfile::tempdir().unwrap();
    let mut features = H5File::default();
    let keypoints = [1.0, 2.0, 30.5, 4.0, 0.0, 23.0];
    let entry = [
        ("keypoints".to_string(), Array::f32(vec![3, 2], &keypoints, false)),
        ("descriptors".to_string(), Array::f32(vec![2, 3], &[0.6, 0.8, 1.0, 0.8, -0.6, 0.0], false)),
        ("scores".to_string(), Array::f32(vec![3], &[1.0; 3], true)),
        ("image_size".to_string(), Array::i64(&[32, 24])),
    ];
    features.entries.insert("seq/a.png".into(), entry.into());
    features.set_kind(Kind::Features);
    features.set_settings(&Settings::from([("keypoints".to_string(), "harris".to_string())]));
    let mut matches = H5File::default();
    let pair = [("matches0".to_string(), Array::i16(&[1, -1, 0]))];
    matches.entries.insert("a.png/b.png".into(), pair.into());
    let seeds = [("features.h5", features), ("matches.h5", matches)].map(|(name, file)| {
        let path = dir.path().join(name);
        file.save(&path).unwrap();
        (name.to_string(), std::fs::read(&path).unwrap())
    });
    fuzz("h5", seeds.to_vec(), 2000, |name, bytes| {
        through_file(name, bytes, |path| {
            let file = H5File::open(path)?;
            file.kind(path)?;
            file.settings(path)?;
            for (name, entry) in file.entries.iter().filter(|(_, e)| e.contains_key("keypoints")) {
                let d = entry.get("descriptors").and_then(|a| a.shape.first().copied()).unwrap_or(0);
                man::sfm::features::Features::read(entry, name, d, path)?;
            }
            Ok(())
        })
    });
}

/// Image files as every command reads them: the header checked against the limits before a
/// pixel is decoded.
#[test]
fn image_files() {
    use man::pipeline::{prepare_image, Given, KeypointSource};
    let mut seeds = corpus("image");
    let gray = image::GrayImage::from_fn(32, 24, |x, y| image::Luma([(x * 7 + y * 3) as u8]));
    for format in [image::ImageFormat::Png, image::ImageFormat::Jpeg, image::ImageFormat::Bmp] {
        let mut bytes = std::io::Cursor::new(Vec::new());
        gray.write_to(&mut bytes, format).unwrap();
        seeds.push((format!("small.{}", format.extensions_str()[0]), bytes.into_inner()));
    }
    let none = Given::Points(&[]);
    let source = KeypointSource::Given([none, none]);
    let limits = man::limits::Limits::default();
    fuzz("image", seeds, 2000, |name, bytes| {
        through_file(name, bytes, |path| prepare_image(path, Some(none), 3, &source, None, &limits))
    });
}

#[test]
fn image_lists() {
    fuzz("image-list", corpus("image-list"), 5000, |name, bytes| {
        through_file(name, bytes, man::sfm::pairs::read_image_list)
    });
}

#[test]
fn model_configs() {
    let mut seeds = corpus("config");
    seeds.extend(PRESETS.iter().map(|p| (format!("{p}.json"), ModelConfig::preset(p).unwrap().to_json().into_bytes())));
    fuzz("config", seeds, 10000, |_, bytes| {
        std::str::from_utf8(bytes).is_ok_and(|text| ModelConfig::from_json(text).is_ok())
    });
}

#[test]
fn training_configs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("model/train");
    let seeds: Vec<Seed> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    fuzz("train-config", seeds, 5000, |name, bytes| through_file(name, bytes, man::train::trainer::TrainConfig::load));
}

#[test]
fn safetensors_weights() {
    let mut seeds = corpus("safetensors");
    let weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
    seeds.push(("tiny.safetensors".into(), weights.to_safetensors().unwrap()));
    fuzz("safetensors", seeds, 3000, |_, bytes| Weights::from_safetensors(bytes, "fuzz").is_ok());
}

#[test]
fn onnx_files() {
    let mut seeds = corpus("onnx");
    let weights = Weights::init(&ModelConfig::preset("tiny").unwrap(), 0).unwrap();
    let options = ExportOptions { sinkhorn_iterations: Some(2), ..ExportOptions::new(GraphKind::Matcher) };
    seeds.push(("tiny-matcher.onnx".into(), encode(&build_graph(&weights, &options).unwrap())));
    // Loading builds a tract plan, so fewer cases than the text parsers.
    fuzz("onnx", seeds, 500, |_, bytes| {
        let summary = inspect::summarize(bytes, "fuzz").is_ok();
        Model::from_bytes(bytes, "fuzz", &RuntimeOptions::tract(1)).is_ok() || summary
    });
}

#[test]
fn pth_checkpoints() {
    fuzz("pth", corpus("pth"), 10000, |name, bytes| through_file(name, bytes, man::import::pth::read_pth));
}

#[test]
fn pickles() {
    fuzz("pickle", corpus("pickle"), 30000, |_, bytes| {
        man::import::pickle::unpickle(bytes).is_ok_and(|value| man::import::pickle::state_dict(&value).is_ok())
    });
}
