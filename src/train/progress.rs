//! A training run as `man train` shows it: a progress bar with the losses (or a line every
//! few steps without a terminal), validation and checkpoint notes, and a wall-time limit.

use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use super::trainer::{Event, History, TrainConfig, Trainer};
use crate::error::Result;

/// Steps between progress lines when no terminal shows the bar.
const LOG_EVERY: usize = 25;

/// How long a run goes.
#[derive(Clone, Copy, Debug)]
pub struct TrainOptions {
    /// Train up to this step (also the learning-rate schedule's horizon).
    pub steps: usize,
    /// Continue from the checkpoint in the output directory.
    pub resume: bool,
    /// Stop after this many minutes of wall time, with a checkpoint and the model written.
    pub minutes: Option<f64>,
}

/// `man train`: trains the config at `config` into the model directory `out`; returns the
/// run's history (its step and time).
pub fn train(config: &Path, out: &Path, options: &TrainOptions) -> Result<History> {
    let mut trainer = Trainer::open(TrainConfig::load(config)?, out, options.resume)?;
    let started = Instant::now();
    let bar = indicatif::ProgressBar::new(options.steps as u64).with_position(trainer.history.step as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}")
            .expect("a valid template"),
    );
    trainer.run(options.steps, out, |event| match event {
        Event::Step(r) => {
            let aux = |name: &str, v: Option<f64>| v.map_or(String::new(), |v| format!(" {name} {v:.3}"));
            let message = format!(
                "loss {:.3} match {:.3}{}{}{} lr {:.1e} {:.2} pairs/s",
                r.loss,
                r.matching,
                aux("ove", r.overlap),
                aux("dee", r.depth),
                aux("desc", r.descriptor),
                r.learning_rate,
                r.pairs_per_second
            );
            // Without a terminal (a background run into a log) the bar is hidden: print lines.
            if bar.is_hidden() && r.step % LOG_EVERY == 0 {
                eprintln!("step {}/{}: {message}", r.step, r.total_steps);
            }
            bar.set_message(message);
            bar.set_position(r.step as u64);
            match options.minutes {
                Some(limit) if started.elapsed().as_secs_f64() > 60.0 * limit => ControlFlow::Break(()),
                _ => ControlFlow::Continue(()),
            }
        }
        Event::Validation(v) => {
            bar.suspend(|| {
                eprintln!(
                    "step {}: validation loss {:.3} (L_match {:.3}), precision {:.3}, recall {:.3}",
                    v.step, v.loss, v.matching, v.precision, v.recall
                )
            });
            ControlFlow::Continue(())
        }
        Event::Checkpoint(path) => {
            let step = bar.position(); // not inside `suspend`, which holds the bar's lock
            bar.suspend(|| eprintln!("step {step}: checkpoint {}", path.display()));
            ControlFlow::Continue(())
        }
    })?;
    bar.finish();
    trainer.save_model(out)?;
    Ok(trainer.history.clone())
}
