//! A whole training run: open or resume the run folder, loop over steps with progress,
//! metrics, checkpoints and pictures, and stop cleanly on the step or time budget, on a stop
//! request (Ctrl-C) or on a non-finite loss.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use ssv_core::checkpoint::Checkpoint;
use ssv_core::{ModelConfig, Viewpoint};

use crate::config::TrainConfig;
use crate::data::{ImageFolder, Loader};
use crate::error::{Result, TrainError};
use crate::run::Run;
use crate::sampling::{self, Purpose, Synthetic};
use crate::trainer::{check_refinable, saved_config, Trainer};
use crate::visuals;

/// What `ssv-train train` was asked to do.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    /// The networks' sizes; `None` takes them from the resumed or `--init` checkpoint, and a
    /// new run from scratch gets `small`.
    pub model: Option<ModelConfig>,
    pub config: TrainConfig,
    /// Total steps of the run (a resumed run does the remainder).
    pub steps: Option<u64>,
    /// Wall-clock budget of this invocation.
    pub minutes: Option<f64>,
    pub checkpoint_every: u64,
    /// Run checkpoints kept.
    pub keep: usize,
    /// Steps between sample grids and sweeps (and the first and last step).
    pub visuals_every: u64,
    pub resume: bool,
    pub init: Option<PathBuf>,
    pub seed: u64,
    /// Flags given explicitly on the command line, applied over a resumed run's saved config.
    pub overrides: Overrides,
    pub progress: bool,
    /// Threads each step's batch is split over, one core each
    /// ([`crate::trainer::Trainer::set_parts`]); 1: the whole batch at once.
    pub parts: usize,
}

/// Command-line values that replace a resumed run's saved ones.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// A `--config` file: replaces the saved config as a whole.
    pub config: Option<TrainConfig>,
    pub lr: Option<f64>,
    pub batch_size: Option<usize>,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub first_step: u64,
    pub last_step: u64,
    pub checkpoint: Option<PathBuf>,
    pub interrupted: bool,
    pub skipped_images: usize,
}

