//! Measures what `L_imc`'s feature extractor gives V to learn from: how `1 - cos(Phi(I),
//! Phi(I'))` grows as a "reconstruction" I' moves away from I. A misplaced object (a pose
//! error) is modelled by shifting the image; a wrong appearance by a colour change.
//!
//! ```text
//! cargo run --release -p ssv-train --example perceptual_check -- [IMAGE_DIR] [--vgg FILE]
//! ```
//!
//! Without IMAGE_DIR it draws discs of random colour, size and place on a dark ground. The
//! table prints the mean distance per shift for raw pixels, the default random conv network,
//! and optionally a torchvision VGG16/AlexNet file, each normalised by its own distance at the
//! largest shift, so the curves' shapes compare: a curve that saturates early gives no
//! gradient for larger pose errors, and one that grows steadily keeps pulling.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssv_train::config::PerceptualConfig;
use ssv_train::data::{ImageFolder, Loader};
use ssv_train::losses;
use ssv_train::perceptual::{self, Perceptual};

const RES: usize = 64;
const SHIFTS: [usize; 7] = [0, 1, 2, 4, 8, 16, 24];

struct Pixels;

impl Perceptual for Pixels {
    fn features(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        Ok(images.clone())
    }
    fn describe(&self) -> String {
        "raw pixels".into()
    }
}

fn discs(n: usize) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut v = Vec::with_capacity(n * 3 * RES * RES);
    for _ in 0..n {
        let (cx, cy) = (rng.random_range(20.0..44.0), rng.random_range(20.0..44.0));
        let r: f64 = rng.random_range(8.0..18.0);
        let colour: [f32; 3] = [
            rng.random_range(-0.2..1.0),
            rng.random_range(-0.2..1.0),
            rng.random_range(-0.2..1.0),
        ];
        for c in colour {
            for y in 0..RES {
                for x in 0..RES {
                    let d = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                    v.push(if d < r * r { c } else { -0.8 });
                }
            }
        }
    }
    Ok(Tensor::from_vec(v, (n, 3, RES, RES), &Device::Cpu)?)
}

/// Shifts right by `s` pixels, filling with each row's first pixel (the background).
fn shift(images: &Tensor, s: usize) -> Result<Tensor> {
    if s == 0 {
        return Ok(images.clone());
    }
    let w = images.dim(3)?;
    let edge = images.narrow(3, 0, 1)?.repeat((1, 1, 1, s))?;
    Ok(Tensor::cat(&[&edge, &images.narrow(3, 0, w - s)?], 3)?)
}

/// `L_imc` itself: `mean(1 - cos(Phi(a), Phi(b)))`.
fn imc(phi: &dyn Perceptual, a: &Tensor, b: &Tensor) -> Result<f64> {
    Ok(losses::l_imc(phi, a, b)?.to_scalar::<f32>()? as f64)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let vgg = args
        .iter()
        .position(|a| a == "--vgg")
        .map(|i| PathBuf::from(&args[i + 1]));
    let dir = args
        .iter()
        .find(|a| !a.starts_with("--") && Some(PathBuf::from(a)) != vgg);
    let images = match dir {
        Some(dir) => {
            let folder = Arc::new(ImageFolder::open(dir.as_ref(), RES as u32)?);
            let n = folder.len().min(32);
            Loader::new(folder, n, 0, 0, 1)
                .next_batch()?
                .tensors(&Device::Cpu)?
                .0
        }
        None => discs(32)?,
    };
    let mut nets: Vec<Box<dyn Perceptual>> = vec![
        Box::new(Pixels),
        perceptual::build(&PerceptualConfig::default(), &Device::Cpu)?,
    ];
    if let Some(path) = vgg {
        let cfg = PerceptualConfig::Torchvision {
            path,
            last_layer: None,
            input_size: 224,
        };
        nets.push(perceptual::build(&cfg, &Device::Cpu)?);
    }
    println!(
        "{} images at {RES} px; 1 - cos, relative to the largest shift",
        images.dim(0)?
    );
    print!("{:<44}", "shift (px)");
    for s in SHIFTS {
        print!("{s:>7}");
    }
    println!(
        "{:>8} {:>8} {:>8} {:>8} {:>8}",
        "colour", "blur", "noise", "s4/nois", "ms/img"
    );
    // Nuisances a reconstruction may differ by without a pose error: another colour, lost
    // fine detail (what a small S renders), pixel noise.
    let recoloured = images.affine(0.6, 0.2)?;
    let blurred = ssv_core::layers::bilinear::upsample2x(
        &ssv_core::layers::bilinear::downsample2x(&images)?,
    )?;
    let noisy = (&images + Tensor::randn(0f32, 0.2, images.shape(), &Device::Cpu)?)?;
    for phi in &nets {
        let t0 = std::time::Instant::now();
        let d: Vec<f64> = SHIFTS
            .iter()
            .map(|&s| imc(phi.as_ref(), &images, &shift(&images, s)?))
            .collect::<Result<_>>()?;
        let ms =
            t0.elapsed().as_secs_f64() * 1e3 / (2.0 * SHIFTS.len() as f64 * images.dim(0)? as f64);
        let top = d.last().copied().unwrap_or(1.0).max(1e-12);
        print!("{:<44}", phi.describe());
        for x in &d {
            print!("{:>7.3}", x / top);
        }
        let noise = imc(phi.as_ref(), &images, &noisy)?;
        println!(
            "{:>8.3} {:>8.3} {:>8.3} {:>8.2} {:>8.3}   (largest-shift distance {top:.4})",
            imc(phi.as_ref(), &images, &recoloured)? / top,
            imc(phi.as_ref(), &images, &blurred)? / top,
            noise / top,
            d[3] / noise,
            ms
        );
    }
    Ok(())
}
