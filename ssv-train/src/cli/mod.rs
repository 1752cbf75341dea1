//! The subcommands of `ssv-train`, one file each, and what they share: where the networks
//! run, a preset's networks, and the reports on stderr and stdout.

use anyhow::{Context, Result};
use candle_core::Device;
use clap::builder::PossibleValuesParser;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ssv_core::config::PRESETS;
use ssv_core::ModelConfig;
use ssv_train::labeled::{LabeledFolder, Skipped};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

pub mod baseline;
pub mod bench;
pub mod calibrate;
pub mod critic;
pub mod eval;
pub mod kid;
pub mod presets;
pub mod sample;
pub mod strip;
pub mod supervise;
pub mod synth;
pub mod train;

/// Runs `work` on a worker of rayon's global pool. From `main`'s thread every parallel op
/// would hand its work to the pool and wait for it, two context switches per op: a third of a
/// one-thread `mini-16` step (docs/performance.md, "Threads"). On a worker the ops run in place.
/// `work` itself must make the process's first `double_backward::enable` call (as
/// `Trainer::new` does), so that the thread that latches candle's choice is the worker.
pub(crate) fn on_the_pool<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| work())
}

/// Runs `work` on a pool of its own with `threads` threads, or with `None` on the global pool
/// as [`on_the_pool`] does.
pub(crate) fn on_a_pool<R: Send>(
    threads: Option<usize>,
    work: impl FnOnce() -> Result<R> + Send,
) -> Result<R> {
    match threads {
        None => on_the_pool(work),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()?
            .install(work),
    }
}

#[derive(Clone, Copy, ValueEnum)]
pub enum DeviceKind {
    Cpu,
    Cuda,
}

/// Where the networks run.
#[derive(Args)]
pub struct DeviceArg {
    /// cuda needs a build with `--features cuda`
    #[arg(
        long = "device",
        value_name = "DEVICE",
        value_enum,
        default_value = "cpu"
    )]
    pub kind: DeviceKind,
}

impl DeviceArg {
    pub fn open(&self) -> Result<Device> {
        match self.kind {
            DeviceKind::Cpu => Ok(Device::Cpu),
            DeviceKind::Cuda => Device::new_cuda(0).context(
                "--device cuda: no CUDA device (ssv-train must be built with --features cuda)",
            ),
        }
    }
}

/// A preset's networks and where they run.
#[derive(Args)]
pub struct NetArgs {
    /// Network sizes (`ssv-train presets` lists them)
    #[arg(long, default_value = "small", value_parser = PossibleValuesParser::new(PRESETS))]
    pub preset: String,
    #[command(flatten)]
    pub device: DeviceArg,
}

impl NetArgs {
    pub fn model(&self) -> Result<ModelConfig> {
        preset(&self.preset)
    }
}

/// A folder of labeled images (`calibrate`, `baseline`, `eval`).
#[derive(Args)]
pub struct LabeledArg {
    /// Folder with labels.csv (file,azimuth_deg,elevation_deg,tilt_deg) beside the images
    #[arg(long = "labeled", value_name = "DIR")]
    pub dir: PathBuf,
}

impl LabeledArg {
    pub fn read(&self) -> Result<LabeledFolder> {
        Ok(LabeledFolder::read(&self.dir)?)
    }
}

/// Which labeled images a fit uses: `calibrate` and `baseline` draw the same ones for the same
/// values, so that the baseline is scored on the images the calibration left out.
#[derive(Args)]
pub struct DrawArgs {
    /// Images drawn for the fit
    #[arg(long, default_value_t = ssv_train::calibrate::DEFAULT_N)]
    pub n: usize,
    /// Seed of the draw (`calibrate` and `baseline` draw the same images for the same --n and --seed)
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// The report's format (`baseline`, `eval`, `critic`, `kid`).
#[derive(Args)]
pub struct JsonArg {
    /// One JSON line instead of the text report
    #[arg(long)]
    pub json: bool,
}

/// A sample size with a spread to measure: at least 2 (`critic --n`, `kid --n`).
pub fn at_least_two(value: &str) -> std::result::Result<usize, String> {
    match value.parse::<usize>() {
        Ok(n) if n >= 2 => Ok(n),
        Ok(n) => Err(format!("{n} is below 2")),
        Err(e) => Err(e.to_string()),
    }
}

pub fn preset(name: &str) -> Result<ModelConfig> {
    ModelConfig::preset(name).with_context(|| format!("unknown preset {name}"))
}

/// The exit code of a command over labeled images: 1 when some could not be read (the rest
/// were used), as `ssv-infer predict` exits when some inputs fail.
pub fn exit_code(skipped: &[Skipped]) -> ExitCode {
    match skipped.is_empty() {
        true => ExitCode::SUCCESS,
        false => ExitCode::from(1),
    }
}

pub fn warn(warnings: &[String], skipped: &[Skipped]) {
    for w in warnings {
        eprintln!("warning: {w}");
    }
    for s in skipped {
        eprintln!("warning: skipped {}: {}", s.path.display(), s.reason);
    }
}

pub fn report(report: &ssv_train::metrics::EvalReport, json: bool) -> Result<()> {
    match json {
        true => println!("{}", serde_json::to_string(report)?),
        false => print!("{}", report.table()),
    }
    Ok(())
}

/// Steps, rate and loss on stderr when it is a terminal; hidden otherwise.
pub fn progress_bar(steps: Option<u64>) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let (bar, template) = match steps {
        Some(n) => (
            ProgressBar::new(n),
            "{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}",
        ),
        None => (
            ProgressBar::no_length(),
            "{pos} steps {per_sec} {elapsed} {msg}",
        ),
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

/// The optimiser's batch and step size (`train`, `supervise`); each subcommand has its own
/// default for what is not given.
#[derive(Args)]
pub struct OptimArgs {
    /// Images per batch [default: train: the recipe's; supervise: 16]
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Adam's learning rate [default: train: the recipe's; supervise: 5e-4]
    #[arg(long)]
    pub lr: Option<f64>,
}

/// How long a run trains: `--steps`, `--minutes` or both (whichever ends first).
#[derive(Args)]
pub struct BudgetArgs {
    /// Total steps of the run (a resumed `train` run does the rest)
    #[arg(long)]
    pub steps: Option<u64>,
    /// Stop after this many minutes of this invocation (`train` writes a checkpoint)
    #[arg(long)]
    pub minutes: Option<f64>,
}

impl BudgetArgs {
    /// An error unless a budget was given.
    pub fn require(&self) -> Result<()> {
        if self.steps.is_none() && self.minutes.is_none() {
            anyhow::bail!("give --steps N or --minutes M");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::at_least_two;

    #[test]
    fn a_sample_size_below_two_is_refused_by_name() {
        assert_eq!(at_least_two("2"), Ok(2));
        assert_eq!(at_least_two("1"), Err("1 is below 2".into()));
        assert!(at_least_two("two").is_err());
    }
}
