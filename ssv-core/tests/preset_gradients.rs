//! V's and S's weight gradients at the reproduction's preset (`mini-16`), whole networks: f32,
//! the dtype training runs in, against f64 copies of the same networks.
//!
//! The layer tests check each op against finite differences at small sizes in f64. The CPU
//! kernels pick their paths by dtype, channel count and the CPU (AVX-512 direct kernels,
//! gathered GEMM, or the generic route), so this checks the f32 paths a training run takes on
//! this machine, at the sizes it takes them, against the f64 route the layer tests verify.
//! Finite differences of the whole networks are no check at this size: with about 10^5 leaky
//! ReLUs, a step of 1e-5 or 1e-6 moves some across their kink and the central difference is off
//! by up to 1e-2 relative (on V's stem and first block: 1e-2 at a step of 1e-6, 2e-6 at 1e-7).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use ssv_core::rotation::rotation_matrices;
use ssv_core::{ModelConfig, SynthesisNet, ViewpointNet};

mod common;

const CPU: Device = Device::Cpu;

fn tensor(shape: &[usize], seed: u64) -> Tensor {
    common::uniform(shape, seed, DType::F64)
}

/// Every variable of `vars` redrawn in name order: weights (and S's constant) with unit
/// variance, as the equalized-lr layers store them; biases and the rest perturbed around their
/// initial values, so that no gradient is checked only at a special point.
fn reseed(vars: &VarMap) {
    let data = vars.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (i, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let noise = tensor(var.dims(), 1000 + i as u64)
            .to_dtype(var.dtype())
            .unwrap();
        let value = if name.ends_with("weight") || name.ends_with("constant") {
            (noise * 3f64.sqrt()).unwrap()
        } else {
            (var.as_tensor() + (noise * 0.1).unwrap()).unwrap()
        };
        var.set(&value).unwrap();
    }
}

/// `vars`' values cast into a second `VarMap` holding the same names in `dtype`.
fn copy_into(from: &VarMap, to: &VarMap) {
    let src = from.data().lock().unwrap();
    let dst = to.data().lock().unwrap();
    assert_eq!(src.len(), dst.len());
    for (name, var) in src.iter() {
        let d = &dst[name];
        d.set(&var.as_tensor().to_dtype(d.dtype()).unwrap())
            .unwrap();
    }
}

/// One network in both dtypes, with the same weights.
struct Pair<N> {
    vars64: VarMap,
    net64: N,
    vars32: VarMap,
    net32: N,
}

impl<N> Pair<N> {
    fn new(build: impl Fn(VarBuilder) -> N) -> Self {
        let (vars64, vars32) = (VarMap::new(), VarMap::new());
        let net64 = build(VarBuilder::from_varmap(&vars64, DType::F64, &CPU));
        let net32 = build(VarBuilder::from_varmap(&vars32, DType::F32, &CPU));
        reseed(&vars64);
        copy_into(&vars64, &vars32);
        Self {
            vars64,
            net64,
            vars32,
            net32,
        }
    }

    /// Checks every variable's gradient of `loss`, f32 against f64; returns how many.
    fn check(&self, loss: impl Fn(&N, DType) -> Tensor) -> usize {
        let scalar = |t: &Tensor| t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
        let grads64 = loss(&self.net64, DType::F64).backward().unwrap();
        let grads32 = loss(&self.net32, DType::F32).backward().unwrap();
        let norm = |t: &Tensor| {
            scalar(
                &t.to_dtype(DType::F64)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap(),
            )
            .sqrt()
        };
        let data64 = self.vars64.data().lock().unwrap();
        let data32 = self.vars32.data().lock().unwrap();
        // A variable the graph does not use (the bias of a conv that an instance norm follows:
        // the layer leaves it out) has no gradient; it counts as zero.
        let grad_of = |grads: &candle_core::backprop::GradStore, var: &Var| match grads
            .get(var.as_tensor())
        {
            Some(g) => g.to_dtype(DType::F64).unwrap(),
            None => var
                .as_tensor()
                .zeros_like()
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap(),
        };
        // The largest gradient sets the scale at which a near-zero one (a bias before an
        // instance norm, which the norm cancels) is compared.
        let scale = data64
            .values()
            .map(|var| norm(&grad_of(&grads64, var)))
            .fold(0.0, f64::max);
        assert!(scale > 0.0 && scale.is_finite(), "gradient scale {scale}");
        let mut names: Vec<&String> = data64.keys().collect();
        names.sort();
        for name in &names {
            let var = &data64[*name];
            let g64 = grad_of(&grads64, var);
            let g32 = grad_of(&grads32, &data32[*name]);
            let (n64, diff) = (norm(&g64), norm(&(&g32 - &g64).unwrap()));
            assert!(
                diff <= 1e-4 * n64 + 1e-6 * scale,
                "{name}: f32 gradient differs from f64 by {diff:.3e} (norm {n64:.3e})"
            );
        }
        names.len()
    }
}

/// A fixed random linear functional of every output: each head's gradient reaches the network.
fn weighted_sum(outputs: &[&Tensor], seed: u64) -> Tensor {
    outputs
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let w = tensor(t.dims(), seed + i as u64)
                .to_dtype(t.dtype())
                .unwrap();
            (*t * w).unwrap().sum_all().unwrap()
        })
        .reduce(|a, b| (a + b).unwrap())
        .unwrap()
}

#[test]
fn viewpoint_net_f32_gradients_at_mini_16_match_f64() {
    let cfg = ModelConfig::mini_16();
    let pair = Pair::new(|vb| ViewpointNet::new(&cfg.v, vb).unwrap());
    let r = cfg.v.resolution;
    // Four images, so that the minibatch-stddev channel couples them as in training.
    let images = tensor(&[4, 3, r, r], 7);
    let checked = pair.check(|v, dtype| {
        let out = v.forward(&images.to_dtype(dtype).unwrap()).unwrap();
        let mut outputs = vec![&out.score, &out.style];
        for head in out.heads.heads() {
            outputs.extend([&head.log_ccss, &head.sign_logits]);
        }
        weighted_sum(&outputs, 11)
    });
    assert!(checked > 20, "only {checked} variables");
}

#[test]
fn synthesis_net_f32_gradients_at_mini_16_match_f64() {
    synthesis_gradients_match(ModelConfig::mini_16());
}

/// The same with S lighting its own images (`mini-16-lit`): the shading's gradients too.
#[test]
fn shading_synthesis_net_f32_gradients_at_mini_16_lit_match_f64() {
    synthesis_gradients_match(ModelConfig::mini_16_lit());
}

fn synthesis_gradients_match(cfg: ModelConfig) {
    let s_cfg = cfg.s.clone().unwrap();
    let pair = Pair::new(|vb| SynthesisNet::new(&s_cfg, vb).unwrap());
    let angles = Tensor::new(&[[0.7f64, -0.3, 0.2], [-1.1, 0.5, -0.4]], &CPU).unwrap();
    let styles = tensor(&[2, s_cfg.style_dim()], 8);
    let checked = pair.check(|s, dtype| {
        let rotation = rotation_matrices(&angles.to_dtype(dtype).unwrap()).unwrap();
        let image = s
            .forward(&rotation, &styles.to_dtype(dtype).unwrap())
            .unwrap();
        weighted_sum(&[&image], 21)
    });
    assert!(checked > 20, "only {checked} variables");
}
