//! The kernel inception distance (Binkowski et al., *Demystifying MMD GANs*, 2018) between what
//! S draws and a real collection: a number for how realistic and how varied S's images are,
//! alongside "does a supervised V read S's viewpoints".
//!
//! KID is the squared maximum mean discrepancy between the two sets of image features, with
//! the cubic polynomial kernel `k(x, y) = (x . y / d + 1)^3`, estimated without bias (the
//! U-statistic, diagonal terms left out) and averaged over random subsets. Unlike FID it has
//! an unbiased estimator, so small samples are comparable with large ones; 0 means the two
//! feature distributions match in their first three moments.
//!
//! **The features** come from [`KidFeatures`], a fixed random convolutional network (no
//! download, the same weights on every machine, seeded apart from `L_imc`'s network so
//! training does not optimise the yardstick). Each of its three stages is pooled over a 4x4
//! grid of cells, by mean and by root mean square: the means keep *where* colours are, so a
//! head whose hair is brighter than its skin, or turned the other way, differs from one with
//! dark hair in the same cells; the root mean squares keep how much edge and texture energy
//! each cell holds, so blurred or noisy images differ from sharp ones. `docs/results.md`
//! measures that it separates those modes.

use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::data::ImageFolder;
use crate::perceptual::{Perceptual, RandomConv};
use crate::samples::load_run;
use crate::sampling::Synthetic;

/// Images per pass of the feature network and of S.
const BATCH: usize = 50;

/// The seed of the feature network's weights (L_imc's default network uses `0x5eed`).
pub const FEATURE_SEED: u64 = 0x6b1d;
/// Output channels of the feature network's three stages.
pub const FEATURE_CHANNELS: [usize; 3] = [32, 64, 128];
/// Each stage's output is average-pooled to this many cells a side.
const GRID: usize = 4;

/// The fixed feature network of KID.
pub struct KidFeatures {
    net: RandomConv,
}

impl KidFeatures {
    pub fn new(device: &Device) -> Result<Self> {
        Ok(Self {
            net: RandomConv::new(FEATURE_SEED, &FEATURE_CHANNELS, device)?,
        })
    }

    /// (B, d) features of (B, 3, R, R) images in [-1, 1]; R must be a multiple of 16.
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        let stages = self.net.stages(images)?;
        let pooled = stages
            .iter()
            .map(|s| {
                let (_, _, h, _) = s.dims4()?;
                if h % GRID != 0 {
                    candle_core::bail!(
                        "KID features: a {h}-pixel stage is not a multiple of {GRID}"
                    )
                }
                let k = h / GRID;
                let mean = s.avg_pool2d(k)?.flatten_from(1)?;
                let rms = s.sqr()?.avg_pool2d(k)?.sqrt()?.flatten_from(1)?;
                Tensor::cat(&[mean, rms], 1)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&pooled, 1)
    }

    pub fn describe(&self) -> String {
        format!(
            "{}, each stage's mean and root mean square over {GRID}x{GRID} cells",
            self.net.describe()
        )
    }
}

/// A KID estimate: the mean of the subsets' unbiased MMD^2 and their standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Kid {
    pub kid: f64,
    pub kid_sd: f64,
    pub subsets: usize,
    pub subset_size: usize,
}

/// The cubic polynomial kernel matrix `(a b^T / d + 1)^3` of (n, d) and (m, d) features, in f64.
pub fn polynomial_kernel(a: &Tensor, b: &Tensor) -> Result<Vec<Vec<f64>>> {
    let d = a.dim(1)? as f64;
    let dots = a
        .to_dtype(DType::F32)?
        .matmul(&b.to_dtype(DType::F32)?.t()?)?;
    let dots: Vec<Vec<f64>> = dots.to_dtype(DType::F64)?.to_vec2()?;
    Ok(dots
        .into_iter()
        .map(|row| row.into_iter().map(|x| (x / d + 1.0).powi(3)).collect())
        .collect())
}

/// The unbiased estimate of MMD^2 from the kernel matrices, over the rows `x` of the first set
/// and `y` of the second: the within-set means leave out the diagonal.
pub fn mmd2_unbiased(
    kxx: &[Vec<f64>],
    kyy: &[Vec<f64>],
    kxy: &[Vec<f64>],
    x: &[usize],
    y: &[usize],
) -> f64 {
    let within = |k: &[Vec<f64>], idx: &[usize]| {
        let n = idx.len() as f64;
        let total: f64 = idx
            .iter()
            .map(|&i| {
                idx.iter()
                    .filter(|&&j| j != i)
                    .map(|&j| k[i][j])
                    .sum::<f64>()
            })
            .sum();
        total / (n * (n - 1.0))
    };
    let across: f64 = x
        .iter()
        .map(|&i| y.iter().map(|&j| kxy[i][j]).sum::<f64>())
        .sum::<f64>()
        / (x.len() * y.len()) as f64;
    within(kxx, x) + within(kyy, y) - 2.0 * across
}