/// Runs training until the budget is spent or `stop` is set. The step that was running when
/// `stop` was set completes, a checkpoint is written, and the run returns normally.
pub fn train(options: &TrainOptions, device: &Device, stop: &AtomicBool) -> Result<Summary> {
    // Before the data loader's thread starts: the setup may set an environment variable.
    ssv_core::double_backward::enable()?;
    if options.steps.is_none() && options.minutes.is_none() {
        return Err(TrainError::Config("give --steps or --minutes".into()));
    }
    let run = Run::open(&options.out)?;
    let existing = run.checkpoints()?;
    if !options.resume && !existing.is_empty() {
        return Err(TrainError::Run {
            path: run.dir().into(),
            reason: format!(
                "already holds {} checkpoint(s) (newest {}); pass --resume to continue it or \
                 choose another --out",
                existing.len(),
                existing
                    .last()
                    .map(|(_, p)| p.display().to_string())
                    .unwrap_or_default()
            ),
        });
    }
    let resumed = match options.resume {
        true => run.latest_valid(device)?,
        false => None,
    };
    let mut trainer = match &resumed {
        Some((ckpt, path)) => {
            if let Some(model) = options
                .model
                .as_ref()
                .filter(|m| ckpt.config.v != m.v || ckpt.config.s != m.s)
            {
                return Err(TrainError::Run {
                    path: path.clone(),
                    reason: format!(
                        "was trained with preset {}, not the requested {}",
                        ckpt.config.preset, model.preset
                    ),
                });
            }
            // A saved config that does not parse must stop the resume: falling back to the
            // defaults would continue the run with other losses and weights without a word.
            let mut config = match &options.overrides.config {
                Some(config) => config.clone(),
                None => saved_config(ckpt)
                    .map_err(|e| TrainError::Run {
                        path: path.clone(),
                        reason: format!("its saved training config cannot be read ({e})"),
                    })?
                    .unwrap_or_else(|| options.config.clone()),
            };
            if let Some(lr) = options.overrides.lr {
                config.adam.lr = lr;
            }
            if let Some(b) = options.overrides.batch_size {
                config.batch_size = b;
            }
            let trainer = Trainer::resume(ckpt, config, device)?;
            eprintln!(
                "resuming {} at step {}",
                path.display(),
                trainer.step_count()
            );
            trainer
        }
        None => {
            let init = match &options.init {
                Some(path) => {
                    let ckpt = Checkpoint::load(path, device)?;
                    check_refinable(&ckpt).map_err(|e| at(path, e))?;
                    Some((ckpt, path))
                }
                None => None,
            };
            let model = match (&options.model, &init) {
                (Some(model), _) => model.clone(),
                (None, Some((ckpt, _))) => ckpt.config.clone(),
                (None, None) => ModelConfig::small(),
            };
            let mut trainer = Trainer::new(model, options.config.clone(), options.seed, device)?;
            if let Some((ckpt, path)) = &init {
                trainer.init_from(ckpt).map_err(|e| at(path, e))?;
                eprintln!("initialised from {}", path.display());
            }
            trainer
        }
    };
    trainer.set_parts(options.parts)?;
    if options.parts > trainer.parts() {
        eprintln!(
            "--threads {}: this config augments the critic's images, whose draws span the whole \
             batch, so each step runs the whole batch at once instead of in {} parts",
            options.parts, options.parts
        );
    }
    run.write_config(&trainer)?;
    let resolution = trainer.model_config().v.resolution as u32;
    let folder = Arc::new(ImageFolder::open(&options.data, resolution)?);
    eprintln!(
        "{} images in {} ({} skipped); V {:.3} GMACs, S {:.3} GMACs per image; perceptual: {}",
        folder.len(),
        options.data.display(),
        folder.skipped(),
        trainer.model_config().v.macs_per_image() as f64 * 1e-9,
        trainer
            .model_config()
            .s
            .as_ref()
            .map_or(0, |s| s.macs_per_image()) as f64
            * 1e-9,
        trainer.perceptual().describe(),
    );
    let first_step = trainer.step_count();
    let total = options.steps.unwrap_or(u64::MAX);
    let batch_size = trainer.config().batch_size;
    let mut loader = Loader::new(
        folder.clone(),
        batch_size,
        trainer.state().seed,
        first_step,
        4,
    );
    let mut metrics = run.metrics(first_step)?;
    let bar = progress_bar(options, first_step, total);
    let started = Instant::now();
    let deadline = options
        .minutes
        .map(|m| started + Duration::from_secs_f64(m * 60.0));
    let mut last_saved: Option<(u64, PathBuf)> = None;
    let mut interrupted = false;
    if first_step == 0 {
        write_visuals(&run, &trainer)?;
    }
    while trainer.step_count() < total {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        if stop.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        let t0 = Instant::now();
        let batch = loader.next_batch()?;
        let (real, mirrored) = batch.tensors(device)?;
        let losses = trainer.step(&real, &mirrored)?;
        let seconds = t0.elapsed().as_secs_f64();
        metrics.append(&losses, batch_size as f64 / seconds, seconds)?;
        bar.set_position(trainer.step_count());
        bar.set_message(format!(
            "loss_v {:.3} loss_s {:.3} L_dis {:.3} L_imc {:.3}",
            losses.loss_v,
            losses.loss_s,
            losses.terms.get("L_dis").copied().unwrap_or(f64::NAN),
            losses.terms.get("L_imc").copied().unwrap_or(f64::NAN),
        ));
        let step = trainer.step_count();
        if step % options.checkpoint_every.max(1) == 0 {
            last_saved = Some((step, run.save(&trainer, options.keep)?));
        }
        if step % options.visuals_every.max(1) == 0 {
            write_visuals(&run, &trainer)?;
        }
    }
    bar.finish_and_clear();
    let last_step = trainer.step_count();
    if last_saved.as_ref().map(|(s, _)| *s) != Some(last_step) {
        last_saved = Some((last_step, run.save(&trainer, options.keep)?));
    }
    if last_step % options.visuals_every.max(1) != 0 {
        write_visuals(&run, &trainer)?;
    }
    visuals::plot_losses(&run.path("loss.png"), &run.loss_series()?)?;
    Ok(Summary {
        first_step,
        last_step,
        checkpoint: last_saved.map(|(_, p)| p),
        interrupted: interrupted || stop.load(Ordering::SeqCst),
        skipped_images: folder.skipped(),
    })
}

