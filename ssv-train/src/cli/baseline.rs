//! `ssv-train baseline`.

use anyhow::{bail, Result};
use candle_core::Device;
use clap::builder::PossibleValuesParser;
use clap::Args;
use ssv_core::config::PRESETS;
use ssv_train::calibrate::{self};
use ssv_train::labeled::LabeledFolder;
use std::path::PathBuf;
use std::process::ExitCode;

use super::{preset, report, warn};

/// Ridge regression from an untrained V's features, fitted on the calibration's images
#[derive(Args)]
pub struct BaselineArgs {
    /// V to take features from (else a fresh one: --preset and --init-seed)
    #[arg(long, value_name = "V.safetensors", required_unless_present = "preset")]
    pub model: Option<PathBuf>,
    /// Preset of a fresh, untrained V (instead of --model)
    #[arg(long, conflicts_with = "model", value_parser = PossibleValuesParser::new(PRESETS))]
    pub preset: Option<String>,
    /// Seed of the fresh V's weights (as `train --seed` draws them)
    #[arg(long, default_value_t = 0, requires = "preset")]
    pub init_seed: u64,
    /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
    #[arg(long, value_name = "DIR")]
    pub labeled: PathBuf,
    /// Images the regression is fitted on (drawn as `calibrate` draws them)
    #[arg(long, default_value_t = calibrate::DEFAULT_N)]
    pub n: usize,
    /// Seed of that draw
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// One JSON line instead of a table
    #[arg(long)]
    pub json: bool,
}

impl BaselineArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            preset: preset_name,
            init_seed,
            labeled,
            n,
            seed,
            json,
        } = self;
        let folder = LabeledFolder::read(&labeled)?;
        let checkpoint = match (&model, &preset_name) {
            (Some(path), _) => ssv_core::Checkpoint::load(path, &Device::Cpu)?,
            (None, Some(name)) => {
                ssv_train::baseline::untrained_checkpoint(&preset(name)?, init_seed, &Device::Cpu)?
            }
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
}
