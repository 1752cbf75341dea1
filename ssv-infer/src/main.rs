//! `ssv-infer`: viewpoint prediction for image files and folders with a trained SSV viewpoint
//! network (paper Sec. 3 and 5; docs/method.md), checkpoint info, and a benchmark.
//!
//! A thin command line over the `ssv_infer` library: it parses arguments, schedules the work
//! and reports. Exit status: 0 when every input was predicted, 1 when some input failed (it
//! could not be read or decoded, or its overlay not written; each gets one `error: PATH: reason`
//! line on stderr and the run goes on), 2 for usage and model errors and when the PATHs hold no
//! image at all.

use std::io::{self, BufWriter, IsTerminal, Write};
use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use ssv_core::config::PRESETS;
use ssv_core::{Checkpoint, ModelConfig};
use ssv_infer::cli::boxes;
use ssv_infer::cli::info::ModelInfo;
use ssv_infer::cli::output::BoxRef;
use ssv_infer::cli::output::{Format, RecordWriter};
use ssv_infer::cli::resume::{self, Shard};
use ssv_infer::cli::{bench, overlay};
use ssv_infer::crop::PixelBox;
use ssv_infer::{export, inputs, pipeline, Predictor};

// See `ssv_infer::cli::allocator` for why and what it measured.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// A progress bar is drawn for more inputs than this (and only on a terminal).
const PROGRESS_MIN_INPUTS: usize = 32;

#[derive(Parser)]
#[command(
    name = "ssv-infer",
    version,
    about = "Viewpoint (azimuth, elevation, tilt) of objects in images with an SSV model"
)]
struct Cli {
    /// Threads for decoding and for V's kernels [default: one per core]
    #[arg(long, global = true, value_name = "N")]
    threads: Option<NonZeroUsize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict the viewpoint of each image: one record per image on stdout, in input order
    Predict(PredictArgs),
    /// Describe a checkpoint: config, size, cost, calibration
    Info(InfoArgs),
    /// Time V with random weights on random images (preprocessing excluded)
    Bench(BenchArgs),
    /// Write V's inference graph, calibration included, as an ONNX model
    Export(ExportArgs),
}

#[derive(Args)]
#[command(after_help = "Example:\n  ssv-infer export --model heads.safetensors --out heads.onnx")]
struct ExportArgs {
    /// The checkpoint to export (ssv-rs safetensors, or the released VPNet weights)
    #[arg(long, short, value_name = "M.safetensors")]
    model: PathBuf,
    /// The ONNX file to write
    #[arg(long, short, value_name = "M.onnx")]
    out: PathBuf,
    /// ONNX opset of the graph
    #[arg(long, default_value_t = 17, value_parser = clap::value_parser!(i64).range(export::MIN_OPSET..=export::MAX_OPSET))]
    opset: i64,
    /// The input's batch axis: `dynamic` (any size) or a fixed number of images
    #[arg(long, default_value = "dynamic", value_parser = parse_batch)]
    batch: export::Batch,
}

fn parse_batch(value: &str) -> Result<export::Batch, String> {
    match value {
        "dynamic" => Ok(export::Batch::Dynamic),
        n => match n.parse::<usize>() {
            Ok(n) if n > 0 => Ok(export::Batch::Fixed(n)),
            _ => Err(format!(
                "expected `dynamic` or a positive number, got `{n}`"
            )),
        },
    }
}

