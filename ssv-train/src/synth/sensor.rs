//! What a camera does to an image after the optics: defocus blur, sensor noise and JPEG
//! compression, applied in that order to a finished render (domain B of the heads,
//! docs/synthetic-data.md).

use image::codecs::jpeg::JpegEncoder;
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensor {
    /// Gaussian blur's standard deviation, as a fraction of the image width (0: none), so that
    /// a collection looks the same at every `--size`.
    pub blur: f64,
    /// Standard deviation of additive Gaussian noise per channel, in [0, 1] intensity units.
    pub noise: f32,
    /// Seed of the noise's stream.
    pub noise_seed: u64,
    /// JPEG quality (1-100) of a compression round trip, if any.
    pub jpeg_quality: Option<u8>,
}

impl Sensor {
    /// A perfect camera: the render unchanged.
    pub const NONE: Sensor = Sensor {
        blur: 0.0,
        noise: 0.0,
        noise_seed: 0,
        jpeg_quality: None,
    };

    /// The same sensor without the effects that are not mirror-symmetric (noise and JPEG's
    /// block grid): blur alone commutes with a horizontal flip.
    pub fn symmetric(&self) -> Sensor {
        Sensor {
            blur: self.blur,
            ..Sensor::NONE
        }
    }

    pub fn apply(&self, image: RgbImage) -> RgbImage {
        let mut image = image;
        let sigma = self.blur * f64::from(image.width());
        if sigma > 0.0 {
            image = gaussian_blur(&image, sigma);
        }
        if self.noise > 0.0 {
            add_noise(&mut image, self.noise, self.noise_seed);
        }
        if let Some(quality) = self.jpeg_quality {
            image = jpeg_round_trip(&image, quality);
        }
        image
    }
}

/// A separable Gaussian blur, the kernel cut at 3 sigma and the edges clamped; the kernel is
/// symmetric, so the blur of a mirror image is the mirror image of the blur.
fn gaussian_blur(image: &RgbImage, sigma: f64) -> RgbImage {
    let radius = (3.0 * sigma).ceil() as i64;
    let weights: Vec<f32> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let total: f32 = weights.iter().sum();
    let weights: Vec<f32> = weights.iter().map(|w| w / total).collect();
    let (w, h) = (image.width() as i64, image.height() as i64);
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut out = vec![0.0f32; src.len()];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    // Sum the mirror-paired taps together, so that the result does not depend
                    // on the direction of summation.
                    let at = |k: i64| {
                        let (sx, sy) = if horizontal {
                            ((x + k).clamp(0, w - 1), y)
                        } else {
                            (x, (y + k).clamp(0, h - 1))
                        };
                        src[((sy * w + sx) * 3 + c) as usize]
                    };
                    let mut sum = weights[radius as usize] * at(0);
                    for k in 1..=radius {
                        sum += weights[(radius + k) as usize] * (at(-k) + at(k));
                    }
                    out[((y * w + x) * 3 + c) as usize] = sum;
                }
            }
        }
        out
    };
    let values: Vec<f32> = image.as_raw().iter().map(|&v| f32::from(v)).collect();
    let blurred = pass(&pass(&values, true), false);
    let bytes = blurred
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    RgbImage::from_raw(image.width(), image.height(), bytes)
        .expect("the blurred buffer has the image's size")
}

fn add_noise(image: &mut RgbImage, sd: f32, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, sd * 255.0).expect("a positive, finite sd");
    for v in image.iter_mut() {
        *v = (f32::from(*v) + normal.sample(&mut rng))
            .round()
            .clamp(0.0, 255.0) as u8;
    }
}

