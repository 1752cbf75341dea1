//! The predictor: V's inference graph on preprocessed images, its heads decoded into a
//! viewpoint (docs/method.md, "Viewpoint representation and loss") and calibrated (docs/method.md,
//! "Evaluation").

use std::path::Path;

use candle_core::{Device, Tensor};
use image::{DynamicImage, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use ssv_core::viewpoint::AngleHead;
use ssv_core::{Calibration, Checkpoint, ModelConfig, VOutput, Viewpoint, ViewpointNet};

use crate::error::InferError;
use crate::preprocess;

type Result<T> = std::result::Result<T, InferError>;

/// One angle's raw head outputs.
///
/// ```
/// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
/// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png").unwrap();
/// let azimuth = predictor.predict(&image).unwrap().head.azimuth;
/// // A log-softmax over (cos^2, sin^2): the two shares add up to one.
/// let [log_cos2, log_sin2] = azimuth.log_ccss;
/// assert!((log_cos2.exp() + log_sin2.exp() - 1.0).abs() < 1e-4);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AngleOutputs {
    /// `(log cos^2, log sin^2)`, a log-softmax.
    pub log_ccss: [f32; 2],
    /// Sign-class logits: 0 = (cos >= 0, sin >= 0), 1 = (+, -), 2 = (-, +), 3 = (-, -).
    pub sign_logits: [f32; 4],
}

/// Everything V outputs for one image.
///
/// ```
/// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
/// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png").unwrap();
/// let head = predictor.predict(&image).unwrap().head;
/// assert_eq!(head.style.len(), predictor.config().v.style_dim);
/// assert!(head.score.is_finite());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadOutputs {
    /// The real/fake critic score.
    pub score: f32,
    /// The predicted style code.
    pub style: Vec<f32>,
    pub azimuth: AngleOutputs,
    pub elevation: AngleOutputs,
    pub tilt: AngleOutputs,
}

/// One image's prediction.
///
/// ```
/// # fn main() -> Result<(), ssv_infer::InferError> {
/// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors")?;
/// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png")?;
/// let prediction = predictor.predict(&image)?;
/// // The bundled model is calibrated: `viewpoint` is the calibrated one.
/// assert_eq!(prediction.viewpoint(), prediction.calibrated.unwrap());
/// let [azimuth, elevation, tilt] = prediction.viewpoint().to_deg();
/// assert!(azimuth.abs() <= 180.0 && elevation.abs() <= 90.0 && tilt.abs() <= 180.0);
/// # Ok(()) }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Decoded from V's heads, in V's own frame.
    pub raw: Viewpoint,
    /// `raw` mapped by the checkpoint's calibration, when it has one.
    pub calibrated: Option<Viewpoint>,
    pub head: HeadOutputs,
}

impl Prediction {
    /// The calibrated viewpoint if there is one, else the raw one.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png").unwrap();
    /// let prediction = predictor.predict(&image).unwrap();
    /// assert_eq!(prediction.viewpoint(), prediction.calibrated.unwrap_or(prediction.raw));
    /// ```
    pub fn viewpoint(&self) -> Viewpoint {
        self.calibrated.unwrap_or(self.raw)
    }
}

/// A loaded viewpoint network with its calibration: load it once, then predict from any
/// number of threads (it is `Send + Sync`, and prediction takes `&self`).
///
/// ```
/// # fn main() -> Result<(), ssv_infer::InferError> {
/// use ssv_infer::{preprocess::load_image, Predictor};
///
/// let predictor = Predictor::load("assets/heads-mini.safetensors")?;
/// let image = load_image("assets/samples/00000.png")?;
/// let [azimuth, elevation, tilt] = predictor.predict(&image)?.viewpoint().to_deg();
/// println!("azimuth {azimuth:.1}, elevation {elevation:.1}, tilt {tilt:.1}");
///
/// // A raw RGB buffer, as a camera hands it over, predicts as the same image does.
/// let rgb = image.to_rgb8();
/// let from_buffer = predictor.predict_rgb8(rgb.as_raw(), rgb.width(), rgb.height())?;
/// assert_eq!(from_buffer, predictor.predict(&image)?);
/// # Ok(()) }
/// ```
///
/// The work runs on rayon's current pool, so `pool.install(|| predictor.predict(&image))`
/// bounds the threads one prediction uses without an environment variable. candle still
/// sizes its matrix products by `RAYON_NUM_THREADS` (or the core count), read on each call:
/// see [`crate::threads`].
#[derive(Debug, Clone)]
pub struct Predictor {
    net: ViewpointNet,
    config: ModelConfig,
    calibration: Option<Calibration>,
    device: Device,
}

