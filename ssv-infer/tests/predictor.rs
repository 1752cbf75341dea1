//! The predictor library on a tiny random-weight V: angle decoding against an f64 reference
//! of docs/method.md, "Viewpoint representation and loss", batch invariance and order, calibration,
//! preprocessing, loading errors, and the many-files pipeline.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use image::{DynamicImage, Rgb, RgbImage, Rgba, RgbaImage};
use ssv_core::calibration::{CalibrationMap, LinearMap};
use ssv_core::{Calibration, ModelConfig};
use ssv_infer::cli::bench::random_checkpoint;
use ssv_infer::inputs::Input;
use ssv_infer::predictor::AngleOutputs;
use ssv_infer::{pipeline, InferError, Prediction, Predictor};

fn tiny() -> Predictor {
    Predictor::from_checkpoint(random_checkpoint(&ModelConfig::tiny(), &Device::Cpu).unwrap())
        .unwrap()
}

/// Deterministic noise images of any size.
fn noise(w: u32, h: u32, seed: u32) -> RgbImage {
    let mut state = seed.wrapping_mul(2654435761).wrapping_add(12345);
    RgbImage::from_fn(w, h, |_, _| {
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 24) as u8
        };
        Rgb([next(), next(), next()])
    })
}

/// The decoding of docs/method.md, "Viewpoint representation and loss", in f64: |cos| = sqrt(p0),
/// |sin| = sqrt(p1), signs from the arg-max class.
fn reference_angle(head: &AngleOutputs) -> f64 {
    let p = head.log_ccss.map(|l| f64::from(l).exp());
    let class = (0..4)
        .max_by(|&a, &b| head.sign_logits[a].total_cmp(&head.sign_logits[b]))
        .unwrap();
    let cos = p[0].sqrt() * if class >= 2 { -1.0 } else { 1.0 };
    let sin = p[1].sqrt() * if class % 2 == 1 { -1.0 } else { 1.0 };
    sin.atan2(cos)
}

fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn raw_angles_decode_the_head_outputs() {
    let predictor = tiny();
    let images: Vec<DynamicImage> = (0..6)
        .map(|i| DynamicImage::ImageRgb8(noise(32, 32, i)))
        .collect();
    let predictions = predictor.predict_batch(&images).unwrap();
    assert_eq!(predictions.len(), 6);
    let mut classes = std::collections::HashSet::new();
    for p in &predictions {
        let h = &p.head;
        assert_eq!(h.style.len(), 16);
        for (angle, head) in [
            (p.raw.azimuth, &h.azimuth),
            (p.raw.elevation, &h.elevation),
            (p.raw.tilt, &h.tilt),
        ] {
            // log-softmax: the probabilities sum to one
            let total: f64 = head.log_ccss.iter().map(|l| f64::from(*l).exp()).sum();
            assert_close(total, 1.0, 1e-5, "sum of p");
            assert_close(angle, reference_angle(head), 1e-5, "angle");
            classes.insert(
                head.sign_logits
                    .iter()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>(),
            );
        }
        assert!(p.calibrated.is_none());
        assert_eq!(p.viewpoint(), p.raw);
    }
    // the outputs depend on the image
    assert!(classes.len() > 6, "V's outputs do not vary across images");
}

#[test]
fn a_batch_predicts_each_image_as_alone_and_in_order() {
    let predictor = tiny();
    let images: Vec<DynamicImage> = (0..5)
        .map(|i| DynamicImage::ImageRgb8(noise(20 + 7 * i, 40, i)))
        .collect();
    let together = predictor.predict_batch(&images).unwrap();
    for (image, batched) in images.iter().zip(&together) {
        let alone = predictor.predict(image).unwrap();
        for (a, b) in alone.raw.to_deg().iter().zip(batched.raw.to_deg()) {
            assert_close(*a, b, 1e-3, "degrees");
        }
        for (a, b) in alone.head.style.iter().zip(&batched.head.style) {
            assert_close(f64::from(*a), f64::from(*b), 1e-4, "style");
        }
    }
    assert!(predictor.predict_batch(&[]).unwrap().is_empty());
}

