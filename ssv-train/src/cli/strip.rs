//! `ssv-train strip`.

use anyhow::{Context, Result};
use candle_core::Device;
use clap::Args;
use ssv_core::checkpoint::Checkpoint;
use std::path::PathBuf;
use std::process::ExitCode;

/// Write a refinable model: a run checkpoint's V, S and S's moving average without the
/// optimiser state, for `train --init` on a new collection
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train strip --model run/ckpt-6000.safetensors --out v.safetensors"
)]
pub struct StripArgs {
    /// A run checkpoint (RUN/ckpt-STEP.safetensors)
    #[arg(long)]
    pub model: PathBuf,
    /// The refinable model to write
    #[arg(long)]
    pub out: PathBuf,
}

impl StripArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self { model, out } = self;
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
}
