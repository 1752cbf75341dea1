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
    /// With `paired`: the split iteration against the whole one on one core, step by step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub against_one_thread: Option<Scaling>,
    pub images_per_s: f64,
}

/// A split iteration timed against the whole one on one thread, in pairs of adjacent steps
/// of one process, so that a host that speeds up or slows down moves both alike.
#[derive(Debug, Clone, Serialize)]
pub struct Scaling {
    pub pairs: usize,
    /// The whole iteration on one thread.
    pub one_thread_median_s: f64,
    /// The same iteration in the report's parts (its `iteration`).
    pub split_median_s: f64,
    /// Median of the pairs' ratios, one-thread time over split time.
    pub speedup: f64,
    pub speedup_min: f64,
    pub speedup_max: f64,
}

/// What [`bench`] times, besides the model.
#[derive(Debug, Clone, Copy)]
pub struct BenchOptions {
    pub batch_size: usize,
    /// Timed repeats of each part, after one warm-up.
    pub repeats: usize,
    /// Parts the iteration's batch is split into (1: whole).
    pub parts: usize,
    /// Only the whole iteration, not its parts.
    pub only_iteration: bool,
    /// With `parts` > 1, each split iteration follows or precedes a whole one on the
    /// current pool (one thread when run as `--threads N`), in alternating order: the
    /// speed-up per pair of steps ([`Scaling`]). The report's `iteration` is then the split
    /// steps timed between whole ones, and its peak memory covers both kinds.
    pub paired: bool,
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
    Ok(summarise(&mut times))
}

/// The upper median and the minimum of `times` (sorted in place), with the peak memory since
/// the last [`reset_peak_rss`].
fn summarise(times: &mut [f64]) -> PartTiming {
    times.sort_by(f64::total_cmp);
    PartTiming {
        median_s: times[times.len() / 2],
        min_s: times[0],
        peak_mib: peak_rss_mib(),
    }
}

/// Times each part `repeats` times (after one warm-up) with random weights and images. The
/// iteration runs its batch in `parts` parts ([`Trainer::set_parts`]); the parts below it
/// always run whole, on the current rayon pool, and are left out with `only_iteration`.
pub fn bench(model: ModelConfig, options: BenchOptions, device: &Device) -> Result<BenchReport> {
    let BenchOptions {
        batch_size,
        repeats,
        parts,
        only_iteration,
        paired,
    } = options;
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

    let (iteration, against_one_thread) = match paired && parts > 1 {
        false => (
            time(repeats, || trainer.step(&real, &mirrored).map(|_| ()))?,
            None,
        ),
        true => {
            let (split, scaling) = time_paired(&mut trainer, parts, repeats, &real, &mirrored)?;
            (split, Some(scaling))
        }
    };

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
        against_one_thread,
    })
}

/// `repeats` pairs of iterations, one whole and one in `parts` parts, the whole one first in
/// every other pair; leaves the trainer split.
fn time_paired(
    trainer: &mut Trainer,
    parts: usize,
    repeats: usize,
    real: &Tensor,
    mirrored: &Tensor,
) -> Result<(PartTiming, Scaling)> {
    let mut step = |n: usize| -> Result<f64> {
        trainer.set_parts(n)?;
        let t0 = Instant::now();
        trainer.step(real, mirrored)?;
        Ok(t0.elapsed().as_secs_f64())
    };
    step(1)?; // warm-up of both
    step(parts)?;
    reset_peak_rss();
    let (mut whole, mut split, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..repeats {
        let (w, s) = match r % 2 {
            0 => {
                let w = step(1)?;
                (w, step(parts)?)
            }
            _ => {
                let s = step(parts)?;
                (step(1)?, s)
            }
        };
        whole.push(w);
        split.push(s);
        ratios.push(w / s);
    }
    trainer.set_parts(parts)?;
    let timing = summarise(&mut split);
    ratios.sort_by(f64::total_cmp);
    let scaling = Scaling {
        pairs: repeats,
        one_thread_median_s: summarise(&mut whole).median_s,
        split_median_s: timing.median_s,
        // The upper median, as for the times.
        speedup: ratios[repeats / 2],
        speedup_min: ratios[0],
        speedup_max: ratios[repeats - 1],
    };
    Ok((timing, scaling))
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
