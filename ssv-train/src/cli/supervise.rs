//! `ssv-train supervise`.

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use ssv_core::ModelConfig;
use ssv_train::config::AdamConfig;
use ssv_train::labeled::LabeledFolder;
use ssv_train::supervised::{self, Budget, LabeledImages, SupervisedConfig};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::{progress_bar, BudgetArgs, NetArgs, OptimArgs};

/// Train V directly on a labeled folder (the reproduction's supervised upper bound)
#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-train supervise --labeled heads/train --preset mini-16 --out supervised --minutes 45"
)]
pub struct SuperviseArgs {
    /// Labeled folder: DIR/labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) and images
    #[arg(long)]
    pub labeled: PathBuf,
    #[command(flatten)]
    pub net: NetArgs,
    /// Run folder: v-latest.safetensors and metrics.jsonl
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub budget: BudgetArgs,
    #[command(flatten)]
    pub optim: OptimArgs,
    /// Seeds the weights and the order of the images
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl SuperviseArgs {
    pub fn run(self) -> Result<ExitCode> {
        self.budget.require()?;
        let Self {
            labeled,
            net,
            out,
            budget: BudgetArgs { steps, minutes },
            optim: OptimArgs { batch_size, lr },
            seed,
        } = self;
        let defaults = SupervisedConfig::default();
        let (model, device) = (net.model()?, net.device.open()?);
        super::on_the_pool(|| {
            supervise(
                &labeled,
                &model,
                &out,
                SupervisedConfig {
                    batch_size: batch_size.unwrap_or(defaults.batch_size),
                    seed,
                    budget: Budget { steps, minutes },
                    adam: AdamConfig {
                        lr: lr.unwrap_or(defaults.adam.lr),
                        ..defaults.adam
                    },
                },
                &device,
            )
        })
    }
}

fn supervise(
    labeled: &Path,
    model: &ModelConfig,
    out: &Path,
    config: SupervisedConfig,
    device: &Device,
) -> Result<ExitCode> {
    let folder = LabeledFolder::read(labeled)?;
    let samples: Vec<_> = folder
        .images
        .iter()
        .map(|image| (image.path.clone(), image.truth))
        .collect();
    eprintln!("decoding {} labeled images", samples.len());
    let data = LabeledImages::decode(&samples, model.v.resolution as u32)?;
    let bar = progress_bar(config.budget.steps);
    let summary = supervised::train(model, &config, &data, out, device, |step, loss| {
        bar.set_position(step);
        bar.set_message(format!("loss {loss:.4}"));
    })?;
    bar.finish_and_clear();
    eprintln!(
        "done: {} steps in {:.0} s, final loss {:.4}; wrote {}",
        summary.steps,
        summary.seconds,
        summary.final_loss,
        summary.model.display()
    );
    Ok(ExitCode::SUCCESS)
}
