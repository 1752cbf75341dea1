//! `ssv-train critic`.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

use super::{at_least_two, DeviceArg, JsonArg};

/// Whether V's critic has learned its training images by heart (ADA's heuristics r_v and
/// r_t): its scores on training images, held-out real images and S's images
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train critic --model run/ckpt-2000.safetensors --train heads/train/images --held-out heads/test/images"
)]
pub struct CriticArgs {
    /// A run checkpoint (ckpt-STEP.safetensors of a training run)
    #[arg(long, value_name = "CKPT.safetensors")]
    pub model: PathBuf,
    /// The images the run trained on
    #[arg(long)]
    pub train: PathBuf,
    /// Real images of the same collection that the run never saw
    #[arg(long)]
    pub held_out: PathBuf,
    /// Images of each source (fewer when a folder holds fewer)
    #[arg(long, default_value_t = 1000, value_parser = at_least_two)]
    pub n: usize,
    /// Chooses the images, and S's viewpoints and styles
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub format: JsonArg,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl CriticArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            train,
            held_out,
            n,
            seed,
            format: JsonArg { json },
            device,
        } = self;
        let device = device.open()?;
        let report = ssv_train::critic::critic_report(&model, &train, &held_out, n, seed, &device)?;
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
}
