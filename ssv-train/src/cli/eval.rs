//! `ssv-train eval`.

use anyhow::Result;
use clap::Args;
use ssv_train::calibrate::{self};
use std::path::PathBuf;
use std::process::ExitCode;

use super::{exit_code, report, warn, JsonArg, LabeledArg};

/// Score a calibrated V on the labeled images its calibration was not fitted on
#[derive(Args)]
#[command(after_help = "Example:\n  ssv-train eval --model v-cal.safetensors --labeled heads/test")]
pub struct EvalArgs {
    /// A calibrated V (what `ssv-train calibrate --out` wrote)
    #[arg(long, value_name = "V.safetensors")]
    pub model: PathBuf,
    #[command(flatten)]
    pub labeled: LabeledArg,
    #[command(flatten)]
    pub format: JsonArg,
}

impl EvalArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            labeled,
            format: JsonArg { json },
        } = self;
        let folder = labeled.read()?;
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
        report(&outcome.report, json)?;
        Ok(exit_code(&outcome.skipped))
    }
}