#[test]
fn an_image_at_model_size_is_fed_as_x_over_127_5_minus_1() {
    let predictor = tiny();
    let image = noise(32, 32, 7);
    // naive reference tensor, built pixel by pixel in f64
    let mut data = vec![0f32; 3 * 32 * 32];
    for (x, y, p) in image.enumerate_pixels() {
        for c in 0..3 {
            data[(c * 32 + y as usize) * 32 + x as usize] = (f64::from(p[c]) / 127.5 - 1.0) as f32;
        }
    }
    let tensor = Tensor::from_vec(data, (1, 3, 32, 32), &Device::Cpu).unwrap();
    let expected = predictor.predict_tensor(&tensor).unwrap().remove(0);
    let got = predictor.predict(&DynamicImage::ImageRgb8(image)).unwrap();
    assert_eq!(got, expected);
}

#[test]
fn preprocessing_crops_the_centre_and_composites_alpha_over_black() {
    let predictor = tiny();
    // a 64 x 40 RGBA image whose left and right 12 columns are garbage and whose centre
    // square is a 2x upscale of a 32 px image, half transparent
    let centre = noise(32, 32, 3);
    let wide = RgbaImage::from_fn(64, 40, |x, y| {
        if !(12..52).contains(&x) {
            return Rgba([255, 0, 255, 255]);
        }
        let p = centre.get_pixel(((x - 12) * 32 / 40).min(31), (y * 32 / 40).min(31));
        Rgba([p[0], p[1], p[2], 128])
    });
    let image = DynamicImage::ImageRgba8(wide.clone());
    let prepared = predictor.prepare(&image).unwrap();
    assert_eq!(prepared.dimensions(), (32, 32));
    // no magenta from outside the square, and half brightness at most
    assert!(prepared.pixels().all(|p| p.0.iter().all(|&c| c <= 129)));
    let via_prepared = predictor.predict_prepared(&[prepared]).unwrap().remove(0);
    assert_eq!(predictor.predict(&image).unwrap(), via_prepared);
    let err = predictor.predict_prepared(&[noise(16, 16, 0)]).unwrap_err();
    assert!(err.to_string().contains("32x32"), "{err}");
}

#[test]
fn the_checkpoint_calibration_is_applied() {
    let mut ckpt = random_checkpoint(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    let plain = Predictor::from_checkpoint(ckpt.clone()).unwrap();
    ckpt.calibration = Some(Calibration {
        map: CalibrationMap::Linear {
            azimuth: LinearMap {
                slope: 2.0,
                intercept_deg: 10.0,
            },
            elevation: LinearMap::IDENTITY,
            tilt: LinearMap {
                slope: -1.0,
                intercept_deg: 0.5,
            },
        },
        images: vec![],
    });
    let calibrated = Predictor::from_checkpoint(ckpt).unwrap();
    assert!(calibrated.calibration().is_some() && plain.calibration().is_none());
    let image = DynamicImage::ImageRgb8(noise(32, 32, 11));
    let a = plain.predict(&image).unwrap();
    let b = calibrated.predict(&image).unwrap();
    assert_eq!(a.raw, b.raw);
    let [ra, re, rt] = b.raw.to_deg();
    let [ca, ce, ct] = b.viewpoint().to_deg();
    assert_eq!(b.viewpoint(), b.calibrated.unwrap());
    assert_close(ca, 2.0 * ra + 10.0, 1e-9, "azimuth");
    assert_close(ce, re, 1e-9, "elevation");
    assert_close(ct, -rt + 0.5, 1e-9, "tilt");
}

#[test]
fn loading_round_trips_and_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = random_checkpoint(&ModelConfig::tiny(), &Device::Cpu).unwrap();
    let path = dir.path().join("m.safetensors");
    ckpt.save(&path).unwrap();
    let loaded = Predictor::load(&path).unwrap();
    let direct = Predictor::from_checkpoint(ckpt).unwrap();
    let image = DynamicImage::ImageRgb8(noise(40, 32, 1));
    assert_eq!(
        loaded.predict(&image).unwrap(),
        direct.predict(&image).unwrap()
    );
    assert_eq!(loaded.resolution(), 32);

    let missing = dir.path().join("absent.safetensors");
    let err = Predictor::load(&missing).unwrap_err();
    assert!(
        matches!(err, InferError::Checkpoint(_)) && err.to_string().contains("absent.safetensors"),
        "{err}"
    );
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not tensors").unwrap();
    let err = Predictor::load(&garbage).unwrap_err().to_string();
    assert!(
        err.contains("garbage.safetensors") && err.contains("not a valid safetensors"),
        "{err}"
    );
}

