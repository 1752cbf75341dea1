//! V and S built from presets: shapes, batch invariance, the released network's skipped block,
//! and checkpoint round trips (names, shapes, dtypes, errors).

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use ssv_core::checkpoint::{prefix, Checkpoint, CheckpointError, Origin};
use ssv_core::{ModelConfig, SynthesisNet, ViewpointNet};

mod common;

fn random_checkpoint(cfg: &ModelConfig, with_s: bool) -> Checkpoint {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    ViewpointNet::new(&cfg.v, vb.pp(prefix::V)).unwrap();
    if with_s {
        SynthesisNet::new(cfg.s.as_ref().unwrap(), vb.pp(prefix::S)).unwrap();
    }
    let tensors = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    Checkpoint::new(cfg.clone(), tensors)
}

fn uniform(shape: &[usize], seed: u64) -> Tensor {
    common::uniform(shape, seed, DType::F32)
}

fn images(b: usize, r: usize, seed: u64) -> Tensor {
    uniform(&[b, 3, r, r], seed)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(D::Minus1)
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn tiny_v_outputs_have_the_documented_shapes() {
    let cfg = ModelConfig::tiny();
    let v = random_checkpoint(&cfg, false).viewpoint_net().unwrap();
    let out = v.forward(&images(3, 32, 1)).unwrap();
    assert_eq!(out.score.dims(), [3]);
    assert_eq!(out.style.dims(), [3, cfg.v.style_dim]);
    for head in [&out.heads.azimuth, &out.heads.elevation, &out.heads.tilt] {
        assert_eq!(head.log_ccss.dims(), [3, 2]);
        assert_eq!(head.sign_logits.dims(), [3, 4]);
        // log-softmax: the two probabilities sum to one
        let sum = head
            .log_ccss
            .exp()
            .unwrap()
            .sum(1)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(sum.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sum:?}");
    }
    let err = v.forward(&images(1, 16, 1)).unwrap_err().to_string();
    assert!(err.contains("(B, 3, 32, 32)"), "{err}");
}

#[test]
fn prediction_is_batch_invariant_and_equals_training_graph_on_one_image() {
    let cfg = ModelConfig::tiny();
    let v = random_checkpoint(&cfg, false).viewpoint_net().unwrap();
    // Frozen, the 3x3 convs run by Winograd where the batch has enough pixels (the 8x8
    // block at batch 4 but not at batch 1), so this also checks the two algorithms agree.
    let frozen = v.clone().freeze().unwrap();
    let batch = images(4, 32, 2);
    let together = frozen.predict(&batch).unwrap();
    for i in 0..4 {
        let one = batch.narrow(0, i, 1).unwrap();
        let alone = frozen.predict(&one).unwrap();
        let trained_graph = v.forward(&one).unwrap();
        for (a, b) in [
            (&alone.style, &together.style.narrow(0, i, 1).unwrap()),
            (
                &alone.heads.tilt.sign_logits,
                &together.heads.tilt.sign_logits.narrow(0, i, 1).unwrap(),
            ),
            (
                &alone.heads.azimuth.log_ccss,
                &trained_graph.heads.azimuth.log_ccss,
            ),
            (&alone.score, &trained_graph.score),
        ] {
            assert!(
                max_abs_diff(a, b) < 1e-5,
                "image {i}: {}",
                max_abs_diff(a, b)
            );
        }
    }
    // The training graph's stddev channel does see the batch.
    let trained = v.forward(&batch).unwrap();
    assert!(max_abs_diff(&trained.score, &together.score) > 1e-6);
}

/// `ckpt` with every bias whose name matches `pick` set to random values.
fn with_random_biases(ckpt: &Checkpoint, pick: impl Fn(&str) -> bool) -> Checkpoint {
    let mut tensors = ckpt.tensors.clone();
    for (i, (name, t)) in tensors.iter_mut().enumerate() {
        if name.ends_with(".bias") && pick(name) {
            *t = uniform(t.dims(), 100 + i as u64);
        }
    }
    Checkpoint::new(ckpt.config.clone(), tensors)
}

#[test]
fn biases_before_instance_norms_cancel_and_the_others_do_not() {
    // The training graphs leave out the biases of convolutions that feed an (adaptive)
    // instance norm (`ConvBeforeNorm`); the inference graph adds every bias.
    let cfg = ModelConfig::tiny();
    let ckpt = random_checkpoint(&cfg, true);
    let v = with_random_biases(&ckpt, |_| true).viewpoint_net().unwrap();
    let frozen = v.clone().freeze().unwrap();
    let one = images(1, 32, 5);
    let (trained, predicted) = (v.forward(&one).unwrap(), frozen.predict(&one).unwrap());
    for (a, b) in [
        (&trained.score, &predicted.score),
        (&trained.style, &predicted.style),
        (&trained.heads.tilt.log_ccss, &predicted.heads.tilt.log_ccss),
    ] {
        assert!(max_abs_diff(a, b) < 1e-5, "{}", max_abs_diff(a, b));
    }

    let rot = ssv_core::rotation::rotation_matrices(
        &Tensor::new(&[[0.3f32, -0.2, 0.1]], &Device::Cpu).unwrap(),
    )
    .unwrap();
    let style = uniform(&[1, cfg.v.style_dim], 6);
    let render = |c: &Checkpoint| {
        c.synthesis_net(prefix::S)
            .unwrap()
            .forward(&rot, &style)
            .unwrap()
    };
    let base = render(&ckpt);
    let styled_convs = |n: &str| n.contains(".blocks3d.") || n.contains(".blocks2d.");
    let cancelled = render(&with_random_biases(&ckpt, |n| {
        styled_convs(n) && n.contains(".conv")
    }));
    assert!(max_abs_diff(&base, &cancelled) < 1e-5);
    // The biases that do count: post-rotation convs and AdaIN's style linears.
    for pick in [
        &(|n: &str| n.contains(".post_rotation.")) as &dyn Fn(&str) -> bool,
        &|n: &str| n.contains(".adain"),
    ] {
        let changed = render(&with_random_biases(&ckpt, pick));
        assert!(max_abs_diff(&base, &changed) > 1e-3);
    }
}

/// Wide enough for the frozen net to run its 8x8 block by Winograd at batch 4 (and its 4x4
/// layer at batch 16), at a size that still builds in milliseconds.
fn winograd_sized() -> ModelConfig {
    let mut cfg = ModelConfig::tiny();
    cfg.v.resolution = 16;
    cfg.v.stem_channels = 32;
    cfg.v.block_channels = vec![128, 256];
    cfg.v.final_channels = 256;
    cfg.s = None;
    cfg
}

#[test]
fn winograd_inference_equals_the_training_graph_and_is_batch_invariant() {
    let cfg = winograd_sized();
    let v = random_checkpoint(&cfg, false).viewpoint_net().unwrap();
    let frozen = v.clone().freeze().unwrap();
    for n in [4, 16] {
        let batch = images(n, 16, 3);
        let together = frozen.predict(&batch).unwrap();
        for i in [0, n - 1] {
            let one = batch.narrow(0, i, 1).unwrap();
            let direct = v.forward(&one).unwrap();
            for (a, b) in [
                (&together.style.narrow(0, i, 1).unwrap(), &direct.style),
                (
                    &together.heads.elevation.log_ccss.narrow(0, i, 1).unwrap(),
                    &direct.heads.elevation.log_ccss,
                ),
                (&together.score.narrow(0, i, 1).unwrap(), &direct.score),
            ] {
                let scale = max_abs_diff(b, &b.zeros_like().unwrap()).max(1.);
                let err = max_abs_diff(a, b);
                assert!(
                    err < 1e-5 * scale,
                    "batch {n}, image {i}: {err} (scale {scale})"
                );
            }
        }
    }
}

/// The released network restarts from a second stem at full resolution; that must equal running
/// the remaining blocks on the half-resolution image with that stem (conv1x1 and 2x2 average
/// pooling commute), which a differently configured net computes independently.
#[test]
fn skipped_first_block_equals_the_shorter_network_on_the_pooled_image() {
    let mut cfg = ModelConfig::tiny();
    cfg.v.skip_first_block = true;
    cfg.s = None;
    let full = random_checkpoint(&cfg, false);

    let mut short_cfg = cfg.clone();
    short_cfg.v.skip_first_block = false;
    short_cfg.v.resolution /= 2;
    short_cfg.v.stem_channels = cfg.v.block_channels[0];
    short_cfg.v.block_channels.remove(0);
    let mut short_tensors = HashMap::new();
    for (name, t) in &full.tensors {
        let renamed = if let Some(rest) = name.strip_prefix("v.stem_skip.") {
            Some(format!("v.stem.{rest}"))
        } else if let Some(rest) = name.strip_prefix("v.blocks.") {
            let (idx, tail) = rest.split_once('.').unwrap();
            let idx: usize = idx.parse().unwrap();
            (idx > 0).then(|| format!("v.blocks.{}.{tail}", idx - 1))
        } else if name.starts_with("v.stem.") {
            None
        } else {
            Some(name.clone())
        };
        if let Some(n) = renamed {
            short_tensors.insert(n, t.clone());
        }
    }
    let short = Checkpoint::new(short_cfg, short_tensors);
    assert!(
        short.check().unwrap().is_empty(),
        "{}",
        short.check().unwrap()
    );

    let x = images(2, 32, 3);
    let pooled = x.avg_pool2d(2).unwrap();
    let a = full.viewpoint_net().unwrap().predict(&x).unwrap();
    let b = short.viewpoint_net().unwrap().predict(&pooled).unwrap();
    assert!(max_abs_diff(&a.style, &b.style) < 1e-4);
    assert!(
        max_abs_diff(
            &a.heads.elevation.sign_logits,
            &b.heads.elevation.sign_logits
        ) < 1e-4
    );
    // and the skipped block really is skipped: changing its weights changes nothing
    let mut perturbed = full.clone();
    let w = perturbed.tensors["v.blocks.0.conv1.weight"].clone();
    perturbed
        .tensors
        .insert("v.blocks.0.conv1.weight".into(), (w * 3.0).unwrap());
    let c = perturbed.viewpoint_net().unwrap().predict(&x).unwrap();
    assert_eq!(max_abs_diff(&a.style, &c.style), 0.0);
}

#[test]
fn synthesis_renders_images_at_v_resolution_and_passes_gradients_to_the_rotation() {
    let cfg = ModelConfig::tiny();
    let ckpt = random_checkpoint(&cfg, true);
    let s = ckpt.synthesis_net(prefix::S).unwrap();
    let dev = Device::Cpu;
    let angles = candle_core::Var::from_tensor(
        &Tensor::new(&[[0.3f32, -0.2, 0.1], [1.0, 0.4, -0.5]], &dev).unwrap(),
    )
    .unwrap();
    let rot = ssv_core::rotation::rotation_matrices(angles.as_tensor()).unwrap();
    let style = uniform(&[2, cfg.v.style_dim], 9);
    let img = s.forward(&rot, &style).unwrap();
    assert_eq!(img.dims(), [2, 3, 32, 32]);
    let grads = img.sqr().unwrap().mean_all().unwrap().backward().unwrap();
    let g = grads
        .get(angles.as_tensor())
        .expect("gradient reaches the angles");
    let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
    assert!(norm.is_finite() && norm > 0.0, "{norm}");
}

/// With `shading`, S's last layer draws albedo and depth, its light lives under `light.`, the
/// gradient reaches the light, and the mirrored light gives another image; without it the
/// light is not there and mirroring it changes nothing.
#[test]
fn a_shading_synthesis_net_lights_its_images_with_its_own_light() {
    let mut cfg = ModelConfig::tiny();
    let plain = random_checkpoint(&cfg, true);
    cfg.s.as_mut().unwrap().shading = true;
    let lit = random_checkpoint(&cfg, true);
    assert!(!plain.tensors.contains_key("s.light.weight"));
    assert_eq!(lit.tensors["s.light.weight"].dims(), [3, 8]);
    assert_eq!(lit.tensors["s.to_rgb.weight"].dims()[0], 4);

    let dev = Device::Cpu;
    let rot = ssv_core::rotation::rotation_matrices(
        &Tensor::new(&[[0.3f32, -0.2, 0.1], [1.0, 0.4, -0.5]], &dev).unwrap(),
    )
    .unwrap();
    let style = uniform(&[2, cfg.v.style_dim], 9);
    let s = plain.synthesis_net(prefix::S).unwrap();
    let mirrored = s
        .forward_lit(&rot, &style, ssv_core::Lit::Mirrored)
        .unwrap();
    assert_eq!(
        max_abs_diff(&s.forward(&rot, &style).unwrap(), &mirrored),
        0.0
    );

    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let s = SynthesisNet::new(cfg.s.as_ref().unwrap(), vb.pp(prefix::S)).unwrap();
    let img = s.forward(&rot, &style).unwrap();
    assert_eq!(img.dims(), [2, 3, 32, 32]);
    let mirrored = s
        .forward_lit(&rot, &style, ssv_core::Lit::Mirrored)
        .unwrap();
    assert!(max_abs_diff(&img, &mirrored) > 1e-3);
    let grads = img.sqr().unwrap().mean_all().unwrap().backward().unwrap();
    let light = varmap.data().lock().unwrap()["s.light.weight"].clone();
    let g = grads
        .get(light.as_tensor())
        .expect("gradient reaches the light");
    let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
    assert!(norm.is_finite() && norm > 0.0, "{norm}");
}

#[test]
fn checkpoint_round_trips_with_config_and_calibration() {
    let cfg = ModelConfig::tiny();
    let mut ckpt = random_checkpoint(&cfg, true);
    ckpt.calibration = Some(ssv_core::Calibration {
        map: ssv_core::calibration::CalibrationMap::Linear {
            azimuth: ssv_core::calibration::LinearMap {
                slope: 1.5,
                intercept_deg: 2.0,
            },
            elevation: ssv_core::calibration::LinearMap::IDENTITY,
            tilt: ssv_core::calibration::LinearMap::IDENTITY,
        },
        images: vec!["x.png".into()],
    });
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    ckpt.save(&path).unwrap();
    let back = Checkpoint::load(&path, &Device::Cpu).unwrap();
    assert_eq!(back.config, cfg);
    assert_eq!(back.calibration, ckpt.calibration);
    assert_eq!(back.origin, Origin::Ssv);
    assert_eq!(back.tensors.len(), ckpt.tensors.len());
    for (name, t) in &ckpt.tensors {
        assert_eq!(max_abs_diff(t, &back.tensors[name]), 0.0, "{name}");
    }
    // no temporary file is left behind
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

fn save_raw(
    path: &std::path::Path,
    tensors: Vec<(String, Tensor)>,
    metadata: Option<HashMap<String, String>>,
) {
    std::fs::write(path, safetensors::serialize(tensors, metadata).unwrap()).unwrap();
}

#[test]
fn loading_reports_missing_unexpected_and_misshaped_tensors_by_name() {
    let cfg = ModelConfig::tiny();
    let ckpt = random_checkpoint(&cfg, false);
    let metadata = ckpt.metadata().unwrap();
    let mut tensors: Vec<(String, Tensor)> = ckpt
        .tensors
        .iter()
        .filter(|(k, _)| k.as_str() != "v.score.bias")
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    for (k, v) in tensors.iter_mut() {
        if k == "v.final.conv2.weight" {
            *v = Tensor::zeros((16, 16, 3, 3), DType::F32, &Device::Cpu).unwrap();
        }
    }
    tensors.push((
        "v.extra.weight".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    ));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    save_raw(&path, tensors, Some(metadata));
    let err = Checkpoint::load(&path, &Device::Cpu).unwrap_err();
    let CheckpointError::Mismatch { report, .. } = &err else {
        panic!("{err}")
    };
    assert_eq!(report.missing, vec![("v.score.bias".to_string(), vec![1])]);
    assert_eq!(
        report.unexpected,
        vec![("v.extra.weight".to_string(), vec![2])]
    );
    assert_eq!(
        report.misshaped,
        vec![(
            "v.final.conv2.weight".to_string(),
            vec![16, 16, 4, 4],
            vec![16, 16, 3, 3]
        )]
    );
    let msg = err.to_string();
    assert!(
        msg.contains("bad.safetensors") && msg.contains("missing    v.score.bias"),
        "{msg}"
    );
}

#[test]
fn half_precision_is_accepted_and_other_dtypes_are_refused() {
    let cfg = ModelConfig::tiny();
    let ckpt = random_checkpoint(&cfg, false);
    let dir = tempfile::tempdir().unwrap();
    for (dtype, ok) in [(DType::F16, true), (DType::BF16, true), (DType::F64, false)] {
        let tensors = ckpt
            .tensors
            .iter()
            .map(|(k, v)| (k.clone(), v.to_dtype(dtype).unwrap()))
            .collect();
        let path = dir.path().join(format!("{dtype:?}.safetensors"));
        save_raw(&path, tensors, Some(ckpt.metadata().unwrap()));
        match Checkpoint::load(&path, &Device::Cpu) {
            Ok(back) => {
                assert!(ok, "{dtype:?} should be refused");
                let t = &back.tensors["v.stem.weight"];
                assert_eq!(t.dtype(), DType::F32);
                // Rounding to bf16 keeps 8 significant bits, so the error is relative:
                // |x - round(x)| <= 2^-8 |x|. An absolute bound fails on large weights.
                let orig = &ckpt.tensors["v.stem.weight"];
                let excess = ((t - orig).unwrap().abs().unwrap()
                    - (orig.abs().unwrap() * 2f64.powi(-8)).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(D::Minus1)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
                assert!(
                    excess <= 1e-7,
                    "{dtype:?}: rounding error exceeds 2^-8 |x| by {excess}"
                );
            }
            Err(e) => {
                assert!(!ok, "{dtype:?}: {e}");
                assert!(matches!(e, CheckpointError::DType { .. }), "{e}");
            }
        }
    }
}

#[test]
fn truncated_garbage_and_metadata_less_files_give_clear_errors() {
    let ckpt = random_checkpoint(&ModelConfig::tiny(), false);
    let bytes = ckpt.to_bytes().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, Vec<u8>, &str); 3] = [
        (
            "truncated",
            bytes[..bytes.len() / 2].to_vec(),
            "not a valid safetensors file",
        ),
        (
            "garbage",
            b"hello, world, definitely not tensors".to_vec(),
            "not a valid safetensors file",
        ),
        ("empty", vec![], "not a valid safetensors file"),
    ];
    for (name, data, expect) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, data).unwrap();
        let msg = Checkpoint::load(&path, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(msg.contains(name) && msg.contains(expect), "{msg}");
    }
    let path = dir.path().join("nometa.safetensors");
    save_raw(&path, ckpt.tensors.clone().into_iter().collect(), None);
    let msg = Checkpoint::load(&path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("ssv.format_version"), "{msg}");
    let msg = Checkpoint::load(dir.path().join("absent"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("absent"), "{msg}");
}

/// A state dict with the released names (our tensors renamed back, plus the leftovers of
/// progressive growing and a `module.` prefix) loads as `official` and computes the same.
#[test]
fn released_state_dict_loads_as_official_and_matches_the_ssv_file() {
    let mut cfg = ModelConfig::preset("official").unwrap();
    cfg.s = None;
    // Full size is 21 GMACs; the name mapping does not depend on the channel counts, so shrink
    // them while keeping the 128 px, five-block layout.
    cfg.v.stem_channels = 4;
    cfg.v.block_channels = vec![8, 8, 8, 8, 8];
    cfg.v.final_channels = 8;
    cfg.v.head_channels = 256;
    let ckpt = random_checkpoint(&cfg, false);
    let to_official = |name: &str| -> String {
        let n = name.strip_prefix("v.").unwrap();
        let (module, param) = n.rsplit_once('.').unwrap();
        let param = if param == "weight" {
            "weight_orig"
        } else {
            "bias"
        };
        let angle = |a: &str| match a {
            "azimuth" => "a",
            "elevation" => "e",
            _ => "t",
        };
        let parts: Vec<&str> = module.split('.').collect();
        let m = match parts.as_slice() {
            ["stem"] => "from_rgb.3.conv".to_string(),
            ["stem_skip"] => "from_rgb.4.conv".to_string(),
            ["blocks", i, c] => format!(
                "progression.{}.conv.{}.conv",
                3 + i.parse::<usize>().unwrap(),
                if *c == "conv1" { 0 } else { 3 }
            ),
            ["final", c] => format!(
                "progression.8.conv.{}.conv",
                if *c == "conv1" { 0 } else { 3 }
            ),
            ["score"] => "class_linear.linear".into(),
            ["style"] => "z_linear.linear".into(),
            [a, "fc"] => format!("head_fc_{}.0.linear", angle(a)),
            [a, "log_ccss"] => format!("head_x2_y2_mag_{}.linear", angle(a)),
            [a, "sign"] => format!("head_sin_cos_direc_{}.linear", angle(a)),
            _ => panic!("{name}"),
        };
        format!("module.{m}.{param}")
    };
    let mut tensors: Vec<(String, Tensor)> = ckpt
        .tensors
        .iter()
        .map(|(k, v)| (to_official(k), v.clone()))
        .collect();
    let z = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap();
    tensors.push((
        "module.from_rgb.0.conv.weight_orig".into(),
        z(&[16, 3, 1, 1]),
    ));
    tensors.push(("module.progression.0.conv.0.conv.bias".into(), z(&[32])));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vpnet.safetensors");
    save_raw(&path, tensors.clone(), None);

    let official = Checkpoint::load(&path, &Device::Cpu).unwrap();
    assert_eq!(official.origin, Origin::Official);
    assert_eq!(official.ignored.len(), 2);
    assert!(official.config.v.skip_first_block);
    let x = images(1, 128, 5);
    // heads sizes of the official preset are fixed; only the style size is read off the file
    let mut expected_cfg = cfg.clone();
    expected_cfg.v.style_dim = official.config.v.style_dim;
    let a = ckpt.viewpoint_net().unwrap().predict(&x).unwrap();
    let b = official.viewpoint_net().unwrap().predict(&x).unwrap();
    assert_eq!(
        max_abs_diff(&a.heads.tilt.log_ccss, &b.heads.tilt.log_ccss),
        0.0
    );

    // an unknown released-looking name is reported, not silently dropped
    tensors.push(("module.head_fc_q.0.linear.bias".into(), z(&[3])));
    save_raw(&path, tensors, None);
    let msg = Checkpoint::load(&path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("unexpected module.head_fc_q.0.linear.bias"),
        "{msg}"
    );
}

/// `inference_layers` describes `predict` exactly: the layers run with candle's own ops
/// (its conv2d, average pooling and composed norms, not this crate's kernels), as an exporter
/// would lay them out, give V's outputs. For the plain and the released (skipped block) layouts.
#[test]
fn inference_layers_rebuilt_with_candle_ops_equal_predict() {
    use ssv_core::layers::norm::{EPS, STDDEV_EPS};
    let instance_norm = |x: &Tensor| {
        let mean = x.mean_keepdim(D::Minus1).unwrap().mean_keepdim(2).unwrap();
        let centred = x.broadcast_sub(&mean).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let var = var.mean_keepdim(2).unwrap();
        centred
            .broadcast_div(&(var + EPS).unwrap().sqrt().unwrap())
            .unwrap()
    };
    let leaky = |x: &Tensor| x.maximum(&(x * 0.2).unwrap()).unwrap();
    let conv = |x: &Tensor, c: &ssv_core::layers::FoldedConv2d, bias: bool| {
        let y = x.conv2d(c.weight(), c.padding(), 1, 1, 1).unwrap();
        match bias {
            true => y
                .broadcast_add(&c.bias().reshape((1, (), 1, 1)).unwrap())
                .unwrap(),
            false => y,
        }
    };
    let linear = |x: &Tensor, l: &ssv_core::layers::linear::FoldedLinear| {
        x.matmul(&l.weight().t().unwrap())
            .unwrap()
            .broadcast_add(l.bias())
            .unwrap()
    };
    for skip in [false, true] {
        let mut cfg = ModelConfig::tiny();
        cfg.v.skip_first_block = skip;
        let net = random_checkpoint(&cfg, false).viewpoint_net().unwrap();
        let layers = net.inference_layers().unwrap();
        assert_eq!(layers.pool_before_stem, skip);
        let x = images(3, cfg.v.resolution, 11);
        let mut xs = match layers.pool_before_stem {
            true => x.avg_pool2d(2).unwrap(),
            false => x.clone(),
        };
        xs = conv(&xs, &layers.stem, true);
        for [c1, c2] in &layers.blocks {
            let ys = leaky(&instance_norm(&conv(&xs, c1, false)));
            xs = leaky(&instance_norm(&conv(&ys, c2, false)))
                .avg_pool2d(2)
                .unwrap();
        }
        let (b, _, h, w) = xs.dims4().unwrap();
        let stddev = Tensor::full(STDDEV_EPS.sqrt() as f32, (b, 1, h, w), &Device::Cpu).unwrap();
        xs = Tensor::cat(&[&xs, &stddev], 1).unwrap();
        xs = leaky(&instance_norm(&conv(&xs, &layers.final_conv1, false)));
        let features = leaky(&conv(&xs, &layers.final_conv2, true))
            .flatten_from(1)
            .unwrap();
        let want = net.predict(&x).unwrap();
        assert!(max_abs_diff(&linear(&features, &layers.style), &want.style) < 1e-4);
        let score = linear(&features, &layers.score).squeeze(1).unwrap();
        assert!(max_abs_diff(&score, &want.score) < 1e-4);
        let heads = [&want.heads.azimuth, &want.heads.elevation, &want.heads.tilt];
        for (head, want) in layers.angles.iter().zip(heads) {
            let hidden = linear(&features, &head.fc).relu().unwrap();
            let log_ccss =
                candle_nn::ops::log_softmax(&linear(&hidden, &head.log_ccss), D::Minus1).unwrap();
            assert!(
                max_abs_diff(&log_ccss, &want.log_ccss) < 1e-4,
                "skip {skip}"
            );
            let sign = linear(&hidden, &head.sign);
            assert!(max_abs_diff(&sign, &want.sign_logits) < 1e-4, "skip {skip}");
        }
    }
}
