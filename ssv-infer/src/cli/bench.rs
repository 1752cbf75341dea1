//! `ssv-infer bench`: throughput of [`Predictor`] on V's inference graph (the presets of
//! docs/method.md, "Networks"), with random weights on random images.
//!
//! What is timed: one [`Predictor::predict_tensor`] call per batch, i.e. V's forward pass plus
//! decoding its heads into viewpoints. Image decoding and preprocessing are excluded (they
//! depend on the files, not the model). A few untimed batches warm caches and the allocator
//! first; then batches repeat for the requested time, at least [`MIN_REPEATS`] of them.

use std::fmt;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Serialize;
use ssv_core::checkpoint::prefix;
use ssv_core::{Checkpoint, ModelConfig, ViewpointNet};

use crate::{InferError, Predictor};

type Result<T> = std::result::Result<T, InferError>;

pub const WARMUP_BATCHES: usize = 2;
pub const MIN_REPEATS: usize = 3;

/// A checkpoint of V alone with N(0, 1) weights and zero biases, as training starts.
pub fn random_checkpoint(config: &ModelConfig, device: &Device) -> Result<Checkpoint> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    ViewpointNet::new(&config.v, vb.pp(prefix::V))?;
    let tensors = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?
        .iter()
        .map(|(name, var)| (name.clone(), var.as_tensor().clone()))
        .collect();
    let mut config = config.clone();
    config.s = None;
    Ok(Checkpoint::new(config, tensors))
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub batch_size: usize,
    /// `batch_size / median seconds per batch`.
    pub images_per_s: f64,
    /// Median milliseconds per batch.
    pub ms_per_batch: f64,
    pub ms_p10: f64,
    pub ms_p90: f64,
    pub batches: usize,
    pub threads: usize,
    pub gmacs_per_image: f64,
    /// Achieved `2 x MACs` per second at the median, in 10^9.
    pub gflops: f64,
}

/// Times `predictor` on batches of `batch_size` random images for about `duration`.
pub fn run(predictor: &Predictor, batch_size: usize, duration: Duration) -> Result<BenchReport> {
    if batch_size == 0 {
        return Err(InferError::Input(
            "the batch size must be at least 1".into(),
        ));
    }
    let r = predictor.config().v.resolution;
    let images = Tensor::rand(-1f32, 1f32, (batch_size, 3, r, r), predictor.device())?;
    for _ in 0..WARMUP_BATCHES {
        predictor.predict_tensor(&images)?;
    }
    let mut ms = Vec::new();
    let start = Instant::now();
    while ms.len() < MIN_REPEATS || start.elapsed() < duration {
        let t = Instant::now();
        let predictions = predictor.predict_tensor(&images)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(predictions);
    }
    let median = percentile(&mut ms, 0.5);
    let gmacs = predictor.config().v.macs_per_image() as f64 * 1e-9;
    Ok(BenchReport {
        preset: predictor.config().preset.clone(),
        batch_size,
        images_per_s: batch_size as f64 / (median * 1e-3),
        ms_per_batch: median,
        ms_p10: percentile(&mut ms, 0.1),
        ms_p90: percentile(&mut ms, 0.9),
        batches: ms.len(),
        threads: rayon::current_num_threads(),
        gmacs_per_image: gmacs,
        gflops: 2.0 * gmacs * batch_size as f64 / (median * 1e-3),
    })
}

/// The `q`-quantile with linear interpolation between order statistics (NumPy's default).
pub fn percentile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    values[lo] + (values[hi] - values[lo]) * (pos - lo as f64)
}

impl fmt::Display for BenchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "V, preset {}, batch {}, {} threads, {} timed batches (preprocessing excluded)",
            self.preset, self.batch_size, self.threads, self.batches
        )?;
        writeln!(f, "{:>14} {:>9} {:>9} {:>9}", "", "median", "p10", "p90")?;
        writeln!(
            f,
            "{:>14} {:>9.3} {:>9.3} {:>9.3}",
            "ms per batch", self.ms_per_batch, self.ms_p10, self.ms_p90
        )?;
        writeln!(f, "{:>14} {:>9.1}", "images/s", self.images_per_s)?;
        writeln!(f, "{:>14} {:>9.4}", "GMACs/image", self.gmacs_per_image)?;
        write!(f, "{:>14} {:>9.1}", "GFLOP/s", self.gflops)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_interpolate_like_numpy() {
        // numpy.percentile([4, 1, 3, 2, 10], [10, 50, 90]) = [1.4, 3.0, 7.6]
        let mut v = [4.0, 1.0, 3.0, 2.0, 10.0];
        assert!((percentile(&mut v, 0.1) - 1.4).abs() < 1e-12);
        assert_eq!(percentile(&mut v, 0.5), 3.0);
        assert!((percentile(&mut v, 0.9) - 7.6).abs() < 1e-12);
        assert_eq!(percentile(&mut [7.0], 0.9), 7.0);
        assert!(percentile(&mut [], 0.5).is_nan());
    }

    #[test]
    fn a_short_run_reports_consistent_numbers() {
        let ckpt = random_checkpoint(&ModelConfig::tiny(), &Device::Cpu).unwrap();
        let predictor = Predictor::from_checkpoint(ckpt).unwrap();
        let report = run(&predictor, 2, Duration::from_millis(50)).unwrap();
        assert!(report.batches >= MIN_REPEATS);
        assert!(report.ms_p10 <= report.ms_per_batch && report.ms_per_batch <= report.ms_p90);
        let ips = 2.0 / (report.ms_per_batch / 1e3);
        assert!((report.images_per_s - ips).abs() < 1e-9 * ips);
        assert!((report.gflops - 2.0 * report.gmacs_per_image * ips).abs() < 1e-9 * report.gflops);
        assert!(run(&predictor, 0, Duration::ZERO).is_err());
    }
}