fn progress_bar(options: &TrainOptions, first: u64, total: u64) -> ProgressBar {
    if !options.progress {
        return ProgressBar::hidden();
    }
    let bar = match options.steps {
        Some(_) => ProgressBar::new(total),
        None => ProgressBar::new_spinner(),
    };
    let template = match options.steps {
        Some(_) => "{elapsed_precise} [{bar:30}] step {pos}/{len} {per_sec} ETA {eta} {msg}",
        None => "{elapsed_precise} {spinner} step {pos} {per_sec} {msg}",
    };
    bar.set_style(
        ProgressStyle::with_template(template)
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_position(first);
    bar
}

/// Frames per viewpoint sweep and styles shown side by side in each.
const SWEEP_FRAMES: usize = 16;
const SWEEP_STYLES: usize = 4;
const SAMPLES: usize = 16;

/// `samples/STEP.png` (a grid from the moving average of S at fixed codes),
/// `sweeps/STEP-{azimuth,elevation,tilt}.gif` (one angle swept over its sampling range, the
/// others at 0, at fixed styles: the paper's Figure 6) and `sweeps/STEP.png`, the same frames
/// as one still sheet (a row per angle and style, the sweep left to right) that any image
/// viewer shows whole.
pub fn write_visuals(run: &Run, trainer: &Trainer) -> Result<()> {
    let step = trainer.step_count();
    let device = trainer.device();
    let s = trainer.synthesis_ema();
    let style_dim = s.config().style_dim();
    let range = &trainer.config().sampling;
    // Fixed codes across the run, so successive grids show the same samples improving.
    let mut rng = sampling::rng(trainer.state().seed, 0, Purpose::Visuals);
    let fixed = Synthetic::draw(&mut rng, SAMPLES, style_dim, range, device)?;
    let images = s.forward(&fixed.rotations, &fixed.styles)?;
    visuals::save_grid(&run.path(&format!("samples/{step}.png")), &images, 4)?;
    let styles = fixed.styles.narrow(0, 0, SWEEP_STYLES)?;
    let mut sheet_rows = Vec::with_capacity(3);
    for (name, [lo, hi]) in range.named() {
        let mut frames = Vec::with_capacity(SWEEP_FRAMES);
        let mut frame_tensors = Vec::with_capacity(SWEEP_FRAMES);
        for k in 0..SWEEP_FRAMES {
            let x = lo + (hi - lo) * k as f64 / (SWEEP_FRAMES - 1) as f64;
            let v = match name {
                "azimuth" => Viewpoint::new(x, 0.0, 0.0),
                "elevation" => Viewpoint::new(0.0, x, 0.0),
                _ => Viewpoint::new(0.0, 0.0, x),
            };
            let rotations = sampling::rotations(&[v; SWEEP_STYLES], device)?;
            let frame: Tensor = s.forward(&rotations, &styles)?;
            frames.push(visuals::image_grid(&frame, SWEEP_STYLES)?);
            frame_tensors.push(frame);
        }
        // (styles, frames, 3, H, W): one sheet row per style.
        sheet_rows.push(Tensor::stack(&frame_tensors, 1)?.flatten_to(1)?);
        visuals::save_gif(
            &run.path(&format!("sweeps/{step}-{name}.gif")),
            &frames,
            120,
        )?;
    }
    visuals::save_grid(
        &run.path(&format!("sweeps/{step}.png")),
        &Tensor::cat(&sheet_rows, 0)?,
        SWEEP_FRAMES,
    )?;
    Ok(())
}

/// A config error about a file given on the command line, with the file's name.
fn at(path: &std::path::Path, e: TrainError) -> TrainError {
    match e {
        TrainError::Config(reason) => TrainError::Run {
            path: path.to_path_buf(),
            reason,
        },
        e => e,
    }
}
