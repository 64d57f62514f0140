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
    let mut trainer = Trainer::new(config(1000)).unwrap();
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
    let mut a = Trainer::new(config(4)).unwrap();
    a.run(6, &straight, |_| ControlFlow::Continue(())).unwrap();
    // The same run, interrupted after step 2 (between checkpoints), then resumed.
    let mut b = Trainer::new(config(4)).unwrap();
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
