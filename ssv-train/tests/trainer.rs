//! The alternating trainer at the tiny preset: finite losses, exact resume through a
//! serialised checkpoint, ablation switches, non-finite detection, and V-only export.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssv_core::{Checkpoint, ModelConfig};
use ssv_train::config::{AdversarialLoss, AugmentConfig, LossWeights};
use ssv_train::losses::flip_horizontal;
use ssv_train::{StepLosses, TrainConfig, TrainError, Trainer};

const CPU: Device = Device::Cpu;

/// A deterministic "real" batch for step `k`: smooth blobs, not noise, in [-1, 1].
fn batch(k: u64, b: usize, r: usize) -> (Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + k);
    let mut values = Vec::with_capacity(b * 3 * r * r);
    for _ in 0..b {
        let (cx, cy, rad) = (
            rng.random_range(0.3..0.7),
            rng.random_range(0.3..0.7),
            rng.random_range(0.15..0.3),
        );
        let colour: [f32; 3] = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        for c in colour {
            for y in 0..r {
                for x in 0..r {
                    let (fx, fy) = (x as f64 / r as f64 - cx, y as f64 / r as f64 - cy);
                    values.push(if fx * fx + fy * fy < rad * rad {
                        c
                    } else {
                        -0.8
                    });
                }
            }
        }
    }
    let real = Tensor::from_vec(values, (b, 3, r, r), &CPU).unwrap();
    let mirrored = flip_horizontal(&real).unwrap();
    (real, mirrored)
}

fn config() -> TrainConfig {
    TrainConfig {
        batch_size: 4,
        ..TrainConfig::default()
    }
}

fn run(trainer: &mut Trainer, steps: std::ops::Range<u64>) -> Vec<StepLosses> {
    let r = trainer.model_config().v.resolution;
    steps
        .map(|k| {
            assert_eq!(trainer.step_count(), k);
            let (real, mirrored) = batch(k, trainer.config().batch_size, r);
            trainer.step(&real, &mirrored).unwrap()
        })
        .collect()
}

#[test]
fn losses_stay_finite_and_every_term_is_logged() {
    let mut t = Trainer::new(ModelConfig::tiny(), config(), 1, &CPU).unwrap();
    let losses = run(&mut t, 0..8);
    let expected = [
        "L_adv",
        "L_dis",
        "L_dis.drift",
        "L_dis.gradient_penalty",
        "L_dis.wasserstein",
        "L_fc",
        "L_imc",
        "L_sv,pair.style",
        "L_sv,pair.viewpoint",
        "L_sv.style",
        "L_sv.viewpoint",
        "L_sym",
    ];
    for l in &losses {
        let names: Vec<&str> = l.terms.keys().map(String::as_str).collect();
        assert_eq!(names, expected);
        assert!(l.loss_v.is_finite() && l.loss_s.is_finite());
        assert!(l.terms.values().all(|v| v.is_finite()));
    }
    // The weighted total is what the paper's weights say it is.
    let w = &config().weights;
    let l = &losses[3];
    let t = |n: &str| l.terms[n];
    assert_v_total_is_the_weighted_terms(l, w, "step 3");
    let s = t("L_adv")
        + w.style * t("L_sv,pair.style")
        + w.viewpoint * t("L_sv,pair.viewpoint")
        + w.s_flip * t("L_fc");
    assert!(
        (s - l.loss_s).abs() < 1e-4 * (1.0 + s.abs()),
        "{s} vs {}",
        l.loss_s
    );
    assert_ne!(losses[0], losses[1], "the weights move");
}

/// V's optimised total is `L_dis` plus the weighted terms of V's step, as logged.
fn assert_v_total_is_the_weighted_terms(l: &StepLosses, w: &LossWeights, what: &str) {
    let t = |n: &str| l.terms[n];
    let v = t("L_dis")
        + w.style * t("L_sv.style")
        + w.viewpoint * t("L_sv.viewpoint")
        + w.image_consistency * t("L_imc")
        + w.v_flip * t("L_sym");
    assert!(
        (v - l.loss_v).abs() < 1e-4 * (1.0 + v.abs()),
        "{what}: {v} vs {}",
        l.loss_v
    );
}

