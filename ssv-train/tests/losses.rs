//! Each loss term on a tiny case computed by hand or by an independent route.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use ssv_core::viewpoint::{AngleHead, ViewpointHeads, ViewpointTargets};
use ssv_core::{ModelConfig, VOutput, Viewpoint, ViewpointNet};
use ssv_train::losses::{self, flip_horizontal};
use ssv_train::perceptual::Perceptual;

const CPU: Device = Device::Cpu;

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Every angle predicts `p = (0.25, 0.75)` and the given sign logits.
fn output(batch: usize, sign_logits: [f64; 4], style: &[f64]) -> VOutput {
    let head = || AngleHead {
        log_ccss: Tensor::new(&[[0.25f64.ln(), 0.75f64.ln()]], &CPU)
            .unwrap()
            .repeat((batch, 1))
            .unwrap(),
        sign_logits: Tensor::new(&[sign_logits], &CPU)
            .unwrap()
            .repeat((batch, 1))
            .unwrap(),
    };
    VOutput {
        score: Tensor::zeros(batch, DType::F64, &CPU).unwrap(),
        style: Tensor::new(style, &CPU)
            .unwrap()
            .reshape((1, ()))
            .unwrap()
            .repeat((batch, 1))
            .unwrap(),
        heads: ViewpointHeads {
            azimuth: head(),
            elevation: head(),
            tilt: head(),
        },
    }
}

fn entropy_term() -> f64 {
    -(0.25f64 * 0.25f64.ln() + 0.75 * 0.75f64.ln())
}

fn log_sum_exp(xs: [f64; 4]) -> f64 {
    xs.iter().map(|x| x.exp()).sum::<f64>().ln()
}

#[test]
fn l_dis_wasserstein_and_drift_by_hand() {
    let (_vars, v) = tiny_v();
    let c_real = Tensor::new(&[1.0f64, 3.0], &CPU).unwrap();
    let c_fake = Tensor::new(&[0.5f64, -0.5], &CPU).unwrap();
    let (real, fake) = (seeded((2, 3, 32, 32), 3), seeded((2, 3, 32, 32), 4));
    // -mean(c_real) + mean(c_fake) = -2 + 0; mean(c_real^2) = 5; no penalty on a lazy step.
    let terms = losses::l_dis(&v, &c_real, &c_fake, &real, &fake, None).unwrap();
    assert_eq!(scalar(&terms.wasserstein), -2.0);
    assert_eq!(scalar(&terms.drift), 5.0);
    assert!(terms.gradient_penalty.is_none());
    // On a penalty step the penalty is WGAN-GP's at the given interpolation weights.
    let eps = Tensor::new(&[0.3f64, 0.8], &CPU).unwrap();
    let terms = losses::l_dis(&v, &c_real, &c_fake, &real, &fake, Some(&eps)).unwrap();
    assert_eq!(
        scalar(&terms.gradient_penalty.unwrap()),
        scalar(&losses::gradient_penalty(&v, &real, &fake, &eps).unwrap())
    );
    assert_eq!(scalar(&losses::l_adv(&c_fake).unwrap()), 0.0);
    assert_eq!(scalar(&losses::l_adv(&c_real).unwrap()), -2.0);
}

#[test]
fn l_sv_by_hand() {
    // Target 60 deg everywhere: ccss (0.25, 0.75), class 0; prediction p = (0.25, 0.75) and
    // zero sign logits, so per angle the loss is the entropy plus ln 4.
    let out = output(2, [0.0; 4], &[1.0, 1.0]);
    let v = Viewpoint::from_deg(60.0, 60.0, 60.0);
    let targets = ViewpointTargets::new(&[v, v], &CPU).unwrap();
    let z = Tensor::new(&[[0.0f64, 1.0], [0.0, 1.0]], &CPU).unwrap();
    let sv = losses::l_sv(&out, &z, &targets).unwrap();
    assert!((scalar(&sv.style) - 0.5).abs() < 1e-12);
    let expected = 3.0 * (entropy_term() + 4f64.ln());
    assert!(
        (scalar(&sv.viewpoint) - expected).abs() < 1e-6,
        "{}",
        scalar(&sv.viewpoint)
    );
    let pair = losses::l_sv_pair(&out, &z, &targets).unwrap();
    assert_eq!(scalar(&pair.viewpoint), scalar(&sv.viewpoint));
}