fn jpeg_round_trip(image: &RgbImage, quality: u8) -> RgbImage {
    let mut bytes = Vec::new();
    // Encoding an 8-bit RGB buffer of at most 65,535 pixels a side into memory, and decoding
    // what was just encoded, cannot fail; `write_collection` refuses larger sizes.
    JpegEncoder::new_with_quality(&mut bytes, quality.clamp(1, 100))
        .encode_image(image)
        .expect("an in-memory JPEG of an RGB image");
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .expect("the JPEG just encoded")
        .to_rgb8()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(size: u32) -> RgbImage {
        RgbImage::from_fn(size, size, |x, y| {
            if (x / 4 + y / 4) % 2 == 0 {
                image::Rgb([230, 40, 40])
            } else {
                image::Rgb([20, 20, 200])
            }
        })
    }

    #[test]
    fn no_effect_leaves_the_image_alone() {
        let img = checker(16);
        assert_eq!(Sensor::NONE.apply(img.clone()), img);
    }

    #[test]
    fn blur_keeps_flat_regions_and_the_mean_and_softens_edges() {
        let flat = RgbImage::from_pixel(12, 12, image::Rgb([100, 150, 200]));
        let sensor = Sensor {
            blur: 0.08,
            ..Sensor::NONE
        };
        assert_eq!(sensor.apply(flat.clone()), flat);
        // A step edge: with sigma 1.28 px, the pixels either side of it move towards the
        // middle, and the far ends stay put.
        let step = RgbImage::from_fn(16, 4, |x, _| {
            image::Rgb(if x < 8 { [0; 3] } else { [200; 3] })
        });
        let blurred = sensor.apply(step);
        let row: Vec<u8> = (0..16).map(|x| blurred.get_pixel(x, 1)[0]).collect();
        assert_eq!((row[0], row[15]), (0, 200));
        assert!(row[7] > 40 && row[7] < 100, "{row:?}");
        assert!(row[8] > 100 && row[8] < 160, "{row:?}");
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        // By hand: the weight of a tap at distance 1 for sigma 1 is exp(-1/2) / sum.
        let impulse = RgbImage::from_fn(9, 1, |x, _| image::Rgb([if x == 4 { 255 } else { 0 }; 3]));
        let one_px = Sensor {
            blur: 1.0 / 9.0,
            ..Sensor::NONE
        };
        let sum: f64 = (-3i32..=3).map(|k| (-(k * k) as f64 / 2.0).exp()).sum();
        let got = one_px.apply(impulse);
        for (x, want) in [(4, 1.0), (5, (-0.5f64).exp()), (6, (-2.0f64).exp())] {
            let want = (255.0 * want / sum).round() as u8;
            assert_eq!(got.get_pixel(x, 0)[0], want, "pixel {x}");
        }
    }

    #[test]
    fn blur_commutes_with_a_flip() {
        let img = RgbImage::from_fn(20, 20, |x, y| {
            image::Rgb([(x * 13 % 256) as u8, (y * 7) as u8, ((x * y) % 256) as u8])
        });
        let sensor = Sensor {
            blur: 0.05,
            ..Sensor::NONE
        };
        let flip = image::imageops::flip_horizontal;
        assert_eq!(sensor.apply(flip(&img)), flip(&sensor.apply(img)));
    }

    #[test]
    fn noise_has_its_sd_and_its_seed_decides_it() {
        let grey = RgbImage::from_pixel(64, 64, image::Rgb([128; 3]));
        let sensor = |seed| Sensor {
            noise: 0.04,
            noise_seed: seed,
            ..Sensor::NONE
        };
        let a = sensor(1).apply(grey.clone());
        assert_eq!(a, sensor(1).apply(grey.clone()));
        assert_ne!(a, sensor(2).apply(grey));
        let values: Vec<f64> = a.iter().map(|&v| f64::from(v) - 128.0).collect();
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 0.3, "mean {mean}");
        assert!((sd - 0.04 * 255.0).abs() < 0.5, "sd {sd}");
    }

    #[test]
    fn jpeg_loses_more_at_low_quality() {
        let img = checker(32);
        let error = |quality| {
            let out = Sensor {
                jpeg_quality: Some(quality),
                ..Sensor::NONE
            }
            .apply(img.clone());
            img.iter()
                .zip(out.iter())
                .map(|(a, b)| f64::from(a.abs_diff(*b)))
                .sum::<f64>()
                / img.len() as f64
        };
        let (low, high) = (error(10), error(95));
        assert!(high < low, "quality 95: {high}, 10: {low}");
        assert!(low > 2.0, "quality 10 changes the image: {low}");
    }
}
