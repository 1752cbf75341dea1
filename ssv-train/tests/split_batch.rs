//! A step whose batch is split over cores (`Trainer::set_parts`) equals the unsplit step: every
//! logged loss term to 1e-5, and the gradient of the network the step trains to 1e-5 of its
//! largest element, at the `tiny` preset. The minibatch-stddev channel couples the batch, the
//! gradient penalty differentiates through it twice, and L_fc is a mean over the first third
//! of S's triple batch only: each is covered by a config below. Leaving out the cross-part sum of the
//! stddev statistic, or its gradient, fails them.
//!
//! The whole step runs on one thread, as each part does. At `mini-16` the gradients are so
//! sensitive to the order of float sums that only the logged terms meet 1e-5 there; see the
//! test for the bounds.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssv_core::ModelConfig;
use ssv_train::config::{AdversarialLoss, AugmentConfig, Recipe};
use ssv_train::losses::flip_horizontal;
use ssv_train::{StepLosses, TrainConfig, TrainError, Trainer};

const CPU: Device = Device::Cpu;

/// A "real" batch: smooth random images in [-1, 1], different for each step.
fn batch(k: u64, b: usize, r: usize) -> (Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(77 + k);
    let (fx, fy): (Vec<f32>, Vec<f32>) = (0..b * 3)
        .map(|_| (rng.random_range(1.0..4.0), rng.random_range(1.0..4.0)))
        .unzip();
    let mut values = Vec::with_capacity(b * 3 * r * r);
    for i in 0..b * 3 {
        for y in 0..r {
            for x in 0..r {
                let (u, v) = (x as f32 / r as f32, y as f32 / r as f32);
                values.push((fx[i] * u + 0.5 * i as f32).sin() * (fy[i] * v).cos());
            }
        }
    }
    let real = Tensor::from_vec(values, (b, 3, r, r), &CPU).unwrap();
    let mirrored = flip_horizontal(&real).unwrap();
    (real, mirrored)
}

fn steps(t: &mut Trainer, n: u64) -> Vec<StepLosses> {
    let (b, r) = (t.config().batch_size, t.model_config().v.resolution);
    (0..n)
        .map(|k| {
            let (real, mirrored) = batch(k, b, r);
            t.step(&real, &mirrored).unwrap()
        })
        .collect()
}

