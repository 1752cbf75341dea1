//! `ssv-train bench`.

use anyhow::Result;
use clap::Args;
use std::process::ExitCode;

use super::NetArgs;

/// Time a full SSV iteration and its parts on random data
#[derive(Args)]
#[command(after_help = "Example:\n  ssv-train bench --preset mini-16 --repeats 10")]
pub struct BenchArgs {
    #[command(flatten)]
    pub net: NetArgs,
    /// Images per batch
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Timed repeats of each part (after one warm-up)
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// JSON instead of a table
    #[arg(long)]
    pub json: bool,
}

impl BenchArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            net,
            batch_size,
            repeats,
            json,
        } = self;
        let report =
            ssv_train::bench::bench(net.model()?, batch_size, repeats, &net.device.open()?)?;
        if json {
            println!("{}", serde_json::to_string(&report)?);
        } else {
            println!(
                "preset {} batch {} (V {:.3} GMACs, S {:.3} GMACs per image), median of {}",
                report.preset, report.batch_size, report.v_gmacs, report.s_gmacs, report.repeats
            );
            println!(
                "{:<22} {:>10} {:>10} {:>10}",
                "part", "median s", "min s", "peak MiB"
            );
            for (name, t) in [
                ("iteration (V + S)", &report.iteration),
                ("V forward+backward", &report.v_forward_backward),
                ("gradient penalty", &report.gradient_penalty),
                ("S forward+backward", &report.s_forward_backward),
                ("S step", &report.s_step),
            ] {
                println!(
                    "{name:<22} {:>10.3} {:>10.3} {:>10.0}",
                    t.median_s, t.min_s, t.peak_mib
                );
            }
            println!("{:.1} real images/s", report.images_per_s);
        }
        Ok(ExitCode::SUCCESS)
    }
}
