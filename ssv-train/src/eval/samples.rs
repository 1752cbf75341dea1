//! S's own labeled collection: images the moving-average S of a run checkpoint draws at
//! viewpoints sampled from the run's ranges, written as a labeled folder (`labels.csv` beside
//! `images/`, as `synth` writes).
//!
//! Any V can then be calibrated and scored on S's images with `calibrate` and `eval`. With a V
//! trained on real labels, this measures whether S draws the viewpoint it is given (the paper's
//! disentanglement of viewpoint from style, Sec. 4) rather than leaving it to the eye: an S that
//! turns a head scores as well as the real images do; an S that changes the hair with the
//! elevation instead scores badly on elevation. The labels are S's viewpoints, in S's frame,
//! which calibration maps to V's.

use std::path::{Path, PathBuf};

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssv_core::checkpoint::write_atomic;
use ssv_core::Checkpoint;

use crate::error::{Result, TrainError};
use crate::labeled::LABELS_FILE;
use crate::sampling::Synthetic;
use crate::synth::{image_file, LABELS_HEADER};
use crate::trainer::{saved_config, TrainState};
use crate::{visuals, Trainer};

/// Images rendered per forward pass of S.
const BATCH: usize = 32;

/// What [`write_samples`] wrote.
#[derive(Debug, Clone)]
pub struct SamplesReport {
    pub images: usize,
    /// The training step of the checkpoint S came from.
    pub step: u64,
    pub labels: PathBuf,
}

/// The trainer of the run checkpoint `model` (a `ckpt-STEP.safetensors`, or a refinable model
/// that `ssv-train strip` wrote from one), with the training config it holds; a checkpoint
/// without one (V alone, say) is an error naming the file.
pub fn load_run(model: &Path, device: &Device) -> Result<Trainer> {
    let checkpoint = Checkpoint::load(model, device)?;
    let not_a_run = |reason: String| TrainError::Run {
        path: model.into(),
        reason,
    };
    let config = saved_config(&checkpoint)
        .map_err(|e| not_a_run(e.to_string()))?
        .ok_or_else(|| {
            not_a_run(
                "not a run checkpoint (no training config in its metadata); \
                 S's images need the ckpt-STEP.safetensors of a training run"
                    .into(),
            )
        })?;
    if TrainState::of(&checkpoint)?.is_some() {
        return Trainer::resume(&checkpoint, config, device);
    }
    // A refinable model has the networks without the optimiser state: its step is 0.
    let mut trainer = Trainer::new(checkpoint.config.clone(), config, 0, device)?;
    trainer
        .init_from(&checkpoint)
        .map_err(|e| not_a_run(e.to_string()))?;
    Ok(trainer)
}

/// Renders `n` images of the moving-average S of the run checkpoint `model`, at viewpoints and
/// styles drawn from a stream seeded by `seed` within the run's sampling ranges, into `out`.
/// `labels.csv` is written last (atomically), so a folder without it is unfinished.
pub fn write_samples(
    model: &Path,
    n: usize,
    seed: u64,
    out: &Path,
    device: &Device,
) -> Result<SamplesReport> {
    if n == 0 {
        return Err(TrainError::Config("--n must be at least 1".into()));
    }
    let labels = out.join(LABELS_FILE);
    let images = out.join("images");
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| TrainError::Io { path, source }
    };
    if labels.exists() {
        return Err(TrainError::Run {
            path: out.into(),
            reason: format!("already holds {LABELS_FILE}; give a new folder"),
        });
    }
    let trainer = load_run(model, device)?;
    std::fs::create_dir_all(&images).map_err(io(&images))?;

    let s = trainer.synthesis_ema();
    let style_dim = s.config().style_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut text = format!("{LABELS_HEADER}\n");
    for first in (0..n).step_by(BATCH) {
        let b = BATCH.min(n - first);
        let synth = Synthetic::draw(&mut rng, b, style_dim, &trainer.config().sampling, device)?;
        let drawn = s.forward(&synth.rotations, &synth.styles)?;
        for (i, viewpoint) in synth.viewpoints.iter().enumerate() {
            let file = image_file(first + i, n);
            let path = out.join(&file);
            let image = visuals::image_grid(&drawn.narrow(0, i, 1)?, 1)?;
            image
                .save_with_format(&path, image::ImageFormat::Png)
                .map_err(|e| TrainError::Run {
                    path: path.clone(),
                    reason: format!("cannot write: {e}"),
                })?;
            let [a, e, t] = viewpoint.to_deg();
            text.push_str(&format!("{file},{a},{e},{t}\n"));
        }
    }
    write_atomic(&labels, text.as_bytes()).map_err(io(&labels))?;
    Ok(SamplesReport {
        images: n,
        step: trainer.step_count(),
        labels,
    })
}
