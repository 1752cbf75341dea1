//! The alternating optimisation of supplementary B: a V step with S frozen, then an S step
//! with V frozen, each with its own Adam, plus the moving average of S.
//!
//! Variables live in three `VarMap`s whose names are the checkpoint's (`v.`, `s.`, `s_ema.`).
//! The frozen network of each step is the same network built on detached views of the other's
//! variables: the optimiser writes variables in place, so the views always see the current
//! weights, and backward never spends time on the frozen network's weight gradients.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use ssv_core::checkpoint::{prefix, Checkpoint};
use ssv_core::rotation::rotation_matrices_from_cos_sin;
use ssv_core::{Lit, ModelConfig, SConfig, SynthesisNet, VConfig, ViewpointNet};

use super::split::{self, Split};
use crate::augment;
use crate::config::{AdversarialLoss, TrainConfig};
use crate::error::{Result, TrainError};
use crate::losses;
use crate::optim::Adam;
use crate::perceptual::{self, Perceptual};
use crate::sampling::{self, Purpose, Synthetic};

/// Metadata keys of the training state in a run checkpoint (see `weights-format.md`).
pub mod keys {
    pub const STATE: &str = "ssv.train.state";
    pub const CONFIG: &str = "ssv.train.config";
}

const ADAM_V: &str = "train.adam_v";
const ADAM_S: &str = "train.adam_s";

/// Scalars a run needs besides tensors: with these, the next step is fully determined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainState {
    /// Steps completed.
    pub step: u64,
    /// Seeds the per-step random streams ([`crate::sampling::rng`]) and the data order.
    pub seed: u64,
    pub adam_v_steps: u64,
    pub adam_s_steps: u64,
}

impl TrainState {
    /// The training state a checkpoint's metadata holds (`None`: a weights-only checkpoint).
    pub fn of(checkpoint: &Checkpoint) -> Result<Option<Self>> {
        metadata_json(checkpoint, keys::STATE)
    }
}

/// The training config a run checkpoint's metadata holds (`None`: a weights-only checkpoint).
pub fn saved_config(checkpoint: &Checkpoint) -> Result<Option<TrainConfig>> {
    metadata_json(checkpoint, keys::CONFIG)
}

/// The JSON value of metadata `key`, parsed (`None` where the checkpoint lacks it).
fn metadata_json<T: serde::de::DeserializeOwned>(
    checkpoint: &Checkpoint,
    key: &str,
) -> Result<Option<T>> {
    checkpoint
        .extra_metadata
        .get(key)
        .map(|s| serde_json::from_str(s).map_err(|e| TrainError::Config(format!("{key}: {e}"))))
        .transpose()
}

/// Every loss term of one step (unweighted, by name) and the two weighted totals.
#[derive(Debug, Clone, PartialEq)]
pub struct StepLosses {
    /// The step these losses were computed at (before its update).
    pub step: u64,
    pub loss_v: f64,
    pub loss_s: f64,
    pub terms: BTreeMap<String, f64>,
}

/// Accumulates a weighted total and the unweighted terms, refusing non-finite values.
///
/// `part` is the share of the batch these terms are means over (1 for a whole batch): the
/// total and the logged terms are scaled by it, so that the parts of a split batch add up to
/// the whole batch's.
struct Totals {
    step: u64,
    part: f64,
    total: Option<Tensor>,
    terms: BTreeMap<String, f64>,
}

/// A step's loss value, its gradients (none when every term is switched off) and its terms.
type Finished = (f64, Option<GradStore>, BTreeMap<String, f64>);

impl Totals {
    fn new(step: u64, part: f64) -> Self {
        Self {
            step,
            part,
            total: None,
            terms: BTreeMap::new(),
        }
    }

    fn value(&self, name: &str, term: &Tensor) -> Result<f64> {
        let value = term.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if !value.is_finite() {
            return Err(TrainError::NonFinite {
                term: name.into(),
                value,
                step: self.step,
            });
        }
        Ok(value)
    }

    fn add(&mut self, name: &str, term: &Tensor, weight: f64) -> Result<()> {
        self.add_share(name, term, weight, self.part)
    }