#[test]
fn the_pipeline_keeps_input_order_and_reports_each_failure_in_place() {
    let predictor = tiny();
    let dir = tempfile::tempdir().unwrap();
    let mut inputs = Vec::new();
    let mut expected: Vec<Option<Prediction>> = Vec::new();
    for i in 0..7u32 {
        let path: PathBuf = dir.path().join(format!("{i}.png"));
        if i % 3 == 1 {
            std::fs::write(&path, b"broken").unwrap();
            expected.push(None);
        } else {
            let image = DynamicImage::ImageRgb8(noise(32 + i, 30, i));
            image.save(&path).unwrap();
            expected.push(Some(predictor.predict(&image).unwrap()));
        }
        inputs.push(Input {
            relative: path.file_name().unwrap().into(),
            path,
        });
    }
    let batches: Vec<Vec<pipeline::Outcome>> =
        pipeline::predict_files(&predictor, &inputs, 3, true).collect();
    assert_eq!(batches.iter().map(Vec::len).collect::<Vec<_>>(), [3, 3, 1]);
    for (i, (outcome, expected)) in batches.into_iter().flatten().zip(&expected).enumerate() {
        match (outcome, expected) {
            (Ok(got), Some(want)) => {
                assert_eq!(got.image.unwrap().width(), 32 + i as u32);
                for (a, b) in got.prediction.raw.to_deg().iter().zip(want.raw.to_deg()) {
                    assert_close(*a, b, 1e-3, "degrees");
                }
            }
            (Err(e), None) => assert!(
                e.to_string().contains(&format!("{i}.png: not an image")),
                "{e}"
            ),
            (got, want) => panic!("input {i}: got {got:?}, expected {want:?}"),
        }
    }
}

#[test]
fn a_raw_rgb_buffer_predicts_as_its_image_and_a_wrong_length_is_refused() {
    let predictor = tiny();
    let image = noise(48, 36, 9);
    let from_buffer = predictor
        .predict_rgb8(image.as_raw(), image.width(), image.height())
        .unwrap();
    assert_eq!(
        from_buffer,
        predictor
            .predict(&DynamicImage::ImageRgb8(image.clone()))
            .unwrap()
    );
    for (w, h) in [(48, 37), (47, 36), (0, 36)] {
        let err = predictor.predict_rgb8(image.as_raw(), w, h).unwrap_err();
        assert!(matches!(err, InferError::Input(_)), "{w}x{h}: {err:?}");
        assert!(err.to_string().contains(&format!("{w}x{h}")), "{err}");
    }
}

#[test]
fn one_predictor_serves_several_threads_at_once() {
    fn send_and_sync<T: Send + Sync>(_: &T) {}
    let predictor = tiny();
    send_and_sync(&predictor);
    let images: Vec<DynamicImage> = (0..4)
        .map(|i| DynamicImage::ImageRgb8(noise(32, 32, 20 + i)))
        .collect();
    let alone: Vec<Prediction> = images
        .iter()
        .map(|i| predictor.predict(i).unwrap())
        .collect();
    let together: Vec<Prediction> = std::thread::scope(|s| {
        let handles: Vec<_> = images
            .iter()
            .map(|image| s.spawn(|| predictor.predict(image).unwrap()))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(alone, together);
}
