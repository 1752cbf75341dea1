//! `ssv-train kid`.

use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

use super::{at_least_two, DeviceArg, JsonArg};

/// Kernel inception distance (KID) between the images a run's moving-average S draws (or a
/// second folder) and a real folder: realism and coverage in one number (0: alike)
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train kid --model run/ckpt-2000.safetensors --real heads/train/images --n 2000"
)]
pub struct KidArgs {
    /// A run checkpoint (ckpt-STEP.safetensors of a training run)
    #[arg(
        long,
        value_name = "CKPT.safetensors",
        required_unless_present = "against"
    )]
    pub model: Option<PathBuf>,
    /// Compare this image folder with --real instead of a run's S
    #[arg(long, conflicts_with = "model")]
    pub against: Option<PathBuf>,
    /// The real images (a folder, searched recursively)
    #[arg(long)]
    pub real: PathBuf,
    /// Images of each side (fewer when a folder holds fewer)
    #[arg(long, default_value_t = 2000, value_parser = at_least_two)]
    pub n: usize,
    /// Resolution the images are compared at with --against (with --model: S's own)
    #[arg(long, default_value_t = 32)]
    pub resolution: u32,
    /// Random subsets the estimate is averaged over
    #[arg(long, default_value_t = 100)]
    pub subsets: usize,
    /// Images per random subset
    #[arg(long, default_value_t = 1000)]
    pub subset_size: usize,
    /// Seeds S's viewpoints and styles, and the choice of images and subsets
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub format: JsonArg,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl KidArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            model,
            against,
            real,
            n,
            resolution,
            subsets,
            subset_size,
            seed,
            format: JsonArg { json },
            device,
        } = self;
        use ssv_train::kid;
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
}