    /// [`Self::add`] for a term that is a mean over another share of the batch than `part`.
    fn add_share(&mut self, name: &str, term: &Tensor, weight: f64, share: f64) -> Result<()> {
        let value = self.value(name, term)?;
        self.terms.insert(name.into(), value * share);
        let weighted = (term * (weight * share))?;
        self.total = Some(match self.total.take() {
            None => weighted,
            Some(t) => (t + weighted)?,
        });
        Ok(())
    }

    /// The total's value, and its gradients (none when every term is switched off).
    fn finish(mut self, total_name: &str) -> Result<Finished> {
        let Some(total) = self.total.take() else {
            return Ok((0.0, None, self.terms));
        };
        let value = self.value(total_name, &total)?;
        let grads = total.backward()?;
        Ok((value, Some(grads), self.terms))
    }
}

/// The random draws of a V step, all made before its losses so that the parts of a split
/// batch take their rows of the whole batch's draws.
struct VDraws {
    synth: Synthetic,
    eps: Tensor,
    /// L_sv's crop jitter, when L_sv learns from moved images.
    shifts: Option<sampling::Shifts>,
}

impl VDraws {
    /// Rows `range` of every draw.
    fn narrow(&self, range: &Range<usize>) -> Result<Self> {
        let rows: Vec<usize> = range.clone().collect();
        Ok(Self {
            synth: self.synth.select(&rows)?,
            eps: self.eps.narrow(0, range.start, range.len())?,
            shifts: self
                .shifts
                .as_ref()
                .map(|s| s.narrow(range.start, range.len())),
        })
    }
}

/// The parts' results added up, in rank order.
fn add_up(parts: Vec<Finished>, vars: &VarMap) -> Result<Finished> {
    let mut value = 0.0;
    let mut terms = BTreeMap::new();
    let mut stores = Vec::with_capacity(parts.len());
    for (v, grads, part_terms) in parts {
        value += v;
        for (name, t) in part_terms {
            *terms.entry(name).or_insert(0.0) += t;
        }
        stores.extend(grads);
    }
    let grads = match stores.is_empty() {
        true => None,
        false => Some(split::sum_gradients(&stores, vars)?),
    };
    Ok((value, grads, terms))
}

/// V, S, the moving average of S, both optimisers and the step counter.
pub struct Trainer {
    model: ModelConfig,
    pub(crate) s_config: SConfig,
    config: TrainConfig,
    device: Device,
    /// Steps completed.
    step: u64,
    seed: u64,
    pub(crate) v_vars: VarMap,
    pub(crate) s_vars: VarMap,
    ema_vars: VarMap,
    pub(crate) v: ViewpointNet,
    v_frozen: ViewpointNet,
    pub(crate) s: SynthesisNet,
    s_frozen: SynthesisNet,
    s_ema: SynthesisNet,
    pub(crate) opt_v: Adam,
    pub(crate) opt_s: Adam,
    phi: Box<dyn Perceptual>,
    /// The batch split over cores ([`Self::set_parts`]); `None`: one part.
    split: Option<Split>,
}

impl Trainer {
    /// Fresh networks; weights drawn from `seed`, so two runs with one seed start alike.
    pub fn new(
        model: ModelConfig,
        config: TrainConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        model.validate().map_err(TrainError::Config)?;
        config.validate().map_err(TrainError::Config)?;
        // The gradient penalties differentiate gradients: set that up (or fail) before any
        // backward pass on this thread.
        ssv_core::double_backward::enable()?;
        let Some(s_config) = model.s.clone() else {
            return Err(TrainError::Config(format!(
                "preset {} has no synthesis network to train",
                model.preset
            )));
        };
        let (v_vars, s_vars, ema_vars) = (VarMap::new(), VarMap::new(), VarMap::new());
        let vb =
            |vars: &VarMap, part: &str| VarBuilder::from_varmap(vars, DType::F32, device).pp(part);
        let v = ViewpointNet::new(&model.v, vb(&v_vars, prefix::V))?;
        let s = SynthesisNet::new(&s_config, vb(&s_vars, prefix::S))?;
        // Creates the moving average's variables; the network that reads them is built below.
        SynthesisNet::new(&s_config, vb(&ema_vars, prefix::S_EMA))?;
        let mut init = sampling::rng(seed, 0, Purpose::Init);
        for vars in [&v_vars, &s_vars] {
            reseed_normal_weights(vars, &mut init)?;
        }
        copy_vars(&s_vars, prefix::S, &ema_vars, prefix::S_EMA)?;
        let v_frozen = ViewpointNet::new(&model.v, frozen_view(&v_vars, device).pp(prefix::V))?;
        let s_frozen = SynthesisNet::new(&s_config, frozen_view(&s_vars, device).pp(prefix::S))?;
        // Nothing differentiates the moving average: on detached views its images record no
        // graph, which a sweep of 48 batches at 64 px would otherwise hold, gigabytes of it.
        let s_ema = SynthesisNet::new(&s_config, frozen_view(&ema_vars, device).pp(prefix::S_EMA))?;
        let mapping = format!("{}.mapping.", prefix::S);
        let (mapping_scale, s_scale) = (config.mapping_lr_scale, config.s_lr_scale);
        let opt_v = Adam::new(&v_vars, config.adam.clone(), |_| 1.0)?;
        let opt_s = Adam::new(&s_vars, config.adam.clone(), |name| {
            if name.starts_with(&mapping) {
                s_scale * mapping_scale
            } else {
                s_scale
            }
        })?;
        let phi = perceptual::build(&config.perceptual, device)?;
        Ok(Self {
            model,
            s_config,
            config,
            device: device.clone(),
            step: 0,
            seed,
            v_vars,
            s_vars,
            ema_vars,
            v,
            v_frozen,
            s,
            s_frozen,
            s_ema,
            opt_v,
            opt_s,
            phi,
            split: None,
        })
    }