#[derive(Args)]
#[command(
    after_help = "Example:\n  ssv-infer predict --model heads.safetensors --format csv photos/ > angles.csv"
)]
struct PredictArgs {
    /// The checkpoint (ssv-rs safetensors, or the released VPNet weights)
    #[arg(long, short, value_name = "M.safetensors")]
    model: PathBuf,
    /// How each record is printed on stdout
    #[arg(long, value_enum, default_value_t)]
    format: Format,
    /// The same as --format jsonl
    #[arg(long, conflicts_with = "format")]
    json: bool,
    /// Images per forward pass of V
    #[arg(long, default_value = "16", value_name = "N")]
    batch_size: NonZeroUsize,
    /// Search folders' sub-folders too
    #[arg(long, short)]
    recursive: bool,
    /// Write each image with its pose axes drawn (x red, y green, z blue) as PNG into DIR
    #[arg(long, value_name = "DIR")]
    overlay_dir: Option<PathBuf>,
    /// Add V's raw outputs: score, style code, and per angle log_ccss and sign_logits
    #[arg(long)]
    with_head_outputs: bool,
    /// Only the K-th of N contiguous slices of the input list (K from 1): one job of an array
    #[arg(long, value_name = "K/N")]
    shard: Option<Shard>,
    /// Leave out the paths already recorded in OUT (an earlier run's output, JSON lines or CSV;
    /// a missing file records none), e.g. `--skip-existing out.jsonl >> out.jsonl`
    #[arg(long, value_name = "OUT")]
    skip_existing: Option<PathBuf>,
    /// Objects by their boxes in larger images: CSV `path,x0,y0,x1,y1[,id]` or JSON lines with
    /// those fields, paths relative to FILE's folder (instead of PATHs)
    #[arg(long, value_name = "FILE", conflicts_with_all = ["paths", "skip_existing"])]
    boxes: Option<PathBuf>,
    /// With --boxes: the crop's side is the box's longer side times 1 + MARGIN
    #[arg(long, default_value_t = DEFAULT_MARGIN, requires = "boxes")]
    margin: f64,
    /// Image files, or folders of them (jpg jpeg png webp bmp gif tif tiff)
    #[arg(required_unless_present = "boxes", value_name = "PATH")]
    paths: Vec<PathBuf>,
}

/// `--margin`'s default: the best of a sweep of the bundled model on heads in larger scenes,
/// cropped through their tight boxes (docs/usage.md, "The margin, measured").
const DEFAULT_MARGIN: f64 = 0.125;

#[derive(Args)]
#[command(after_help = "Example:\n  ssv-infer info --model heads.safetensors --verbose")]
struct InfoArgs {
    /// The checkpoint to describe
    #[arg(
        long,
        short,
        value_name = "M.safetensors",
        required_unless_present = "model_path"
    )]
    model: Option<PathBuf>,
    /// The checkpoint, as a positional argument (the older form of --model)
    #[arg(value_name = "M.safetensors", conflicts_with = "model")]
    model_path: Option<PathBuf>,
    /// Also list the calibration's images and print the whole config
    #[arg(long, short)]
    verbose: bool,
    /// One JSON object with everything, instead of text
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
#[command(after_help = "Example:\n  ssv-infer bench --preset official --batch-size 16")]
struct BenchArgs {
    /// Network sizes to time, with random weights
    #[arg(long, default_value = "small", value_parser = clap::builder::PossibleValuesParser::new(PRESETS))]
    preset: String,
    /// Images per forward pass
    #[arg(long, default_value = "1", value_name = "B")]
    batch_size: NonZeroUsize,
    /// Time to spend on timed batches (after a warm-up)
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    seconds: f64,
    /// One JSON line instead of a table
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    #[cfg(feature = "mimalloc")]
    ssv_infer::cli::allocator::keep_freed_memory();
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        // candle sizes its gemm and conv work by RAYON_NUM_THREADS; the pool runs it. Both
        // are set before any thread exists.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n.get())
            .build_global()
        {
            eprintln!("error: --threads {n}: {e}");
            return ExitCode::from(2);
        }
    }
    // After --threads, which sets it itself: a no-op then.
    ssv_infer::threads::pin_rayon_thread_count();
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Info(args) => info(args),
        Command::Bench(args) => run_bench(args),
        Command::Export(args) => run_export(args),
    };
    result.unwrap_or_else(|e| {
        eprintln!("error: {}", ssv_infer::error::error_chain(e.as_ref()));
        ExitCode::from(2)
    })
}