#[test]
fn l_sym_by_hand() {
    // V predicts class 0 with logits (2, 0, 0, 0) for the image and, unchanged, for its
    // mirror. The mirror's targets flip azimuth and tilt to class 1, keep elevation at 0.
    let logits = [2.0, 0.0, 0.0, 0.0];
    let out = output(1, logits, &[0.5, -0.5]);
    let mirrored = output(1, logits, &[0.0, 0.0]);
    let ce = |class: usize| log_sum_exp(logits) - logits[class];
    let expected = 3.0 * entropy_term() + 2.0 * ce(1) + ce(0);
    let sym = losses::l_sym(&out, &mirrored, false).unwrap();
    assert!(
        (scalar(&sym) - expected).abs() < 1e-6,
        "{} vs {expected}",
        scalar(&sym)
    );
    // The paper's style part: mean((0 - 0.5)^2, (0 + 0.5)^2) = 0.25.
    let with_style = losses::l_sym(&out, &mirrored, true).unwrap();
    assert!((scalar(&with_style) - expected - 0.25).abs() < 1e-6);
}

/// Features = the pixels themselves, so the cosine is computable by hand.
struct Identity;

impl Perceptual for Identity {
    fn features(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        Ok(images.clone())
    }
    fn describe(&self) -> String {
        "identity".into()
    }
}

#[test]
fn l_imc_by_hand() {
    let a = Tensor::new(&[1.0f64, 0.0, 0.0, 0.0], &CPU)
        .unwrap()
        .reshape((1, 1, 2, 2))
        .unwrap();
    let b = Tensor::new(&[1.0f64, 1.0, 0.0, 0.0], &CPU)
        .unwrap()
        .reshape((1, 1, 2, 2))
        .unwrap();
    let imc = losses::l_imc(&Identity, &a, &b).unwrap();
    assert!((scalar(&imc) - (1.0 - 0.5f64.sqrt())).abs() < 1e-9);
    let same = losses::l_imc(&Identity, &b, &(&b * 3.0).unwrap()).unwrap();
    assert!(scalar(&same).abs() < 1e-9, "the cosine ignores scale");
}

