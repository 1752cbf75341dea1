//! Adam (Kingma & Ba 2015) over named variables, with a per-variable learning-rate scale (S's
//! mapping MLP learns at 0.01x) and a state that round-trips through checkpoints exactly.
//!
//! candle_nn's `AdamW` keeps its moments private, so a run could not be resumed exactly.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, Layout, Result, Storage, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;

use crate::config::AdamConfig;

#[derive(Debug)]
struct Param {
    name: String,
    var: Var,
    lr_scale: f64,
    m: Tensor,
    v: Tensor,
}

/// One step's factors: `m_hat = m * inv_correction1` (candle divides by a scalar as a
/// multiply by its inverse, and the host path rounds the same way).
struct Coefficients {
    beta1: f64,
    beta2: f64,
    inv_correction1: f64,
    inv_correction2: f64,
    eps: f64,
}

/// The update as tensor ops, for any device and dtype.
fn update_with_ops(p: &mut Param, g: &Tensor, k: &Coefficients, step: f64) -> Result<()> {
    p.m = ((&p.m * k.beta1)? + (g * (1.0 - k.beta1))?)?;
    p.v = ((&p.v * k.beta2)? + (g.sqr()? * (1.0 - k.beta2))?)?;
    let m_hat = (&p.m * k.inv_correction1)?;
    let v_hat = (&p.v * k.inv_correction2)?;
    let update = (m_hat / (v_hat.sqrt()? + k.eps)?)?;
    let next = (p.var.as_tensor().detach() - (update * step)?)?;
    p.var.set(&next)
}

/// The same update in one pass over contiguous f32 host memory, element by element with the
/// roundings of [`update_with_ops`] (tested equal to it, value for value). The ops make about
/// a dozen passes, each into a fresh tensor, a measurable part of a V step (docs/performance.md).
/// Returns false, touching nothing, where the tensors are not contiguous f32 on the CPU.
fn update_on_host(p: &mut Param, g: &Tensor, k: &Coefficients, step: f64) -> Result<bool> {
    let (shape, device) = (p.var.shape().clone(), p.var.device().clone());
    let (b1, b2) = (k.beta1 as f32, k.beta2 as f32);
    let (a1, a2) = ((1.0 - k.beta1) as f32, (1.0 - k.beta2) as f32);
    let (c1, c2) = (k.inv_correction1 as f32, k.inv_correction2 as f32);
    let (eps, step) = (k.eps as f32, step as f32);
    let (m, v, w) = {
        let (gs, gl) = g.storage_and_layout();
        let (ws, wl) = p.var.as_tensor().storage_and_layout();
        let (ms, ml) = p.m.storage_and_layout();
        let (vs, vl) = p.v.storage_and_layout();
        let (Some(g), Some(w), Some(m), Some(v)) = (
            host_f32(&gs, gl),
            host_f32(&ws, wl),
            host_f32(&ms, ml),
            host_f32(&vs, vl),
        ) else {
            return Ok(false);
        };
        let n = w.len();
        let (mut m1, mut v1, mut w1) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        const CHUNK: usize = 1 << 14;
        m1.par_chunks_mut(CHUNK)
            .zip(v1.par_chunks_mut(CHUNK))
            .zip(w1.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(c, ((m1, v1), w1))| {
                let at = c * CHUNK;
                for (i, ((m1, v1), w1)) in m1.iter_mut().zip(v1).zip(w1).enumerate() {
                    let (g, j) = (g[at + i], at + i);
                    *m1 = m[j] * b1 + g * a1;
                    *v1 = v[j] * b2 + g * g * a2;
                    let update = (*m1 * c1) / ((*v1 * c2).sqrt() + eps);
                    *w1 = w[j] - update * step;
                }
            });
        (m1, v1, w1)
    };
    p.m = Tensor::from_vec(m, shape.clone(), &device)?;
    p.v = Tensor::from_vec(v, shape.clone(), &device)?;
    p.var.set(&Tensor::from_vec(w, shape, &device)?)?;
    Ok(true)
}

/// A contiguous f32 host tensor's elements.
fn host_f32<'a>(storage: &'a Storage, layout: &Layout) -> Option<&'a [f32]> {
    match storage {
        Storage::Cpu(CpuStorage::F32(data)) => layout
            .contiguous_offsets()
            .map(|(start, end)| &data[start..end]),
        _ => None,
    }
}

