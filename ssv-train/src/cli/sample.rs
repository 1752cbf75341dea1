//! `ssv-train sample`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

use super::DeviceArg;

/// Write S's images at sampled viewpoints as a labeled folder (images/, labels.csv), so
/// that a V can be scored on them: how faithfully S draws the viewpoint it is given
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train sample --model run/ckpt-2000.safetensors --n 100 --out samples/"
)]
pub struct SampleArgs {
    /// A run checkpoint (ckpt-STEP.safetensors of a training run) or a refinable model
    /// (`ssv-train strip`)
    #[arg(long, value_name = "CKPT.safetensors")]
    pub model: PathBuf,
    /// Number of images
    #[arg(long, default_value_t = 1000)]
    pub n: usize,
    /// Seeds the viewpoints and styles
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A new folder
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl SampleArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            n,
            seed,
            out,
            device,
        } = self;
        let report = ssv_train::samples::write_samples(&model, n, seed, &out, &device.open()?)?;
        eprintln!(
            "wrote {} images of S at step {} and {}",
            report.images,
            report.step,
            report.labels.display()
        );
        Ok(ExitCode::SUCCESS)
    }
}
