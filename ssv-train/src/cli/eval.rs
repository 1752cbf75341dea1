//! `ssv-train eval`.

use anyhow::Result;
use clap::Args;
use ssv_train::calibrate::{self};
use ssv_train::labeled::LabeledFolder;
use std::path::PathBuf;
use std::process::ExitCode;

use super::{report, warn};

/// Score a calibrated V on the labeled images its calibration was not fitted on
#[derive(Args)]
pub struct EvalArgs {
    /// A calibrated V (what `ssv-train calibrate --out` wrote)
    #[arg(long, value_name = "V.safetensors")]
    pub model: PathBuf,
    /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
    #[arg(long, value_name = "DIR")]
    pub labeled: PathBuf,
    /// One JSON line instead of a table
    #[arg(long)]
    pub json: bool,
}

impl EvalArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            labeled,
            json,
        } = self;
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
}