/// Adam over a fixed, name-sorted set of variables.
#[derive(Debug)]
pub struct Adam {
    config: AdamConfig,
    params: Vec<Param>,
    /// Updates applied so far (bias correction uses it).
    t: u64,
}

impl Adam {
    /// Every variable of `vars`; `lr_scale(name)` scales its learning rate.
    pub fn new(vars: &VarMap, config: AdamConfig, lr_scale: impl Fn(&str) -> f64) -> Result<Self> {
        let data = vars.data().lock().expect("VarMap lock poisoned");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let params = names
            .into_iter()
            .map(|name| {
                let var = data[name].clone();
                Ok(Param {
                    name: name.clone(),
                    lr_scale: lr_scale(name),
                    m: var.zeros_like()?,
                    v: var.zeros_like()?,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            config,
            params,
            t: 0,
        })
    }

    pub fn steps(&self) -> u64 {
        self.t
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// One update from `grads`; variables without a gradient are left alone (moments too).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.config;
        let t = self.t as i32;
        let k = Coefficients {
            beta1,
            beta2,
            inv_correction1: 1.0 / (1.0 - beta1.powi(t)),
            inv_correction2: 1.0 / (1.0 - beta2.powi(t)),
            eps,
        };
        for p in &mut self.params {
            let Some(g) = grads.get(p.var.as_tensor()) else {
                continue;
            };
            let step = lr * p.lr_scale;
            if !update_on_host(p, g, &k, step)? {
                update_with_ops(p, &g.detach(), &k, step)?;
            }
        }
        Ok(())
    }

    /// The moments as `{prefix}.m.{name}` / `{prefix}.v.{name}` tensors.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .flat_map(|p| {
                [
                    (format!("{prefix}.m.{}", p.name), p.m.clone()),
                    (format!("{prefix}.v.{}", p.name), p.v.clone()),
                ]
            })
            .collect()
    }

    /// Restores what [`Self::state`] wrote and the step count; every moment must be present
    /// with its variable's shape.
    pub fn load_state(
        &mut self,
        prefix: &str,
        tensors: &HashMap<String, Tensor>,
        t: u64,
    ) -> Result<()> {
        for p in &mut self.params {
            for (kind, slot) in [("m", &mut p.m), ("v", &mut p.v)] {
                let key = format!("{prefix}.{kind}.{}", p.name);
                let Some(saved) = tensors.get(&key) else {
                    candle_core::bail!("optimiser state: missing tensor {key}")
                };
                if saved.dims() != p.var.dims() {
                    candle_core::bail!(
                        "optimiser state: {key} has shape {:?}, its variable {:?}",
                        saved.dims(),
                        p.var.dims()
                    )
                }
                *slot = saved.to_device(p.var.device())?.to_dtype(p.var.dtype())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// Adam's update written out on the host for one scalar.
    fn host_adam(grads: &[f64], cfg: &AdamConfig, scale: f64, x0: f64) -> f64 {
        let (mut x, mut m, mut v) = (x0, 0.0, 0.0);
        for (i, g) in grads.iter().enumerate() {
            let t = (i + 1) as i32;
            m = cfg.beta1 * m + (1.0 - cfg.beta1) * g;
            v = cfg.beta2 * v + (1.0 - cfg.beta2) * g * g;
            let (mh, vh) = (m / (1.0 - cfg.beta1.powi(t)), v / (1.0 - cfg.beta2.powi(t)));
            x -= cfg.lr * scale * mh / (vh.sqrt() + cfg.eps);
        }
        x
    }

    #[test]
    fn matches_the_host_formula_with_per_variable_scales() {
        let d = Device::Cpu;
        let vars = VarMap::new();
        let a = vars
            .get(1, "mapping.a", candle_nn::Init::Const(1.0), DType::F64, &d)
            .unwrap();
        let b = vars
            .get(1, "b", candle_nn::Init::Const(-2.0), DType::F64, &d)
            .unwrap();
        let cfg = AdamConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
        };
        let mut opt = Adam::new(&vars, cfg.clone(), |n| {
            if n.starts_with("mapping.") {
                0.01
            } else {
                1.0
            }
        })
        .unwrap();
        // loss = a^2 + 3 b: gradients 2a and 3.
        let (mut ga, mut gb) = (vec![], vec![]);
        for _ in 0..5 {
            let av = a.flatten_all().unwrap().to_vec1::<f64>().unwrap()[0];
            ga.push(2.0 * av);
            gb.push(3.0);
            let loss = (a.sqr().unwrap() + (&b * 3.0).unwrap())
                .unwrap()
                .sum_all()
                .unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
        }
        let got = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap()[0];
        assert!((got(&a) - host_adam(&ga, &cfg, 0.01, 1.0)).abs() < 1e-12);
        assert!((got(&b) - host_adam(&gb, &cfg, 1.0, -2.0)).abs() < 1e-12);
    }

    /// The host pass against the tensor ops, over several steps of random gradients (three
    /// chunks of the pass, a partial last one) and a mapping-layer learning-rate scale.
    #[test]
    fn the_host_pass_equals_the_tensor_ops() {
        let d = Device::Cpu;
        let n = (1 << 15) + 123;
        let cfg = AdamConfig::default();
        let w0 = Tensor::randn(0f32, 1., n, &d).unwrap();
        let fresh = |name: &str| Param {
            name: name.into(),
            var: Var::from_tensor(&w0).unwrap(),
            lr_scale: 0.01,
            m: w0.zeros_like().unwrap(),
            v: w0.zeros_like().unwrap(),
        };
        let (mut host, mut ops) = (fresh("host"), fresh("ops"));
        for t in 1..=4 {
            let g = Tensor::randn(0f32, 1., n, &d).unwrap();
            let k = Coefficients {
                beta1: cfg.beta1,
                beta2: cfg.beta2,
                inv_correction1: 1.0 / (1.0 - cfg.beta1.powi(t)),
                inv_correction2: 1.0 / (1.0 - cfg.beta2.powi(t)),
                eps: cfg.eps,
            };
            let step = cfg.lr * 0.01;
            assert!(update_on_host(&mut host, &g, &k, step).unwrap());
            update_with_ops(&mut ops, &g, &k, step).unwrap();
            let flat = |t: &Tensor| t.to_vec1::<f32>().unwrap();
            for (what, a, b) in [
                ("weight", host.var.as_tensor(), ops.var.as_tensor()),
                ("m", &host.m, &ops.m),
                ("v", &host.v, &ops.v),
            ] {
                let (a, b) = (flat(a), flat(b));
                let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
                assert_eq!(differ, 0, "{what} after step {t}: {differ} of {n} differ");
            }
        }
        // f64 (the tests' reference dtype) has no host pass.
        let mut p = fresh("f64");
        p.var = Var::from_tensor(&w0.to_dtype(DType::F64).unwrap()).unwrap();
        let g = p.var.as_tensor().ones_like().unwrap();
        let k = Coefficients {
            beta1: 0.9,
            beta2: 0.99,
            inv_correction1: 1.0,
            inv_correction2: 1.0,
            eps: 1e-8,
        };
        assert!(!update_on_host(&mut p, &g, &k, 0.1).unwrap());
    }

    #[test]
    fn state_round_trips() {
        let d = Device::Cpu;
        let vars = VarMap::new();
        let x = vars
            .get((2, 2), "x", candle_nn::Init::Const(1.0), DType::F32, &d)
            .unwrap();
        let mut opt = Adam::new(&vars, AdamConfig::default(), |_| 1.0).unwrap();
        opt.step(&x.sqr().unwrap().sum_all().unwrap().backward().unwrap())
            .unwrap();
        let saved: HashMap<String, Tensor> = opt.state("train.adam").into_iter().collect();
        assert!(saved.contains_key("train.adam.m.x") && saved.contains_key("train.adam.v.x"));
        let mut fresh = Adam::new(&vars, AdamConfig::default(), |_| 1.0).unwrap();
        fresh.load_state("train.adam", &saved, opt.steps()).unwrap();
        assert_eq!(fresh.steps(), 1);
        let err = fresh
            .load_state("train.other", &saved, 1)
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing tensor train.other.m.x"), "{err}");
    }
}