    /// Continues from a run checkpoint written by [`Self::checkpoint`]: weights, moving
    /// average, optimiser moments, step and seed. `config` may differ from the saved one (e.g.
    /// a new learning rate); the networks' sizes come from the checkpoint.
    pub fn resume(checkpoint: &Checkpoint, config: TrainConfig, device: &Device) -> Result<Self> {
        let state = TrainState::of(checkpoint)?.ok_or_else(|| {
            TrainError::Config(format!(
                "checkpoint has no {} metadata: not a training checkpoint (use --init to start from its weights)",
                keys::STATE
            ))
        })?;
        let mut trainer = Self::new(checkpoint.config.clone(), config, state.seed, device)?;
        trainer.load_weights(checkpoint, true)?;
        trainer
            .opt_v
            .load_state(ADAM_V, &checkpoint.tensors, state.adam_v_steps)?;
        trainer
            .opt_s
            .load_state(ADAM_S, &checkpoint.tensors, state.adam_s_steps)?;
        trainer.step = state.step;
        Ok(trainer)
    }

    /// Starts a new run from another run's weights (the paper's refinement on a new
    /// collection): fresh optimisers, step 0. The checkpoint must hold V and S, since an
    /// untrained S would restart the adversarial game against a trained V and can wreck it; a
    /// missing moving average of S starts as a copy of S.
    pub fn init_from(&mut self, checkpoint: &Checkpoint) -> Result<()> {
        check_refinable(checkpoint)?;
        if checkpoint.config.v != self.model.v
            || checkpoint
                .config
                .s
                .as_ref()
                .is_some_and(|s| *s != self.s_config)
        {
            return Err(TrainError::Config(format!(
                "--init checkpoint has preset {} with other network sizes than this run's {}",
                checkpoint.config.preset, self.model.preset
            )));
        }
        self.load_weights(checkpoint, false)
    }

    fn load_weights(&mut self, checkpoint: &Checkpoint, require_all: bool) -> Result<()> {
        let has = |part| holds(checkpoint, part);
        for (vars, part) in [
            (&self.v_vars, prefix::V),
            (&self.s_vars, prefix::S),
            (&self.ema_vars, prefix::S_EMA),
        ] {
            if !has(part) {
                if require_all {
                    return Err(TrainError::Config(format!(
                        "training checkpoint has no `{part}.` tensors"
                    )));
                }
                if part == prefix::S_EMA && has(prefix::S) {
                    copy_vars(&self.s_vars, prefix::S, &self.ema_vars, prefix::S_EMA)?;
                }
                continue;
            }
            let data = vars.data().lock().expect("VarMap lock poisoned");
            for (name, var) in data.iter() {
                let Some(t) = checkpoint.tensors.get(name) else {
                    return Err(TrainError::Config(format!(
                        "checkpoint lacks tensor {name}"
                    )));
                };
                var.set(&t.to_device(&self.device)?.to_dtype(DType::F32)?)?;
            }
        }
        Ok(())
    }

