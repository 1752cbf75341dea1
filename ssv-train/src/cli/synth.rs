//! `ssv-train synth`.

use anyhow::Result;
use clap::Args;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

/// Render a labeled synthetic collection: DIR/images/*.png, DIR/labels.csv, and the objects'
/// tight boxes in DIR/boxes.csv
#[derive(Args)]
#[command(after_help = "Example:\n  ssv-train synth --category head --n 20000 --out heads/train")]
pub struct SynthArgs {
    /// head or car
    #[arg(long)]
    pub category: ssv_train::synth::Category,
    /// a (the default) or b: another head renderer, a second domain (docs/synthetic-data.md)
    #[arg(long, default_value = "a")]
    pub domain: ssv_train::synth::Domain,
    /// With --domain b: B's differences from A to take back from A, to find which one a
    /// method fails on: head, light, background, framing, sensor (comma-separated)
    #[arg(long, value_delimiter = ',')]
    pub as_in_a: Vec<ssv_train::synth::Difference>,
    /// Number of images
    #[arg(long)]
    pub n: usize,
    /// Image side in pixels (at least 16)
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// How many times wider than a training crop each image is: above 1 renders scenes with
    /// the object placed at random, to test `ssv-infer predict --boxes DIR/boxes.csv`
    #[arg(long, default_value_t = 1.0)]
    pub frame: f64,
    /// Seeds the objects, their viewpoints, lighting and backgrounds
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A new or empty folder
    #[arg(long)]
    pub out: PathBuf,
    /// Rendering threads (default: all cores)
    #[arg(long)]
    pub threads: Option<usize>,
}

impl SynthArgs {
    pub fn run(self) -> Result<ExitCode> {
        let Self {
            category,
            domain,
            as_in_a,
            n,
            size,
            frame,
            seed,
            out,
            threads,
        } = self;
        let progress = std::io::stderr().is_terminal();
        let options = ssv_train::synth::SynthOptions {
            category,
            domain,
            as_in_a,
            n,
            size,
            frame,
            seed,
            out,
            threads,
            progress,
        };
        let report = ssv_train::synth::write_collection(&options)?;
        eprintln!(
            "wrote {} images and {} in {:.1} s",
            report.images,
            report.labels.display(),
            report.seconds
        );
        Ok(ExitCode::SUCCESS)
    }
}
