//! `ssv-train`: train V and S on an unlabeled image folder, list presets, benchmark, and, with
//! a labeled folder, calibrate, evaluate and run the frozen-feature baseline.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::builder::PossibleValuesParser;
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ssv_core::checkpoint::Checkpoint;
use ssv_core::config::PRESETS;
use ssv_core::ModelConfig;
use ssv_infer::error::error_chain;
use ssv_train::calibrate::{self, CalibrateOptions, Method};
use ssv_train::config::{AdamConfig, Recipe};
use ssv_train::labeled::{LabeledFolder, Skipped};
use ssv_train::session::{self, Overrides, TrainOptions};
use ssv_train::supervised::{self, Budget, LabeledImages, SupervisedConfig};

// Training allocates and frees large tensors at a high rate: with memory going back to the OS
// on free, zeroing fresh pages took about half the CPU time of a `small` step. See
// `ssv_infer::cli::allocator`.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "ssv-train",
    version,
    about = "Self-supervised viewpoint learning (SSV, CVPR 2020)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceKind {
    Cpu,
    Cuda,
}

#[derive(Subcommand)]
enum Command {
    /// Train V and S from a folder of unlabeled images
    Train {
        /// Image folder (searched recursively: jpg, png, webp, bmp)
        #[arg(long)]
        data: PathBuf,
        /// Network sizes (`ssv-train presets` lists them); default: those of the --init or
        /// resumed checkpoint, else small
        #[arg(long, value_parser = PossibleValuesParser::new(PRESETS))]
        preset: Option<String>,
        #[command(flatten)]
        device: DeviceArg,
        /// Run folder: checkpoints, metrics, pictures
        #[arg(long)]
        out: PathBuf,
        /// Total steps of the run (a resumed run does the rest)
        #[arg(long)]
        steps: Option<u64>,
        /// Stop after this many minutes of this invocation (checkpointed)
        #[arg(long)]
        minutes: Option<f64>,
        /// Images per batch [default: the recipe's]
        #[arg(long)]
        batch_size: Option<usize>,
        /// Adam's learning rate [default: the recipe's]
        #[arg(long)]
        lr: Option<f64>,
        /// Seeds the weights, the order of the images and every sampled viewpoint and style
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Steps between checkpoints (one is always written at the end)
        #[arg(long, default_value_t = 500)]
        checkpoint_every: u64,
        /// Run checkpoints to keep
        #[arg(long, default_value_t = 3)]
        keep: usize,
        /// Steps between sample grids and viewpoint sweeps
        #[arg(long, default_value_t = 500)]
        visuals_every: u64,
        /// Continue the newest valid checkpoint in --out (a folder without one starts afresh)
        #[arg(long)]
        resume: bool,
        /// Start from this checkpoint's weights (fresh optimisers, step 0)
        #[arg(long, conflicts_with = "resume")]
        init: Option<PathBuf>,
        /// The named settings to start from: faces (the best measured, the default), released
        /// (the authors' code) or cars (full-circle azimuth); a resumed run keeps its own
        #[arg(long)]
        recipe: Option<Recipe>,
        /// Training config JSON (any subset of the fields of `config.json`'s "train"),
        /// overriding the recipe's values
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Write a refinable model: a run checkpoint's V, S and S's moving average without the
    /// optimiser state, for `train --init` on a new collection
    Strip {
        /// A run checkpoint (RUN/ckpt-STEP.safetensors)
        #[arg(long)]
        model: PathBuf,
        /// The refinable model to write
        #[arg(long)]
        out: PathBuf,
    },
    /// Train V directly on a labeled folder (the reproduction's supervised upper bound)
    Supervise {
        /// Labeled folder: DIR/labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) and images
        #[arg(long)]
        labeled: PathBuf,
        #[command(flatten)]
        net: NetArgs,
        /// Run folder: v-latest.safetensors and metrics.jsonl
        #[arg(long)]
        out: PathBuf,
        /// Total steps (give --steps, --minutes or both)
        #[arg(long)]
        steps: Option<u64>,
        /// Stop after this many minutes
        #[arg(long)]
        minutes: Option<f64>,
        /// Labeled images per batch
        #[arg(long, default_value_t = 16)]
        batch_size: usize,
        /// Adam's learning rate
        #[arg(long, default_value_t = 5e-4)]
        lr: f64,
        /// Seeds the weights and the order of the images
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// List the presets with their resolution, style size and GMACs per image
    Presets {
        /// JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Time a full SSV iteration and its parts on random data
    Bench {
        #[command(flatten)]
        net: NetArgs,
        /// Images per batch
        #[arg(long, default_value_t = 8)]
        batch_size: usize,
        /// Timed repeats of each part (after one warm-up)
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// JSON instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Fit the map from V's angles to a labeled folder's on --n of its images (into --out)
    Calibrate {
        /// The V to calibrate: a run's v-latest.safetensors or one of its checkpoints
        #[arg(long, value_name = "V.safetensors")]
        model: PathBuf,
        /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
        #[arg(long, value_name = "DIR")]
        labeled: PathBuf,
        /// Images drawn for the fit
        #[arg(long, default_value_t = calibrate::DEFAULT_N)]
        n: usize,
        /// Seed of the draw (the baseline draws the same images for the same --n and --seed)
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// linear (per angle, the paper's protocol) or rotation (one 3D rotation, for full-circle azimuth)
        #[arg(long, value_enum, default_value_t)]
        method: Method,
        /// The checkpoint with the calibration set (may be --model itself)
        #[arg(long, value_name = "V-cal.safetensors")]
        out: PathBuf,
    },
    /// Score a calibrated V on the labeled images its calibration was not fitted on
    Eval {
        /// A calibrated V (what `ssv-train calibrate --out` wrote)
        #[arg(long, value_name = "V.safetensors")]
        model: PathBuf,
        /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
        #[arg(long, value_name = "DIR")]
        labeled: PathBuf,
        /// One JSON line instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Ridge regression from an untrained V's features, fitted on the calibration's images
    Baseline {
        /// V to take features from (else a fresh one: --preset and --init-seed)
        #[arg(long, value_name = "V.safetensors", required_unless_present = "preset")]
        model: Option<PathBuf>,
        /// Preset of a fresh, untrained V (instead of --model)
        #[arg(long, conflicts_with = "model", value_parser = PossibleValuesParser::new(PRESETS))]
        preset: Option<String>,
        /// Seed of the fresh V's weights (as `train --seed` draws them)
        #[arg(long, default_value_t = 0, requires = "preset")]
        init_seed: u64,
        /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
        #[arg(long, value_name = "DIR")]
        labeled: PathBuf,
        /// Images the regression is fitted on (drawn as `calibrate` draws them)
        #[arg(long, default_value_t = calibrate::DEFAULT_N)]
        n: usize,
        /// Seed of that draw
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// One JSON line instead of a table
        #[arg(long)]
        json: bool,
    },
    /// Write S's images at sampled viewpoints as a labeled folder (images/, labels.csv), so
    /// that a V can be scored on them: how faithfully S draws the viewpoint it is given
    Sample {
        /// A run checkpoint (ckpt-STEP.safetensors of a training run)
        #[arg(long, value_name = "CKPT.safetensors")]
        model: PathBuf,
        /// Number of images
        #[arg(long, default_value_t = 1000)]
        n: usize,
        /// Seeds the viewpoints and styles
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A new folder
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Kernel inception distance (KID) between the images a run's moving-average S draws (or a
    /// second folder) and a real folder: realism and coverage in one number (0: alike)
    Kid {
        /// A run checkpoint (ckpt-STEP.safetensors of a training run)
        #[arg(
            long,
            value_name = "CKPT.safetensors",
            required_unless_present = "against"
        )]
        model: Option<PathBuf>,
        /// Compare this image folder with --real instead of a run's S
        #[arg(long, conflicts_with = "model")]
        against: Option<PathBuf>,
        /// The real images (a folder, searched recursively)
        #[arg(long)]
        real: PathBuf,
        /// Images of each side (fewer when a folder holds fewer)
        #[arg(long, default_value_t = 2000)]
        n: usize,
        /// Resolution the images are compared at with --against (with --model: S's own)
        #[arg(long, default_value_t = 32)]
        resolution: u32,
        /// Random subsets the estimate is averaged over
        #[arg(long, default_value_t = 100)]
        subsets: usize,
        /// Images per random subset
        #[arg(long, default_value_t = 1000)]
        subset_size: usize,
        /// Seeds S's viewpoints and styles, and the choice of images and subsets
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// One JSON line instead of text
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Whether V's critic has learned its training images by heart (ADA's heuristics r_v and
    /// r_t): its scores on training images, held-out real images and S's images
    Critic {
        /// A run checkpoint (ckpt-STEP.safetensors of a training run)
        #[arg(long, value_name = "CKPT.safetensors")]
        model: PathBuf,
        /// The images the run trained on
        #[arg(long)]
        train: PathBuf,
        /// Real images of the same collection that the run never saw
        #[arg(long)]
        held_out: PathBuf,
        /// Images of each source (fewer when a folder holds fewer)
        #[arg(long, default_value_t = 1000)]
        n: usize,
        /// Chooses the images, and S's viewpoints and styles
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// One JSON line instead of text
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Render a labeled synthetic collection: DIR/images/*.png and DIR/labels.csv
    Synth {
        /// head or car
        #[arg(long)]
        category: ssv_train::synth::Category,
        /// a (the default) or b: another head renderer, a second domain (docs/synthetic-data.md)
        #[arg(long, default_value = "a")]
        domain: ssv_train::synth::Domain,
        /// Number of images
        #[arg(long)]
        n: usize,
        /// Image side in pixels (at least 16)
        #[arg(long, default_value_t = 64)]
        size: u32,
        /// Seeds the objects, their viewpoints, lighting and backgrounds
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A new or empty folder
        #[arg(long)]
        out: PathBuf,
        /// Rendering threads (default: all cores)
        #[arg(long)]
        threads: Option<usize>,
    },
}

/// Where the networks run.
#[derive(Args)]
struct DeviceArg {
    /// cuda needs a build with `--features cuda`
    #[arg(
        long = "device",
        value_name = "DEVICE",
        value_enum,
        default_value = "cpu"
    )]
    kind: DeviceKind,
}

impl DeviceArg {
    fn open(&self) -> Result<Device> {
        match self.kind {
            DeviceKind::Cpu => Ok(Device::Cpu),
            DeviceKind::Cuda => Device::new_cuda(0).context(
                "--device cuda: no CUDA device (ssv-train must be built with --features cuda)",
            ),
        }
    }
}

/// A preset's networks and where they run.
#[derive(Args)]
struct NetArgs {
    /// Network sizes (`ssv-train presets` lists them)
    #[arg(long, default_value = "small", value_parser = PossibleValuesParser::new(PRESETS))]
    preset: String,
    #[command(flatten)]
    device: DeviceArg,
}

impl NetArgs {
    fn model(&self) -> Result<ModelConfig> {
        preset(&self.preset)
    }
}

fn preset(name: &str) -> Result<ModelConfig> {
    ModelConfig::preset(name).with_context(|| format!("unknown preset {name}"))
}

fn main() -> ExitCode {
    ssv_infer::cli::allocator::keep_freed_memory();
    ssv_infer::threads::pin_rayon_thread_count();
    // candle runs element-wise ops (> 64K elements) on its own spin-waiting thread pool, sized
    // by this variable when the pool starts. The training graph's element-wise ops are
    // memory-bound, and with the other cores busy the calling thread spins until their chunks
    // are done; one thread for them is faster under load and level when idle
    // (docs/performance.md, "Threads"). Matrix products and convolutions keep using every core
    // (rayon). An explicit setting wins.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Calibrate {
            model,
            labeled,
            n,
            seed,
            method,
            out,
        } => {
            let folder = LabeledFolder::read(&labeled)?;
            let mut checkpoint = ssv_core::Checkpoint::load(&model, &Device::Cpu)?;
            let options = CalibrateOptions { n, seed, method };
            let summary = calibrate::calibrate(&mut checkpoint, &folder, &options)?;
            warn(&summary.warnings, &summary.skipped);
            checkpoint.save(&out)?;
            let cal = &summary.calibration;
            println!(
                "calibrated ({}) on {} images of {}, seed {seed}: {}",
                method.name(),
                cal.images.len(),
                folder.labels.display(),
                out.display()
            );
            println!("{}", serde_json::to_string(&cal.map)?);
            println!(
                "on the calibration images: MAE mean {:.2} deg, median geodesic {:.2} deg",
                summary.fit.mae_deg.mean, summary.fit.median_geodesic_deg
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Eval {
            model,
            labeled,
            json,
        } => {
            let folder = LabeledFolder::read(&labeled)?;
            let predictor = ssv_infer::Predictor::load(&model)?;
            let outcome = ssv_train::eval::evaluate(&predictor, &folder, calibrate::BATCH_SIZE)?;
            warn(&outcome.warnings, &outcome.skipped);
            eprintln!(
                "{} images scored ({}), {} calibration images excluded, {} unreadable skipped",
                outcome.report.n,
                if outcome.calibrated {
                    "calibrated"
                } else {
                    "raw"
                },
                outcome.excluded,
                outcome.skipped.len()
            );
            report(&outcome.report, json)
        }
        Command::Baseline {
            model,
            preset: preset_name,
            init_seed,
            labeled,
            n,
            seed,
            json,
        } => {
            let folder = LabeledFolder::read(&labeled)?;
            let checkpoint = match (&model, &preset_name) {
                (Some(path), _) => ssv_core::Checkpoint::load(path, &Device::Cpu)?,
                (None, Some(name)) => ssv_train::baseline::untrained_checkpoint(
                    &preset(name)?,
                    init_seed,
                    &Device::Cpu,
                )?,
                (None, None) => bail!("give --model or --preset"),
            };
            let net = checkpoint.viewpoint_net()?.freeze()?;
            let outcome = ssv_train::baseline::baseline(&net, &folder, n, seed)?;
            warn(&[], &outcome.skipped);
            eprintln!(
                "ridge on {} features of {} images (lambda {:.4e} by leave-one-out, RMSE {:.2} deg); {} unreadable skipped",
                outcome.features,
                outcome.fitted,
                outcome.lambda,
                outcome.loo_rmse_deg,
                outcome.skipped.len()
            );
            report(&outcome.report, json)
        }
        Command::Presets { json } => presets(json),
        Command::Supervise {
            labeled,
            net,
            out,
            steps,
            minutes,
            batch_size,
            lr,
            seed,
        } => supervise(
            &labeled,
            &net.model()?,
            &out,
            SupervisedConfig {
                batch_size,
                seed,
                budget: Budget { steps, minutes },
                adam: AdamConfig {
                    lr,
                    ..SupervisedConfig::default().adam
                },
            },
            &net.device.open()?,
        ),
        Command::Sample {
            model,
            n,
            seed,
            out,
            device,
        } => {
            let report = ssv_train::samples::write_samples(&model, n, seed, &out, &device.open()?)?;
            eprintln!(
                "wrote {} images of S at step {} and {}",
                report.images,
                report.step,
                report.labels.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Kid {
            model,
            against,
            real,
            n,
            resolution,
            subsets,
            subset_size,
            seed,
            json,
            device,
        } => {
            use ssv_train::kid;
            if n < 2 {
                bail!("--n must be at least 2");
            }
            let device = device.open()?;
            let features = kid::KidFeatures::new(&device)?;
            let (other, resolution) = match (&model, &against) {
                (Some(model), _) => kid::synthesis_features(&features, model, n, seed, &device)?,
                (None, Some(dir)) => (
                    kid::folder_features(&features, dir, resolution, n, seed, &device)?,
                    resolution,
                ),
                (None, None) => bail!("give --model CKPT or --against DIR"),
            };
            let real_features = kid::folder_features(
                &features,
                &real,
                resolution,
                n,
                seed.wrapping_add(1),
                &device,
            )?;
            let estimate = kid::kid(&real_features, &other, subsets, subset_size, seed)?;
            let (n_real, n_other) = (real_features.dim(0)?, other.dim(0)?);
            if json {
                let value = serde_json::json!({
                    "kid": estimate.kid,
                    "kid_sd": estimate.kid_sd,
                    "subsets": estimate.subsets,
                    "subset_size": estimate.subset_size,
                    "n_real": n_real,
                    "n_other": n_other,
                    "resolution": resolution,
                    "features": features.describe(),
                });
                println!("{value}");
            } else {
                println!(
                    "KID x 1000: {:.3} (sd over {} subsets of {}: {:.3}); {n_real} real, {n_other} other images at {resolution} px",
                    estimate.kid * 1000.0,
                    estimate.subsets,
                    estimate.subset_size,
                    estimate.kid_sd * 1000.0,
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Critic {
            model,
            train,
            held_out,
            n,
            seed,
            json,
            device,
        } => {
            if n < 2 {
                bail!("--n must be at least 2");
            }
            let device = device.open()?;
            let report =
                ssv_train::critic::critic_report(&model, &train, &held_out, n, seed, &device)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                for (name, s) in [
                    ("training images", report.train),
                    ("held-out images", report.held_out),
                    ("S's images", report.synthetic),
                ] {
                    println!(
                        "{name:<16} {:>5}  score {:+.4} (sd {:.4})",
                        s.n, s.mean, s.sd
                    );
                }
                println!(
                    "step {}: r_v {:.3} (0: unseen images score as training ones; 1: as S's), r_t {:.3}",
                    report.step, report.r_v, report.r_t
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Strip { model, out } => {
            let ckpt = Checkpoint::load(&model, &Device::Cpu)?;
            let refinable = ssv_train::refinable::refinable_model(&ckpt)
                .with_context(|| format!("{}", model.display()))?;
            refinable.save(&out)?;
            eprintln!(
                "{}: V, S and S's moving average ({} tensors) of {}",
                out.display(),
                refinable.tensors.len(),
                model.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Synth {
            category,
            domain,
            n,
            size,
            seed,
            out,
            threads,
        } => {
            let progress = std::io::stderr().is_terminal();
            let options = ssv_train::synth::SynthOptions {
                category,
                domain,
                n,
                size,
                seed,
                out,
                threads,
                progress,
            };
            let report = ssv_train::synth::write_collection(&options)?;
            eprintln!(
                "wrote {} images and {} in {:.1} s",
                report.images,
                report.labels.display(),
                report.seconds
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            net,
            batch_size,
            repeats,
            json,
        } => {
            let report =
                ssv_train::bench::bench(net.model()?, batch_size, repeats, &net.device.open()?)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "preset {} batch {} (V {:.3} GMACs, S {:.3} GMACs per image), median of {}",
                    report.preset,
                    report.batch_size,
                    report.v_gmacs,
                    report.s_gmacs,
                    report.repeats
                );
                println!(
                    "{:<22} {:>10} {:>10} {:>10}",
                    "part", "median s", "min s", "peak MiB"
                );
                for (name, t) in [
                    ("iteration (V + S)", &report.iteration),
                    ("V forward+backward", &report.v_forward_backward),
                    ("gradient penalty", &report.gradient_penalty),
                    ("S forward+backward", &report.s_forward_backward),
                    ("S step", &report.s_step),
                ] {
                    println!(
                        "{name:<22} {:>10.3} {:>10.3} {:>10.0}",
                        t.median_s, t.min_s, t.peak_mib
                    );
                }
                println!("{:.1} real images/s", report.images_per_s);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Train {
            data,
            preset: preset_name,
            device,
            out,
            steps,
            minutes,
            batch_size,
            lr,
            seed,
            checkpoint_every,
            keep,
            visuals_every,
            resume,
            init,
            recipe,
            config,
        } => {
            let base = recipe.unwrap_or_default().config();
            // An explicit recipe or config file is an override a resumed run applies; without
            // either, a resumed run keeps the config it saved.
            let file_config = match (&config, recipe) {
                (Some(path), _) => {
                    let text = std::fs::read_to_string(path)
                        .with_context(|| format!("{}", path.display()))?;
                    Some(base.with_overrides(&text).map_err(|e| {
                        anyhow::anyhow!("{}: not a training config: {e}", path.display())
                    })?)
                }
                (None, Some(_)) => Some(base.clone()),
                (None, None) => None,
            };
            let mut train_config = file_config.clone().unwrap_or(base);
            if let Some(b) = batch_size {
                train_config.batch_size = b;
            }
            if let Some(lr) = lr {
                train_config.adam.lr = lr;
            }
            if steps.is_none() && minutes.is_none() {
                bail!("give --steps N or --minutes M");
            }
            let stop = Arc::new(AtomicBool::new(false));
            let handler_stop = stop.clone();
            ctrlc::set_handler(move || {
                if handler_stop.swap(true, Ordering::SeqCst) {
                    eprintln!("\ninterrupted again: exiting without a checkpoint");
                    std::process::exit(130);
                }
                eprintln!("\ninterrupted: finishing this step and writing a checkpoint (Ctrl-C again to quit now)");
            })
            .context("installing the Ctrl-C handler")?;
            let options = TrainOptions {
                data,
                out,
                model: preset_name.as_deref().map(preset).transpose()?,
                config: train_config,
                steps,
                minutes,
                checkpoint_every,
                keep,
                visuals_every,
                resume,
                init,
                seed,
                overrides: Overrides {
                    config: file_config,
                    lr,
                    batch_size,
                },
                progress: std::io::stderr().is_terminal(),
            };
            let summary = session::train(&options, &device.open()?, &stop)?;
            let ckpt = summary
                .checkpoint
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default();
            eprintln!(
                "{} at step {} (started at {}); checkpoint {ckpt}; {} unreadable image(s) skipped",
                if summary.interrupted {
                    "interrupted"
                } else {
                    "done"
                },
                summary.last_step,
                summary.first_step,
                summary.skipped_images
            );
            Ok(if summary.interrupted {
                ExitCode::from(130)
            } else {
                ExitCode::SUCCESS
            })
        }
    }
}

fn warn(warnings: &[String], skipped: &[Skipped]) {
    for w in warnings {
        eprintln!("warning: {w}");
    }
    for s in skipped {
        eprintln!("warning: skipped {}: {}", s.path.display(), s.reason);
    }
}

fn report(report: &ssv_train::metrics::EvalReport, json: bool) -> Result<ExitCode> {
    match json {
        true => println!("{}", serde_json::to_string(report)?),
        false => print!("{}", report.table()),
    }
    Ok(ExitCode::SUCCESS)
}

fn supervise(
    labeled: &Path,
    model: &ModelConfig,
    out: &Path,
    config: SupervisedConfig,
    device: &Device,
) -> Result<ExitCode> {
    if config.budget.steps.is_none() && config.budget.minutes.is_none() {
        bail!("give --steps N or --minutes M");
    }
    let folder = LabeledFolder::read(labeled)?;
    let samples: Vec<_> = folder
        .images
        .iter()
        .map(|image| (image.path.clone(), image.truth))
        .collect();
    eprintln!("decoding {} labeled images", samples.len());
    let data = LabeledImages::decode(&samples, model.v.resolution as u32)?;
    let bar = progress_bar(config.budget.steps);
    let summary = supervised::train(model, &config, &data, out, device, |step, loss| {
        bar.set_position(step);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish_and_clear();
    eprintln!(
        "done: {} steps in {:.0} s, final loss {:.4}; wrote {}",
        summary.steps,
        summary.seconds,
        summary.final_loss,
        summary.model.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Steps, rate and loss on stderr when it is a terminal; hidden otherwise.
fn progress_bar(steps: Option<u64>) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let (bar, template) = match steps {
        Some(n) => (
            ProgressBar::new(n),
            "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}",
        ),
        None => (
            ProgressBar::no_length(),
            "{pos} steps {per_sec} {elapsed} {msg}",
        ),
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

fn presets(json: bool) -> Result<ExitCode> {
    let mut table = BTreeMap::new();
    for name in PRESETS {
        let cfg = preset(name)?;
        table.insert(
            name,
            serde_json::json!({
                "resolution": cfg.v.resolution,
                "style_dim": cfg.v.style_dim,
                "v_gmacs": cfg.v.macs_per_image() as f64 * 1e-9,
                "s_gmacs": cfg.s.as_ref().map_or(0.0, |s| s.macs_per_image() as f64 * 1e-9),
            }),
        );
    }
    if json {
        println!("{}", serde_json::to_string(&table)?);
    } else {
        println!(
            "{:<14} {:>10} {:>10} {:>10} {:>10}",
            "preset", "resolution", "style", "V GMACs", "S GMACs"
        );
        for (name, v) in &table {
            println!(
                "{name:<14} {:>10} {:>10} {:>10.3} {:>10.3}",
                v["resolution"].as_u64().unwrap_or(0),
                v["style_dim"].as_u64().unwrap_or(0),
                v["v_gmacs"].as_f64().unwrap_or(0.0),
                v["s_gmacs"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every flag and argument of every subcommand says what it is in `--help`.
    #[test]
    fn every_argument_has_help_text() {
        let missing = ssv_infer::cli::help::arguments_without_help(&super::Cli::command());
        assert!(missing.is_empty(), "no help text: {missing:?}");
    }
}
