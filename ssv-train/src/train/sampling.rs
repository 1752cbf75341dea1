//! Random draws of a training step: synthetic viewpoints and style codes.
//!
//! Every draw comes from a ChaCha8 stream chosen by `(seed, step, purpose)`, never from a
//! generator threaded through the run, so the RNG state of a run is just its seed and step:
//! a resumed run draws exactly what an uninterrupted one would have.

use candle_core::{Device, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssv_core::viewpoint::ViewpointTargets;
use ssv_core::Viewpoint;

use crate::config::ViewpointRange;

/// What a stream is used for; each purpose of each step gets its own stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    VStep = 0,
    SStep = 1,
    Init = 2,
    Visuals = 3,
}

/// The generator of one purpose at one step.
pub fn rng(seed: u64, step: u64, purpose: Purpose) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step.wrapping_mul(4).wrapping_add(purpose as u64));
    rng
}

/// The generator of the augmentations of one purpose at one step: a stream apart from
/// [`rng`]'s, so that switching augmentation on or off leaves every other draw of the step
/// unchanged.
pub fn augment_rng(seed: u64, step: u64, purpose: Purpose) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(b"augment!");
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(step.wrapping_mul(4).wrapping_add(purpose as u64));
    rng
}

/// `n` viewpoints uniform in `range`.
pub fn viewpoints(rng: &mut impl Rng, n: usize, range: &ViewpointRange) -> Vec<Viewpoint> {
    let mut draw = |[lo, hi]: [f64; 2]| {
        if lo == hi {
            lo
        } else {
            rng.random_range(lo..=hi)
        }
    };
    (0..n)
        .map(|_| Viewpoint::new(draw(range.azimuth), draw(range.elevation), draw(range.tilt)))
        .collect()
}

/// (n, dim) style codes, each entry uniform in [-1, 1] (docs/method.md, "Networks").
pub fn styles(rng: &mut impl Rng, n: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let values: Vec<f32> = (0..n * dim)
        .map(|_| rng.random_range(-1.0f32..=1.0))
        .collect();
    Tensor::from_vec(values, (n, dim), device)
}

/// (n,) uniform in [0, 1].
pub fn uniform(rng: &mut impl Rng, n: usize, device: &Device) -> Result<Tensor> {
    let values: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    Tensor::from_vec(values, n, device)
}

/// `images` (B, C, H, W), each moved by a random whole number of pixels, up to `max_shift` of
/// the width (and height) each way, the edge pixels repeated into the uncovered border: the
/// crop jitter of a real collection, which a synthesis network's centred output lacks.
pub fn shift(rng: &mut impl Rng, images: &Tensor, max_shift: f64) -> Result<Tensor> {
    let (b, _c, h, w) = images.dims4()?;
    Shifts::draw(rng, b, max_shift, (h, w)).apply(images)
}

/// The random moves of [`shift`], drawn apart from the images they move: a batch split over
/// threads draws them once for the whole batch, then moves each part's rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Shifts {
    /// The border repeated on each side, in pixels (0: no move).
    border: usize,
    /// `(dy, dx)` per image, each in `0..=2 * border`.
    moves: Vec<(usize, usize)>,
}

impl Shifts {
    /// `n` moves for (h, w) images, drawn as [`shift`] draws them (none when they round to 0).
    pub fn draw(rng: &mut impl Rng, n: usize, max_shift: f64, (h, w): (usize, usize)) -> Self {
        let border = (max_shift * w.max(h) as f64).round() as usize;
        let moves = match border {
            0 => Vec::new(),
            k => (0..n)
                .map(|_| (rng.random_range(0..=2 * k), rng.random_range(0..=2 * k)))
                .collect(),
        };
        Self { border, moves }
    }

    /// The moves of rows `start..start + len`.
    pub fn narrow(&self, start: usize, len: usize) -> Self {
        Self {
            border: self.border,
            moves: match self.border {
                0 => Vec::new(),
                _ => self.moves[start..start + len].to_vec(),
            },
        }
    }