#[test]
fn l_fc_by_hand_and_detached() {
    // flip(images) is (3, 0.5) against zeros: smooth L1 (2.5 + 0.125) / 2.
    let images = Var::new(&[[[[0.5f64, 3.0]]]], &CPU).unwrap();
    let flipped_view = Var::new(&[[[[0.0f64, 0.0]]]], &CPU).unwrap();
    let fc = losses::l_fc(flipped_view.as_tensor(), images.as_tensor()).unwrap();
    assert!((scalar(&fc) - 1.3125).abs() < 1e-12);
    let grads = fc.backward().unwrap();
    assert!(
        grads.get(images.as_tensor()).is_none(),
        "the mirrored image is a fixed target"
    );
    let g: Vec<f64> = grads
        .get(flipped_view.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    // d/da of the mean: (a - 3) / 2 clipped to -1/2, (a - 0.5) / 2.
    assert!(
        (g[0] + 0.5).abs() < 1e-12 && (g[1] + 0.25).abs() < 1e-12,
        "{g:?}"
    );
    let x = Tensor::arange(0f32, 6., &CPU)
        .unwrap()
        .reshape((1, 1, 2, 3))
        .unwrap();
    let flipped: Vec<f32> = flip_horizontal(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(flipped, [2., 1., 0., 5., 4., 3.]);
}

/// N(0, 1) values from a fixed seed: finite differences across a leaky-ReLU kink would fail
/// at random, so every input of these tests is reproducible.
fn seeded(shape: (usize, usize, usize, usize), seed: u64) -> Tensor {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = shape.0 * shape.1 * shape.2 * shape.3;
    let v: Vec<f64> = (0..n)
        .map(|_| rand_distr::StandardNormal.sample(&mut rng))
        .collect();
    Tensor::from_vec(v, shape, &CPU).unwrap()
}

/// The tiny preset's V in f64, with weights drawn from a fixed seed.
fn tiny_v() -> (VarMap, ViewpointNet) {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let vars = VarMap::new();
    let cfg = ModelConfig::tiny().v;
    let v = ViewpointNet::new(&cfg, VarBuilder::from_varmap(&vars, DType::F64, &CPU)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let data = vars.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names.into_iter().filter(|n| n.ends_with("weight")) {
        let var = &data[name];
        let w: Vec<f64> = (0..var.elem_count())
            .map(|_| rand_distr::StandardNormal.sample(&mut rng))
            .collect();
        var.set(&Tensor::from_vec(w, var.shape(), &CPU).unwrap())
            .unwrap();
    }
    drop(data);
    (vars, v)
}

#[test]
fn gradient_penalty_value_matches_finite_difference_input_gradients() {
    let (_vars, v) = tiny_v();
    let r = 32;
    let real = seeded((2, 3, r, r), 1);
    let fake = seeded((2, 3, r, r), 2);
    let eps = Tensor::new(&[0.3f64, 0.8], &CPU).unwrap();
    let gp = scalar(&losses::gradient_penalty(&v, &real, &fake, &eps).unwrap());
    // Independent route: rebuild grad_x c with a separate backward and check it against a
    // central difference along a random direction, then form the penalty from its norms.
    let x_hat = (&fake
        + ((&real - &fake)
            .unwrap()
            .broadcast_mul(&eps.reshape((2, 1, 1, 1)).unwrap()))
        .unwrap())
    .unwrap();
    let xv = Var::from_tensor(&x_hat).unwrap();
    let score = v.forward(xv.as_tensor()).unwrap().score;
    let grad = score
        .sum_all()
        .unwrap()
        .backward()
        .unwrap()
        .get(xv.as_tensor())
        .unwrap()
        .clone();
    let u = seeded(x_hat.dims4().unwrap(), 99);
    let h = 1e-6;
    let total = |x: &Tensor| scalar(&v.forward(x).unwrap().score.sum_all().unwrap());
    let fd = (total(&(&x_hat + (&u * h).unwrap()).unwrap())
        - total(&(&x_hat - (&u * h).unwrap()).unwrap()))
        / (2.0 * h);
    let analytic = scalar(&(&grad * &u).unwrap().sum_all().unwrap());
    assert!(
        (fd - analytic).abs() < 1e-6 * (1.0 + analytic.abs()),
        "{fd} vs {analytic}"
    );
    let norms: Vec<f64> = grad
        .sqr()
        .unwrap()
        .flatten_from(1)
        .unwrap()
        .sum(1)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_vec1()
        .unwrap();
    let expected = norms.iter().map(|n| (n - 1.0).powi(2)).sum::<f64>() / 2.0;
    assert!(
        (gp - expected).abs() < 1e-9 * (1.0 + expected),
        "{gp} vs {expected}"
    );
}

#[test]
fn gradient_penalty_weight_gradients_match_finite_differences() {
    // The penalty's gradient w.r.t. V's weights is a double backward (it differentiates
    // grad_x c); compare it with central differences of the penalty itself.
    let (vars, v) = tiny_v();
    let r = 32;
    let real = seeded((2, 3, r, r), 3);
    let fake = seeded((2, 3, r, r), 4);
    let eps = Tensor::new(&[0.25f64, 0.6], &CPU).unwrap();
    check_weight_gradients(&vars, || {
        losses::gradient_penalty(&v, &real, &fake, &eps).unwrap()
    });
}

#[test]
fn r1_value_matches_finite_difference_input_gradients() {
    let (_vars, v) = tiny_v();
    let real = seeded((2, 3, 32, 32), 5);
    let r1 = scalar(&losses::r1_penalty(&v, &real).unwrap());
    // Independent route: per image, ||grad_x c||^2 is the squared derivative of c along the
    // gradient's own unit direction. V's minibatch stddev couples the images, so each image is
    // moved within its batch and the batch's summed score is differenced.
    let xv = Var::from_tensor(&real).unwrap();
    let score = v.forward(xv.as_tensor()).unwrap().score;
    let grad = score.sum_all().unwrap().backward().unwrap();
    let grad = grad.get(xv.as_tensor()).unwrap().clone();
    let h = 1e-6;
    let c = |x: &Tensor| scalar(&v.forward(x).unwrap().score.sum_all().unwrap());
    let mut expected = 0.0;
    for i in 0..2 {
        let mut mask = vec![0f64; 2];
        mask[i] = 1.0;
        let mask = Tensor::from_vec(mask, (2, 1, 1, 1), &CPU).unwrap();
        let g = grad.broadcast_mul(&mask).unwrap();
        let norm = scalar(&g.sqr().unwrap().sum_all().unwrap()).sqrt();
        let u = (g / norm).unwrap();
        let fd = (c(&(&real + (&u * h).unwrap()).unwrap())
            - c(&(&real - (&u * h).unwrap()).unwrap()))
            / (2.0 * h);
        expected += fd * fd / 2.0;
    }
    assert!(
        (r1 - expected).abs() < 1e-6 * (1.0 + expected),
        "{r1} vs {expected}"
    );
}

#[test]
fn r1_weight_gradients_match_finite_differences() {
    // As for the WGAN-GP penalty: a double backward, against central differences of R1.
    let (vars, v) = tiny_v();
    let real = seeded((2, 3, 32, 32), 6);
    check_weight_gradients(&vars, || losses::r1_penalty(&v, &real).unwrap());
}

/// Autograd's gradient of `loss()` against central differences at three entries of five of
/// V's weight tensors, from the stem to the score.
fn check_weight_gradients(vars: &VarMap, loss: impl Fn() -> Tensor) {
    let grads = loss().backward().unwrap();
    let data = vars.data().lock().unwrap();
    let mut checked = 0;
    for name in [
        "stem.weight",
        "blocks.0.conv1.weight",
        "final.conv1.weight",
        "final.conv2.weight",
        "score.weight",
    ] {
        let var = data
            .get(name)
            .unwrap_or_else(|| panic!("no variable {name}"));
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"))
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let w0 = var.as_tensor().copy().unwrap();
        let n = w0.elem_count();
        for k in [0, n / 3, n - 1] {
            let h = 1e-5;
            let mut bump = vec![0f64; n];
            bump[k] = h;
            let bump = Tensor::from_vec(bump, w0.shape(), &CPU).unwrap();
            var.set(&(&w0 + &bump).unwrap()).unwrap();
            let plus = scalar(&loss());
            var.set(&(&w0 - &bump).unwrap()).unwrap();
            let minus = scalar(&loss());
            var.set(&w0).unwrap();
            let fd = (plus - minus) / (2.0 * h);
            assert!(
                (fd - g[k]).abs() < 1e-5 * (1.0 + fd.abs()),
                "{name}[{k}]: autograd {} vs finite differences {fd}",
                g[k]
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 15);
}

#[test]
fn softplus_and_the_logistic_losses_by_hand() {
    let x = Tensor::new(&[0.0f64, 2.0, -3.0, 800.0, -800.0], &CPU).unwrap();
    let sp: Vec<f64> = losses::softplus(&x).unwrap().to_vec1().unwrap();
    let expected = [
        2f64.ln(),
        (1.0 + 2f64.exp()).ln(),
        (1.0 + (-3f64).exp()).ln(),
        800.0,
        0.0,
    ];
    for (a, b) in sp.iter().zip(expected) {
        assert!((a - b).abs() < 1e-12, "{sp:?}");
    }
    let real = Tensor::new(&[1.0f64, -2.0], &CPU).unwrap();
    let fake = Tensor::new(&[0.5f64, 3.0], &CPU).unwrap();
    let ln1pe = |t: f64| (1.0 + t.exp()).ln();
    // mean softplus(-c_real) + mean softplus(c_fake).
    let dis = (ln1pe(-1.0) + ln1pe(2.0)) / 2.0 + (ln1pe(0.5) + ln1pe(3.0)) / 2.0;
    assert!((scalar(&losses::l_dis_logistic(&real, &fake).unwrap()) - dis).abs() < 1e-12);
    let adv = (ln1pe(-0.5) + ln1pe(-3.0)) / 2.0;
    assert!((scalar(&losses::l_adv_logistic(&fake).unwrap()) - adv).abs() < 1e-12);
}

#[test]
fn softplus_gradient_is_the_sigmoid() {
    let x = Var::new(&[-30.0f64, -1.5, 0.0, 0.7, 40.0], &CPU).unwrap();
    let grads = losses::softplus(x.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g: Vec<f64> = grads.get(x.as_tensor()).unwrap().to_vec1().unwrap();
    for (xi, gi) in [-30.0f64, -1.5, 0.0, 0.7, 40.0].iter().zip(g) {
        let sigmoid = 1.0 / (1.0 + (-xi).exp());
        assert!((gi - sigmoid).abs() < 1e-12, "x {xi}: {gi} vs {sigmoid}");
    }
}