fn tensors(t: &Trainer) -> BTreeMap<String, Vec<f32>> {
    t.checkpoint()
        .unwrap()
        .tensors
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

/// Which step to compare, from one initial state.
#[derive(Clone, Copy)]
enum Step {
    V,
    S,
}

/// Each network's gradient after one `step` from the same state, whole (`parts` 1) or split,
/// read from Adam's first moments, which are exactly `(1 - beta1) g` after a first update.
/// Also the logged terms.
fn one_step(
    model: &ModelConfig,
    config: &TrainConfig,
    parts: usize,
    step: Step,
) -> (BTreeMap<String, f64>, BTreeMap<String, Vec<f32>>) {
    let mut t = Trainer::new(model.clone(), config.clone(), 5, &CPU).unwrap();
    t.set_parts(parts).unwrap();
    assert_eq!(t.parts(), parts);
    let (real, mirrored) = batch(0, config.batch_size, model.v.resolution);
    let (_, terms) = match step {
        Step::V => t.v_step(&real, &mirrored).unwrap(),
        Step::S => t.s_step(config.batch_size).unwrap(),
    };
    let moments = match step {
        Step::V => "train.adam_v.m.",
        Step::S => "train.adam_s.m.",
    };
    let grads = tensors(&t)
        .into_iter()
        .filter(|(k, _)| k.starts_with(moments))
        .collect();
    (terms, grads)
}

/// The largest difference between two networks' gradients, over the largest element of `a`.
fn relative_difference(a: &BTreeMap<String, Vec<f32>>, b: &BTreeMap<String, Vec<f32>>) -> f32 {
    assert!(!a.is_empty());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    let largest = a.values().flatten().fold(0f32, |m, x| m.max(x.abs()));
    assert!(largest > 0.0, "no gradient");
    let worst = a
        .iter()
        .flat_map(|(k, x)| x.iter().zip(&b[k]))
        .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
    worst / largest
}

/// The split step's logged terms to `terms_tolerance` (relative) and its network's gradient to
/// `tolerance` of the gradient's largest element, against the whole step's.
fn assert_split_matches(
    model: &ModelConfig,
    config: &TrainConfig,
    parts: usize,
    step: Step,
    (terms_tolerance, tolerance): (f64, f32),
) {
    // The whole step on one thread, as each part runs: how many threads a kernel shares its
    // sums among changes their rounding, and at `mini-16` the gradients amplify it.
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (terms_a, a) = one_thread.install(|| one_step(model, config, 1, step));
    let (terms_b, b) = one_step(model, config, parts, step);
    assert_eq!(
        terms_a.keys().collect::<Vec<_>>(),
        terms_b.keys().collect::<Vec<_>>()
    );
    for (name, x) in &terms_a {
        let y = terms_b[name];
        assert!(
            (x - y).abs() <= terms_tolerance * x.abs().max(1.0),
            "{name}: {x} whole, {y} in {parts} parts"
        );
    }
    let d = relative_difference(&a, &b);
    assert!(
        d <= tolerance,
        "the gradients differ by {d:.2e} in {parts} parts (tolerance {tolerance:.2e}, {})",
        match step {
            Step::V => "V step",
            Step::S => "S step",
        }
    );
}

/// Both steps of `config` at `tiny`, to 1e-5.
fn assert_both_steps_match(config: TrainConfig, parts: usize) {
    let model = ModelConfig::tiny();
    assert_split_matches(&model, &config, parts, Step::V, (1e-5, 1e-5));
    assert_split_matches(&model, &config, parts, Step::S, (1e-5, 1e-5));
}

fn with_batch(config: TrainConfig, batch_size: usize) -> TrainConfig {
    TrainConfig {
        batch_size,
        ..config
    }
}

#[test]
fn the_default_game_with_a_penalty_every_step_matches_in_two_parts() {
    assert_both_steps_match(with_batch(TrainConfig::default(), 8), 2);
}

#[test]
fn the_faces_recipe_matches_in_uneven_parts() {
    // Batch 7: V's parts have 3, 2 and 2 rows; S's triple batch of 9 rows, 3 per part.
    assert_both_steps_match(with_batch(Recipe::Faces.config(), 7), 3);
}

#[test]
fn paired_lessons_and_averaged_lessons_match() {
    let mut config = with_batch(Recipe::Cars.config(), 8);
    config.sv_pair_from = 0;
    config.sv_from_average = true;
    assert_both_steps_match(config, 2);
}

#[test]
fn the_logistic_game_with_r1_matches() {
    let mut config = with_batch(TrainConfig::default(), 6);
    config.adversarial.loss = AdversarialLoss::LogisticR1;
    config.adversarial.r1_gamma = 1.0;
    assert_both_steps_match(config, 2);
}

#[test]
fn more_parts_than_rows_use_fewer_parts() {
    // Batch 4: V's 4 parts of a row; S's triple batch of 6 rows in 4 parts, two of which have
    // none of the plain rows that L_fc mirrors.
    assert_both_steps_match(with_batch(TrainConfig::default(), 4), 4);
}

/// At `mini-16`, the reproduction's preset: the logged terms to 1e-5, as at `tiny`. Its
/// gradients are much more sensitive to rounding: the whole step on two threads differs from
/// the whole step on one by about 1.6e-4 (V) and 2.7e-3 (S) of their largest elements, where
/// the split matches the one-thread step to about 1.1e-5 (V) and 6.3e-4 (S) (AVX-512;
/// docs/performance.md, "One run on several cores"). The bounds are those with headroom.
#[test]
fn the_reproduction_preset_matches() {
    let model = ModelConfig::preset("mini-16").unwrap();
    let config = with_batch(Recipe::Faces.config(), 8);
    assert_split_matches(&model, &config, 2, Step::V, (1e-5, 5e-5));
    assert_split_matches(&model, &config, 2, Step::S, (1e-5, 2e-3));
    let mut no_imc = config.clone();
    no_imc.losses.imc = false;
    assert_split_matches(&model, &no_imc, 2, Step::V, (1e-5, 5e-5));
}

#[test]
fn an_augmenting_config_runs_unsplit_and_identically() {
    let mut config = with_batch(TrainConfig::default(), 6);
    config.adversarial.augment = AugmentConfig {
        translation: 0.125,
        ..AugmentConfig::default()
    };
    let mut whole = Trainer::new(ModelConfig::tiny(), config.clone(), 2, &CPU).unwrap();
    let mut split = Trainer::new(ModelConfig::tiny(), config, 2, &CPU).unwrap();
    split.set_parts(2).unwrap();
    assert_eq!(split.parts(), 1);
    assert_eq!(steps(&mut whole, 2), steps(&mut split, 2));
    assert_eq!(tensors(&whole), tensors(&split));
}

#[test]
fn a_non_finite_part_stops_the_step_before_any_update() {
    let config = with_batch(TrainConfig::default(), 6);
    let mut t = Trainer::new(ModelConfig::tiny(), config, 1, &CPU).unwrap();
    t.set_parts(2).unwrap();
    let before = tensors(&t);
    let (real, mirrored) = batch(0, 6, 32);
    // Only the second part's rows are poisoned: the first must not wait for it forever.
    let mask: Vec<f32> = (0..6)
        .flat_map(|i| vec![if i < 3 { 0.0 } else { f32::NAN }; 3 * 32 * 32])
        .collect();
    let poisoned = (real + Tensor::from_vec(mask, (6, 3, 32, 32), &CPU).unwrap()).unwrap();
    match t.step(&poisoned, &mirrored).unwrap_err() {
        TrainError::NonFinite { step: 0, .. } => {}
        other => panic!("expected NonFinite at step 0, got {other}"),
    }
    assert_eq!(t.step_count(), 0);
    assert_eq!(tensors(&t), before);
}

#[test]
fn zero_parts_is_refused() {
    let mut t = Trainer::new(ModelConfig::tiny(), TrainConfig::default(), 1, &CPU).unwrap();
    assert!(t.set_parts(0).is_err());
    t.set_parts(1).unwrap();
    assert_eq!(t.parts(), 1);
}

/// A split run is deterministic: resumed from a checkpoint in the same number of parts, it
/// repeats the uninterrupted split run bit for bit.
#[test]
fn a_split_run_resumes_exactly() {
    let config = with_batch(Recipe::Faces.config(), 6);
    let start = |t: &mut Trainer| t.set_parts(2).unwrap();
    let mut straight = Trainer::new(ModelConfig::tiny(), config.clone(), 4, &CPU).unwrap();
    start(&mut straight);
    let expected = steps(&mut straight, 4);
    let mut first = Trainer::new(ModelConfig::tiny(), config.clone(), 4, &CPU).unwrap();
    start(&mut first);
    assert_eq!(steps(&mut first, 2), expected[..2]);
    let mut resumed = Trainer::resume(&first.checkpoint().unwrap(), config, &CPU).unwrap();
    start(&mut resumed);
    let (b, r) = (6, 32);
    let tail: Vec<StepLosses> = (2..4)
        .map(|k| {
            let (real, mirrored) = batch(k, b, r);
            resumed.step(&real, &mirrored).unwrap()
        })
        .collect();
    assert_eq!(tail, expected[2..]);
    assert_eq!(tensors(&resumed), tensors(&straight));
}