    /// `images` (B, C, H, W), image `i` moved by move `i`.
    pub fn apply(&self, images: &Tensor) -> Result<Tensor> {
        let k = self.border;
        if k == 0 {
            return Ok(images.clone());
        }
        let (b, _c, h, w) = images.dims4()?;
        if b != self.moves.len() {
            candle_core::bail!("{} shifts for {b} images", self.moves.len());
        }
        let padded = images.pad_with_same(2, k, k)?.pad_with_same(3, k, k)?;
        let moved = self
            .moves
            .iter()
            .enumerate()
            .map(|(i, &(dy, dx))| padded.narrow(0, i, 1)?.narrow(2, dy, h)?.narrow(3, dx, w))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&moved, 0)
    }
}

/// (n, 3, 3) rotation matrices of host viewpoints.
pub fn rotations(viewpoints: &[Viewpoint], device: &Device) -> Result<Tensor> {
    let angles: Vec<f32> = viewpoints
        .iter()
        .flat_map(|v| v.as_array().map(|x| x as f32))
        .collect();
    let angles = Tensor::from_vec(angles, (viewpoints.len(), 3), device)?;
    ssv_core::rotation::rotation_matrices(&angles)
}

/// Synthetic inputs of S: viewpoints, their rotations and targets, and style codes.
#[derive(Debug, Clone)]
pub struct Synthetic {
    pub viewpoints: Vec<Viewpoint>,
    pub rotations: Tensor,
    pub targets: ViewpointTargets,
    pub styles: Tensor,
}

impl Synthetic {
    pub fn new(viewpoints: Vec<Viewpoint>, styles: Tensor) -> Result<Self> {
        let device = styles.device().clone();
        Ok(Self {
            rotations: rotations(&viewpoints, &device)?,
            targets: ViewpointTargets::new(&viewpoints, &device)?,
            viewpoints,
            styles,
        })
    }

    /// `n` independent draws.
    pub fn draw(
        rng: &mut impl Rng,
        n: usize,
        style_dim: usize,
        range: &ViewpointRange,
        device: &Device,
    ) -> Result<Self> {
        let viewpoints = viewpoints(rng, n, range);
        Self::new(viewpoints, styles(rng, n, style_dim, device)?)
    }

    /// The draws `rows`, in that order (rotations and targets recomputed from their
    /// viewpoints, so they equal the full draw's rows).
    pub fn select(&self, rows: &[usize]) -> Result<Self> {
        let index: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
        let index = Tensor::from_vec(index, rows.len(), self.styles.device())?;
        Self::new(
            rows.iter().map(|&r| self.viewpoints[r]).collect(),
            self.styles.index_select(&index, 0)?,
        )
    }

    /// The same styles seen from the mirrored viewpoints `(-a, e, -t)`.
    pub fn mirrored_views(&self) -> Result<Self> {
        Self::new(
            self.viewpoints.iter().map(Viewpoint::flip).collect(),
            self.styles.clone(),
        )
    }
}

