//! The viewpoint and its encoding (paper Sec. 3 and eq. 2; docs/method.md, "Viewpoint
//! representation and loss").
//!
//! Each Euler angle `phi` is predicted as a magnitude part, `ccss = (cos^2 phi, sin^2 phi)`
//! (a 2-way log-softmax), and a sign part, one of four quadrant classes. This module holds the
//! host-side encoding and decoding, the tensor-side heads of V, the viewpoint loss, and the
//! differentiable `(cos, sin)` through which S's rotation trains V.

use candle_core::{bail, DType, Device, IndexOp, Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// Three Euler angles in radians; see [`crate::rotation`] for the convention.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Viewpoint {
    pub azimuth: f64,
    pub elevation: f64,
    pub tilt: f64,
}

impl Viewpoint {
    pub const fn new(azimuth: f64, elevation: f64, tilt: f64) -> Self {
        Self {
            azimuth,
            elevation,
            tilt,
        }
    }

    pub fn from_deg(azimuth: f64, elevation: f64, tilt: f64) -> Self {
        Self::new(
            azimuth.to_radians(),
            elevation.to_radians(),
            tilt.to_radians(),
        )
    }

    /// From `[azimuth, elevation, tilt]` in radians, the order of [`Angle::ALL`].
    pub const fn from_array([azimuth, elevation, tilt]: [f64; 3]) -> Self {
        Self::new(azimuth, elevation, tilt)
    }

    pub fn azimuth_deg(&self) -> f64 {
        self.azimuth.to_degrees()
    }

    pub fn elevation_deg(&self) -> f64 {
        self.elevation.to_degrees()
    }

    pub fn tilt_deg(&self) -> f64 {
        self.tilt.to_degrees()
    }

    /// `[azimuth, elevation, tilt]` in degrees.
    pub fn to_deg(&self) -> [f64; 3] {
        self.as_array().map(f64::to_degrees)
    }

    /// `[azimuth, elevation, tilt]` in radians.
    pub const fn as_array(&self) -> [f64; 3] {
        [self.azimuth, self.elevation, self.tilt]
    }

    pub fn get(&self, angle: Angle) -> f64 {
        self.as_array()[angle.index()]
    }

    /// The viewpoint of the horizontally mirrored image: `(-a, e, -t)`.
    pub fn flip(&self) -> Self {
        Self::new(-self.azimuth, self.elevation, -self.tilt)
    }
}

/// One of the three Euler angles, in the order used by every `(B, 3, ..)` tensor here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Angle {
    Azimuth,
    Elevation,
    Tilt,
}

impl Angle {
    pub const ALL: [Angle; 3] = [Angle::Azimuth, Angle::Elevation, Angle::Tilt];

    pub const fn name(self) -> &'static str {
        match self {
            Angle::Azimuth => "azimuth",
            Angle::Elevation => "elevation",
            Angle::Tilt => "tilt",
        }
    }

    /// Position in [`Viewpoint::as_array`] and along the angle axis of the tensors here.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Whether mirroring the image negates this angle ([`Viewpoint::flip`]).
    pub const fn negated_by_flip(self) -> bool {
        !matches!(self, Angle::Elevation)
    }
}

/// Number of sign classes per angle (the four quadrants).
pub const NUM_SIGN_CLASSES: usize = 4;

/// `(cos^2 phi, sin^2 phi)`, the magnitude target of one angle.
pub fn ccss(phi: f64) -> [f64; 2] {
    let (s, c) = phi.sin_cos();
    [c * c, s * s]
}

/// The quadrant class: 0 = (cos >= 0, sin >= 0), 1 = (cos >= 0, sin < 0), 2 = (cos < 0, sin >= 0),
/// 3 = (cos < 0, sin < 0); bit 1 is the sign of cos, bit 0 the sign of sin.
pub fn sign_class(phi: f64) -> usize {
    let (s, c) = phi.sin_cos();
    2 * usize::from(c < 0.0) + usize::from(s < 0.0)
}

/// The class of `-phi`: negation flips the sign of sin only, so 0 <-> 1 and 2 <-> 3.
pub const fn flip_class(class: usize) -> usize {
    class ^ 1
}

