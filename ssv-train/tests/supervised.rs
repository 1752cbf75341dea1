//! The supervised upper bound learns from labels: on images that encode their viewpoint in a
//! mirror-consistent way, V's viewpoint loss falls and its predictions follow the labels.

use std::path::PathBuf;

use candle_core::Device;
use image::{Rgb, RgbImage};
use ssv_core::{Checkpoint, ModelConfig, Viewpoint};
use ssv_train::supervised::{self, Budget, LabeledImages, SupervisedConfig};

/// Red ramps left-right with slope sin(a), blue with sin(t), green is sin(e) everywhere: a
/// mirrored image is then exactly the image of (-a, e, -t), as for a real symmetric object.
fn encode(v: &Viewpoint, size: u32) -> RgbImage {
    let (sa, se, st) = (v.azimuth.sin(), v.elevation.sin(), v.tilt.sin());
    RgbImage::from_fn(size, size, |x, _| {
        let u = (x as f64 + 0.5) / size as f64 * 2.0 - 1.0;
        let px = |value: f64| (127.5 + 120.0 * value).round().clamp(0.0, 255.0) as u8;
        Rgb([px(sa * u), px(se), px(st * u)])
    })
}

fn collection(dir: &std::path::Path, n: usize) -> Vec<(PathBuf, Viewpoint)> {
    (0..n)
        .map(|i| {
            let f = |k: usize| ((i * 7919 + k * 104729) % 1000) as f64 / 1000.0 * 2.0 - 1.0;
            let v = Viewpoint::from_deg(70.0 * f(1), 35.0 * f(2), 25.0 * f(3));
            let path = dir.join(format!("{i:03}.png"));
            encode(&v, 32).save(&path).unwrap();
            (path, v)
        })
        .collect()
}

#[test]
fn supervised_v_learns_viewpoints_from_labels() {
    let dir = tempfile::tempdir().unwrap();
    let samples = collection(dir.path(), 64);
    let model = ModelConfig::preset("tiny").unwrap();
    let data = LabeledImages::decode(&samples, model.v.resolution as u32).unwrap();
    assert_eq!(data.len(), 64);
    let mut losses = Vec::new();
    let out = dir.path().join("run");
    let config = SupervisedConfig {
        batch_size: 16,
        seed: 3,
        budget: Budget {
            steps: Some(300),
            minutes: None,
        },
        ..SupervisedConfig::default()
    };
    let summary = supervised::train(&model, &config, &data, &out, &Device::Cpu, |_, l| {
        losses.push(l)
    })
    .unwrap();
    assert_eq!(summary.steps, 300);
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let (first, last) = (mean(&losses[..20]), mean(&losses[280..]));
    assert!(last < 0.5 * first, "loss {first:.3} -> {last:.3}");

    // The written model predicts the labels' azimuths far better than their mean does.
    let ckpt = Checkpoint::load(&summary.model, &Device::Cpu).unwrap();
    let v = ckpt.viewpoint_net().unwrap();
    let mut err = 0.0;
    let mut spread = 0.0;
    for (path, truth) in &samples[..16] {
        let image = ssv_infer::preprocess::load_image(path).unwrap();
        let image = ssv_infer::preprocess::prepare(&image, 32).unwrap();
        let mut chw = vec![0f32; 3 * 32 * 32];
        ssv_train::data::rgb_to_chw(&image, &mut chw);
        let x = candle_core::Tensor::from_vec(chw, (1, 3, 32, 32), &Device::Cpu).unwrap();
        let predicted = v.predict(&x).unwrap().heads.decode().unwrap()[0];
        err += (predicted.azimuth_deg() - truth.azimuth_deg()).abs();
        spread += truth.azimuth_deg().abs();
    }
    assert!(
        err < 0.5 * spread,
        "azimuth error {err:.1} vs spread {spread:.1}"
    );
    assert!(
        std::fs::read_to_string(out.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count()
            == 300
    );
}

#[test]
fn an_unreadable_labeled_image_is_skipped_and_none_readable_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut samples = collection(dir.path(), 3);
    let bad = dir.path().join("bad.png");
    std::fs::write(&bad, b"not a png").unwrap();
    samples.push((bad.clone(), Viewpoint::from_deg(0.0, 0.0, 0.0)));
    assert_eq!(LabeledImages::decode(&samples, 32).unwrap().len(), 3);
    let err = LabeledImages::decode(&samples[3..], 32)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("could be decoded"), "{err}");
}
