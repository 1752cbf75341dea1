//! Training hyper-parameters (docs/method.md, "Losses"; supplementary B), serialisable so a
//! run's `config.json` says exactly how it was trained and `--config FILE` can change any of
//! them.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Everything about a training run except the network sizes ([`ssv_core::ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// The named recipe these values started from, before any `--config` overrides
    /// (informational: the values below are what the run uses).
    pub recipe: Recipe,
    /// Real images per V step; the S step renders about as many (see [`Trainer`](crate::Trainer)).
    pub batch_size: usize,
    pub adam: AdamConfig,
    /// Multiplies the learning rate of S's mapping MLP (docs/method.md, "Networks": 0.01x the
    /// rest).
    pub mapping_lr_scale: f64,
    /// Multiplies the learning rate of all of S (on top of `mapping_lr_scale`), so that the
    /// two players learn at rates of their own (TTUR; Heusel et al. 2017). 1: one rate, the
    /// paper's way.
    pub s_lr_scale: f64,
    /// Decay of the moving average of S used for samples and evaluation.
    pub ema_decay: f64,
    pub weights: LossWeights,
    pub losses: EnabledLosses,
    /// Where synthetic viewpoints are drawn from, in radians.
    pub sampling: ViewpointRange,
    pub perceptual: PerceptualConfig,
    /// Lazy regularisation (Karras et al., StyleGAN2, 2020): the critic's penalty (WGAN-GP or
    /// R1, see [`AdversarialConfig`]) on every k-th V step only, weighted k times, so that its
    /// average pull is unchanged. 1, the paper's way, computes it every step; the penalty is a
    /// large part of a CPU iteration (docs/performance.md).
    pub gradient_penalty_every: u64,
    /// Moves the synthetic images V learns viewpoints from in `L_sv` by up to this fraction of
    /// their width ([`crate::sampling::shift`]; 0: off, the paper's way). Not in the paper: it
    /// gives V's synthetic lessons the crop jitter of real collections, which S's centred
    /// images lack early in training and which V otherwise reads as a viewpoint (a head
    /// shifted sideways as a tilt; `docs/results.md`).
    pub sv_shift: f64,
    /// `L_imc` reaches V only through its style estimate: S redraws the real image from V's
    /// detached viewpoint (false: the paper's way). Not in the paper: where S cannot draw a
    /// real image's appearance by style, the full gradient moves V's viewpoint to draw it
    /// instead. Measured in `docs/results.md`.
    pub imc_style_only: bool,
    /// S's paired lesson `L_sv,pair` starts at this step; before it, S learns from `L_adv` and
    /// `L_fc` alone (0: from the start, the paper's way). Not in the paper: on the full circle
    /// of cars' azimuths, the lesson from the start lets S and V settle on a code of their own
    /// for the azimuth instead of a turn of the car; started once S turns the car, it keeps
    /// the turn (`docs/results-cars.md`).
    pub sv_pair_from: u64,
    /// V's lesson from S's images `L_sv` starts at this step; before it, V learns only as S's
    /// critic and from the real images (`L_imc`, `L_sym`), so that S draws faces before V
    /// learns viewpoints from them (0: from the start, the paper's way).
    pub sv_from: u64,
    /// V learns `L_sv` from the moving average of S rather than from S itself (false: the
    /// paper's way). The average draws steadier, less noisy images (they are what
    /// `ssv-train sample` and `kid` show); the critic still scores the live S.
    pub sv_from_average: bool,
    /// The game between S and V's critic (`L_dis`, `L_adv`), and the augmentation of the
    /// images the critic scores.
    pub adversarial: AdversarialConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            recipe: Recipe::Released,
            batch_size: 8,
            adam: AdamConfig::default(),
            mapping_lr_scale: 0.01,
            s_lr_scale: 1.0,
            ema_decay: 0.999,
            weights: LossWeights::default(),
            losses: EnabledLosses::default(),
            sampling: ViewpointRange::default(),
            perceptual: PerceptualConfig::default(),
            gradient_penalty_every: 1,
            sv_shift: 0.0,
            imc_style_only: false,
            sv_pair_from: 0,
            sv_from: 0,
            sv_from_average: false,
            adversarial: AdversarialConfig::default(),
        }
    }
}