/// `(sign of cos, sign of sin)` per class.
const CLASS_SIGNS: [[f64; 2]; NUM_SIGN_CLASSES] =
    [[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]];

/// Decodes one angle from its head outputs: `|cos| = sqrt(p0)`, `|sin| = sqrt(p1)` with
/// `p = exp(log_ccss)` renormalised to sum 1, signs from the arg-max class, then `atan2`.
/// Returns an angle in `[-pi, pi]`.
pub fn decode_angle(log_ccss: [f64; 2], sign_logits: [f64; 4]) -> f64 {
    // Shifting by the max before exp keeps unnormalised inputs from overflowing.
    let max = log_ccss[0].max(log_ccss[1]);
    let [p0, p1] = log_ccss.map(|l| (l - max).exp());
    let class = (1..NUM_SIGN_CLASSES).fold(0, |best, c| {
        if sign_logits[c] > sign_logits[best] {
            c
        } else {
            best
        }
    });
    let [sign_cos, sign_sin] = CLASS_SIGNS[class];
    let norm = p0 + p1;
    (sign_sin * (p1 / norm).sqrt()).atan2(sign_cos * (p0 / norm).sqrt())
}

/// V's outputs for one angle.
#[derive(Debug, Clone)]
pub struct AngleHead {
    /// (B, 2) log-softmax: `(log cos^2, log sin^2)`.
    pub log_ccss: Tensor,
    /// (B, 4) unnormalised sign-class logits.
    pub sign_logits: Tensor,
}

impl AngleHead {
    fn batch_size(&self) -> Result<usize> {
        let (b, two) = self.log_ccss.dims2()?;
        let (b_sign, four) = self.sign_logits.dims2()?;
        if two != 2 || four != NUM_SIGN_CLASSES || b_sign != b {
            bail!(
                "angle head: expected log_ccss (B, 2) and sign_logits (B, 4), got {:?} and {:?}",
                self.log_ccss.shape(),
                self.sign_logits.shape()
            )
        }
        Ok(b)
    }

    /// (B,) u32 arg-max sign class; not differentiable.
    pub fn class(&self) -> Result<Tensor> {
        self.sign_logits.argmax(D::Minus1)
    }

    /// (B, 2) `(cos, sin)`, differentiable w.r.t. `log_ccss`.
    fn cos_sin(&self) -> Result<Tensor> {
        let signs = Tensor::new(&CLASS_SIGNS, self.log_ccss.device())?
            .to_dtype(self.log_ccss.dtype())?
            .index_select(&self.class()?, 0)?;
        // exp(l / 2) is sqrt(exp(l)) exactly, and its derivative 0.5 * sqrt(p) stays finite at
        // p = 0 where that of sqrt(p) does not, so no clamp is needed.
        (&self.log_ccss * 0.5)?.exp()?.mul(&signs)
    }
}

/// V's outputs for all three angles.
#[derive(Debug, Clone)]
pub struct ViewpointHeads {
    pub azimuth: AngleHead,
    pub elevation: AngleHead,
    pub tilt: AngleHead,
}

impl ViewpointHeads {
    /// The heads in the order of [`Angle::ALL`].
    pub fn heads(&self) -> [&AngleHead; 3] {
        [&self.azimuth, &self.elevation, &self.tilt]
    }

    /// The batch size, after checking that all six tensors agree on it and on their widths.
    pub fn batch_size(&self) -> Result<usize> {
        let [a, e, t] = self.heads().map(AngleHead::batch_size);
        let (a, e, t) = (a?, e?, t?);
        if a != e || a != t {
            bail!("viewpoint heads: batch sizes differ: azimuth {a}, elevation {e}, tilt {t}")
        }
        Ok(a)
    }

