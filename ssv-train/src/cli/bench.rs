//! `ssv-train bench`.

use anyhow::Result;
use clap::Args;
use std::process::ExitCode;

use ssv_train::bench::BenchOptions;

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
    /// With --threads N (N >= 2): also time the whole iteration on one thread, alternating
    /// with the split one step by step in this process, and report the speed-up per pair
    #[arg(long, requires = "threads", conflicts_with = "no_split")]
    pub paired: bool,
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
            paired,
            json,
        } = self;
        if paired && threads.is_some_and(|n| n < 2) {
            anyhow::bail!(
                "--paired compares a split iteration with a whole one: give --threads 2 or more"
            );
        }
        let device = net.device.open()?;
        let model = net.model()?;
        let (pool, parts) = match (threads, no_split) {
            (None, _) => (None, 1),
            (Some(n), true) => (Some(n as usize), 1),
            (Some(n), false) => (Some(1), n as usize),
        };
        let run = || -> Result<_> {
            let options = BenchOptions {
                batch_size,
                repeats,
                parts,
                only_iteration,
                paired,
            };
            Ok(ssv_train::bench::bench(model.clone(), options, &device)?)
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
            if let Some(p) = &report.against_one_thread {
                println!(
                    "against one thread, {} pairs of steps: {:.3} s whole, {:.3} s split, \
                     speed-up {:.2}x (median of the pairs; {:.2}-{:.2})",
                    p.pairs,
                    p.one_thread_median_s,
                    p.split_median_s,
                    p.speedup,
                    p.speedup_min,
                    p.speedup_max
                );
            }
            println!("{:.1} real images/s", report.images_per_s);
        }
        Ok(ExitCode::SUCCESS)
    }
}