impl TrainConfig {
    /// `self` with the members of the JSON object `overrides` (any subset of the fields)
    /// replacing its own; nested objects merge member by member, except a perceptual network
    /// (tagged by `kind`), which is replaced whole.
    pub fn with_overrides(&self, overrides: &str) -> Result<Self, String> {
        let overrides: serde_json::Value =
            serde_json::from_str(overrides).map_err(|e| e.to_string())?;
        if !overrides.is_object() {
            return Err("a training config must be a JSON object".into());
        }
        let mut merged = serde_json::to_value(self).map_err(|e| e.to_string())?;
        merge(&mut merged, overrides);
        serde_json::from_value(merged).map_err(|e| e.to_string())
    }

    /// Checks the values that would otherwise fail deep inside a step.
    pub fn validate(&self) -> Result<(), String> {
        if self.batch_size < 2 {
            // Minibatch stddev and the triple batch of L_sv,pair need company.
            return Err(format!("batch_size must be >= 2, got {}", self.batch_size));
        }
        if !(0.0..0.5).contains(&self.sv_shift) {
            return Err(format!(
                "sv_shift must lie in [0, 0.5), got {}",
                self.sv_shift
            ));
        }
        self.adversarial.validate()?;
        if self.gradient_penalty_every == 0 {
            return Err("gradient_penalty_every must be >= 1".into());
        }
        let a = &self.adam;
        if !(a.lr > 0.0 && a.lr.is_finite()) {
            return Err(format!("adam.lr must be positive, got {}", a.lr));
        }
        if !(self.s_lr_scale > 0.0 && self.s_lr_scale.is_finite()) {
            return Err(format!(
                "s_lr_scale must be positive, got {}",
                self.s_lr_scale
            ));
        }
        if !(0.0..1.0).contains(&a.beta1) || !(0.0..1.0).contains(&a.beta2) {
            return Err(format!(
                "adam betas must lie in [0, 1), got ({}, {})",
                a.beta1, a.beta2
            ));
        }
        if !(0.0..=1.0).contains(&self.ema_decay) {
            return Err(format!(
                "ema_decay must lie in [0, 1], got {}",
                self.ema_decay
            ));
        }
        for (name, [lo, hi]) in self.sampling.named() {
            if !(lo <= hi && lo.is_finite() && hi.is_finite()) {
                return Err(format!("sampling.{name}: bad range [{lo}, {hi}]"));
            }
        }
        Ok(())
    }
}

/// `base` with `overrides`' members, recursively (see [`TrainConfig::with_overrides`]).
fn merge(base: &mut serde_json::Value, overrides: serde_json::Value) {
    use serde_json::Value;
    match (base, overrides) {
        (Value::Object(base), Value::Object(overrides)) => {
            for (key, value) in overrides {
                match base.get_mut(&key) {
                    Some(slot) if value.get("kind").is_none() => merge(slot, value),
                    _ => {
                        base.insert(key, value);
                    }
                }
            }
        }
        (slot, value) => *slot = value,
    }
}

/// Named starting points of a training config (`ssv-train train --recipe NAME`); `--config`
/// overrides any of their values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recipe {
    /// The best measured for faces on a CPU budget (`docs/results.md`): the released settings
    /// with the lazy penalty, StyleGAN2's learning rate and crop jitter on V's synthetic lessons.
    #[default]
    Faces,
    /// The authors' released face settings, as the paper trained.
    Released,
    /// Faces' settings for a category seen from every side: full-circle azimuth, a camera
    /// above the object, little tilt, and S's paired lesson from step 3,000
    /// (`docs/results-cars.md`).
    Cars,
}