    /// Decodes every sample ([`decode_angle`] per angle).
    pub fn decode(&self) -> Result<Vec<Viewpoint>> {
        self.batch_size()?;
        let rows = |t: &Tensor| t.to_dtype(DType::F64)?.to_vec2::<f64>();
        let mut decoded = Vec::with_capacity(Angle::ALL.len());
        for head in self.heads() {
            let (log_ccss, logits) = (rows(&head.log_ccss)?, rows(&head.sign_logits)?);
            let angles: Vec<f64> = log_ccss
                .iter()
                .zip(&logits)
                .map(|(l, s)| decode_angle([l[0], l[1]], [s[0], s[1], s[2], s[3]]))
                .collect();
            decoded.push(angles);
        }
        Ok((0..decoded[0].len())
            .map(|i| Viewpoint::new(decoded[0][i], decoded[1][i], decoded[2][i]))
            .collect())
    }

    /// (B, 3) cos and (B, 3) sin of the three angles: magnitudes differentiable w.r.t. each
    /// `log_ccss`, signs from the (detached) arg-max class. Feeds
    /// [`crate::rotation::rotation_matrices_from_cos_sin`] so gradients reach V without atan2.
    pub fn cos_sin(&self) -> Result<(Tensor, Tensor)> {
        self.batch_size()?;
        let [a, e, t] = self.heads().map(AngleHead::cos_sin);
        let cs = Tensor::stack(&[a?, e?, t?], 1)?;
        Ok((cs.i((.., .., 0))?, cs.i((.., .., 1))?))
    }

    /// Soft targets for the symmetry loss: the prediction for an image, detached and mapped to
    /// its mirror (`ccss = exp(log_ccss)` is unchanged by the flip, classes are flipped).
    pub fn flipped_targets_detached(&self) -> Result<ViewpointTargets> {
        self.batch_size()?;
        let [a, e, t] = self.heads().map(|h| h.log_ccss.exp());
        let [ca, ce, ct] = self.heads().map(AngleHead::class);
        let targets = ViewpointTargets {
            ccss: Tensor::stack(&[a?, e?, t?], 1)?.detach(),
            class: Tensor::stack(&[ca?, ce?, ct?], 1)?,
        };
        targets.flipped()
    }
}

/// Viewpoint-loss targets for a batch.
#[derive(Debug, Clone)]
pub struct ViewpointTargets {
    /// (B, 3, 2) `(cos^2, sin^2)` per angle; soft targets need not be exact squares.
    pub ccss: Tensor,
    /// (B, 3) u32 sign class per angle.
    pub class: Tensor,
}

impl ViewpointTargets {
    /// Hard targets of known viewpoints, `ccss` in f32 ([`viewpoint_loss`] casts it to the
    /// heads' dtype).
    pub fn new(viewpoints: &[Viewpoint], device: &Device) -> Result<Self> {
        let b = viewpoints.len();
        let angles = || viewpoints.iter().flat_map(Viewpoint::as_array);
        let ccss: Vec<f32> = angles().flat_map(ccss).map(|x| x as f32).collect();
        let class: Vec<u32> = angles().map(|phi| sign_class(phi) as u32).collect();
        Ok(Self {
            ccss: Tensor::from_vec(ccss, (b, 3, 2), device)?,
            class: Tensor::from_vec(class, (b, 3), device)?,
        })
    }

    /// The targets of the mirrored images: azimuth and tilt classes flipped, the rest kept.
    pub fn flipped(&self) -> Result<Self> {
        let (b, three) = self.class.dims2()?;
        if three != 3 {
            bail!(
                "viewpoint targets: class must be (B, 3), got {:?}",
                self.class.shape()
            )
        }
        let device = self.class.device();
        // A lookup table indexed by 4 * angle + class.
        let table: Vec<u32> = Angle::ALL
            .iter()
            .flat_map(|angle| {
                (0..NUM_SIGN_CLASSES).map(move |c| {
                    let c = if angle.negated_by_flip() {
                        flip_class(c)
                    } else {
                        c
                    };
                    c as u32
                })
            })
            .collect();
        let offsets = Tensor::new(&[0u32, 4, 8], device)?;
        let index = self
            .class
            .to_dtype(DType::U32)?
            .broadcast_add(&offsets)?
            .flatten_all()?;
        let class = Tensor::new(table, device)?
            .index_select(&index, 0)?
            .reshape((b, 3))?;
        Ok(Self {
            ccss: self.ccss.clone(),
            class,
        })
    }
}

