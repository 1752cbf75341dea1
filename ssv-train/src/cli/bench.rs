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
    /// Threads: 2 or more split the iteration's batch into that many parts, one core each;
    /// 1 runs on one core. Default: the whole batch on RAYON_NUM_THREADS threads
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub threads: Option<u32>,
    /// With --threads N: the whole batch on an N-thread pool instead of N parts (each
    /// kernel parallel), to compare the two
    #[arg(long, requires = "threads")]
    pub no_split: bool,
    /// Time the whole iteration only, not its parts
    #[arg(long)]
    pub only_iteration: bool,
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
            threads,
            no_split,
            only_iteration,
            json,
        } = self;
        let device = net.device.open()?;
        let model = net.model()?;
        let (pool, parts) = match (threads, no_split) {
            (None, _) => (None, 1),
            (Some(n), true) => (Some(n as usize), 1),
            (Some(n), false) => (Some(1), n as usize),
        };
        let run = || -> Result<_> {
            Ok(ssv_train::bench::bench(
                model.clone(),
                batch_size,
                repeats,
                parts,
                only_iteration,
                &device,
            )?)
        };
        let report = super::on_a_pool(pool, run)?;
        if json {
            println!("{}", serde_json::to_string(&report)?);
        } else {
            println!(
                "preset {} batch {} in {} part(s) on {} thread(s) (V {:.3} GMACs, S {:.3} GMACs \
                 per image), median of {}",
                report.preset,
                report.batch_size,
                report.parts,
                report.threads,
                report.v_gmacs,
                report.s_gmacs,
                report.repeats
            );
            println!(
                "{:<22} {:>10} {:>10} {:>10}",
                "part", "median s", "min s", "peak MiB"
            );
            for (name, t) in [
                ("iteration (V + S)", Some(&report.iteration)),
                ("V forward+backward", report.v_forward_backward.as_ref()),
                ("gradient penalty", report.gradient_penalty.as_ref()),
                ("S forward+backward", report.s_forward_backward.as_ref()),
                ("S step", report.s_step.as_ref()),
            ] {
                let Some(t) = t else { continue };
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