impl Recipe {
    pub const ALL: [Recipe; 3] = [Recipe::Faces, Recipe::Released, Recipe::Cars];

    pub fn name(self) -> &'static str {
        match self {
            Recipe::Faces => "faces",
            Recipe::Released => "released",
            Recipe::Cars => "cars",
        }
    }

    /// The recipe's every value.
    pub fn config(self) -> TrainConfig {
        let released = TrainConfig::default();
        // StyleGAN2's lazy regularisation and learning rate, and crop jitter for L_sv
        // (docs/results.md measures each).
        let faces = TrainConfig {
            recipe: Recipe::Faces,
            gradient_penalty_every: 4,
            adam: AdamConfig {
                lr: 2e-3,
                ..AdamConfig::default()
            },
            sv_shift: 0.08,
            ..released.clone()
        };
        match self {
            Recipe::Released => released,
            Recipe::Faces => faces,
            Recipe::Cars => TrainConfig {
                recipe: Recipe::Cars,
                sampling: ViewpointRange {
                    azimuth: [-std::f64::consts::PI, std::f64::consts::PI],
                    // Negative elevation is a camera above the object (y down).
                    elevation: [-0.611, 0.087],
                    tilt: [-0.175, 0.175],
                },
                sv_pair_from: 3000,
                ..faces
            },
        }
    }
}

impl std::str::FromStr for Recipe {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Recipe::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Recipe::ALL.iter().map(|r| r.name()).collect();
                format!("unknown recipe {s:?}; one of {}", names.join(", "))
            })
    }
}

/// Which losses S and V's critic play, and how the critic's images are augmented.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdversarialConfig {
    pub loss: AdversarialLoss,
    /// R1's weight gamma (`AdversarialLoss::LogisticR1`): the penalty `gamma / 2 *
    /// E ||grad_x c(x)||^2` on real images.
    pub r1_gamma: f64,
    pub augment: AugmentConfig,
}

impl Default for AdversarialConfig {
    fn default() -> Self {
        Self {
            loss: AdversarialLoss::WganGp,
            r1_gamma: 0.026,
            augment: AugmentConfig::default(),
        }
    }
}

impl AdversarialConfig {
    fn validate(&self) -> Result<(), String> {
        if !(self.r1_gamma >= 0.0 && self.r1_gamma.is_finite()) {
            return Err(format!(
                "adversarial.r1_gamma must be >= 0, got {}",
                self.r1_gamma
            ));
        }
        self.augment.validate()
    }
}

/// The adversarial losses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdversarialLoss {
    /// The released code's: Wasserstein critic with the gradient penalty on interpolates
    /// (weight `weights.gradient_penalty`) and the drift term (`weights.drift`).
    WganGp,
    /// The non-saturating logistic loss (Goodfellow et al. 2014) for critic and S, with the R1
    /// penalty on real images only (Mescheder et al. 2018), as in StyleGAN2.
    LogisticR1,
}

/// Differentiable augmentation (Zhao et al., DiffAugment, 2020) of every image V's critic
/// scores, real and synthetic, in both steps; S's gradients flow through it. Only transforms
/// that keep the viewpoint: no flips, rotations or scalings. Each transform is applied to each
/// image with probability `p` (ADA's way, Karras et al. 2020; DiffAugment's is 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Random brightness, saturation and contrast.
    pub color: bool,
    /// Moves each image by up to this fraction of its width each way, zero-padded (0: off;
    /// DiffAugment's: 0.125).
    pub translation: f64,
    /// Blanks a square of this fraction of the width at a random place (0: off;
    /// DiffAugment's: 0.5).
    pub cutout: f64,
    pub p: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            color: false,
            translation: 0.0,
            cutout: 0.0,
            p: 1.0,
        }
    }
}

impl AugmentConfig {
    /// DiffAugment's published policy: colour, translation by 1/8, cutout of 1/2.
    pub fn diffaugment() -> Self {
        Self {
            color: true,
            translation: 0.125,
            cutout: 0.5,
            p: 1.0,
        }
    }