/// KID between two (n, d) and (m, d) feature sets: `subsets` random subsets of
/// `min(subset_size, n, m)` rows of each, drawn from `seed`.
pub fn kid(x: &Tensor, y: &Tensor, subsets: usize, subset_size: usize, seed: u64) -> Result<Kid> {
    let (n, m) = (x.dim(0)?, y.dim(0)?);
    let size = subset_size.min(n).min(m);
    if size < 2 || subsets == 0 {
        candle_core::bail!("KID needs at least 2 images in each set and 1 subset")
    }
    let (kxx, kyy, kxy) = (
        polynomial_kernel(x, x)?,
        polynomial_kernel(y, y)?,
        polynomial_kernel(x, y)?,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f64> = (0..subsets)
        .map(|_| {
            let xi = sample(&mut rng, n, size).into_vec();
            let yi = sample(&mut rng, m, size).into_vec();
            mmd2_unbiased(&kxx, &kyy, &kxy, &xi, &yi)
        })
        .collect();
    let mean = values.iter().sum::<f64>() / subsets as f64;
    let sd = match subsets {
        1 => 0.0,
        k => (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (k - 1) as f64).sqrt(),
    };
    Ok(Kid {
        kid: mean,
        kid_sd: sd,
        subsets,
        subset_size: size,
    })
}

/// Features of `n` images of the folder `dir` prepared at `resolution` as for training (all
/// of them when it holds fewer; a random subset chosen by `seed` otherwise).
pub fn folder_features(
    features: &KidFeatures,
    dir: &Path,
    resolution: u32,
    n: usize,
    seed: u64,
    device: &Device,
) -> crate::error::Result<Tensor> {
    let batches = ImageFolder::open(dir, resolution)?.sampled_batches(n, seed, BATCH, device)?;
    let parts = batches
        .iter()
        .map(|images| features.features(images))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&parts, 0)?)
}

/// Features of `n` images that the moving-average S of run checkpoint `model` draws at
/// viewpoints and styles from the run's sampling ranges (stream `seed`), rounded to 8 bits
/// as a saved image would be; and the resolution they were drawn at.
pub fn synthesis_features(
    features: &KidFeatures,
    model: &Path,
    n: usize,
    seed: u64,
    device: &Device,
) -> crate::error::Result<(Tensor, u32)> {
    let trainer = load_run(model, device)?;
    let s = trainer.synthesis_ema();
    let style_dim = s.config().style_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut parts = Vec::new();
    for first in (0..n).step_by(BATCH) {
        let b = BATCH.min(n - first);
        let synth = Synthetic::draw(&mut rng, b, style_dim, &trainer.config().sampling, device)?;
        // Detached: S's weights are variables, and a kept graph per batch would hold every
        // batch's activations until the end.
        let drawn = s.forward(&synth.rotations, &synth.styles)?.detach();
        let quantised = ((drawn.clamp(-1.0, 1.0)? + 1.0)? * 127.5)?
            .round()?
            .affine(1.0 / 127.5, -1.0)?;
        parts.push(features.features(&quantised)?);
    }
    let resolution = trainer.model_config().v.resolution as u32;
    Ok((Tensor::cat(&parts, 0)?, resolution))
}

#[cfg(test)]
mod tests {
    use rand_distr::{Distribution, StandardNormal};

    use super::*;

