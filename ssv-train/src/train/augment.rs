//! Differentiable augmentation of the images V's critic scores (Zhao et al., DiffAugment,
//! 2020), restricted to transforms that leave the viewpoint unchanged: colour, translation and
//! cutout. Every transform is a composition of differentiable candle ops, so S's gradient in
//! its own step flows through the augmentation of its images.
//!
//! Random values are drawn on the host, per image, from the step's stream; an image a
//! transform skips (probability `1 - p`) gets that transform's identity.

use candle_core::{Result, Tensor};
use rand::Rng;

use crate::config::AugmentConfig;

/// `images` (B, C, H, W) in [-1, 1], augmented by `config` (unchanged when it is off).
pub fn augment(rng: &mut impl Rng, images: &Tensor, config: &AugmentConfig) -> Result<Tensor> {
    if !config.enabled() {
        return Ok(images.clone());
    }
    let mut x = images.clone();
    if config.color {
        x = color(rng, &x, config.p)?;
    }
    if config.translation > 0.0 {
        x = translate(rng, &x, config.translation, config.p)?;
    }
    if config.cutout > 0.0 {
        x = cutout(rng, &x, config.cutout, config.p)?;
    }
    Ok(x)
}

/// Per-image factors `factor(r)`, `r ~ U[0, 1)`, for the images that a transform applies to,
/// `identity` for the others, as a (B, 1, 1, 1) tensor of `like`'s dtype.
fn per_image(
    rng: &mut impl Rng,
    like: &Tensor,
    p: f64,
    identity: f64,
    factor: impl Fn(f64) -> f64,
) -> Result<Tensor> {
    let b = like.dim(0)?;
    let values: Vec<f64> = (0..b)
        .map(|_| {
            let apply = rng.random::<f64>() < p;
            let r = factor(rng.random::<f64>());
            if apply {
                r
            } else {
                identity
            }
        })
        .collect();
    Tensor::from_vec(values, (b, 1, 1, 1), like.device())?.to_dtype(like.dtype())
}

/// DiffAugment's colour transforms, in its order: brightness `x + (r - 0.5)`, saturation
/// `(x - mean_c) * 2r + mean_c`, contrast `(x - mean) * (r + 0.5) + mean`, `r ~ U[0, 1)`.
pub fn color(rng: &mut impl Rng, x: &Tensor, p: f64) -> Result<Tensor> {
    let brightness = per_image(rng, x, p, 0.0, |r| r - 0.5)?;
    let x = x.broadcast_add(&brightness)?;
    let saturation = per_image(rng, &x, p, 1.0, |r| 2.0 * r)?;
    let mean_c = x.mean_keepdim(1)?;
    let x = x
        .broadcast_sub(&mean_c)?
        .broadcast_mul(&saturation)?
        .broadcast_add(&mean_c)?;
    let contrast = per_image(rng, &x, p, 1.0, |r| r + 0.5)?;
    let mean = x
        .flatten_from(1)?
        .mean_keepdim(1)?
        .unsqueeze(2)?
        .unsqueeze(3)?;
    x.broadcast_sub(&mean)?
        .broadcast_mul(&contrast)?
        .broadcast_add(&mean)
}