    /// Whether any transform is on.
    pub fn enabled(&self) -> bool {
        self.p > 0.0 && (self.color || self.translation > 0.0 || self.cutout > 0.0)
    }

    fn validate(&self) -> Result<(), String> {
        for (name, x) in [("translation", self.translation), ("cutout", self.cutout)] {
            if !(0.0..=1.0).contains(&x) {
                return Err(format!(
                    "adversarial.augment.{name} must lie in [0, 1], got {x}"
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.p) {
            return Err(format!(
                "adversarial.augment.p must lie in [0, 1], got {}",
                self.p
            ));
        }
        Ok(())
    }
}

/// Adam; the defaults are the released code's betas (0, 0.99) and learning rate 5e-4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 5e-4,
            beta1: 0.0,
            beta2: 0.99,
            eps: 1e-8,
        }
    }
}

/// Loss weights; defaults are the released face training's (docs/method.md, "Losses").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// Style-reconstruction part of `L_sv` and `L_sv,pair`.
    pub style: f64,
    /// Viewpoint part of `L_sv` and `L_sv,pair`.
    pub viewpoint: f64,
    /// `L_imc`.
    pub image_consistency: f64,
    /// `L_sym` (V's flip consistency).
    pub v_flip: f64,
    /// `L_fc` (S's flip consistency).
    pub s_flip: f64,
    /// WGAN-GP penalty inside `L_dis`.
    pub gradient_penalty: f64,
    /// Drift term `mean(c_real^2)` inside `L_dis`.
    pub drift: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            style: 0.8,
            viewpoint: 0.8,
            image_consistency: 0.4,
            v_flip: 0.4,
            s_flip: 0.5,
            gradient_penalty: 10.0,
            drift: 0.001,
        }
    }
}

/// Switches for the paper's ablations (Table 1): without `L_imc`; without `L_imc` and
/// `L_sym`; S without `L_sv,pair`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnabledLosses {
    pub dis: bool,
    pub sv: bool,
    pub imc: bool,
    pub sym: bool,
    /// Adds the paper's style part `||z_hat - z_hat*||^2` to `L_sym` (the released code
    /// keeps only the viewpoint part, so off by default).
    pub sym_style: bool,
    pub adv: bool,
    pub sv_pair: bool,
    pub fc: bool,
}

impl Default for EnabledLosses {
    fn default() -> Self {
        Self {
            dis: true,
            sv: true,
            imc: true,
            sym: true,
            sym_style: false,
            adv: true,
            sv_pair: true,
            fc: true,
        }
    }
}

/// Uniform sampling ranges of synthetic viewpoints, radians. Defaults: the released face
/// command; full-circle categories (cars) want azimuth [-pi, pi].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewpointRange {
    pub azimuth: [f64; 2],
    pub elevation: [f64; 2],
    pub tilt: [f64; 2],
}

impl Default for ViewpointRange {
    fn default() -> Self {
        Self {
            azimuth: [-1.4, 1.4],
            elevation: [-1.2, 1.2],
            tilt: [-0.75, 0.75],
        }
    }
}

impl ViewpointRange {
    pub fn named(&self) -> [(&'static str, [f64; 2]); 3] {
        [
            ("azimuth", self.azimuth),
            ("elevation", self.elevation),
            ("tilt", self.tilt),
        ]
    }
}

/// The feature extractor `Phi` of `L_imc` (see [`crate::perceptual`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PerceptualConfig {
    /// A fixed, seeded random convolutional network: needs no download.
    RandomConv {
        seed: u64,
        /// Output channels of each 3x3 conv -> LReLU -> x0.5 stage.
        channels: Vec<usize>,
    },
    /// torchvision VGG16 or AlexNet `features` weights converted to safetensors
    /// (`features.N.weight` / `features.N.bias`); the architecture is recognised from the
    /// first layer's shape. Features are taken after layer `last_layer` (torchvision index;
    /// default 29 = relu5_3 for VGG16, 4 = relu2 for AlexNet).
    Torchvision {
        path: PathBuf,
        #[serde(default)]
        last_layer: Option<usize>,
        /// Images are resized to about this size before the network (ImageNet nets see 224).
        #[serde(default = "default_input_size")]
        input_size: usize,
    },
}

