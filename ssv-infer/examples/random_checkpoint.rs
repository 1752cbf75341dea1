//! Writes a preset's V with random weights (the ones `ssv-infer bench` times) as a checkpoint,
//! to time its ONNX export (`ssv-infer export`, then `scripts/python/bench_ort.py --onnx`)
//! against `ssv-infer bench` on the same network.
//!
//! `cargo run --release -p ssv-infer --example random_checkpoint -- PRESET OUT.safetensors`

use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [preset, out] = args.as_slice() else {
        eprintln!("usage: random_checkpoint PRESET OUT.safetensors");
        return ExitCode::from(2);
    };
    let Some(config) = ssv_core::ModelConfig::preset(preset) else {
        eprintln!("error: unknown preset {preset}");
        return ExitCode::from(2);
    };
    let written = ssv_infer::cli::bench::random_checkpoint(&config, &candle_core::Device::Cpu)
        .map_err(|e| e.to_string())
        .and_then(|c| c.save(out).map_err(|e| ssv_infer::error::error_chain(&e)));
    match written {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