    /// Splits each step's batch into `parts` parts computed side by side, one core each
    /// (1: the whole batch at once, its kernels on the current rayon pool), on the CPU only.
    /// The result equals the unsplit step's up to the order of floating-point sums. A step
    /// with fewer rows than parts uses fewer; a config that augments the critic's images runs
    /// unsplit.
    pub fn set_parts(&mut self, parts: usize) -> Result<()> {
        if parts == 0 {
            return Err(TrainError::Config(
                "the batch needs at least one part".into(),
            ));
        }
        if parts > 1 && !self.device.is_cpu() {
            return Err(TrainError::Config(format!(
                "a batch split over {parts} threads runs on the CPU only, not on {:?}",
                self.device.location()
            )));
        }
        self.split = match parts {
            1 => None,
            n => Some(Split::new(n)?),
        };
        Ok(())
    }

    /// The parts each step's batch is split into: 1 when the config augments the critic's
    /// images, whatever [`Self::set_parts`] asked for.
    pub fn parts(&self) -> usize {
        self.active_split().map_or(1, Split::parts)
    }

    /// The split to run a step on, if any: augmentation draws per image from one stream
    /// across the batch, which its parts cannot share.
    fn active_split(&self) -> Option<&Split> {
        self.split
            .as_ref()
            .filter(|_| !self.config.adversarial.augment.enabled())
    }

