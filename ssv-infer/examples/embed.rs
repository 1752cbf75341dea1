//! Embedding ssv-infer in an application: load the bundled head model once, then predict on
//! an image file, on a raw RGB buffer (as a camera or a GUI toolkit hands it over) and on a
//! batch, with no command line involved.
//!
//! ```sh
//! cargo run --release -p ssv-infer --example embed [IMAGE...]
//! ```
//!
//! Without arguments it reads the bundled sample heads.

use std::path::PathBuf;
use std::process::ExitCode;

use ssv_infer::preprocess::load_image;
use ssv_infer::{InferError, Predictor};

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), InferError> {
    let assets = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets");
    let predictor = Predictor::load(assets.join("heads-mini.safetensors"))?;
    println!(
        "model: preset {}, {}x{} input, calibrated: {}",
        predictor.config().preset,
        predictor.resolution(),
        predictor.resolution(),
        predictor.calibration().is_some()
    );

    let mut paths: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    if paths.is_empty() {
        paths = (0..4)
            .map(|i| assets.join("samples").join(format!("{i:05}.png")))
            .collect();
    }

    // One image file at a time.
    let images = paths
        .iter()
        .map(load_image)
        .collect::<Result<Vec<_>, _>>()?;
    for (path, image) in paths.iter().zip(&images) {
        let [azimuth, elevation, tilt] = predictor.predict(image)?.viewpoint().to_deg();
        println!(
            "{}: azimuth {azimuth:6.1}  elevation {elevation:6.1}  tilt {tilt:6.1}",
            path.display()
        );
    }

    // A raw, tightly packed RGB buffer, row by row: what a frame grabber gives.
    let frame = images[0].to_rgb8();
    let (width, height) = frame.dimensions();
    let from_buffer = predictor.predict_rgb8(frame.as_raw(), width, height)?;
    let [azimuth, elevation, tilt] = from_buffer.viewpoint().to_deg();
    println!("raw RGB buffer {width}x{height}: azimuth {azimuth:.1}  elevation {elevation:.1}  tilt {tilt:.1}");

    // The whole batch at once: faster per image, and the same angles up to float rounding (the
    // convolution kernels chosen depend on the batch size).
    let batch = predictor.predict_batch(&images)?;
    let mut largest = 0f64;
    for (one, image) in batch.iter().zip(&images) {
        let alone = predictor.predict(image)?.viewpoint().to_deg();
        for (a, b) in one.viewpoint().to_deg().iter().zip(alone) {
            largest = largest.max((a - b).abs());
        }
    }
    println!(
        "batch of {}: largest difference from one at a time {largest:.1e} degrees",
        batch.len()
    );
    if largest > 1e-3 {
        return Err(InferError::Input(format!(
            "a batch predicted {largest} degrees away from single images"
        )));
    }
    Ok(())
}
