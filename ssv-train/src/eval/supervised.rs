//! The supervised upper bound of the reproduction (paper Section 5, Table 1's comparison with
//! supervised methods): V trained directly on labeled images with the viewpoint loss (eq. 2;
//! docs/method.md, "Viewpoint representation and loss"), the same network and the same
//! wall-time budget as an SSV run.
//!
//! The labeled images are decoded once into memory (the reproduction's collections are a few
//! hundred MB at 32-64 px), each batch is drawn with replacement from a ChaCha8 stream of
//! `(seed, step)`, and each image is mirrored with probability 1/2 with its label flipped to
//! `(-a, e, -t)`: the same symmetry SSV's `L_sym` relies on, used here as augmentation.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use ssv_core::checkpoint::write_atomic;
use ssv_core::viewpoint::{viewpoint_loss, ViewpointTargets};
use ssv_core::{Checkpoint, ModelConfig, Viewpoint};
use ssv_infer::preprocess::{load_image, prepare};

use crate::config::AdamConfig;
use crate::data::rgb_to_chw;
use crate::error::{Result, TrainError};
use crate::optim::Adam;
use crate::trainer::{detached_tensors, seeded_viewpoint_net};

/// Settings of a supervised run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SupervisedConfig {
    pub batch_size: usize,
    /// Weights and batches are drawn from it.
    pub seed: u64,
    pub budget: Budget,
    /// Adam with the usual momentum: there is no adversarial game here to destabilise.
    pub adam: AdamConfig,
}

impl Default for SupervisedConfig {
    fn default() -> Self {
        Self {
            batch_size: 16,
            seed: 0,
            budget: Budget {
                steps: Some(10_000),
                minutes: None,
            },
            adam: AdamConfig {
                lr: 5e-4,
                beta1: 0.9,
                beta2: 0.999,
                eps: 1e-8,
            },
        }
    }
}

/// Labeled images decoded at one resolution, CHW in [-1, 1] (see [`rgb_to_chw`]).
pub struct LabeledImages {
    pixels: Vec<f32>,
    labels: Vec<Viewpoint>,
    resolution: usize,
}

impl LabeledImages {
    /// Decodes every `(path, viewpoint)` in parallel; files that fail are skipped with a warning
    /// naming them. No decodable image at all is an error.
    pub fn decode(samples: &[(PathBuf, Viewpoint)], resolution: u32) -> Result<Self> {
        let plane = 3 * resolution as usize * resolution as usize;
        let decoded: Vec<Option<Vec<f32>>> = samples
            .par_iter()
            .map(|(path, _)| {
                let image = load_image(path)
                    .map_err(|e| e.to_string())
                    .and_then(|im| prepare(&im, resolution).map_err(|e| e.to_string()));
                match image {
                    Ok(image) => {
                        let mut chw = vec![0f32; plane];
                        rgb_to_chw(&image, &mut chw);
                        Some(chw)
                    }
                    Err(e) => {
                        eprintln!("warning: {}: skipped: {e}", path.display());
                        None
                    }
                }
            })
            .collect();
        let mut pixels = Vec::with_capacity(samples.len() * plane);
        let mut labels = Vec::with_capacity(samples.len());
        for (chw, (_, label)) in decoded.into_iter().zip(samples) {
            if let Some(chw) = chw {
                pixels.extend_from_slice(&chw);
                labels.push(*label);
            }
        }
        if labels.is_empty() {
            return Err(TrainError::Config(format!(
                "none of the {} labeled images could be decoded",
                samples.len()
            )));
        }
        Ok(Self {
            pixels,
            labels,
            resolution: resolution as usize,
        })
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Step `step`'s batch: images (B, 3, R, R) and their viewpoints, each mirrored (image and
    /// label) with probability 1/2.
    pub fn batch(
        &self,
        seed: u64,
        step: u64,
        batch_size: usize,
        device: &Device,
    ) -> Result<(Tensor, Vec<Viewpoint>)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(step);
        let (r, plane) = (self.resolution, 3 * self.resolution * self.resolution);
        let mut images = vec![0f32; batch_size * plane];
        let mut labels = Vec::with_capacity(batch_size);
        for out in images.chunks_exact_mut(plane) {
            let i = rng.random_range(0..self.len());
            let src = &self.pixels[i * plane..(i + 1) * plane];
            if rng.random_bool(0.5) {
                for (row, out_row) in src.chunks_exact(r).zip(out.chunks_exact_mut(r)) {
                    out_row
                        .iter_mut()
                        .zip(row.iter().rev())
                        .for_each(|(o, v)| *o = *v);
                }
                labels.push(self.labels[i].flip());
            } else {
                out.copy_from_slice(src);
                labels.push(self.labels[i]);
            }
        }
        let images = Tensor::from_vec(images, (batch_size, 3, r, r), device)?;
        Ok((images, labels))
    }
}

