//! `ssv-train baseline`.

use anyhow::{bail, Result};
use candle_core::Device;
use clap::builder::PossibleValuesParser;
use clap::Args;
use ssv_core::config::PRESETS;
use std::path::PathBuf;
use std::process::ExitCode;

use super::{exit_code, preset, report, warn, DrawArgs, JsonArg, LabeledArg};

/// Ridge regression from an untrained V's features, fitted on the calibration's images
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train baseline --preset mini-16 --labeled heads/test --n 100"
)]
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
    #[command(flatten)]
    pub labeled: LabeledArg,
    // The images the regression is fitted on.
    #[command(flatten)]
    pub draw: DrawArgs,
    #[command(flatten)]
    pub format: JsonArg,
}

impl BaselineArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            preset: preset_name,
            init_seed,
            labeled,
            draw: DrawArgs { n, seed },
            format: JsonArg { json },
        } = self;
        let folder = labeled.read()?;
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
        report(&outcome.report, json)?;
        Ok(exit_code(&outcome.skipped))
    }
}