/// Under a lazy penalty (every 4th step, weighted 4x), the logged `L_dis` is what V's step
/// optimised, on the penalty steps and between them, for both adversarial games.
#[test]
fn the_logged_l_dis_is_the_optimised_one_under_a_lazy_penalty() {
    for loss in ["wgan_gp", "logistic_r1"] {
        let lazy = config()
            .with_overrides(&format!(
                r#"{{"gradient_penalty_every": 4, "adversarial": {{"loss": "{loss}", "r1_gamma": 0.5}}}}"#
            ))
            .unwrap();
        let w = lazy.weights.clone();
        let mut t = Trainer::new(ModelConfig::tiny(), lazy, 2, &CPU).unwrap();
        for (step, l) in run(&mut t, 0..5).iter().enumerate() {
            assert_v_total_is_the_weighted_terms(l, &w, &format!("{loss} step {step}"));
            let penalty = ["L_dis.gradient_penalty", "L_dis.r1"]
                .iter()
                .any(|n| l.terms.contains_key(*n));
            assert_eq!(penalty, step % 4 == 0, "{loss} step {step}");
        }
    }
}

#[test]
fn the_same_seed_starts_the_same_run() {
    let a = run(
        &mut Trainer::new(ModelConfig::tiny(), config(), 5, &CPU).unwrap(),
        0..2,
    );
    let b = run(
        &mut Trainer::new(ModelConfig::tiny(), config(), 5, &CPU).unwrap(),
        0..2,
    );
    let c = run(
        &mut Trainer::new(ModelConfig::tiny(), config(), 6, &CPU).unwrap(),
        0..2,
    );
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn resuming_from_a_checkpoint_repeats_the_uninterrupted_run_exactly() {
    let mut straight = Trainer::new(ModelConfig::tiny(), config(), 3, &CPU).unwrap();
    let expected = run(&mut straight, 0..6);

    let mut first = Trainer::new(ModelConfig::tiny(), config(), 3, &CPU).unwrap();
    let head = run(&mut first, 0..3);
    assert_eq!(head, expected[..3]);
    // Through bytes, as a file would go: f32 tensors and JSON metadata only.
    let bytes = first.checkpoint().unwrap().to_bytes().unwrap();
    drop(first);
    let ckpt = Checkpoint::from_bytes(&bytes, Path::new("mem.safetensors"), &CPU).unwrap();
    let mut resumed = Trainer::resume(&ckpt, config(), &CPU).unwrap();
    assert_eq!(resumed.step_count(), 3);
    let tail = run(&mut resumed, 3..6);
    assert_eq!(tail, expected[3..]);
}

#[test]
fn ablation_switches_remove_their_terms() {
    let mut cfg = config();
    cfg.losses.imc = false;
    cfg.losses.sym = false;
    cfg.losses.sv_pair = false;
    let mut t = Trainer::new(ModelConfig::tiny(), cfg, 1, &CPU).unwrap();
    let l = &run(&mut t, 0..2)[1];
    for gone in ["L_imc", "L_sym", "L_sv,pair.style", "L_sv,pair.viewpoint"] {
        assert!(!l.terms.contains_key(gone), "{gone} still logged");
    }
    for kept in ["L_dis", "L_sv.viewpoint", "L_adv", "L_fc"] {
        assert!(l.terms.contains_key(kept), "{kept} missing");
    }
}

#[test]
fn shifting_changes_only_the_viewpoint_lessons() {
    let plain = &run(
        &mut Trainer::new(ModelConfig::tiny(), config(), 4, &CPU).unwrap(),
        0..1,
    )[0];
    let mut cfg = config();
    cfg.sv_shift = 0.2;
    let moved = &run(
        &mut Trainer::new(ModelConfig::tiny(), cfg, 4, &CPU).unwrap(),
        0..1,
    )[0];
    // The same S images and real images: L_dis and the real-image losses are unchanged...
    for same in ["L_dis.wasserstein", "L_dis.drift", "L_imc", "L_sym"] {
        assert_eq!(plain.terms[same], moved.terms[same], "{same}");
    }
    // ...while V reads viewpoints and styles from moved copies.
    for differs in ["L_sv.viewpoint", "L_sv.style"] {
        assert_ne!(plain.terms[differs], moved.terms[differs], "{differs}");
    }
    // Without L_dis, V skips its pass on the unmoved images; the lessons stay the same.
    let mut cfg = config();
    cfg.sv_shift = 0.2;
    cfg.losses.dis = false;
    let no_dis = &run(
        &mut Trainer::new(ModelConfig::tiny(), cfg, 4, &CPU).unwrap(),
        0..1,
    )[0];
    assert!(!no_dis.terms.contains_key("L_dis.wasserstein"));
    for same in ["L_sv.viewpoint", "L_sv.style", "L_imc", "L_sym"] {
        assert_eq!(no_dis.terms[same], moved.terms[same], "{same}");
    }
}

#[test]
fn a_late_paired_lesson_starts_at_its_step() {
    let has_pair = |l: &StepLosses| l.terms.contains_key("L_sv,pair.viewpoint");
    let mut late = config();
    late.sv_pair_from = 2;
    let late = run(
        &mut Trainer::new(ModelConfig::tiny(), late, 6, &CPU).unwrap(),
        0..4,
    );
    assert_eq!(
        late.iter().map(has_pair).collect::<Vec<_>>(),
        [false, false, true, true]
    );
    // Until then it is the run without the lesson, step for step.
    let mut without = config();
    without.losses.sv_pair = false;
    let without = run(
        &mut Trainer::new(ModelConfig::tiny(), without, 6, &CPU).unwrap(),
        0..3,
    );
    assert_eq!(late[..2], without[..2]);
    assert_ne!(late[2], without[2]);
}

#[test]
fn a_lazy_gradient_penalty_runs_on_every_kth_step_only() {
    let mut cfg = config();
    cfg.gradient_penalty_every = 3;
    let mut t = Trainer::new(ModelConfig::tiny(), cfg, 1, &CPU).unwrap();
    let has_penalty: Vec<bool> = run(&mut t, 0..4)
        .iter()
        .map(|l| l.terms.contains_key("L_dis.gradient_penalty"))
        .collect();
    assert_eq!(has_penalty, [true, false, false, true]);
    let mut bad = config();
    bad.gradient_penalty_every = 0;
    assert!(Trainer::new(ModelConfig::tiny(), bad, 1, &CPU).is_err());
}

fn v_tensors(t: &Trainer) -> HashMap<String, Vec<f32>> {
    t.viewpoint_checkpoint()
        .tensors
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

#[test]
fn a_non_finite_loss_stops_the_step_before_any_update() {
    let mut t = Trainer::new(ModelConfig::tiny(), config(), 1, &CPU).unwrap();
    run(&mut t, 0..1);
    let before = v_tensors(&t);
    let (real, mirrored) = batch(1, 4, 32);
    let poisoned = real.affine(1.0, f64::NAN).unwrap();
    let err = t.step(&poisoned, &mirrored).unwrap_err();
    match &err {
        TrainError::NonFinite { term, step, .. } => {
            assert_eq!(*step, 1);
            assert!(term.starts_with("L_"), "{term}");
        }
        other => panic!("expected NonFinite, got {other}"),
    }
    assert!(err.to_string().contains("at step 1"), "{err}");
    assert_eq!(t.step_count(), 1);
    assert_eq!(v_tensors(&t), before, "V was not updated");
}

#[test]
fn viewpoint_export_loads_as_a_predictor() {
    let mut t = Trainer::new(ModelConfig::tiny(), config(), 2, &CPU).unwrap();
    run(&mut t, 0..2);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.safetensors");
    t.viewpoint_checkpoint().save(&path).unwrap();
    let predictor = ssv_infer::Predictor::load(&path).unwrap();
    let image = image::DynamicImage::new_rgb8(32, 32);
    let p = predictor.predict(&image).unwrap();
    assert!(p.raw.azimuth.is_finite());
    // The export holds exactly V's tensors.
    let ckpt = Checkpoint::load(&path, &CPU).unwrap();
    assert!(ckpt.tensors.keys().all(|k| k.starts_with("v.")));
}

#[test]
fn init_copies_weights_into_a_fresh_run() {
    let mut a = Trainer::new(ModelConfig::tiny(), config(), 2, &CPU).unwrap();
    run(&mut a, 0..2);
    let mut b = Trainer::new(ModelConfig::tiny(), config(), 9, &CPU).unwrap();
    assert_ne!(v_tensors(&a), v_tensors(&b));
    b.init_from(&a.checkpoint().unwrap()).unwrap();
    assert_eq!(v_tensors(&a), v_tensors(&b));
    assert_eq!(b.step_count(), 0);
    let small = Trainer::new(ModelConfig::small(), config(), 0, &CPU).unwrap();
    let err = b
        .init_from(&small.checkpoint().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("other network sizes"), "{err}");
    // A V-only export has no S to continue the game with.
    let err = b
        .init_from(&a.viewpoint_checkpoint())
        .unwrap_err()
        .to_string();
    assert!(err.contains("V only"), "{err}");
}

/// A refinable model keeps the networks and drops the optimiser state: a run initialised from
/// it has the weights a run initialised from the full checkpoint has.
#[test]
fn a_refinable_model_initialises_as_its_checkpoint_does() {
    let mut a = Trainer::new(ModelConfig::tiny(), config(), 2, &CPU).unwrap();
    run(&mut a, 0..2);
    let full = a.checkpoint().unwrap();
    let model = ssv_train::refinable::refinable_model(&full).unwrap();
    assert!(model.tensors.len() < full.tensors.len());
    assert!(model
        .tensors
        .keys()
        .all(|k| ["v.", "s.", "s_ema."].iter().any(|p| k.starts_with(p))));
    assert!(model.tensors.keys().any(|k| k.starts_with("s_ema.")));
    assert!(!model
        .extra_metadata
        .contains_key(ssv_train::trainer::keys::STATE));
    let (mut from_full, mut from_model) = (
        Trainer::new(ModelConfig::tiny(), config(), 9, &CPU).unwrap(),
        Trainer::new(ModelConfig::tiny(), config(), 9, &CPU).unwrap(),
    );
    from_full.init_from(&full).unwrap();
    from_model.init_from(&model).unwrap();
    assert_eq!(v_tensors(&from_full), v_tensors(&from_model));
    assert_eq!(s_tensors(&from_full), s_tensors(&from_model));
    assert_eq!(s_tensors(&from_model), s_tensors(&a));
    // A V-only file is not refinable.
    assert!(ssv_train::refinable::refinable_model(&a.viewpoint_checkpoint()).is_err());
}

#[test]
fn a_style_only_imc_leaves_the_viewpoint_heads_alone() {
    let moved = |style_only: bool| {
        let mut cfg = config();
        (cfg.losses.dis, cfg.losses.sv, cfg.losses.sym) = (false, false, false);
        cfg.imc_style_only = style_only;
        let mut t = Trainer::new(ModelConfig::tiny(), cfg, 1, &CPU).unwrap();
        let before = v_tensors(&t);
        let (real, mirrored) = batch(0, 4, t.model_config().v.resolution);
        let (_, terms) = t.v_step(&real, &mirrored).unwrap();
        assert!(terms.contains_key("L_imc"));
        let after = v_tensors(&t);
        let changed = |head: &str| {
            let names: Vec<_> = before.keys().filter(|k| k.contains(head)).collect();
            assert!(!names.is_empty(), "no tensor named {head}");
            names.iter().any(|k| before[*k] != after[*k])
        };
        (
            changed("style."),
            changed("elevation."),
            changed("azimuth."),
        )
    };
    assert_eq!(moved(false), (true, true, true));
    assert_eq!(moved(true), (true, false, false));
}

#[test]
fn the_logistic_game_logs_its_terms_and_r1_on_every_kth_step() {
    let mut cfg = config();
    cfg.adversarial.loss = AdversarialLoss::LogisticR1;
    cfg.adversarial.r1_gamma = 0.5;
    cfg.gradient_penalty_every = 2;
    let mut t = Trainer::new(ModelConfig::tiny(), cfg.clone(), 1, &CPU).unwrap();
    let losses = run(&mut t, 0..3);
    for (k, l) in losses.iter().enumerate() {
        assert!(!l.terms.contains_key("L_dis.wasserstein") && !l.terms.contains_key("L_dis.drift"));
        assert_eq!(l.terms.contains_key("L_dis.r1"), k % 2 == 0, "step {k}");
        let r1 = l.terms.get("L_dis.r1").copied().unwrap_or_default();
        // As optimised: the lazy R1 counts k = 2 times on the steps that compute it.
        let k = cfg.gradient_penalty_every as f64;
        let expected = l.terms["L_dis.logistic"] + cfg.adversarial.r1_gamma / 2.0 * k * r1;
        assert!((l.terms["L_dis"] - expected).abs() < 1e-9);
        // softplus terms are positive; the critic starts near c = 0, where each is ln 2.
        assert!(l.terms["L_adv"] > 0.0 && l.terms["L_dis.logistic"] > 0.0);
    }
    // L_dis.logistic is two softplus means, so at c near 0 about 2 ln 2.
    assert!((losses[0].terms["L_dis.logistic"] - 2.0 * 2f64.ln()).abs() < 0.5);
}

#[test]
fn augmentation_changes_the_critic_scores_and_leaves_the_lessons_unaugmented() {
    let plain = config();
    let mut augmented = config();
    augmented.adversarial.augment = AugmentConfig::diffaugment();
    let a = run(
        &mut Trainer::new(ModelConfig::tiny(), plain, 4, &CPU).unwrap(),
        0..1,
    );
    let mut t = Trainer::new(ModelConfig::tiny(), augmented, 4, &CPU).unwrap();
    let b = run(&mut t, 0..1);
    // The critic's scores change; the V step's lessons see the same unaugmented images (the S
    // step's lessons differ anyway: V's step has moved V differently).
    for name in ["L_dis.wasserstein", "L_adv"] {
        assert_ne!(a[0].terms[name], b[0].terms[name], "{name}");
    }
    for name in ["L_sv.style", "L_sv.viewpoint", "L_imc", "L_sym", "L_fc"] {
        assert_eq!(a[0].terms[name], b[0].terms[name], "{name}");
    }
}

#[test]
fn s_learns_through_augmented_critic_scores() {
    // L_adv alone in the S step, with every image augmented: S's weights can only move if the
    // gradient flows through the augmentation.
    let mut cfg = config();
    cfg.losses.sv_pair = false;
    cfg.losses.fc = false;
    cfg.adversarial.augment = AugmentConfig::diffaugment();
    let mut t = Trainer::new(ModelConfig::tiny(), cfg, 2, &CPU).unwrap();
    let before = s_tensors(&t);
    t.s_step(4).unwrap();
    let after = s_tensors(&t);
    let moved = before
        .iter()
        .filter(|(name, w)| after[*name] != **w)
        .count();
    assert!(
        moved > before.len() / 2,
        "{moved} of {} S tensors moved",
        before.len()
    );
}

fn s_tensors(t: &Trainer) -> HashMap<String, Vec<f32>> {
    t.checkpoint()
        .unwrap()
        .tensors
        .into_iter()
        .filter(|(name, _)| name.starts_with("s."))
        .map(|(name, w)| (name, w.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

#[test]
fn the_viewpoint_lesson_starts_at_its_step() {
    let has_sv = |l: &StepLosses| l.terms.contains_key("L_sv.viewpoint");
    let mut late = config();
    late.sv_from = 2;
    let late = run(
        &mut Trainer::new(ModelConfig::tiny(), late, 6, &CPU).unwrap(),
        0..4,
    );
    assert_eq!(
        late.iter().map(has_sv).collect::<Vec<_>>(),
        [false, false, true, true]
    );
    // Until then it is the run without the lesson, step for step.
    let mut without = config();
    without.losses.sv = false;
    let without = run(
        &mut Trainer::new(ModelConfig::tiny(), without, 6, &CPU).unwrap(),
        0..3,
    );
    assert_eq!(late[..2], without[..2]);
    assert_ne!(late[2], without[2]);
}

#[test]
fn s_learning_rate_scale_scales_s_updates_and_leaves_v_alone() {
    // Adam's first update is lr * g / |g| per weight (beta1 = 0, bias-corrected), so from
    // one start a doubled rate moves every S weight exactly twice as far.
    let stepped = |scale: f64| {
        let mut cfg = config();
        cfg.s_lr_scale = scale;
        let mut t = Trainer::new(ModelConfig::tiny(), cfg, 3, &CPU).unwrap();
        let before = s_tensors(&t);
        run(&mut t, 0..1);
        (before, s_tensors(&t), v_tensors(&t))
    };
    let (before, once, v_once) = stepped(1.0);
    let (_, twice, v_twice) = stepped(2.0);
    assert_eq!(v_once, v_twice);
    let mut moved = 0;
    for (name, w0) in &before {
        for ((a, b), w) in once[name].iter().zip(&twice[name]).zip(w0) {
            let (d1, d2) = (a - w, b - w);
            assert!(
                (d2 - 2.0 * d1).abs() <= 1e-6 + 1e-3 * d1.abs(),
                "{name}: moved {d1} at scale 1, {d2} at scale 2"
            );
            moved += usize::from(d1 != 0.0);
        }
    }
    assert!(moved > 0, "no S weight moved");
}

#[test]
fn the_averaged_lesson_is_the_live_one_exactly_when_the_average_is_s() {
    let sv_terms = |average: bool, decay: f64| {
        let mut cfg = config();
        cfg.sv_from_average = average;
        cfg.ema_decay = decay;
        run(
            &mut Trainer::new(ModelConfig::tiny(), cfg, 7, &CPU).unwrap(),
            0..3,
        )
        .iter()
        .map(|l| l.terms["L_sv.viewpoint"])
        .collect::<Vec<_>>()
    };
    // Decay 0: the average is S after every S step, so V learns from the same images.
    for (a, b) in sv_terms(true, 0.0).iter().zip(sv_terms(false, 0.0)) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} against {b}");
    }
    // Decay 1: the average stays at the initial S, which S leaves after its first step.
    let (average, live) = (sv_terms(true, 1.0), sv_terms(false, 1.0));
    assert_eq!(average[0], live[0]);
    assert!(average[1..].iter().zip(&live[1..]).all(|(a, b)| a != b));
}

/// An S that lights its own images (`SConfig::shading`) trains with finite losses, and its
/// light goes through the checkpoint: a resumed run repeats the uninterrupted one exactly.
#[test]
fn a_shading_synthesis_net_trains_and_resumes_exactly() {
    let mut model = ModelConfig::tiny();
    model.s.as_mut().unwrap().shading = true;
    let mut straight = Trainer::new(model.clone(), config(), 4, &CPU).unwrap();
    let expected = run(&mut straight, 0..4);
    for l in &expected {
        assert!(l.loss_v.is_finite() && l.loss_s.is_finite(), "{l:?}");
        assert!(l.terms["L_fc"] > 0.0);
    }
    let plain = run(
        &mut Trainer::new(ModelConfig::tiny(), config(), 4, &CPU).unwrap(),
        0..1,
    );
    assert_ne!(plain[0], expected[0], "the shading changes the images");

    let mut first = Trainer::new(model, config(), 4, &CPU).unwrap();
    run(&mut first, 0..2);
    let bytes = first.checkpoint().unwrap().to_bytes().unwrap();
    let ckpt = Checkpoint::from_bytes(&bytes, Path::new("mem.safetensors"), &CPU).unwrap();
    assert!(ckpt.tensors.contains_key("s.light.weight"));
    let mut resumed = Trainer::resume(&ckpt, config(), &CPU).unwrap();
    assert_eq!(run(&mut resumed, 2..4), expected[2..]);
}