/// Eq. 2 summed over the three angles and averaged over the batch (a scalar): per angle the
/// magnitude term `-sum_i ccss_i * log p_i` plus the cross-entropy of the sign logits against
/// the target class.
pub fn viewpoint_loss(heads: &ViewpointHeads, targets: &ViewpointTargets) -> Result<Tensor> {
    let b = heads.batch_size()?;
    if b == 0 {
        bail!("viewpoint loss: empty batch")
    }
    if targets.ccss.dims() != [b, 3, 2] || targets.class.dims() != [b, 3] {
        bail!(
            "viewpoint loss: expected targets ccss ({b}, 3, 2) and class ({b}, 3), got {:?} and {:?}",
            targets.ccss.shape(),
            targets.class.shape()
        )
    }
    let dtype = heads.azimuth.log_ccss.dtype();
    let device = heads.azimuth.log_ccss.device();
    // Both terms are cross-entropies, so one product of (B, 3, 6) targets and log-probabilities
    // covers them: [ccss | one-hot class] against [log_ccss | log-softmax of the sign logits].
    let mut log_probs = Vec::with_capacity(3);
    for head in heads.heads() {
        let log_sign = candle_nn::ops::log_softmax(&head.sign_logits, D::Minus1)?;
        log_probs.push(Tensor::cat(&[&head.log_ccss, &log_sign], 1)?);
    }
    let log_probs = Tensor::stack(&log_probs, 1)?;
    let classes = Tensor::arange(0u32, NUM_SIGN_CLASSES as u32, device)?.reshape((1, 1, ()))?;
    let one_hot = targets
        .class
        .to_dtype(DType::U32)?
        .unsqueeze(2)?
        .broadcast_eq(&classes)?
        .to_dtype(dtype)?;
    let target = Tensor::cat(&[&targets.ccss.to_dtype(dtype)?, &one_hot], 2)?;
    (target * log_probs)?
        .sum_all()?
        .affine(-1.0 / b as f64, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;
    use std::f64::consts::PI;

    const DEV: Device = Device::Cpu;

    /// Deterministic uniform samples in `[lo, hi)` (splitmix64), so failures reproduce.
    fn uniform(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Result<Tensor> {
        let mut state = seed;
        let n = shape.iter().product();
        let data: Vec<f64> = (0..n)
            .map(|_| {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                lo + (hi - lo) * (z >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect();
        Tensor::from_vec(data, shape, &DEV)
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    /// Autograd gradient of the scalar `f` at `x` against central differences (all f64).
    fn check_gradient(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor, tol: f64) -> Result<()> {
        let var = Var::from_tensor(x)?;
        let grads = f(var.as_tensor())?.backward()?;
        let analytic = grads
            .get(var.as_tensor())
            .expect("no gradient")
            .flatten_all()?;
        let analytic = analytic.to_vec1::<f64>()?;
        let x0 = x.flatten_all()?.to_vec1::<f64>()?;
        let eval = |i: usize, h: f64| -> Result<f64> {
            let mut xs = x0.clone();
            xs[i] += h;
            f(&Tensor::from_vec(xs, x.shape(), x.device())?)?.to_scalar::<f64>()
        };
        let h = 1e-6;
        for (i, g) in analytic.iter().enumerate() {
            let numeric = (eval(i, h)? - eval(i, -h)?) / (2.0 * h);
            assert!(
                close(*g, numeric, tol),
                "d/dx[{i}]: autograd {g}, finite differences {numeric}"
            );
        }
        Ok(())
    }

    fn log_softmax_f64(x: &[f64]) -> Vec<f64> {
        let max = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lse = max + x.iter().map(|v| (v - max).exp()).sum::<f64>().ln();
        x.iter().map(|v| v - lse).collect()
    }

    /// Heads whose magnitude logits are `x` (3, B, 2) through a log-softmax; sign logits fixed.
    fn heads_from(x: &Tensor, sign_logits: &Tensor) -> Result<ViewpointHeads> {
        let head = |k: usize| -> Result<AngleHead> {
            Ok(AngleHead {
                log_ccss: candle_nn::ops::log_softmax(&x.get(k)?, 1)?,
                sign_logits: sign_logits.get(k)?,
            })
        };
        Ok(ViewpointHeads {
            azimuth: head(0)?,
            elevation: head(1)?,
            tilt: head(2)?,
        })
    }

    fn random(shape: &[usize], seed: u64) -> Result<Tensor> {
        uniform(shape, seed, -2.0, 2.0)
    }

    #[test]
    fn encoding_of_hand_angles() {
        let cases = [
            (30.0, [0.75, 0.25], 0),
            (120.0, [0.25, 0.75], 2),
            (-60.0, [0.25, 0.75], 1),
            (-150.0, [0.75, 0.25], 3),
        ];
        for (deg, want_ccss, want_class) in cases {
            let phi = f64::to_radians(deg);
            let got = ccss(phi);
            assert!(
                close(got[0], want_ccss[0], 1e-15) && close(got[1], want_ccss[1], 1e-15),
                "{deg}: {got:?}"
            );
            assert_eq!(sign_class(phi), want_class, "{deg}");
        }
        // Boundaries: zero counts as non-negative.
        assert_eq!(sign_class(0.0), 0);
        assert_eq!(sign_class(PI), 2);
        assert_eq!(sign_class(-PI), 3);
    }

    #[test]
    fn flip_swaps_sin_sign_classes() {
        assert_eq!([0, 1, 2, 3].map(flip_class), [1, 0, 3, 2]);
        for k in 1..72 {
            let phi = -PI + 2.0 * PI * (k as f64 + 0.3) / 72.0;
            assert_eq!(sign_class(-phi), flip_class(sign_class(phi)), "phi {phi}");
            assert_eq!(ccss(-phi), ccss(phi));
        }
        let v = Viewpoint::from_deg(10.0, 20.0, -30.0);
        assert_eq!(v.flip(), Viewpoint::new(-v.azimuth, v.elevation, -v.tilt));
        assert_eq!(v.flip().flip(), v);
    }

    #[test]
    fn viewpoint_accessors() {
        let v = Viewpoint::from_deg(10.0, -20.0, 30.0);
        assert!(close(v.azimuth, 10f64.to_radians(), 1e-15));
        let [a, e, t] = v.to_deg();
        assert!(close(a, 10.0, 1e-13) && close(e, -20.0, 1e-13) && close(t, 30.0, 1e-13));
        assert!(close(v.elevation_deg(), -20.0, 1e-13) && close(v.tilt_deg(), 30.0, 1e-13));
        assert!(close(v.azimuth_deg(), 10.0, 1e-13));
        assert_eq!(Viewpoint::from_array(v.as_array()), v);
        for angle in Angle::ALL {
            assert_eq!(v.get(angle), v.as_array()[angle.index()]);
        }
        assert_eq!(
            Angle::ALL.map(Angle::name),
            ["azimuth", "elevation", "tilt"]
        );
    }

    #[test]
    fn decode_round_trips_over_the_circle() {
        let n = 360;
        for k in 1..=n {
            let phi = -PI + 2.0 * PI * k as f64 / n as f64;
            let mut logits = [0.0; 4];
            logits[sign_class(phi)] = 3.0;
            let log_ccss = ccss(phi).map(f64::ln);
            let got = decode_angle(log_ccss, logits);
            assert!((got - phi).abs() < 1e-12, "phi {phi}: decoded {got}");
            // Unnormalised log-probabilities decode the same.
            let shifted = log_ccss.map(|l| l + 800.0);
            assert!((decode_angle(shifted, logits) - phi).abs() < 1e-12);
        }
    }

    #[test]
    fn targets_and_their_flip() -> Result<()> {
        let vps = [
            Viewpoint::from_deg(30.0, 120.0, -60.0),
            Viewpoint::from_deg(-150.0, -60.0, 120.0),
        ];
        let targets = ViewpointTargets::new(&vps, &DEV)?;
        assert_eq!(targets.class.to_vec2::<u32>()?, [[0, 2, 1], [3, 1, 2]]);
        let ccss_t = targets.ccss.to_dtype(DType::F64)?.to_vec3::<f64>()?;
        for (row, vp) in ccss_t.iter().zip(&vps) {
            for (got, phi) in row.iter().zip(vp.as_array()) {
                let want = ccss(phi);
                assert!(close(got[0], want[0], 1e-7) && close(got[1], want[1], 1e-7));
            }
        }
        let flipped = targets.flipped()?;
        // Azimuth and tilt classes flip, elevation stays.
        assert_eq!(flipped.class.to_vec2::<u32>()?, [[1, 2, 0], [2, 1, 3]]);
        let mirrored: Vec<Viewpoint> = vps.iter().map(Viewpoint::flip).collect();
        let of_mirror = ViewpointTargets::new(&mirrored, &DEV)?;
        assert_eq!(
            flipped.class.to_vec2::<u32>()?,
            of_mirror.class.to_vec2::<u32>()?
        );
        assert_eq!(
            flipped.ccss.to_vec3::<f32>()?,
            of_mirror.ccss.to_vec3::<f32>()?
        );
        Ok(())
    }

    #[test]
    fn loss_of_one_sample_by_hand() -> Result<()> {
        let mag = [[0.3, -0.2], [1.5, 0.5], [-0.7, 0.1]];
        let signs = [
            [0.1, 2.0, -1.0, 0.5],
            [1.0, 0.0, 0.3, -0.4],
            [-0.2, 0.2, 0.9, 0.0],
        ];
        let vp = Viewpoint::from_deg(-60.0, 120.0, 30.0);
        let mut want = 0.0;
        for k in 0..3 {
            let log_p = log_softmax_f64(&mag[k]);
            let log_s = log_softmax_f64(&signs[k]);
            let phi = vp.as_array()[k];
            let c = ccss(phi);
            want += -(c[0] * log_p[0] + c[1] * log_p[1]) - log_s[sign_class(phi)];
        }
        let x = Tensor::new(&mag, &DEV)?.unsqueeze(1)?;
        let s = Tensor::new(&signs, &DEV)?.unsqueeze(1)?;
        let heads = heads_from(&x, &s)?;
        let mut targets = ViewpointTargets::new(&[vp], &DEV)?;
        // f64 targets so the comparison is exact; `new` makes f32 ones.
        targets.ccss = Tensor::new(&[vp.as_array().map(ccss)], &DEV)?;
        let got = viewpoint_loss(&heads, &targets)?.to_scalar::<f64>()?;
        assert!(close(got, want, 1e-14), "loss {got}, by hand {want}");
        Ok(())
    }

    #[test]
    fn loss_is_a_batch_mean() -> Result<()> {
        let (x, s) = (random(&[3, 2, 2], 1)?, random(&[3, 2, 4], 2)?);
        let vps = [
            Viewpoint::from_deg(10.0, 20.0, 30.0),
            Viewpoint::from_deg(-100.0, 5.0, 170.0),
        ];
        let targets = ViewpointTargets::new(&vps, &DEV)?;
        let both = viewpoint_loss(&heads_from(&x, &s)?, &targets)?.to_scalar::<f64>()?;
        let mut sum = 0.0;
        for i in 0..2 {
            let heads = heads_from(&x.narrow(1, i, 1)?, &s.narrow(1, i, 1)?)?;
            sum += viewpoint_loss(&heads, &ViewpointTargets::new(&vps[i..=i], &DEV)?)?
                .to_scalar::<f64>()?;
        }
        assert!(close(both, sum / 2.0, 1e-12));
        Ok(())
    }

    #[test]
    fn cos_sin_matches_decode() -> Result<()> {
        let heads = heads_from(&random(&[3, 16, 2], 3)?, &random(&[3, 16, 4], 4)?)?;
        let (cos, sin) = heads.cos_sin()?;
        let (cos, sin) = (cos.to_vec2::<f64>()?, sin.to_vec2::<f64>()?);
        for (i, vp) in heads.decode()?.iter().enumerate() {
            for (k, phi) in vp.as_array().into_iter().enumerate() {
                assert!(
                    (cos[i][k] - phi.cos()).abs() < 1e-12 && (sin[i][k] - phi.sin()).abs() < 1e-12
                );
            }
        }
        Ok(())
    }

    #[test]
    fn cos_sin_gradient_matches_finite_differences() -> Result<()> {
        let s = random(&[3, 4, 4], 5)?;
        let (wc, ws) = (random(&[4, 3], 6)?, random(&[4, 3], 7)?);
        let f = |x: &Tensor| -> Result<Tensor> {
            let (cos, sin) = heads_from(x, &s)?.cos_sin()?;
            (cos * &wc)?.sum_all()? + (sin * &ws)?.sum_all()?
        };
        check_gradient(f, &random(&[3, 4, 2], 8)?, 1e-7)?;
        // Near p = 0 the gradient stays finite (and correct).
        let x = Tensor::new(&[[[30.0, -30.0]], [[-25.0, 25.0]], [[0.0, 0.0]]], &DEV)?;
        let s1 = s.narrow(1, 0, 1)?;
        let f1 = |x: &Tensor| -> Result<Tensor> {
            let (cos, sin) = heads_from(x, &s1)?.cos_sin()?;
            cos.sum_all()? + sin.sum_all()?
        };
        check_gradient(f1, &x, 1e-6)
    }

    #[test]
    fn loss_gradient_matches_finite_differences() -> Result<()> {
        let vps = [
            Viewpoint::from_deg(30.0, -10.0, 170.0),
            Viewpoint::from_deg(-120.0, 45.0, -5.0),
        ];
        let targets = ViewpointTargets::new(&vps, &DEV)?;
        let s = random(&[3, 2, 4], 9)?;
        let x = random(&[3, 2, 2], 10)?;
        check_gradient(|x| viewpoint_loss(&heads_from(x, &s)?, &targets), &x, 1e-7)?;
        check_gradient(|s| viewpoint_loss(&heads_from(&x, s)?, &targets), &s, 1e-7)
    }

    #[test]
    fn flipped_targets_are_detached_predictions_of_the_mirror() -> Result<()> {
        let x = Var::from_tensor(&random(&[3, 5, 2], 11)?)?;
        let s = random(&[3, 5, 4], 12)?;
        let heads = heads_from(x.as_tensor(), &s)?;
        let targets = heads.flipped_targets_detached()?;
        let want: Vec<Vec<u32>> = heads
            .decode()?
            .iter()
            .map(|v| {
                v.flip()
                    .as_array()
                    .map(|phi| sign_class(phi) as u32)
                    .to_vec()
            })
            .collect();
        assert_eq!(targets.class.to_vec2::<u32>()?, want);
        for (k, head) in heads.heads().into_iter().enumerate() {
            let diff = (targets.ccss.i((.., k, ..))? - head.log_ccss.exp()?)?
                .abs()?
                .max_all()?;
            assert!(diff.to_scalar::<f64>()? < 1e-15);
        }
        // Only the prediction side carries gradient.
        let other = heads_from(&random(&[3, 5, 2], 13)?, &s)?;
        let loss = viewpoint_loss(&other, &targets)?;
        assert!(loss.backward()?.get(x.as_tensor()).is_none());
        Ok(())
    }

    #[test]
    fn bad_shapes_are_errors() -> Result<()> {
        let heads = heads_from(&random(&[3, 2, 2], 14)?, &random(&[3, 2, 4], 15)?)?;
        let targets = ViewpointTargets::new(&[Viewpoint::default()], &DEV)?;
        assert!(viewpoint_loss(&heads, &targets).is_err());
        let mut bad = heads.clone();
        bad.tilt.sign_logits = random(&[2, 3], 16)?;
        assert!(bad.decode().is_err() && bad.cos_sin().is_err());
        bad.tilt.sign_logits = random(&[1, 4], 17)?;
        assert!(bad.batch_size().is_err());
        Ok(())
    }
}
