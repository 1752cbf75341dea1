//! `ssv-train`: train V and S on an unlabeled image folder, list presets, benchmark, and, with
//! a labeled folder, calibrate, evaluate and run the frozen-feature baseline.

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use ssv_infer::error::error_chain;

mod cli;

// Training allocates and frees large tensors at a high rate, and glibc's allocator hands them
// back to the OS on every free (`ssv_infer::cli::allocator`, docs/performance.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "ssv-train",
    version,
    about = "Self-supervised viewpoint learning (SSV, CVPR 2020)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train V and S from a folder of unlabeled images
    Train(cli::train::TrainArgs),
    /// Write a refinable model: a run checkpoint's V, S and S's moving average without the
    /// optimiser state, for `train --init` on a new collection
    Strip(cli::strip::StripArgs),
    /// Train V directly on a labeled folder (the reproduction's supervised upper bound)
    Supervise(cli::supervise::SuperviseArgs),
    /// List the presets with their resolution, style size and GMACs per image
    Presets(cli::presets::PresetsArgs),
    /// Time a full SSV iteration and its parts on random data
    Bench(cli::bench::BenchArgs),
    /// Fit the map from V's angles to a labeled folder's on --n of its images (into --out)
    Calibrate(cli::calibrate::CalibrateArgs),
    /// Score a calibrated V on the labeled images its calibration was not fitted on
    Eval(cli::eval::EvalArgs),
    /// Ridge regression from an untrained V's features, fitted on the calibration's images
    Baseline(cli::baseline::BaselineArgs),
    /// Write S's images at sampled viewpoints as a labeled folder (images/, labels.csv), so
    /// that a V can be scored on them: how faithfully S draws the viewpoint it is given
    Sample(cli::sample::SampleArgs),
    /// Kernel inception distance (KID) between the images a run's moving-average S draws (or a
    /// second folder) and a real folder: realism and coverage in one number (0: alike)
    Kid(cli::kid::KidArgs),
    /// Whether V's critic has learned its training images by heart (ADA's heuristics r_v and
    /// r_t): its scores on training images, held-out real images and S's images
    Critic(cli::critic::CriticArgs),
    /// Render a labeled synthetic collection: DIR/images/*.png and DIR/labels.csv
    Synth(cli::synth::SynthArgs),
}

fn main() -> ExitCode {
    ssv_infer::cli::allocator::keep_freed_memory();
    ssv_infer::threads::pin_rayon_thread_count();
    // candle runs element-wise ops (> 64K elements) on its own spin-waiting thread pool, sized
    // by this variable when the pool starts. The training graph's element-wise ops are
    // memory-bound, and with the other cores busy the calling thread spins until their chunks
    // are done; one thread for them is faster under load and level when idle
    // (docs/performance.md, "Threads"). Matrix products and convolutions keep using every core
    // (rayon). An explicit setting wins.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_chain(e.as_ref()));
            // As in ssv-infer: 2 for a usage, model, config or data error (clap's own code for
            // usage errors); 1 is for a run in which some inputs failed.
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Train(args) => args.run(),
        Command::Strip(args) => args.run(),
        Command::Supervise(args) => args.run(),
        Command::Presets(args) => args.run(),
        Command::Bench(args) => args.run(),
        Command::Calibrate(args) => args.run(),
        Command::Eval(args) => args.run(),
        Command::Baseline(args) => args.run(),
        Command::Sample(args) => args.run(),
        Command::Kid(args) => args.run(),
        Command::Critic(args) => args.run(),
        Command::Synth(args) => args.run(),
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every flag and argument of every subcommand says what it is in `--help`.
    #[test]
    fn every_argument_has_help_text() {
        let missing = ssv_infer::cli::help::arguments_without_help(&super::Cli::command());
        assert!(missing.is_empty(), "no help text: {missing:?}");
    }

    /// Every subcommand's `--help` ends with an example that parses.
    #[test]
    fn every_subcommand_has_an_example_that_parses() {
        let problems = ssv_infer::cli::help::example_problems(&super::Cli::command());
        assert!(problems.is_empty(), "{problems:#?}");
    }
}