/// The triple batch of `L_sv,pair`: `(z0, v0), (z0, v1), (z1, v0)`, `group` samples each, in
/// that order (so the first `group` rows are the plain draw `(z0, v0)`).
pub fn pair_batch(
    rng: &mut impl Rng,
    group: usize,
    style_dim: usize,
    range: &ViewpointRange,
    device: &Device,
) -> Result<Synthetic> {
    let v0 = viewpoints(rng, group, range);
    let v1 = viewpoints(rng, group, range);
    let z0 = styles(rng, group, style_dim, device)?;
    let z1 = styles(rng, group, style_dim, device)?;
    let views = [v0.clone(), v1, v0].concat();
    Synthetic::new(views, Tensor::cat(&[&z0, &z0, &z1], 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_depend_on_seed_step_and_purpose_only() {
        let draw = |seed, step, purpose| {
            viewpoints(&mut rng(seed, step, purpose), 3, &ViewpointRange::default())
        };
        assert_eq!(draw(1, 5, Purpose::VStep), draw(1, 5, Purpose::VStep));
        assert_ne!(draw(1, 5, Purpose::VStep), draw(1, 6, Purpose::VStep));
        assert_ne!(draw(1, 5, Purpose::VStep), draw(1, 5, Purpose::SStep));
        assert_ne!(draw(1, 5, Purpose::VStep), draw(2, 5, Purpose::VStep));
    }

    #[test]
    fn draws_stay_in_their_ranges() {
        let range = ViewpointRange {
            azimuth: [-0.5, 0.25],
            elevation: [0.1, 0.1],
            tilt: [-0.2, 0.3],
        };
        let mut r = rng(0, 0, Purpose::VStep);
        for v in viewpoints(&mut r, 500, &range) {
            assert!((-0.5..=0.25).contains(&v.azimuth));
            assert_eq!(v.elevation, 0.1);
            assert!((-0.2..=0.3).contains(&v.tilt));
        }
        let z = styles(&mut r, 100, 8, &Device::Cpu).unwrap();
        let z: Vec<f32> = z.flatten_all().unwrap().to_vec1().unwrap();
        assert!(z.iter().all(|x| (-1.0..=1.0).contains(x)));
        // Uniform on [-1, 1]: mean 0, variance 1/3 (800 draws: 5-sigma bands).
        let mean = z.iter().sum::<f32>() / z.len() as f32;
        let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / z.len() as f32;
        assert!(
            mean.abs() < 0.1 && (var - 1.0 / 3.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn pair_batch_varies_one_factor_at_a_time() {
        let mut r = rng(3, 1, Purpose::SStep);
        let b = pair_batch(&mut r, 4, 6, &ViewpointRange::default(), &Device::Cpu).unwrap();
        let z: Vec<Vec<f32>> = b.styles.to_vec2().unwrap();
        let v = &b.viewpoints;
        for i in 0..4 {
            assert_eq!(z[i], z[4 + i], "(z0, v1) keeps z0");
            assert_ne!(z[i], z[8 + i], "(z1, v0) changes the style");
            assert_eq!(v[i], v[8 + i], "(z1, v0) keeps v0");
            assert_ne!(v[i], v[4 + i], "(z0, v1) changes the viewpoint");
        }
        assert_eq!(b.rotations.dims(), &[12, 3, 3]);
    }

    #[test]
    fn shifting_moves_whole_pixels_and_repeats_the_edge() {
        let dev = Device::Cpu;
        let (b, h, w) = (16, 6, 8);
        let values: Vec<f32> = (0..b * h * w).map(|i| i as f32).collect();
        let images = Tensor::from_vec(values.clone(), (b, 1, h, w), &dev).unwrap();
        // 0.25 of the width of 8: up to 2 pixels each way.
        let moved = shift(&mut rng(2, 0, Purpose::VStep), &images, 0.25).unwrap();
        let moved: Vec<Vec<Vec<f32>>> = moved.squeeze(1).unwrap().to_vec3().unwrap();
        let mut offsets = std::collections::BTreeSet::new();
        for (i, img) in moved.iter().enumerate() {
            let src = |y: isize, x: isize| {
                let (y, x) = (
                    y.clamp(0, h as isize - 1) as usize,
                    x.clamp(0, w as isize - 1) as usize,
                );
                values[(i * h + y) * w + x]
            };
            let found = (-2..=2isize)
                .flat_map(|dy| (-2..=2isize).map(move |dx| (dy, dx)))
                .find(|&(dy, dx)| {
                    (0..h)
                        .all(|y| (0..w).all(|x| img[y][x] == src(y as isize + dy, x as isize + dx)))
                });
            offsets.insert(found.expect("each image is its source moved by at most 2 pixels"));
        }
        assert!(offsets.len() > 4, "offsets vary: {offsets:?}");
        let still = shift(&mut rng(2, 0, Purpose::VStep), &images, 0.0).unwrap();
        assert_eq!(
            still.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            values
        );
    }
}