    pub fn state(&self) -> TrainState {
        TrainState {
            step: self.step,
            seed: self.seed,
            adam_v_steps: self.opt_v.steps(),
            adam_s_steps: self.opt_s.steps(),
        }
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    pub fn model_config(&self) -> &ModelConfig {
        &self.model
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn viewpoint_net(&self) -> &ViewpointNet {
        &self.v
    }

    /// The moving average of S (for samples and evaluation).
    pub fn synthesis_ema(&self) -> &SynthesisNet {
        &self.s_ema
    }

    pub fn perceptual(&self) -> &dyn Perceptual {
        self.phi.as_ref()
    }

    /// One iteration: a V step on `real` (B, 3, R, R) and its mirror image `mirrored`, then
    /// an S step. A non-finite loss term is an error raised before the update of the network it
    /// trains: after one of V's terms nothing has changed; after one of S's, this iteration's V
    /// update is already made (a run then stops and keeps its last checkpoint, from before).
    pub fn step(&mut self, real: &Tensor, mirrored: &Tensor) -> Result<StepLosses> {
        let step = self.step;
        let (loss_v, mut terms) = self.v_step(real, mirrored)?;
        let (loss_s, s_terms) = self.s_step(real.dim(0)?)?;
        terms.extend(s_terms);
        self.step += 1;
        Ok(StepLosses {
            step,
            loss_v,
            loss_s,
            terms,
        })
    }

    /// The V step (S frozen): `L_dis + w L_sv + w L_imc + w L_sym`.
    pub fn v_step(
        &mut self,
        real: &Tensor,
        mirrored: &Tensor,
    ) -> Result<(f64, BTreeMap<String, f64>)> {
        let draws = self.v_draws(real)?;
        let b = real.dim(0)?;
        let (loss, grads, mut terms) = match self.active_split() {
            None => self.v_losses(real, mirrored, &draws, 1.0)?,
            Some(split) => {
                let parts = split::ranges(b, split.parts());
                let results = split.run(parts.len(), |rank| {
                    let rows = &parts[rank];
                    self.v_losses(
                        &real.narrow(0, rows.start, rows.len())?,
                        &mirrored.narrow(0, rows.start, rows.len())?,
                        &draws.narrow(rows)?,
                        rows.len() as f64 / b as f64,
                    )
                })?;
                add_up(results, &self.v_vars)?
            }
        };
        if let Some(grads) = grads {
            self.opt_v.step(&grads)?;
        }
        let (cfg, w) = (&self.config, &self.config.weights);
        if let (Some(wass), Some(drift)) =
            (terms.get("L_dis.wasserstein"), terms.get("L_dis.drift"))
        {
            let gp = terms
                .get("L_dis.gradient_penalty")
                .copied()
                .unwrap_or_default();
            // As optimised: a lazy penalty counts k times on the steps that compute it.
            let k = cfg.gradient_penalty_every as f64;
            let l_dis = wass + w.drift * drift + w.gradient_penalty * k * gp;
            terms.insert("L_dis".into(), l_dis);
        }
        if let Some(logistic) = terms.get("L_dis.logistic") {
            let r1 = terms.get("L_dis.r1").copied().unwrap_or_default();
            let k = cfg.gradient_penalty_every as f64;
            let l_dis = logistic + cfg.adversarial.r1_gamma / 2.0 * k * r1;
            terms.insert("L_dis".into(), l_dis);
        }
        Ok((loss, terms))
    }

    /// Whether this step's V learns from S's images (`L_sv`): on, and its start step reached.
    fn sv_lesson_on(&self) -> bool {
        self.config.losses.sv && self.step >= self.config.sv_from
    }

    /// Whether this step's S takes the paired lesson (`L_sv,pair`) and its triple batch.
    fn sv_pair_lesson_on(&self) -> bool {
        self.config.losses.sv_pair && self.step >= self.config.sv_pair_from
    }

    /// The V step's draws for a batch like `real`, in the order the step has always drawn them
    /// from its stream: S's viewpoints and styles, the penalty's mixing weights, L_sv's moves.
    fn v_draws(&self, real: &Tensor) -> Result<VDraws> {
        let cfg = &self.config;
        let (b, _c, h, w) = real.dims4()?;
        let mut rng = sampling::rng(self.seed, self.step, Purpose::VStep);
        let synth = Synthetic::draw(
            &mut rng,
            b,
            self.s_config.style_dim(),
            &cfg.sampling,
            &self.device,
        )?;
        let eps = sampling::uniform(&mut rng, b, &self.device)?;
        let sv = self.sv_lesson_on();
        let moved = sv && (cfg.sv_from_average || cfg.sv_shift != 0.0);
        let shifts = moved.then(|| sampling::Shifts::draw(&mut rng, b, cfg.sv_shift, (h, w)));
        Ok(VDraws { synth, eps, shifts })
    }

    /// The V step's losses on `real` (and its mirror image) with `draws` of the same rows,
    /// scaled by `part`, the rows' share of the batch; then their gradients.
    fn v_losses(
        &self,
        real: &Tensor,
        mirrored: &Tensor,
        draws: &VDraws,
        part: f64,
    ) -> Result<Finished> {
        let (cfg, w, on) = (&self.config, &self.config.weights, &self.config.losses);
        let VDraws { synth, eps, shifts } = draws;
        let adversarial = &cfg.adversarial;
        let augmenting = adversarial.augment.enabled();
        let mut aug_rng = sampling::augment_rng(self.seed, self.step, Purpose::VStep);
        let mut totals = Totals::new(self.step, part);
        let out_real = self.v.forward(real)?;
        let sv = self.sv_lesson_on();
        if on.dis || sv {
            let fake = self
                .s_frozen
                .forward(&synth.rotations, &synth.styles)?
                .detach();
            // L_sv's images at the same viewpoints and styles, drawn by the moving average.
            let averaged = match sv && cfg.sv_from_average {
                true => Some(
                    self.s_ema
                        .forward(&synth.rotations, &synth.styles)?
                        .detach(),
                ),
                false => None,
            };
            // Whether L_sv learns from S's images exactly as the critic gets them.
            let sv_on_fake = averaged.is_none() && cfg.sv_shift == 0.0;
            // V's pass on S's images as they are: the critic's unless it scores augmented
            // copies, and L_sv's unless it learns from other images (passes of their own).
            let out_fake = match (on.dis && !augmenting) || (sv && sv_on_fake) {
                true => Some(self.v.forward(&fake)?),
                false => None,
            };
            if on.dis {
                let (real_in, fake_in) = match augmenting {
                    true => (
                        augment::augment(&mut aug_rng, real, &adversarial.augment)?,
                        augment::augment(&mut aug_rng, &fake, &adversarial.augment)?,
                    ),
                    false => (real.clone(), fake.clone()),
                };
                let (c_real, c_fake) = match (augmenting, &out_fake) {
                    (false, Some(out_fake)) => (out_real.score.clone(), out_fake.score.clone()),
                    _ => (
                        self.v.forward(&real_in)?.score,
                        self.v.forward(&fake_in)?.score,
                    ),
                };
                let every = cfg.gradient_penalty_every;
                let penalise = self.step.is_multiple_of(every);
                match adversarial.loss {
                    AdversarialLoss::WganGp => {
                        let eps = penalise.then_some(eps);
                        let d = losses::l_dis(&self.v, &c_real, &c_fake, &real_in, &fake_in, eps)?;
                        totals.add("L_dis.wasserstein", &d.wasserstein, 1.0)?;
                        totals.add("L_dis.drift", &d.drift, w.drift)?;
                        if let Some(gp) = &d.gradient_penalty {
                            totals.add(
                                "L_dis.gradient_penalty",
                                gp,
                                w.gradient_penalty * every as f64,
                            )?;
                        }
                    }
                    AdversarialLoss::LogisticR1 => {
                        let logistic = losses::l_dis_logistic(&c_real, &c_fake)?;
                        totals.add("L_dis.logistic", &logistic, 1.0)?;
                        if penalise && adversarial.r1_gamma > 0.0 {
                            let r1 = losses::r1_penalty(&self.v, &real_in)?;
                            totals.add(
                                "L_dis.r1",
                                &r1,
                                adversarial.r1_gamma / 2.0 * every as f64,
                            )?;
                        }
                    }
                }
            }
            if sv {
                let out_sv = match out_fake {
                    Some(out) if sv_on_fake => out,
                    _ => {
                        let lesson = averaged.as_ref().unwrap_or(&fake);
                        // `v_draws` draws the moves whenever L_sv's images move.
                        let shifts = shifts.as_ref().ok_or_else(|| {
                            TrainError::Config("L_sv's moves were not drawn".into())
                        })?;
                        self.v.forward(&shifts.apply(lesson)?)?
                    }
                };
                let sv = losses::l_sv(&out_sv, &synth.styles, &synth.targets)?;
                totals.add("L_sv.style", &sv.style, w.style)?;
                totals.add("L_sv.viewpoint", &sv.viewpoint, w.viewpoint)?;
            }
        }
        if on.imc {
            let (mut cos, mut sin) = out_real.heads.cos_sin()?;
            if cfg.imc_style_only {
                (cos, sin) = (cos.detach(), sin.detach());
            }
            let rotations = rotation_matrices_from_cos_sin(&cos, &sin)?;
            let reconstructed = self.s_frozen.forward(&rotations, &out_real.style)?;
            let imc = losses::l_imc(self.phi.as_ref(), real, &reconstructed)?;
            totals.add("L_imc", &imc, w.image_consistency)?;
        }
        if on.sym {
            let out_mirrored = self.v.forward(mirrored)?;
            let sym = losses::l_sym(&out_real, &out_mirrored, on.sym_style)?;
            totals.add("L_sym", &sym, w.v_flip)?;
        }
        totals.finish("loss_v")
    }

    /// The S step (V frozen): `L_adv + w L_sv,pair + w L_fc`, then the moving average.
    /// `batch_size` real images' worth: the triple batch has `ceil(B / 3)` per group.
    pub fn s_step(&mut self, batch_size: usize) -> Result<(f64, BTreeMap<String, f64>)> {
        let cfg = &self.config;
        let group = batch_size.div_ceil(3).max(1);
        let mut rng = sampling::rng(self.seed, self.step, Purpose::SStep);
        let style_dim = self.s_config.style_dim();
        let synth = match self.sv_pair_lesson_on() {
            true => sampling::pair_batch(&mut rng, group, style_dim, &cfg.sampling, &self.device)?,
            // As many images as the triple batch, so that L_adv's batch does not shrink.
            false => Synthetic::draw(&mut rng, 3 * group, style_dim, &cfg.sampling, &self.device)?,
        };
        let (loss, grads, terms) = match self.active_split() {
            None => self.s_losses(&synth, group, (1.0, 1.0))?,
            Some(split) => {
                // Every loss of the S step is a mean over rows of the triple batch; L_fc's are
                // its first third. Each part takes a share of that third and a share of the
                // rest, so that the parts are as even as the rows allow.
                let parts = split.parts().min(2 * group);
                let (plain, rest) = (
                    split::even_ranges(group, parts),
                    split::even_ranges(2 * group, parts),
                );
                let results = split.run(parts, |rank| {
                    let rows: Vec<usize> = plain[rank]
                        .clone()
                        .chain(rest[rank].clone().map(|i| group + i))
                        .collect();
                    let shares = (
                        rows.len() as f64 / (3 * group) as f64,
                        plain[rank].len() as f64 / group as f64,
                    );
                    self.s_losses(&synth.select(&rows)?, plain[rank].len(), shares)
                })?;
                add_up(results, &self.s_vars)?
            }
        };
        if let Some(grads) = grads {
            self.opt_s.step(&grads)?;
            self.update_ema()?;
        }
        Ok((loss, terms))
    }

    /// The S step's losses on rows of its triple batch whose first `plain` rows are plain draws
    /// (L_fc renders their mirror views), then their gradients. `shares` are the rows' share of
    /// the step's triple batch and the plain rows' share of its first third, which scale the
    /// losses over all rows and L_fc.
    fn s_losses(&self, synth: &Synthetic, plain: usize, shares: (f64, f64)) -> Result<Finished> {
        let (cfg, w, on) = (&self.config, &self.config.weights, &self.config.losses);
        let sv_pair = self.sv_pair_lesson_on();
        let mut totals = Totals::new(self.step, shares.0);
        let images = self.s.forward(&synth.rotations, &synth.styles)?;
        let adversarial = &cfg.adversarial;
        let augmenting = adversarial.augment.enabled();
        // V's pass on S's images as they are, for L_sv,pair, and for L_adv unless the critic
        // scores augmented copies (a pass of its own).
        let out = match sv_pair || (on.adv && !augmenting) {
            true => Some(self.v_frozen.forward(&images)?),
            false => None,
        };
        if on.adv {
            let c_fake = match (&out, augmenting) {
                (Some(out), false) => out.score.clone(),
                _ => {
                    let mut aug_rng = sampling::augment_rng(self.seed, self.step, Purpose::SStep);
                    let augmented = augment::augment(&mut aug_rng, &images, &adversarial.augment)?;
                    self.v_frozen.forward(&augmented)?.score
                }
            };
            let l_adv = match adversarial.loss {
                AdversarialLoss::WganGp => losses::l_adv(&c_fake)?,
                AdversarialLoss::LogisticR1 => losses::l_adv_logistic(&c_fake)?,
            };
            totals.add("L_adv", &l_adv, 1.0)?;
        }
        if let (true, Some(out)) = (sv_pair, &out) {
            let pair = losses::l_sv_pair(out, &synth.styles, &synth.targets)?;
            totals.add("L_sv,pair.style", &pair.style, w.style)?;
            totals.add("L_sv,pair.viewpoint", &pair.viewpoint, w.viewpoint)?;
        }
        if on.fc && plain > 0 {
            let mirrored = Synthetic::new(
                synth.viewpoints[..plain].to_vec(),
                synth.styles.narrow(0, 0, plain)?,
            )?
            .mirrored_views()?;
            // The mirror image is lit from the mirrored side: S's own light, if it has one, too.
            let flipped_view =
                self.s
                    .forward_lit(&mirrored.rotations, &mirrored.styles, Lit::Mirrored)?;
            let fc = losses::l_fc(&flipped_view, &images.narrow(0, 0, plain)?)?;
            totals.add_share("L_fc", &fc, w.s_flip, shares.1)?;
        }
        totals.finish("loss_s")
    }

    fn update_ema(&self) -> Result<()> {
        let decay = self.config.ema_decay;
        let s = self.s_vars.data().lock().expect("VarMap lock poisoned");
        let ema = self.ema_vars.data().lock().expect("VarMap lock poisoned");
        for (name, var) in s.iter() {
            let ema_name = format!("{}{}", prefix::S_EMA, &name[prefix::S.len()..]);
            let avg = &ema[&ema_name];
            let next = ((avg.as_tensor().detach() * decay)?
                + (var.as_tensor().detach() * (1.0 - decay))?)?;
            avg.set(&next)?;
        }
        Ok(())
    }

    /// Everything needed to continue the run exactly (see `weights-format.md`, run checkpoints).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        let mut tensors = HashMap::new();
        for vars in [&self.v_vars, &self.s_vars, &self.ema_vars] {
            tensors.extend(detached_tensors(vars));
        }
        tensors.extend(self.opt_v.state(ADAM_V));
        tensors.extend(self.opt_s.state(ADAM_S));
        let mut ckpt = Checkpoint::new(self.model.clone(), tensors);
        let json = |e: serde_json::Error| TrainError::Config(e.to_string());
        ckpt.extra_metadata.insert(
            keys::STATE.into(),
            serde_json::to_string(&self.state()).map_err(json)?,
        );
        ckpt.extra_metadata.insert(
            keys::CONFIG.into(),
            serde_json::to_string(&self.config).map_err(json)?,
        );
        Ok(ckpt)
    }

    /// V alone, ready for `ssv-infer`.
    pub fn viewpoint_checkpoint(&self) -> Checkpoint {
        let tensors = detached_tensors(&self.v_vars);
        Checkpoint::new(self.model.clone(), tensors)
    }
}

/// Detached views of `vars`' tensors by name: the current values, recording no gradient.
pub(crate) fn detached_tensors(vars: &VarMap) -> HashMap<String, Tensor> {
    vars.data()
        .lock()
        .expect("VarMap lock poisoned")
        .iter()
        .map(|(name, var)| (name.clone(), var.as_tensor().detach()))
        .collect()
}

/// A `VarBuilder` over detached views of `vars` (names unchanged): a network built on it reads
/// the current weights but records no gradient for them.
fn frozen_view(vars: &VarMap, device: &Device) -> VarBuilder<'static> {
    let tensors = detached_tensors(vars);
    VarBuilder::from_tensors(tensors, DType::F32, device)
}