fn predict(args: PredictArgs) -> anyhow::Result<ExitCode> {
    let predictor = Predictor::load(&args.model)?;
    if let Some(file) = &args.boxes {
        return predict_boxes(&args, &predictor, file);
    }
    let (mut inputs, input_errors) = inputs::collect(&args.paths, args.recursive);
    // Before --shard and --skip-existing, which may leave nothing to do (and that is no error).
    if inputs.is_empty() && input_errors.is_empty() {
        bail!(
            "no images in the given paths (folders are searched for {})",
            inputs::IMAGE_EXTENSIONS.join(" ")
        );
    }
    if let Some(shard) = args.shard {
        inputs = inputs[shard.range(inputs.len())].to_vec();
    }
    let (mut header, mut starts_new_line) = (true, false);
    if let Some(out) = &args.skip_existing {
        let recorded = resume::recorded_paths(out).map_err(anyhow::Error::msg)?;
        if recorded.cut_short {
            eprintln!(
                "warning: {}: its last record is incomplete; that image is predicted again",
                out.display()
            );
        }
        for line in &recorded.ignored_lines {
            eprintln!(
                "warning: {}:{line}: not a record of `ssv-infer predict`; ignored",
                out.display()
            );
        }
        starts_new_line = recorded.needs_newline;
        inputs.retain(|input| !recorded.paths.contains(&input.path.display().to_string()));
        // A continuation of a CSV output adds rows, not a second header.
        header = !(recorded.csv && args.format == Format::Csv && !args.json);
    }
    for e in &input_errors {
        eprintln!("error: {}: {}", e.path.display(), e.error);
    }
    let overlay_paths = match &args.overlay_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            overlay::overlay_paths(&inputs, dir)
        }
        None => Vec::new(),
    };

    let style_dim = predictor.config().v.style_dim;
    let mut stdout = BufWriter::new(io::stdout().lock());
    if starts_new_line && !inputs.is_empty() {
        writeln!(stdout)?;
    }
    let format = match args.json {
        true => Format::Jsonl,
        false => args.format,
    };
    let head = (args.with_head_outputs, style_dim);
    let mut writer = RecordWriter::new(stdout, format, head, false, header)?;
    let bar = progress_bar(inputs.len());
    let mut failed = input_errors.len();
    let batch = args.batch_size.get();
    let batches = pipeline::predict_files(&predictor, &inputs, batch, args.overlay_dir.is_some());
    for (index, outcomes) in batches.enumerate() {
        let first = index * batch;
        let mut overlays = Vec::new();
        for (i, outcome) in (first..).zip(outcomes) {
            bar.inc(1);
            match outcome {
                Ok(p) => {
                    let path = inputs[i].path.display().to_string();
                    if let Err(e) = writer.write(&path, &p.prediction, None) {
                        return stdout_failed(e, failed);
                    }
                    if let Some(image) = p.image {
                        overlays.push((i, image, p.prediction.viewpoint()));
                    }
                }
                Err(e) => {
                    bar.suspend(|| eprintln!("error: {e}"));
                    failed += 1;
                }
            }
        }
        if let Err(e) = writer.flush() {
            return stdout_failed(e, failed);
        }
        let overlay_errors: Vec<String> = overlays
            .into_par_iter()
            .filter_map(|(i, image, viewpoint)| {
                let path = &overlay_paths[i];
                overlay::save(&image, &viewpoint, path).err().map(|e| {
                    format!(
                        "{}: cannot write the overlay {}: {e}",
                        inputs[i].path.display(),
                        path.display()
                    )
                })
            })
            .collect();
        for e in &overlay_errors {
            bar.suspend(|| eprintln!("error: {e}"));
        }
        failed += overlay_errors.len();
    }
    bar.finish_and_clear();
    Ok(exit_code(failed))
}

