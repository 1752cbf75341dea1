//! Has V's critic learned its training images by heart? ADA's overfitting heuristics (Karras
//! et al., *Training Generative Adversarial Networks with Limited Data*, 2020, Sec. 3) for a run
//! checkpoint: the reason to augment the critic's images is a critic that scores the images it
//! trains on above unseen ones from the same collection.
//!
//! - `r_v = (E[D(train)] - E[D(held out)]) / (E[D(train)] - E[D(S)])`: 0 when unseen real images
//!   score as the training ones do, 1 when they score as S's images do. It needs a held-out
//!   folder; shifts and scalings of the scores leave it unchanged, so it reads the same for the
//!   Wasserstein critic as for the logistic one.
//! - `r_t = E[sign(D(train))]`: what ADA steers its augmentation probability by (target 0.6).
//!   It needs no held-out images, but only the logistic game puts its boundary at 0.

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::data::ImageFolder;
use crate::error::Result;
use crate::samples::load_run;
use crate::sampling::Synthetic;

/// Mean and sd of a set of critic scores.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scores {
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
}

impl Scores {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        let mean = values.iter().sum::<f64>() / n.max(1) as f64;
        let var = values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64;
        Self {
            n,
            mean,
            sd: var.sqrt(),
        }
    }
}

/// The critic's scores on the three sources, and the two heuristics.
#[derive(Debug, Clone, Serialize)]
pub struct CriticReport {
    pub step: u64,
    pub train: Scores,
    pub held_out: Scores,
    pub synthetic: Scores,
    pub r_v: f64,
    pub r_t: f64,
}

/// `r_v` of the module docs from the three sets' mean scores.
pub fn r_v(train: f64, held_out: f64, synthetic: f64) -> f64 {
    (train - held_out) / (train - synthetic)
}

/// `r_t` of the module docs: the mean sign of the training images' scores.
pub fn r_t(train: &[f64]) -> f64 {
    train.iter().map(|&x| x.signum()).sum::<f64>() / train.len().max(1) as f64
}

/// Scores `n` training images, `n` held-out images and `n` images of the live S (the one the
/// critic plays against) with the critic of run checkpoint `model`, in batches of the run's
/// batch size, one source per batch, as in training (the critic's minibatch statistics see
/// a batch of one kind). `seed` chooses the images and S's viewpoints and styles.
pub fn critic_report(
    model: &Path,
    train: &Path,
    held_out: &Path,
    n: usize,
    seed: u64,
    device: &Device,
) -> Result<CriticReport> {
    let trainer = load_run(model, device)?;
    let v = trainer.viewpoint_net();
    let batch = trainer.config().batch_size;
    let resolution = trainer.model_config().v.resolution as u32;
    let score = |images: &Tensor| -> Result<Vec<f64>> {
        let s = v.forward(images)?.score.flatten_all()?;
        Ok(s.to_dtype(candle_core::DType::F64)?.to_vec1()?)
    };
    let folder_scores = |dir: &Path, seed: u64| -> Result<Vec<f64>> {
        let folder = ImageFolder::open(dir, resolution)?;
        let mut scores = Vec::with_capacity(n.min(folder.len()));
        for images in folder.sampled_batches(n, seed, batch, device)? {
            scores.extend(score(&images)?);
        }
        Ok(scores)
    };
    let train_scores = folder_scores(train, seed)?;
    let held_scores = folder_scores(held_out, seed.wrapping_add(1))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(2));
    let style_dim = trainer.s.config().style_dim();
    let mut synthetic = Vec::with_capacity(n);
    for first in (0..n).step_by(batch) {
        let b = batch.min(n - first);
        let synth = Synthetic::draw(&mut rng, b, style_dim, &trainer.config().sampling, device)?;
        synthetic.extend(score(&trainer.s.forward(&synth.rotations, &synth.styles)?)?);
    }
    let (train_s, held_s, synth_s) = (
        Scores::of(&train_scores),
        Scores::of(&held_scores),
        Scores::of(&synthetic),
    );
    Ok(CriticReport {
        step: trainer.step_count(),
        train: train_s,
        held_out: held_s,
        synthetic: synth_s,
        r_v: r_v(train_s.mean, held_s.mean, synth_s.mean),
        r_t: r_t(&train_scores),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heuristics_by_hand() {
        // Held-out images scoring as the training ones: 0; as S's: 1; halfway: 0.5.
        assert_eq!(r_v(2.0, 2.0, -2.0), 0.0);
        assert_eq!(r_v(2.0, -2.0, -2.0), 1.0);
        assert_eq!(r_v(3.0, 1.0, -1.0), 0.5);
        // Unchanged by a shift and a scaling of every score.
        assert!((r_v(3.0 * 7.0 + 5.0, 7.0 + 5.0, -7.0 + 5.0) - 0.5).abs() < 1e-12);
        assert_eq!(r_t(&[1.0, 2.0, -0.5, 3.0]), 0.5);
        let s = Scores::of(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!((s.n, s.mean), (4, 2.5));
        assert!((s.sd - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }
}