/// V alone with the weights a training run with `seed` starts it from ([`Trainer::new`] draws
/// V first from the same stream), and the variables that hold them: the supervised bound and
/// the frozen-feature baseline start where SSV does.
pub(crate) fn seeded_viewpoint_net(
    config: &VConfig,
    seed: u64,
    device: &Device,
) -> Result<(VarMap, ViewpointNet)> {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, device).pp(prefix::V);
    let v = ViewpointNet::new(config, vb)?;
    reseed_normal_weights(&vars, &mut sampling::rng(seed, 0, Purpose::Init))?;
    Ok((vars, v))
}

/// Redraws every N(0, 1)-initialised variable (equalized-lr weights end in `weight`; S's
/// learned constant) from `rng`, in name order, so that initialisation follows the run's seed
/// (candle's own CPU generator cannot be seeded).
fn reseed_normal_weights(vars: &VarMap, rng: &mut impl rand::Rng) -> Result<()> {
    let data = vars.data().lock().expect("VarMap lock poisoned");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        if !(name.ends_with("weight") || name.ends_with("constant")) {
            continue;
        }
        let var = &data[name];
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| StandardNormal.sample(rng))
            .collect();
        var.set(&Tensor::from_vec(values, var.shape(), var.device())?)?;
    }
    Ok(())
}

