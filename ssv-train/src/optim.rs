//! Adam (Kingma & Ba 2015) over named variables, with a per-variable learning-rate scale (S's
//! mapping MLP learns at 0.01x) and a state that round-trips through checkpoints exactly.
//!
//! candle_nn's `AdamW` keeps its moments private, so a run could not be resumed exactly.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

use crate::config::AdamConfig;

#[derive(Debug)]
struct Param {
    name: String,
    var: Var,
    lr_scale: f64,
    m: Tensor,
    v: Tensor,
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
        let correction1 = 1.0 - beta1.powi(t);
        let correction2 = 1.0 - beta2.powi(t);
        for p in &mut self.params {
            let Some(g) = grads.get(p.var.as_tensor()) else {
                continue;
            };
            let g = g.detach();
            p.m = ((&p.m * beta1)? + (&g * (1.0 - beta1))?)?;
            p.v = ((&p.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&p.m / correction1)?;
            let v_hat = (&p.v / correction2)?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next = (p.var.as_tensor().detach() - (update * (lr * p.lr_scale))?)?;
            p.var.set(&next)?;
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
