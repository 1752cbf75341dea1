//! `ssv-train bench`: times a full SSV iteration (a V step with the gradient penalty plus an
//! S step) and its parts, with the peak resident memory of each, on random images.

use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::Serialize;
use ssv_core::ModelConfig;

use crate::config::TrainConfig;
use crate::error::Result;
use crate::losses;
use crate::sampling::{self, Purpose, Synthetic};
use crate::trainer::Trainer;

/// Median seconds and peak resident memory of one part.
#[derive(Debug, Clone, Serialize)]
pub struct PartTiming {
    pub median_s: f64,
    pub min_s: f64,
    pub peak_mib: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub batch_size: usize,
    /// Parts the iteration's batch is split into, one thread each (1: whole).
    pub parts: usize,
    /// Threads the run used: the parts, or the pool the whole batch ran on.
    pub threads: usize,
    pub repeats: usize,
    pub v_gmacs: f64,
    pub s_gmacs: f64,
    /// `Trainer::step`: every loss of both steps, both updates, the moving average.
    pub iteration: PartTiming,
    /// V forward + backward + Adam on the real batch (viewpoint, style and score heads).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub v_forward_backward: Option<PartTiming>,
    /// The gradient penalty alone: forward, input gradient, double backward, Adam.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gradient_penalty: Option<PartTiming>,
    /// S forward + backward + Adam on B images (a mean-square loss): the yardstick's "S".
    #[serde(skip_serializing_if = "Option::is_none")]
    pub s_forward_backward: Option<PartTiming>,
    /// The whole S step: triple batch and flip images (about 1.33 B), V frozen, Adam, EMA.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub s_step: Option<PartTiming>,
    pub images_per_s: f64,
}

/// Peak resident set size since the last [`reset_peak_rss`] (Linux; 0 elsewhere).
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

fn reset_peak_rss() {
    // "5" resets the peak RSS counter (Linux >= 4.0); harmless where unsupported.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn time(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<PartTiming> {
    f()?; // warm-up: first-touch allocations, lazy initialisation
    reset_peak_rss();
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(PartTiming {
        median_s: times[times.len() / 2],
        min_s: times[0],
        peak_mib: peak_rss_mib(),
    })
}

/// Times each part `repeats` times (after one warm-up) with random weights and images. The
/// iteration runs its batch in `parts` parts ([`Trainer::set_parts`]); the parts below it
/// always run whole, on the current rayon pool, and are left out with `only_iteration`.
pub fn bench(
    model: ModelConfig,
    batch_size: usize,
    repeats: usize,
    parts: usize,
    only_iteration: bool,
    device: &Device,
) -> Result<BenchReport> {
    let config = TrainConfig {
        batch_size,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(model.clone(), config, 0, device)?;
    trainer.set_parts(parts)?;
    let r = model.v.resolution;
    let real = Tensor::rand(-1f32, 1., (batch_size, 3, r, r), device)?;
    let mirrored = losses::flip_horizontal(&real)?;
    let repeats = repeats.max(1);

    let iteration = time(repeats, || trainer.step(&real, &mirrored).map(|_| ()))?;

    let parts_timed = match only_iteration {
        true => None,
        false => Some(time_parts(
            &mut trainer,
            &real,
            batch_size,
            repeats,
            device,
        )?),
    };
    let (v_forward_backward, gradient_penalty, s_forward_backward, s_step) = match parts_timed {
        Some((a, b, c, d)) => (Some(a), Some(b), Some(c), Some(d)),
        None => (None, None, None, None),
    };

    Ok(BenchReport {
        preset: model.preset.clone(),
        batch_size,
        parts,
        threads: match parts {
            1 => rayon::current_num_threads(),
            n => n,
        },
        repeats,
        v_gmacs: model.v.macs_per_image() as f64 * 1e-9,
        s_gmacs: model.s.as_ref().map_or(0, |s| s.macs_per_image()) as f64 * 1e-9,
        images_per_s: batch_size as f64 / iteration.median_s,
        iteration,
        v_forward_backward,
        gradient_penalty,
        s_forward_backward,
        s_step,
    })
}

/// V forward+backward, the gradient penalty, S forward+backward and the S step, each timed.
fn time_parts(
    trainer: &mut Trainer,
    real: &Tensor,
    batch_size: usize,
    repeats: usize,
    device: &Device,
) -> Result<(PartTiming, PartTiming, PartTiming, PartTiming)> {
    let style_dim = trainer.s_config.style_dim();
    let range = trainer.config().sampling.clone();
    let mut rng = sampling::rng(0, 0, Purpose::VStep);
    let synth = Synthetic::draw(&mut rng, batch_size, style_dim, &range, device)?;
    let v_forward_backward = time(repeats, || {
        let out = trainer.v.forward(real)?;
        let sv = losses::l_sv(&out, &synth.styles, &synth.targets)?;
        let loss = ((sv.style + sv.viewpoint)? + out.score.mean_all()?)?;
        trainer.opt_v.step(&loss.backward()?)?;
        Ok(())
    })?;

    let fake = trainer.s.forward(&synth.rotations, &synth.styles)?.detach();
    let eps = sampling::uniform(&mut rng, batch_size, device)?;
    let gradient_penalty = time(repeats, || {
        let gp = losses::gradient_penalty(&trainer.v, real, &fake, &eps)?;
        trainer.opt_v.step(&gp.backward()?)?;
        Ok(())
    })?;

    let s_forward_backward = time(repeats, || {
        let images = trainer.s.forward(&synth.rotations, &synth.styles)?;
        trainer.opt_s.step(&images.sqr()?.mean_all()?.backward()?)?;
        Ok(())
    })?;
    let s_step = time(repeats, || trainer.s_step(batch_size).map(|_| ()))?;

    Ok((
        v_forward_backward,
        gradient_penalty,
        s_forward_backward,
        s_step,
    ))
}