/// `predict --boxes FILE`: one record per box, in the file's order; a line without a valid
/// box, an image that cannot be read and a box outside its image each print `error:
/// FILE:LINE: reason`, and the run goes on.
fn predict_boxes(
    args: &PredictArgs,
    predictor: &Predictor,
    file: &std::path::Path,
) -> anyhow::Result<ExitCode> {
    let boxes = boxes::read(file).map_err(anyhow::Error::msg)?;
    let mut entries = boxes.entries;
    if let Some(shard) = args.shard {
        entries = entries[shard.range(entries.len())].to_vec();
    }
    for (line, reason) in &boxes.errors {
        eprintln!("error: {}:{line}: {reason}", file.display());
    }
    if let Some(dir) = &args.overlay_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let format = match args.json {
        true => Format::Jsonl,
        false => args.format,
    };
    let stdout = BufWriter::new(io::stdout().lock());
    let head = (args.with_head_outputs, predictor.config().v.style_dim);
    let mut writer = RecordWriter::new(stdout, format, head, true, true)?;
    let pairs: Vec<(PathBuf, PixelBox)> =
        entries.iter().map(|e| (e.path.clone(), e.bbox)).collect();
    let bar = progress_bar(entries.len());
    let mut failed = boxes.errors.len();
    let batch = args.batch_size.get();
    let keep = args.overlay_dir.is_some();
    let batches = pipeline::predict_boxes(predictor, &pairs, args.margin, batch, keep);
    for (index, outcomes) in batches.enumerate() {
        for (entry, outcome) in entries[index * batch..].iter().zip(outcomes) {
            bar.inc(1);
            let p = match outcome {
                Ok(p) => p,
                Err(e) => {
                    bar.suspend(|| eprintln!("error: {}:{}: {e}", file.display(), entry.line));
                    failed += 1;
                    continue;
                }
            };
            let boxed = BoxRef {
                bbox: &entry.bbox,
                id: entry.id.as_deref(),
            };
            let path = entry.path.display().to_string();
            if let Err(e) = writer.write(&path, &p.prediction, Some(boxed)) {
                return stdout_failed(e, failed);
            }
            if let (Some(dir), Some(image)) = (&args.overlay_dir, &p.image) {
                let stem = entry.path.file_stem().unwrap_or_default().to_string_lossy();
                let out = dir.join(format!("{stem}-line{}.png", entry.line));
                let drawn = overlay::draw_box_axes(image, &p.prediction.viewpoint(), &entry.bbox);
                if let Err(e) = drawn.save_with_format(&out, image::ImageFormat::Png) {
                    bar.suspend(|| eprintln!("error: {}: {e}", out.display()));
                    failed += 1;
                }
            }
        }
        if let Err(e) = writer.flush() {
            return stdout_failed(e, failed);
        }
    }
    bar.finish_and_clear();
    Ok(exit_code(failed))
}

/// A closed stdout (`| head`) ends the run quietly; any other write error is reported.
fn stdout_failed(e: io::Error, failed: usize) -> anyhow::Result<ExitCode> {
    if e.kind() == io::ErrorKind::BrokenPipe {
        return Ok(exit_code(failed));
    }
    Err(anyhow::Error::new(e).context("cannot write to stdout"))
}

fn exit_code(failed: usize) -> ExitCode {
    ExitCode::from(u8::from(failed > 0))
}

fn progress_bar(inputs: usize) -> ProgressBar {
    if inputs <= PROGRESS_MIN_INPUTS || !io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let style = ProgressStyle::with_template("{bar:40} {pos}/{len} images, {per_sec}, eta {eta}")
        .expect("a valid progress template");
    ProgressBar::new(inputs as u64).with_style(style)
}

fn info(args: InfoArgs) -> anyhow::Result<ExitCode> {
    let model = args
        .model
        .or(args.model_path)
        .context("give --model M.safetensors")?;
    let checkpoint = Checkpoint::load(&model, &candle_core::Device::Cpu)?;
    let info = ModelInfo::new(&model.display().to_string(), &checkpoint)
        .with_context(|| format!("{}: cannot size the network", model.display()))?;
    let mut out = io::stdout().lock();
    match args.json {
        true => writeln!(out, "{}", serde_json::to_string(&info)?)?,
        false => write!(out, "{}", info.text(args.verbose)?)?,
    }
    Ok(ExitCode::SUCCESS)
}

fn run_export(args: ExportArgs) -> anyhow::Result<ExitCode> {
    let options = export::ExportOptions {
        opset: args.opset,
        batch: args.batch,
    };
    export::export_onnx_file(&args.model, &args.out, &options)?;
    eprintln!(
        "wrote {} (opset {}, batch {})",
        args.out.display(),
        args.opset,
        match args.batch {
            export::Batch::Dynamic => "dynamic".to_string(),
            export::Batch::Fixed(n) => n.to_string(),
        }
    );
    Ok(ExitCode::SUCCESS)
}

fn run_bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    if !(args.seconds.is_finite() && args.seconds >= 0.0) {
        bail!(
            "--seconds must be a non-negative number, got {}",
            args.seconds
        );
    }
    let config = ModelConfig::preset(&args.preset).context("unknown preset")?;
    let checkpoint = bench::random_checkpoint(&config, &candle_core::Device::Cpu)?;
    let predictor = Predictor::from_checkpoint(checkpoint)?;
    let report = bench::run(
        &predictor,
        args.batch_size.get(),
        Duration::from_secs_f64(args.seconds),
    )?;
    match args.json {
        true => println!("{}", serde_json::to_string(&report)?),
        false => println!("{report}"),
    }
    Ok(ExitCode::SUCCESS)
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