/// Whether a checkpoint can start a refinement ([`Trainer::init_from`]): it must hold S as well
/// as V, since an untrained S would restart the adversarial game against a trained V.
pub fn check_refinable(checkpoint: &Checkpoint) -> Result<()> {
    let has = |part| holds(checkpoint, part);
    if has(prefix::V) && has(prefix::S) {
        return Ok(());
    }
    Err(TrainError::Config(format!(
        "--init needs V and S, and this file holds {}: a V-only export such as \
         v-latest.safetensors cannot be refined; start from a training checkpoint \
         (ckpt-STEP.safetensors) or a refinable model (V and S)",
        match (has(prefix::V), has(prefix::S)) {
            (true, _) => "V only",
            (false, true) => "S only",
            (false, false) => "neither",
        }
    )))
}

/// Whether a checkpoint holds tensors of a part (`v`, `s`, `s_ema`).
fn holds(checkpoint: &Checkpoint, part: &str) -> bool {
    let start = format!("{part}.");
    checkpoint.tensors.keys().any(|k| k.starts_with(&start))
}

/// `to.{name} = from.{name}` for every variable of `from` (prefix `from_part` replaced).
fn copy_vars(from: &VarMap, from_part: &str, to: &VarMap, to_part: &str) -> Result<()> {
    let src = from.data().lock().expect("VarMap lock poisoned");
    let dst = to.data().lock().expect("VarMap lock poisoned");
    for (name, var) in src.iter() {
        let target = format!("{to_part}{}", &name[from_part.len()..]);
        let Some(d) = dst.get(&target) else {
            return Err(TrainError::Config(format!(
                "no variable {target} to copy {name} into"
            )));
        };
        d.set(&var.as_tensor().detach().copy()?)?;
    }
    Ok(())
}