/// Moves each image by a whole number of pixels, up to `ratio` of its size each way; the
/// uncovered border is zero (mid-grey in [-1, 1]), as in DiffAugment.
pub fn translate(rng: &mut impl Rng, x: &Tensor, ratio: f64, p: f64) -> Result<Tensor> {
    let (b, _c, h, w) = x.dims4()?;
    let (ky, kx) = (
        (ratio * h as f64).round() as usize,
        (ratio * w as f64).round() as usize,
    );
    if ky == 0 && kx == 0 {
        return Ok(x.clone());
    }
    let padded = x.pad_with_zeros(2, ky, ky)?.pad_with_zeros(3, kx, kx)?;
    let moved = (0..b)
        .map(|i| {
            let apply = rng.random::<f64>() < p;
            let dy = rng.random_range(0..=2 * ky);
            let dx = rng.random_range(0..=2 * kx);
            let (dy, dx) = if apply { (dy, dx) } else { (ky, kx) };
            padded.narrow(0, i, 1)?.narrow(2, dy, h)?.narrow(3, dx, w)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&moved, 0)
}

/// Zeroes a square of side `ratio` of the image size (rounded) centred at a uniformly random
/// pixel, clipped at the border, as in DiffAugment.
pub fn cutout(rng: &mut impl Rng, x: &Tensor, ratio: f64, p: f64) -> Result<Tensor> {
    let (b, _c, h, w) = x.dims4()?;
    let (sh, sw) = (
        (ratio * h as f64).round() as usize,
        (ratio * w as f64).round() as usize,
    );
    let mut mask = vec![1f32; b * h * w];
    for i in 0..b {
        let apply = rng.random::<f64>() < p;
        // Centres over the whole image, as DiffAugment draws them (an odd side has one more).
        let cy = rng.random_range(0..h + 1 - sh % 2) as isize;
        let cx = rng.random_range(0..w + 1 - sw % 2) as isize;
        if !apply {
            continue;
        }
        let (y0, x0) = (cy - (sh / 2) as isize, cx - (sw / 2) as isize);
        for y in y0.max(0)..(y0 + sh as isize).min(h as isize) {
            for xx in x0.max(0)..(x0 + sw as isize).min(w as isize) {
                mask[(i * h + y as usize) * w + xx as usize] = 0.0;
            }
        }
    }
    let mask = Tensor::from_vec(mask, (b, 1, h, w), x.device())?.to_dtype(x.dtype())?;
    x.broadcast_mul(&mask)
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Var};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn ramp(b: usize, c: usize, h: usize, w: usize) -> Tensor {
        let values: Vec<f64> = (0..b * c * h * w).map(|i| 1.0 + i as f64).collect();
        Tensor::from_vec(values, (b, c, h, w), &Device::Cpu).unwrap()
    }

    fn values(x: &Tensor) -> Vec<Vec<Vec<f64>>> {
        x.squeeze(1).unwrap().to_vec3().unwrap()
    }

    #[test]
    fn translation_moves_whole_pixels_and_fills_with_zeros() {
        let (b, h, w) = (24, 8, 8);
        let x = ramp(b, 1, h, w);
        let src = values(&x);
        let moved = values(&translate(&mut ChaCha8Rng::seed_from_u64(1), &x, 0.25, 1.0).unwrap());
        let mut offsets = std::collections::BTreeSet::new();
        for i in 0..b {
            let at = |y: isize, x: isize| match (0..h as isize).contains(&y)
                && (0..w as isize).contains(&x)
            {
                true => src[i][y as usize][x as usize],
                false => 0.0,
            };
            let found = (-2..=2isize)
                .flat_map(|dy| (-2..=2isize).map(move |dx| (dy, dx)))
                .find(|&(dy, dx)| {
                    (0..h).all(|y| {
                        (0..w).all(|x| moved[i][y][x] == at(y as isize + dy, x as isize + dx))
                    })
                });
            offsets.insert(found.expect("each image is its source moved by at most 2 pixels"));
        }
        assert!(offsets.len() > 8, "offsets vary: {offsets:?}");
    }

    #[test]
    fn cutout_blanks_one_square_at_most_of_its_side() {
        let (b, h, w) = (32, 8, 8);
        let x = Tensor::ones((b, 3, h, w), DType::F64, &Device::Cpu).unwrap();
        let out = cutout(&mut ChaCha8Rng::seed_from_u64(2), &x, 0.5, 1.0).unwrap();
        let out: Vec<Vec<Vec<Vec<f64>>>> = (0..b)
            .map(|i| out.get(i).unwrap().to_vec3().unwrap())
            .collect();
        let mut full = 0;
        for img in &out {
            let zeros: Vec<(usize, usize)> = (0..h)
                .flat_map(|y| (0..w).map(move |x| (y, x)))
                .filter(|&(y, x)| img[0][y][x] == 0.0)
                .collect();
            // The same pixels in every channel.
            for c in 1..3 {
                assert!(
                    (0..h).all(|y| (0..w).all(|x| (img[c][y][x] == 0.0) == (img[0][y][x] == 0.0)))
                );
            }
            let (ys, xs): (Vec<usize>, Vec<usize>) = zeros.iter().copied().unzip();
            if let (Some(y0), Some(y1), Some(x0), Some(x1)) = (
                ys.iter().min(),
                ys.iter().max(),
                xs.iter().min(),
                xs.iter().max(),
            ) {
                assert!(y1 - y0 < 4 && x1 - x0 < 4, "within a 4x4 square");
                assert_eq!(zeros.len(), (y1 - y0 + 1) * (x1 - x0 + 1), "a rectangle");
            }
            full += (zeros.len() == 16) as usize;
        }
        assert!(
            full > 0 && full < b,
            "{full} of {b} squares lie wholly inside"
        );
    }

    #[test]
    fn probability_zero_is_the_identity_and_one_changes_every_image() {
        let x = ramp(6, 3, 8, 8);
        let off = AugmentConfig {
            p: 0.0,
            ..AugmentConfig::diffaugment()
        };
        let same = augment(&mut ChaCha8Rng::seed_from_u64(3), &x, &off).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert_eq!(flat(&same), flat(&x));
        for p in [0.0, 1.0] {
            let cfg = AugmentConfig {
                p,
                translation: 0.0,
                cutout: 0.0,
                ..AugmentConfig::diffaugment()
            };
            let out = color(&mut ChaCha8Rng::seed_from_u64(4), &x, cfg.p).unwrap();
            for i in 0..6 {
                let (a, b) = (flat(&x.get(i).unwrap()), flat(&out.get(i).unwrap()));
                assert_eq!(a == b, p == 0.0, "image {i} at p = {p}");
            }
        }
    }

    #[test]
    fn gradients_flow_through_every_transform() {
        // Given its random draws the augmentation is affine in the image, so autograd's
        // directional derivative must match a central difference of the same draws.
        let x = ramp(4, 3, 8, 8).affine(0.01, -1.0).unwrap();
        let u = ramp(4, 3, 8, 8).affine(0.37, 0.0).unwrap().sin().unwrap();
        let cfg = AugmentConfig::diffaugment();
        let f = |x: &Tensor| {
            let y = augment(&mut ChaCha8Rng::seed_from_u64(5), x, &cfg).unwrap();
            (y.sqr().unwrap() * &u).unwrap().sum_all().unwrap()
        };
        let xv = Var::from_tensor(&x).unwrap();
        let grads = f(xv.as_tensor()).backward().unwrap();
        let g = grads
            .get(xv.as_tensor())
            .expect("a gradient reaches the input");
        let dir = u.cos().unwrap();
        let analytic: f64 = (g * &dir).unwrap().sum_all().unwrap().to_scalar().unwrap();
        let h = 1e-5;
        let at = |s: f64| -> f64 { f(&(&x + (&dir * s).unwrap()).unwrap()).to_scalar().unwrap() };
        let fd = (at(h) - at(-h)) / (2.0 * h);
        assert!(analytic.abs() > 1e-3, "{analytic}");
        assert!(
            (fd - analytic).abs() < 1e-6 * (1.0 + fd.abs()),
            "{fd} vs {analytic}"
        );
    }
}
