//! Training end to end: a short run lowers the loss, and a resumed run continues exactly.

use std::ops::ControlFlow;
use std::path::PathBuf;

use man::train::trainer::{Event, TrainConfig, Trainer, CHECKPOINT_FILE};
use man::ModelConfig;

fn config(checkpoint_every: usize) -> TrainConfig {
    TrainConfig {
        model: ModelConfig::preset("tiny").unwrap(),
        seed: 3,
        image_width: 96,
        image_height: 72,
        keypoints: 64,
        random_fraction: 0.25,
        detector: "harris".into(),
        learning_rate: 3e-3,
        warmup_steps: 2,
        final_lr_fraction: 0.5,
        weight_decay: 1e-4,
        clip_norm: 1.0,
        validation_every: 1000,
        validation_pairs: 6,
        checkpoint_every,
        textures: None,
        procedural_textures: 6,
        descriptor_loss: 1.0,
        frozen: None,
        balanced_match_loss: false,
        schedule_steps: None,
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("man-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn twenty_steps_lower_the_validation_loss() {
    let out = scratch("smoke");
    let mut trainer = Trainer::new(config(1000), &out).unwrap();
    let before = trainer.validate().unwrap();
    let mut losses = Vec::new();
    trainer
        .run(20, &out, |event| {
            if let Event::Step(r) = event {
                assert!(r.loss.is_finite() && r.pairs_per_second > 0.0);
                losses.push(r.loss);
            }
            ControlFlow::Continue(())
        })
        .unwrap();
    let after = trainer.validate().unwrap();
    assert_eq!(losses.len(), 20);
    assert!(after.loss < 0.95 * before.loss, "validation loss {} → {}", before.loss, after.loss);
    trainer.save_model(&out).unwrap();
    let saved = man::weights::load_model_dir(&out).unwrap();
    assert_eq!(saved.config, config(1000).model);
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn a_resumed_run_continues_exactly() {
    let (straight, split) = (scratch("straight"), scratch("split"));
    let mut a = Trainer::new(config(4), &straight).unwrap();
    a.run(6, &straight, |_| ControlFlow::Continue(())).unwrap();
    // The same run, interrupted after step 2 (between checkpoints), then resumed.
    let mut b = Trainer::new(config(4), &split).unwrap();
    let interrupt = |event: Event| match event {
        Event::Step(r) if r.step == 2 => ControlFlow::Break(()),
        _ => ControlFlow::Continue(()),
    };
    b.run(6, &split, interrupt).unwrap();
    drop(b);
    let mut b = Trainer::resume(config(4), &split.join(CHECKPOINT_FILE)).unwrap();
    assert_eq!(b.history.step, 2);
    b.run(6, &split, |_| ControlFlow::Continue(())).unwrap();
    let (wa, wb) = (a.weights().unwrap(), b.weights().unwrap());
    let differ = wa.params().zip(wb.params()).filter(|((_, x), (_, y))| x != y).count();
    assert_eq!(differ, 0, "{differ} tensors differ between the straight and the resumed run");
    // A checkpoint from another config is refused, naming the file.
    let mut other = config(4);
    other.seed = 4;
    let err = Trainer::resume(other, &split.join(CHECKPOINT_FILE)).err().unwrap().to_string();
    assert!(err.contains("checkpoint.safetensors") && err.contains("different config"), "{err}");
    // A corrupt checkpoint is an error, not a panic.
    std::fs::write(split.join(CHECKPOINT_FILE), b"not safetensors").unwrap();
    assert!(Trainer::resume(config(4), &split.join(CHECKPOINT_FILE)).is_err());
    std::fs::remove_dir_all(straight).unwrap();
    std::fs::remove_dir_all(split).unwrap();
}

/// With a frozen γ the matcher trains on cached descriptors of homographic photo pairs and
/// photo-textured scenes: γ's weights come out unchanged, the matcher's change, the pool is
/// cached for a resume, its scene pairs carry depth labels, and a run can start from a
/// model's matcher.
#[test]
fn a_frozen_gamma_trains_the_matcher_only() {
    let dir = scratch("frozen");
    // A random-init ALIKE-t as γ, and two textured RGB "photographs".
    let variant = man::import::alike::Variant::by_name("t").unwrap();
    let mut model = config(4).model;
    (model.backbone, model.descriptor_dim) = (variant.backbone(), variant.dim);
    model.kenc_widths = vec![32];
    model.arm_widths = vec![64];
    let gamma = man::Weights::init(&model, 9).unwrap();
    man::weights::save_model_dir(&dir.join("gamma"), &gamma, "test γ").unwrap();
    std::fs::write(dir.join("gamma/LICENSE"), "γ's license").unwrap();
    std::fs::create_dir_all(dir.join("photos")).unwrap();
    for (i, name) in ["a.png", "b.png"].iter().enumerate() {
        let gray = man::vision::synthetic::texture(200, 150, i as u64);
        let rgb: Vec<u8> =
            gray.data.iter().flat_map(|v| [(v * 255.0) as u8, (v * 200.0) as u8, (v * 90.0) as u8]).collect();
        image::RgbImage::from_raw(200, 150, rgb).unwrap().save(dir.join("photos").join(name)).unwrap();
    }
    let mut c = config(5);
    c.model = model;
    (c.image_width, c.image_height, c.keypoints, c.validation_pairs) = (96, 64, 24, 1);
    (c.textures, c.procedural_textures, c.descriptor_loss) = (None, 0, 0.0);
    c.frozen = Some(man::train::frozen::FrozenGamma {
        backbone_from: dir.join("gamma"),
        photos: dir.join("photos"),
        validation_photos: vec!["b.png".into()],
        pool_pairs: 3,
        candidates: 48,
        nearest_neighbour_start: None,
        scene_pairs: 2,
        matcher_from: None,
        view_change: Some(man::train::homographic::ViewChange { max_rotation: 1.6, max_scale: 3.0, perspective: 0.2 }),
    });
    let out = dir.join("run");
    let mut trainer = Trainer::new(c.clone(), &out).unwrap();
    let initial = trainer.weights().unwrap();
    trainer.run(5, &out, |_| ControlFlow::Continue(())).unwrap();
    assert!(out.join(man::train::frozen::POOL_FILE).is_file());
    let trained = trainer.weights().unwrap();
    let (mut backbone, mut matcher) = (0, 0);
    for (((name, a), (_, b)), (_, g)) in trained.params().zip(initial.params()).zip(gamma.params()) {
        if name.starts_with("backbone.") {
            assert!(a == b && a == g, "{name}: γ must stay frozen");
            backbone += 1;
        } else if a != b {
            matcher += 1;
        }
    }
    assert!(backbone > 20 && matcher > 20, "{backbone} γ tensors, {matcher} matcher tensors changed");
    // The model written holds γ, so γ's license goes beside it.
    trainer.save_model(&out).unwrap();
    assert_eq!(std::fs::read_to_string(out.join("LICENSE")).unwrap(), "γ's license");
    // A resume reads the cached pool and goes on from the checkpoint.
    let mut resumed = Trainer::resume(c.clone(), &out.join(CHECKPOINT_FILE)).unwrap();
    resumed.run(6, &out, |_| ControlFlow::Continue(())).unwrap();
    assert_eq!(resumed.history.step, 6);
    // The pool: pairs 0..3 homographic (planar: no depth regions), 3 and 4 scenes (small and
    // wide motion), whose truth has depth regions; the small one has correspondences.
    let frozen = c.frozen.clone().unwrap();
    let pool = man::train::frozen::DescriptorPool::open(&frozen, &trained, (96, 64), 1, 5, &out.join("pool")).unwrap();
    assert_eq!(pool.train.len(), 5);
    for index in 0..5 {
        let input = pool.input(false, index, 24, 7);
        assert_eq!(input.truth.thresholds.is_some(), index >= 3, "pair {index}");
        if index == 3 {
            assert!(!input.truth.targets.positives.is_empty(), "scene pair {index} has no positives");
        }
    }
    // A run that starts from the saved model's matcher starts with its parameters.
    let mut warm = c;
    warm.frozen.as_mut().unwrap().matcher_from = Some(out.clone());
    let started = Trainer::new(warm.clone(), &dir.join("warm")).unwrap().weights().unwrap();
    assert!(started.params().zip(trained.params()).all(|((_, a), (_, b))| a == b));
    warm.frozen.as_mut().unwrap().nearest_neighbour_start =
        Some(man::train::frozen::NearestNeighbourStart { score_scale: 30.0, bin_score: 15.0 });
    let both = Trainer::new(warm, &dir.join("both")).err().unwrap().to_string();
    assert!(both.contains("not both"), "{both}");
    std::fs::remove_dir_all(dir).unwrap();
}

/// At 167×125 (W mod 8 = 7, H mod 8 = 5) keypoints near the right and bottom edges have all
/// four sampling taps outside the stride-8 map: their descriptor is zero before the L2
/// normalisation, whose backward must stay finite there.
#[test]
fn image_sizes_off_the_stride_train_without_nan() {
    let out = scratch("odd-size");
    let mut c = config(1000);
    (c.image_width, c.image_height, c.keypoints, c.random_fraction) = (167, 125, 128, 0.5);
    let mut trainer = Trainer::new(c, &out).unwrap();
    let mut steps = 0;
    trainer
        .run(6, &out, |event| {
            if let Event::Step(r) = event {
                assert!(r.loss.is_finite(), "step {}: loss {}", r.step, r.loss);
                steps += 1;
            }
            ControlFlow::Continue(())
        })
        .unwrap();
    assert_eq!(steps, 6);
    assert!(trainer.weights().unwrap().params().all(|(_, p)| p.data.iter().all(|v| v.is_finite())));
    std::fs::remove_dir_all(out).unwrap();
}

/// With `schedule_steps` in the config, a run stopped at `--steps 4` and resumed to 6 ends
/// where a straight run to 6 does; without it the resume restarts the schedule warm (its
/// horizon is each invocation's `--steps`), so the two differ.
#[test]
fn a_fixed_schedule_survives_a_resume_to_a_longer_run() {
    let weights_after = |schedule: Option<usize>, split: bool| {
        let out = scratch(&format!("schedule-{schedule:?}-{split}"));
        let mut c = config(1000);
        c.schedule_steps = schedule;
        let mut t = Trainer::new(c.clone(), &out).unwrap();
        if split {
            t.run(4, &out, |_| ControlFlow::Continue(())).unwrap();
            drop(t);
            t = Trainer::resume(c, &out.join(CHECKPOINT_FILE)).unwrap();
        }
        t.run(6, &out, |_| ControlFlow::Continue(())).unwrap();
        let w = t.weights().unwrap();
        std::fs::remove_dir_all(out).unwrap();
        w
    };
    let same = |a: &man::Weights, b: &man::Weights| a.params().zip(b.params()).all(|((_, x), (_, y))| x == y);
    assert!(same(&weights_after(Some(6), false), &weights_after(Some(6), true)));
    assert!(!same(&weights_after(None, false), &weights_after(None, true)));
}