    fn gaussian(rng: &mut ChaCha8Rng, n: usize, d: usize, mean: f64) -> Tensor {
        let v: Vec<f64> = (0..n * d)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut *rng);
                mean + z
            })
            .collect();
        Tensor::from_vec(v, (n, d), &Device::Cpu).unwrap()
    }

    #[test]
    fn the_kernel_by_hand() {
        let a = Tensor::new(&[[1.0f64, 2.0], [0.0, -1.0]], &Device::Cpu).unwrap();
        let k = polynomial_kernel(&a, &a).unwrap();
        // (5/2 + 1)^3, (-2/2 + 1)^3, (1/2 + 1)^3.
        assert!((k[0][0] - 3.5f64.powi(3)).abs() < 1e-9);
        assert!(k[0][1].abs() < 1e-9 && k[1][0].abs() < 1e-9);
        assert!((k[1][1] - 1.5f64.powi(3)).abs() < 1e-9);
    }

    #[test]
    fn the_estimator_is_unbiased_on_small_samples() {
        // Two Gaussians a mean shift apart, d = 3. The population MMD^2 is taken from one
        // large sample (n = 3,000); the mean of 2,000 estimates from 6 points each must match
        // it within 4 standard errors, where the biased V-statistic (diagonals kept) is far off.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let d = 3;
        let (x, y) = (
            gaussian(&mut rng, 3000, d, 0.0),
            gaussian(&mut rng, 3000, d, 0.6),
        );
        let population = kid(&x, &y, 1, 3000, 0).unwrap().kid;
        let n = 6;
        let idx: Vec<usize> = (0..n).collect();
        let (mut unbiased, mut biased) = (Vec::new(), Vec::new());
        for _ in 0..2000 {
            let (x, y) = (gaussian(&mut rng, n, d, 0.0), gaussian(&mut rng, n, d, 0.6));
            let (kxx, kyy, kxy) = (
                polynomial_kernel(&x, &x).unwrap(),
                polynomial_kernel(&y, &y).unwrap(),
                polynomial_kernel(&x, &y).unwrap(),
            );
            unbiased.push(mmd2_unbiased(&kxx, &kyy, &kxy, &idx, &idx));
            let mean = |k: &[Vec<f64>]| k.iter().flatten().sum::<f64>() / (n * n) as f64;
            biased.push(mean(&kxx) + mean(&kyy) - 2.0 * mean(&kxy));
        }
        let stats = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
            (m, (var / v.len() as f64).sqrt())
        };
        let (mu, se) = stats(&unbiased);
        assert!(population > 10.0 * se, "{population} {se}");
        assert!(
            (mu - population).abs() < 4.0 * se,
            "{mu} +- {se} vs {population}"
        );
        let (mb, _) = stats(&biased);
        assert!(
            (mb - population).abs() > 20.0 * se,
            "biased {mb} vs {population}"
        );
    }

    #[test]
    fn one_distribution_scores_about_zero_and_a_shift_scores_more() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let x = gaussian(&mut rng, 400, 16, 0.0);
        let same = kid(
            &x.narrow(0, 0, 200).unwrap(),
            &x.narrow(0, 200, 200).unwrap(),
            20,
            100,
            1,
        )
        .unwrap();
        assert!(same.kid.abs() < 3.0 * same.kid_sd.max(1e-9), "{same:?}");
        let shifted = (x.narrow(0, 200, 200).unwrap() + 0.5).unwrap();
        let apart = kid(&x.narrow(0, 0, 200).unwrap(), &shifted, 20, 100, 1).unwrap();
        assert!(
            apart.kid > same.kid + 5.0 * apart.kid_sd,
            "{apart:?} vs {same:?}"
        );
    }
}

#[cfg(test)]
mod image_tests {
    use rand::Rng;

    use super::*;

    /// `n` 32-px images of a disc of random colour, place and size on a random background.
    fn discs(rng: &mut ChaCha8Rng, n: usize) -> Tensor {
        let r = 32;
        let mut v = Vec::with_capacity(n * 3 * r * r);
        for _ in 0..n {
            let (cx, cy, rad) = (
                rng.random_range(10.0..22.0),
                rng.random_range(10.0..22.0),
                rng.random_range(4.0..10.0),
            );
            let fg: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let bg: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0..-0.2));
            for c in 0..3 {
                for y in 0..r {
                    for x in 0..r {
                        let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                        v.push(if d2 < rad * rad { fg[c] } else { bg[c] });
                    }
                }
            }
        }
        Tensor::from_vec(v, (n, 3, r, r), &Device::Cpu).unwrap()
    }

    #[test]
    fn halves_of_one_collection_score_about_zero_and_noise_raises_the_score() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let images = discs(&mut rng, 400);
        let net = KidFeatures::new(&Device::Cpu).unwrap();
        let (a, b) = (
            images.narrow(0, 0, 200).unwrap(),
            images.narrow(0, 200, 200).unwrap(),
        );
        let fa = net.features(&a).unwrap();
        let score = |other: &Tensor| kid(&fa, &net.features(other).unwrap(), 20, 100, 3).unwrap();
        let same = score(&b);
        let noisy: Vec<Kid> = [0.4, 0.7, 1.0]
            .iter()
            .map(|&sigma| score(&(&b + (b.randn_like(0.0, sigma).unwrap())).unwrap()))
            .collect();
        assert!(same.kid.abs() < 3.0 * same.kid_sd, "{same:?}");
        assert!(
            noisy[0].kid > same.kid + 3.0 * noisy[0].kid_sd,
            "{noisy:?} vs {same:?}"
        );
        assert!(
            noisy[1].kid > noisy[0].kid && noisy[2].kid > noisy[1].kid,
            "{noisy:?}"
        );
    }
}