impl Predictor {
    /// Loads a checkpoint (ssv-rs or the released VPNet weights) onto the CPU.
    ///
    /// ```
    /// let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// assert_eq!(predictor.resolution(), 32);
    /// let missing = ssv_infer::Predictor::load("no-such-model.safetensors").unwrap_err();
    /// assert!(missing.to_string().contains("no-such-model.safetensors"));
    /// ```
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::load_on(path, &Device::Cpu)
    }

    /// As [`Self::load`] onto `device` (a CUDA device with the `cuda` feature).
    ///
    /// ```
    /// use candle_core::Device;
    /// let predictor =
    ///     ssv_infer::Predictor::load_on("assets/heads-mini.safetensors", &Device::Cpu).unwrap();
    /// assert!(predictor.device().is_cpu());
    /// ```
    pub fn load_on(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        Self::build(Checkpoint::load(path, device)?).map_err(|source| InferError::Model {
            path: path.into(),
            source,
        })
    }

    /// Builds V from a checkpoint's `v.` tensors, on the device they live on.
    ///
    /// ```
    /// let checkpoint = ssv_core::Checkpoint::load(
    ///     "assets/heads-mini.safetensors",
    ///     &candle_core::Device::Cpu,
    /// )
    /// .unwrap();
    /// let predictor = ssv_infer::Predictor::from_checkpoint(checkpoint).unwrap();
    /// assert_eq!(predictor.resolution(), 32);
    /// ```
    pub fn from_checkpoint(checkpoint: Checkpoint) -> Result<Self> {
        Self::build(checkpoint).map_err(InferError::Network)
    }

    fn build(checkpoint: Checkpoint) -> candle_core::Result<Self> {
        let net = checkpoint.viewpoint_net()?.freeze()?;
        let device = checkpoint
            .tensors
            .values()
            .next()
            .map_or(Device::Cpu, |t| t.device().clone());
        Ok(Self {
            net,
            config: checkpoint.config,
            calibration: checkpoint.calibration,
            device,
        })
    }

    /// The networks' configuration the checkpoint was saved with (its preset and sizes).
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// assert_eq!(predictor.config().v.resolution, 32);
    /// ```
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The calibration stored in the checkpoint (`ssv-train calibrate`), if any.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// assert!(predictor.calibration().is_some(), "the bundled model is calibrated");
    /// ```
    pub fn calibration(&self) -> Option<&Calibration> {
        self.calibration.as_ref()
    }

    /// Where V's weights live.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// assert!(predictor.device().is_cpu());
    /// ```
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Side of the square images V reads.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// assert_eq!(predictor.resolution(), 32);
    /// ```
    pub fn resolution(&self) -> u32 {
        self.config.v.resolution as u32
    }

    /// The RGB image V sees (see [`preprocess`]): what [`Self::predict_prepared`] takes.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// let photo = image::DynamicImage::new_rgb8(640, 480);
    /// assert_eq!(predictor.prepare(&photo).unwrap().dimensions(), (32, 32));
    /// ```
    pub fn prepare(&self, image: &DynamicImage) -> Result<RgbImage> {
        preprocess::prepare(image, self.resolution())
    }

    /// The viewpoint of the object in `image`, any size and colour type: its centre square is
    /// resized to V's resolution (see [`preprocess`]).
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// let image = ssv_infer::preprocess::load_image("assets/samples/00001.png").unwrap();
    /// let [azimuth, elevation, tilt] = predictor.predict(&image).unwrap().viewpoint().to_deg();
    /// assert!([azimuth, elevation, tilt].iter().all(|a| a.is_finite()));
    /// ```
    pub fn predict(&self, image: &DynamicImage) -> Result<Prediction> {
        let mut predictions = self.predict_batch(std::slice::from_ref(image))?;
        predictions
            .pop()
            .ok_or_else(|| InferError::Input("V returned no prediction".into()))
    }

    /// As [`Self::predict`] for a tightly packed 8-bit RGB buffer, row by row (`width * height
    /// * 3` bytes), the layout cameras and GUI toolkits hand over.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// let grey = vec![128u8; 40 * 30 * 3];
    /// assert!(predictor.predict_rgb8(&grey, 40, 30).is_ok());
    /// let err = predictor.predict_rgb8(&grey, 40, 40).unwrap_err();
    /// assert!(err.to_string().contains("got 3600"), "{err}");
    /// ```
    pub fn predict_rgb8(&self, data: &[u8], width: u32, height: u32) -> Result<Prediction> {
        let expected = width as usize * height as usize * 3;
        if data.len() != expected {
            return Err(InferError::Input(format!(
                "an RGB buffer of {width}x{height} pixels holds {expected} bytes, got {}",
                data.len()
            )));
        }
        let image = RgbImage::from_raw(width, height, data.to_vec()).ok_or_else(|| {
            InferError::Input(format!("cannot read a {width}x{height} RGB buffer"))
        })?;
        self.predict(&DynamicImage::ImageRgb8(image))
    }

    /// Predicts a batch at once; preprocessing runs in parallel. Each image's prediction is
    /// the same as alone up to float rounding: V's inference graph is batch-invariant, and the
    /// convolution kernels it picks depend on the batch size.
    ///
    /// ```
    /// use ssv_infer::preprocess::load_image;
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// let images: Vec<_> = ["00000", "00001", "00002"]
    ///     .iter()
    ///     .map(|n| load_image(format!("assets/samples/{n}.png")).unwrap())
    ///     .collect();
    /// let batch = predictor.predict_batch(&images).unwrap();
    /// let alone = predictor.predict(&images[1]).unwrap();
    /// let (a, b) = (batch[1].raw.to_deg(), alone.raw.to_deg());
    /// assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-3), "{a:?} {b:?}");
    /// ```
    pub fn predict_batch(&self, images: &[DynamicImage]) -> Result<Vec<Prediction>> {
        let prepared = images
            .par_iter()
            .map(|image| self.prepare(image))
            .collect::<Result<Vec<_>>>()?;
        self.predict_prepared(&prepared)
    }

    /// Predicts on images already at V's resolution.
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png").unwrap();
    /// let prepared = predictor.prepare(&image).unwrap();
    /// let predictions = predictor.predict_prepared(&[prepared]).unwrap();
    /// assert_eq!(predictions[0], predictor.predict(&image).unwrap());
    /// ```
    pub fn predict_prepared(&self, images: &[RgbImage]) -> Result<Vec<Prediction>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let r = self.resolution();
        if let Some(bad) = images.iter().find(|i| i.dimensions() != (r, r)) {
            return Err(InferError::Input(format!(
                "prepared images must be {r}x{r}, got {}x{}",
                bad.width(),
                bad.height()
            )));
        }
        self.predict_tensor(&preprocess::to_tensor(images, &self.device)?)
    }

    /// Predicts on a (B, 3, R, R) tensor of values in [-1, 1].
    ///
    /// ```
    /// # let predictor = ssv_infer::Predictor::load("assets/heads-mini.safetensors").unwrap();
    /// # let image = ssv_infer::preprocess::load_image("assets/samples/00000.png").unwrap();
    /// let prepared = predictor.prepare(&image).unwrap();
    /// let tensor = ssv_infer::preprocess::to_tensor(&[prepared], predictor.device()).unwrap();
    /// let predictions = predictor.predict_tensor(&tensor).unwrap();
    /// assert_eq!(predictions[0], predictor.predict(&image).unwrap());
    /// ```
    pub fn predict_tensor(&self, images: &Tensor) -> Result<Vec<Prediction>> {
        let out = self.net.predict(images)?;
        Ok(self.decode(&out)?)
    }

    fn decode(&self, out: &VOutput) -> candle_core::Result<Vec<Prediction>> {
        let raw = out.heads.decode()?;
        let score = out.score.to_vec1::<f32>()?;
        let style = out.style.to_vec2::<f32>()?;
        let azimuth = angle_outputs(&out.heads.azimuth)?;
        let elevation = angle_outputs(&out.heads.elevation)?;
        let tilt = angle_outputs(&out.heads.tilt)?;
        if [
            score.len(),
            style.len(),
            azimuth.len(),
            elevation.len(),
            tilt.len(),
        ] != [raw.len(); 5]
        {
            candle_core::bail!("V's heads disagree on the batch size");
        }
        Ok(raw
            .into_iter()
            .zip(score)
            .zip(style)
            .zip(azimuth.into_iter().zip(elevation).zip(tilt))
            .map(
                |(((raw, score), style), ((azimuth, elevation), tilt))| Prediction {
                    raw,
                    calibrated: self.calibration.as_ref().map(|c| c.apply(&raw)),
                    head: HeadOutputs {
                        score,
                        style,
                        azimuth,
                        elevation,
                        tilt,
                    },
                },
            )
            .collect())
    }
}

fn angle_outputs(head: &AngleHead) -> candle_core::Result<Vec<AngleOutputs>> {
    let log_ccss = head.log_ccss.to_vec2::<f32>()?;
    let sign = head.sign_logits.to_vec2::<f32>()?;
    log_ccss
        .into_iter()
        .zip(sign)
        .map(|(l, s)| {
            Ok(AngleOutputs {
                log_ccss: l
                    .try_into()
                    .map_err(|_| candle_core::Error::Msg("log_ccss must have 2 columns".into()))?,
                sign_logits: s.try_into().map_err(|_| {
                    candle_core::Error::Msg("sign_logits must have 4 columns".into())
                })?,
            })
        })
        .collect()
}