/// When a supervised run stops: after `steps` steps or `minutes` of wall time, whichever
/// comes first.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    pub steps: Option<u64>,
    pub minutes: Option<f64>,
}

/// What a finished run did.
#[derive(Debug, Clone, Serialize)]
pub struct SupervisedSummary {
    pub steps: u64,
    pub seconds: f64,
    pub final_loss: f64,
    pub model: PathBuf,
}

/// Trains V of `model` on `data` until the budget runs out, writing `out/metrics.jsonl` as it
/// goes and `out/v-latest.safetensors` (V alone, for `ssv-infer`) every `save_every` steps and at
/// the end. `progress` is called after every step with `(step, loss)`.
pub fn train(
    model: &ModelConfig,
    config: &SupervisedConfig,
    data: &LabeledImages,
    out: &Path,
    device: &Device,
    mut progress: impl FnMut(u64, f64),
) -> Result<SupervisedSummary> {
    model.validate().map_err(TrainError::Config)?;
    let (budget, seed) = (config.budget, config.seed);
    if budget.steps.is_none() && budget.minutes.is_none() {
        return Err(TrainError::Config(
            "give a number of steps or minutes".into(),
        ));
    }
    if config.batch_size == 0 {
        return Err(TrainError::Config("batch_size must be positive".into()));
    }
    if data.resolution != model.v.resolution {
        return Err(TrainError::Config(format!(
            "images decoded at {} px for a {} px network",
            data.resolution, model.v.resolution
        )));
    }
    std::fs::create_dir_all(out).map_err(|source| TrainError::Io {
        path: out.into(),
        source,
    })?;
    let (vars, v) = seeded_viewpoint_net(&model.v, seed, device)?;
    let mut opt = Adam::new(&vars, config.adam.clone(), |_| 1.0)?;
    let model_path = out.join("v-latest.safetensors");
    let metrics_path = out.join("metrics.jsonl");
    let mut metrics = String::new();
    let started = Instant::now();
    let save = |metrics: &str| -> Result<()> {
        let tensors = detached_tensors(&vars);
        Checkpoint::new(model.clone(), tensors).save(&model_path)?;
        write_atomic(&metrics_path, metrics.as_bytes()).map_err(|source| TrainError::Io {
            path: metrics_path.clone(),
            source,
        })
    };
    let (mut step, mut loss_value) = (0u64, f64::NAN);
    loop {
        let out_of_time = budget
            .minutes
            .is_some_and(|m| started.elapsed().as_secs_f64() >= 60.0 * m);
        if out_of_time || budget.steps.is_some_and(|n| step >= n) {
            break;
        }
        let (images, labels) = data.batch(seed, step, config.batch_size, device)?;
        let heads = v.forward(&images)?.heads;
        let loss = viewpoint_loss(&heads, &ViewpointTargets::new(&labels, device)?)?;
        loss_value = loss.to_scalar::<f32>()? as f64;
        if !loss_value.is_finite() {
            return Err(TrainError::NonFinite {
                term: "viewpoint".into(),
                step,
                value: loss_value,
            });
        }
        opt.step(&loss.backward()?)?;
        step += 1;
        metrics.push_str(
            &serde_json::json!({
                "step": step - 1,
                "loss": loss_value,
                "seconds": started.elapsed().as_secs_f64(),
            })
            .to_string(),
        );
        metrics.push('\n');
        progress(step, loss_value);
        if step.is_multiple_of(500) {
            save(&metrics)?;
        }
    }
    save(&metrics)?;
    Ok(SupervisedSummary {
        steps: step,
        seconds: started.elapsed().as_secs_f64(),
        final_loss: loss_value,
        model: model_path,
    })
}
