//! `ssv-train train`.

use anyhow::{Context, Result};
use clap::builder::PossibleValuesParser;
use clap::Args;
use ssv_core::config::PRESETS;
use ssv_train::config::Recipe;
use ssv_train::session::{self, Overrides, TrainOptions};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use super::{preset, BudgetArgs, DeviceArg, OptimArgs};

/// Train V and S from a folder of unlabeled images
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train train --data heads/train/images --preset mini-16 --out run --steps 6000"
)]
pub struct TrainArgs {
    /// Image folder (searched recursively: jpg, png, webp, bmp)
    #[arg(long)]
    pub data: PathBuf,
    /// Network sizes (`ssv-train presets` lists them); default: those of the --init or
    /// resumed checkpoint, else small
    #[arg(long, value_parser = PossibleValuesParser::new(PRESETS))]
    pub preset: Option<String>,
    #[command(flatten)]
    pub device: DeviceArg,
    /// Run folder: checkpoints, metrics, pictures
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub budget: BudgetArgs,
    #[command(flatten)]
    pub optim: OptimArgs,
    /// Seeds the weights, the order of the images and every sampled viewpoint and style
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Steps between checkpoints (one is always written at the end)
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Run checkpoints to keep
    #[arg(long, default_value_t = 3)]
    pub keep: usize,
    /// Steps between sample grids and viewpoint sweeps
    #[arg(long, default_value_t = 500)]
    pub visuals_every: u64,
    /// Continue the newest valid checkpoint in --out (a folder without one starts afresh)
    #[arg(long)]
    pub resume: bool,
    /// Start from this checkpoint's weights (fresh optimisers, step 0)
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// The named settings to start from: faces (the best measured, the default), released
    /// (the authors' code) or cars (full-circle azimuth); a resumed run keeps its own
    #[arg(long)]
    pub recipe: Option<Recipe>,
    /// Training config JSON (any subset of the fields of `config.json`'s "train"),
    /// overriding the recipe's values
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Threads for one run: 2 or more split each step's batch into that many parts, one core
    /// each (the same step to rounding); 1 runs on one core. Default: the whole batch, its
    /// kernels on RAYON_NUM_THREADS threads (all cores)
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: Option<u32>,
}

impl TrainArgs {
    pub fn run(self) -> Result<ExitCode> {
        self.budget.require()?;
        let Self {
            data,
            preset: preset_name,
            device,
            out,
            budget: BudgetArgs { steps, minutes },
            optim: OptimArgs { batch_size, lr },
            seed,
            checkpoint_every,
            keep,
            visuals_every,
            resume,
            init,
            recipe,
            config,
            threads,
        } = self;
        let base = recipe.unwrap_or_default().config();
        // An explicit recipe or config file is an override a resumed run applies; without
        // either, a resumed run keeps the config it saved.
        let file_config = match (&config, recipe) {
            (Some(path), _) => {
                let text =
                    std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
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
            parts: threads.map_or(1, |n| n as usize),
        };
        let device = device.open()?;
        // One part on a pool of one thread, so that the kernels run serially too; otherwise
        // the global pool (the parts of a split run have pools of their own).
        let pool = threads.filter(|&n| n == 1).map(|_| 1);
        let summary = super::on_a_pool(pool, || Ok(session::train(&options, &device, &stop)?))?;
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