fn default_input_size() -> usize {
    224
}

impl Default for PerceptualConfig {
    fn default() -> Self {
        Self::RandomConv {
            seed: 0x5eed,
            channels: vec![32, 64, 128],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partial_json_fills_defaults_and_unknown_fields_are_refused() {
        let cfg: TrainConfig =
            serde_json::from_str(r#"{"batch_size": 4, "losses": {"imc": false}}"#).unwrap();
        assert_eq!(cfg.batch_size, 4);
        assert!(!cfg.losses.imc && cfg.losses.sym);
        assert_eq!(cfg.weights, LossWeights::default());
        assert!(serde_json::from_str::<TrainConfig>(r#"{"batch": 4}"#).is_err());
        let round: TrainConfig =
            serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(round, cfg);
    }

    #[test]
    fn overrides_replace_only_the_members_they_name() {
        let base = Recipe::Faces.config();
        let cfg = base
            .with_overrides(r#"{"adam": {"beta2": 0.9}, "adversarial": {"loss": "logistic_r1"}}"#)
            .unwrap();
        assert_eq!(cfg.adam.beta2, 0.9);
        assert_eq!(
            cfg.adam.lr, 2e-3,
            "the recipe's lr survives a sibling override"
        );
        assert_eq!(cfg.adversarial.loss, AdversarialLoss::LogisticR1);
        assert_eq!(cfg.adversarial.r1_gamma, base.adversarial.r1_gamma);
        assert_eq!(cfg.recipe, Recipe::Faces);
        let torch = cfg
            .with_overrides(r#"{"perceptual": {"kind": "torchvision", "path": "vgg.safetensors"}}"#)
            .unwrap();
        assert!(matches!(
            torch.perceptual,
            PerceptualConfig::Torchvision { .. }
        ));
        assert!(base
            .with_overrides(r#"{"batch": 4}"#)
            .unwrap_err()
            .contains("batch"));
        assert!(base.with_overrides("[1]").is_err());
    }

    #[test]
    fn recipes_by_name_and_their_departures_from_the_released_settings() {
        for r in Recipe::ALL {
            assert_eq!(r.name().parse::<Recipe>().unwrap(), r);
            assert_eq!(r.config().recipe, r);
            assert!(r.config().validate().is_ok());
        }
        assert!("nope".parse::<Recipe>().unwrap_err().contains("faces"));
        assert_eq!(Recipe::Released.config(), TrainConfig::default());
        let cars = Recipe::Cars.config();
        assert_eq!(cars.sampling.azimuth[1], std::f64::consts::PI);
        assert_eq!(cars.sv_pair_from, 3000);
        assert_eq!(cars.adam, Recipe::Faces.config().adam);
    }

    #[test]
    fn validate_rejects_bad_values() {
        let mut cfg = TrainConfig::default();
        assert!(cfg.validate().is_ok());
        cfg.batch_size = 1;
        assert!(cfg.validate().unwrap_err().contains("batch_size"));
        let mut cfg = TrainConfig::default();
        cfg.adam.beta2 = 1.0;
        assert!(cfg.validate().is_err());
        let mut cfg = TrainConfig::default();
        cfg.sampling.tilt = [1.0, -1.0];
        assert!(cfg.validate().unwrap_err().contains("tilt"));
        for bad in [0.0, -1.0, f64::NAN] {
            let cfg = TrainConfig {
                s_lr_scale: bad,
                ..TrainConfig::default()
            };
            assert!(cfg.validate().unwrap_err().contains("s_lr_scale"));
        }
    }
}
