//! `ssv-train calibrate`.

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use ssv_train::calibrate::{self, CalibrateOptions, Method};
use std::path::PathBuf;
use std::process::ExitCode;

use super::{exit_code, warn, DrawArgs, LabeledArg};

/// Fit the map from V's angles to a labeled folder's on --n of its images (into --out)
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train calibrate --model run/v-latest.safetensors --labeled heads/test --out v-cal.safetensors"
)]
pub struct CalibrateArgs {
    /// The V to calibrate: a run's v-latest.safetensors or one of its checkpoints
    #[arg(long, value_name = "V.safetensors")]
    pub model: PathBuf,
    #[command(flatten)]
    pub labeled: LabeledArg,
    #[command(flatten)]
    pub draw: DrawArgs,
    /// linear (per angle, the paper's protocol) or rotation (one 3D rotation, for full-circle azimuth)
    #[arg(long, default_value_t, value_parser = method_parser())]
    pub method: Method,
    /// The checkpoint with the calibration set (may be --model itself)
    #[arg(long, value_name = "V-cal.safetensors")]
    pub out: PathBuf,
}

impl CalibrateArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            labeled,
            draw: DrawArgs { n, seed },
            method,
            out,
        } = self;
        let folder = labeled.read()?;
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
        Ok(exit_code(&summary.skipped))
    }
}

/// `--method`: one of the calibration methods' names.
fn method_parser() -> impl clap::builder::TypedValueParser<Value = Method> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Method::ALL.map(Method::name))
        .map(|name| name.parse::<Method>().expect("one of the possible values"))
}
