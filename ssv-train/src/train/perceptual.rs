//! The frozen feature extractor `Phi` of the image-consistency loss `L_imc` (paper Sec. 3.1:
//! VGG16 conv5 features; the released code: AlexNet's first two conv layers at 224 px).
//!
//! [`RandomConv`] is the default: a fixed, seeded random convolutional network that needs no
//! download. Random convolutional features are a known usable perceptual space (they keep
//! local structure at several scales, unlike a pixel-wise cosine that is dominated by the
//! mean colour); `examples/perceptual_check.rs` measures how each candidate separates a
//! misaligned reconstruction from an aligned one. [`Torchvision`] runs a user's VGG16 or
//! AlexNet `features` weights converted to safetensors.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ssv_core::kernels::conv2d::{conv2d, conv2d_with_bias};
use ssv_core::layers::{bilinear, leaky_relu};

use crate::config::PerceptualConfig;

/// A frozen image feature extractor; images (B, 3, R, R) in [-1, 1].
pub trait Perceptual: Send + Sync {
    /// Features (B, ...) compared by cosine; differentiable with respect to `images`.
    fn features(&self, images: &Tensor) -> Result<Tensor>;
    /// A short description for logs.
    fn describe(&self) -> String;
}

/// Why a perceptual network could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PerceptualError {
    #[error("{path}: {reason}")]
    Weights { path: PathBuf, reason: String },
    #[error("the perceptual network cannot be built")]
    Candle(#[from] candle_core::Error),
}

/// Builds the extractor a config names.
pub fn build(
    config: &PerceptualConfig,
    device: &Device,
) -> std::result::Result<Box<dyn Perceptual>, PerceptualError> {
    Ok(match config {
        PerceptualConfig::RandomConv { seed, channels } => {
            Box::new(RandomConv::new(*seed, channels, device)?)
        }
        PerceptualConfig::Torchvision {
            path,
            last_layer,
            input_size,
        } => Box::new(Torchvision::load(path, *last_layer, *input_size, device)?),
    })
}

/// `[conv3x3 -> LReLU -> x0.5]` stages with He-scaled N(0, 1) weights drawn from a seed, so
/// every run (and every machine) uses the same features. The features are the outputs of all
/// stages, each scaled to unit mean square so that no scale dominates the cosine.
#[derive(Debug, Clone)]
pub struct RandomConv {
    seed: u64,
    weights: Vec<Tensor>,
}

impl RandomConv {
    pub fn new(seed: u64, channels: &[usize], device: &Device) -> Result<Self> {
        if channels.is_empty() {
            candle_core::bail!("random_conv perceptual network: channels is empty")
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut in_c = 3;
        let mut weights = Vec::with_capacity(channels.len());
        for &out_c in channels {
            let fan_in = in_c * 9;
            let scale = (2.0 / fan_in as f64).sqrt();
            let values: Vec<f32> = (0..out_c * fan_in)
                .map(|_| {
                    let x: f64 = StandardNormal.sample(&mut rng);
                    (x * scale) as f32
                })
                .collect();
            weights.push(Tensor::from_vec(values, (out_c, in_c, 3, 3), device)?);
            in_c = out_c;
        }
        Ok(Self { seed, weights })
    }
}

impl RandomConv {
    /// Each stage's output (B, C_k, H_k, W_k), before the stage's downsampling.
    pub fn stages(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        let mut xs = images.clone();
        let mut stages = Vec::with_capacity(self.weights.len());
        for w in &self.weights {
            xs = leaky_relu(&conv2d(&xs, w, 1)?)?;
            stages.push(xs.clone());
            if xs.dim(2)? > 1 {
                xs = bilinear::downsample2x(&xs)?;
            }
        }
        Ok(stages)
    }
}

impl Perceptual for RandomConv {
    fn features(&self, images: &Tensor) -> Result<Tensor> {
        let stages = self
            .stages(images)?
            .iter()
            .map(|xs| {
                let flat = xs.flatten_from(1)?;
                flat.clone() / (flat.dim(1)? as f64).sqrt()
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&stages, 1)
    }

    fn describe(&self) -> String {
        let widths: Vec<String> = self
            .weights
            .iter()
            .map(|w| w.dim(0).unwrap_or(0).to_string())
            .collect();
        format!(
            "random conv (seed {}, channels {})",
            self.seed,
            widths.join("-")
        )
    }
}

#[derive(Debug, Clone)]
enum Layer {
    Conv {
        weight: Tensor,
        bias: Tensor,
        stride: usize,
        padding: usize,
    },
    Relu,
    MaxPool {
        kernel: usize,
        stride: usize,
    },
}

/// torchvision's `features` of VGG16 or AlexNet (ImageNet normalisation inside).
#[derive(Debug, Clone)]
pub struct Torchvision {
    name: &'static str,
    layers: Vec<Layer>,
    input_size: usize,
    mean: Tensor,
    std: Tensor,
}

/// torchvision layer lists: `C(out, kernel, stride, padding)`, `R` (ReLU), `M(kernel, stride)`.
#[derive(Clone, Copy)]
enum Spec {
    C(usize, usize, usize, usize),
    R,
    M(usize, usize),
}

fn vgg16() -> Vec<Spec> {
    use Spec::*;
    let mut specs = Vec::new();
    // torchvision's configuration "D"; 0 marks a max pool.
    for c in [
        64, 64, 0, 128, 128, 0, 256, 256, 256, 0, 512, 512, 512, 0, 512, 512, 512, 0,
    ] {
        if c == 0 {
            specs.push(M(2, 2));
        } else {
            specs.extend([C(c, 3, 1, 1), R]);
        }
    }
    specs
}

fn alexnet() -> Vec<Spec> {
    use Spec::*;
    vec![
        C(64, 11, 4, 2),
        R,
        M(3, 2),
        C(192, 5, 1, 2),
        R,
        M(3, 2),
        C(384, 3, 1, 1),
        R,
        C(256, 3, 1, 1),
        R,
        C(256, 3, 1, 1),
        R,
        M(3, 2),
    ]
}

impl Torchvision {
    /// Reads `features.N.weight|bias`; the architecture is recognised from `features.0.weight`
    /// (64x3x3x3: VGG16, 64x3x11x11: AlexNet). Layers after `last_layer` are not built.
    pub fn load(
        path: &Path,
        last_layer: Option<usize>,
        input_size: usize,
        device: &Device,
    ) -> std::result::Result<Self, PerceptualError> {
        let err = |reason: String| PerceptualError::Weights {
            path: path.into(),
            reason,
        };
        let tensors: HashMap<String, Tensor> = candle_core::safetensors::load(path, device)
            .map_err(|e| err(format!("cannot read safetensors: {e}")))?;
        let first = tensors.get("features.0.weight").ok_or_else(|| {
            err(
                "no tensor features.0.weight: not torchvision VGG16/AlexNet `features` weights"
                    .into(),
            )
        })?;
        let (name, specs, default_last) = match first.dims() {
            [64, 3, 3, 3] => ("VGG16", vgg16(), 29),
            [64, 3, 11, 11] => ("AlexNet", alexnet(), 4),
            other => {
                return Err(err(format!(
                    "features.0.weight has shape {other:?}; expected [64, 3, 3, 3] (VGG16) or [64, 3, 11, 11] (AlexNet)"
                )))
            }
        };
        let last = last_layer.unwrap_or(default_last);
        if last >= specs.len() {
            return Err(err(format!(
                "last_layer {last} is beyond {name}'s {} feature layers",
                specs.len()
            )));
        }
        let mut layers = Vec::with_capacity(last + 1);
        let mut in_c = 3;
        for (i, spec) in specs.into_iter().take(last + 1).enumerate() {
            layers.push(match spec {
                Spec::C(out_c, k, stride, padding) => {
                    let get = |suffix: &str,
                               shape: &[usize]|
                     -> std::result::Result<Tensor, PerceptualError> {
                        let key = format!("features.{i}.{suffix}");
                        let t = tensors
                            .get(&key)
                            .ok_or_else(|| err(format!("missing tensor {key} {shape:?}")))?;
                        if t.dims() != shape {
                            return Err(err(format!(
                                "{key}: expected shape {shape:?}, found {:?}",
                                t.dims()
                            )));
                        }
                        Ok(t.to_dtype(DType::F32)?)
                    };
                    let layer = Layer::Conv {
                        weight: get("weight", &[out_c, in_c, k, k])?,
                        bias: get("bias", &[out_c])?,
                        stride,
                        padding,
                    };
                    in_c = out_c;
                    layer
                }
                Spec::R => Layer::Relu,
                Spec::M(kernel, stride) => Layer::MaxPool { kernel, stride },
            });
        }
        Ok(Self {
            name,
            layers,
            input_size,
            mean: Tensor::new(&[0.485f32, 0.456, 0.406], device)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&[0.229f32, 0.224, 0.225], device)?.reshape((1, 3, 1, 1))?,
        })
    }
}

impl Perceptual for Torchvision {
    fn features(&self, images: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = images.dims4()?;
        // An integer nearest-neighbour factor keeps the resize exact and differentiable.
        let factor = ((self.input_size as f64 / h as f64).round() as usize).max(1);
        let mut xs = images.affine(0.5, 0.5)?;
        xs = xs.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        if factor > 1 {
            xs = xs.upsample_nearest2d(h * factor, w * factor)?;
        }
        for layer in &self.layers {
            xs = match layer {
                Layer::Conv {
                    weight,
                    bias,
                    stride: 1,
                    padding,
                } => conv2d_with_bias(&xs, weight, bias, *padding)?,
                Layer::Conv {
                    weight,
                    bias,
                    stride,
                    padding,
                } => xs
                    .conv2d(weight, *padding, *stride, 1, 1)?
                    .broadcast_add(&bias.reshape((1, (), 1, 1))?)?,
                Layer::Relu => xs.relu()?,
                Layer::MaxPool { kernel, stride } if kernel == stride => {
                    xs.max_pool2d_with_stride(*kernel, *stride)?
                }
                Layer::MaxPool { kernel, stride } => max_pool_overlapping(&xs, *kernel, *stride)?,
            };
        }
        Ok(xs)
    }

    fn describe(&self) -> String {
        format!(
            "torchvision {} features ({} layers, input about {} px)",
            self.name,
            self.layers.len(),
            self.input_size
        )
    }
}

/// Max pooling with kernel > stride (AlexNet's 3/2), as a maximum over the kernel's shifted,
/// strided views: candle's own max pool has no backward for this case.
fn max_pool_overlapping(xs: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    if h < kernel || w < kernel {
        candle_core::bail!("max pool {kernel}/{stride}: input {h}x{w} is smaller than the kernel")
    }
    let (oh, ow) = ((h - kernel) / stride + 1, (w - kernel) / stride + 1);
    // Pad so every shifted view spans a whole number of strides; the pad is never selected
    // because only the first `oh` x `ow` positions of each view are kept.
    let (ph, pw) = (
        (oh - 1) * stride + kernel + stride,
        (ow - 1) * stride + kernel + stride,
    );
    let xs = xs
        .pad_with_zeros(2, 0, ph - h)?
        .pad_with_zeros(3, 0, pw - w)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..kernel {
        for dx in 0..kernel {
            let view = xs
                .narrow(2, dy, oh * stride)?
                .narrow(3, dx, ow * stride)?
                .reshape((b, c, oh, stride, ow * stride))?
                .narrow(3, 0, 1)?
                .reshape((b, c, oh, ow, stride))?
                .narrow(4, 0, 1)?
                .reshape((b, c, oh, ow))?;
            out = Some(match out {
                None => view,
                Some(m) => m.maximum(&view)?,
            });
        }
    }
    Ok(out.expect("kernel >= 1"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlapping_max_pool_matches_a_loop() {
        let (h, w) = (9, 7);
        let values: Vec<f32> = (0..2 * h * w)
            .map(|i| ((i * 37) % 23) as f32 - 11.0)
            .collect();
        let xs = Tensor::from_vec(values.clone(), (1, 2, h, w), &Device::Cpu).unwrap();
        let out = max_pool_overlapping(&xs, 3, 2).unwrap();
        let (oh, ow) = ((h - 3) / 2 + 1, (w - 3) / 2 + 1);
        assert_eq!(out.dims(), &[1, 2, oh, ow]);
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        for c in 0..2 {
            for i in 0..oh {
                for j in 0..ow {
                    let mut m = f32::MIN;
                    for dy in 0..3 {
                        for dx in 0..3 {
                            m = m.max(values[c * h * w + (2 * i + dy) * w + 2 * j + dx]);
                        }
                    }
                    assert_eq!(got[(c * oh + i) * ow + j], m);
                }
            }
        }
    }

    #[test]
    fn random_conv_is_fixed_by_its_seed() {
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 3, 16, 16), &d).unwrap();
        let f = |seed| {
            RandomConv::new(seed, &[4, 8], &d)
                .unwrap()
                .features(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(f(1), f(1));
        assert_ne!(f(1), f(2));
        // 4 x 16^2 + 8 x 8^2 features per image.
        assert_eq!(f(1).len(), 2 * (4 * 256 + 8 * 64));
    }

    #[test]
    fn torchvision_weights_are_recognised_and_checked() {
        let d = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("alexnet.safetensors");
        let mut tensors = HashMap::new();
        tensors.insert(
            "features.0.weight".to_string(),
            Tensor::randn(0f32, 0.01, (64, 3, 11, 11), &d).unwrap(),
        );
        tensors.insert(
            "features.0.bias".to_string(),
            Tensor::zeros(64, DType::F32, &d).unwrap(),
        );
        tensors.insert(
            "features.3.weight".to_string(),
            Tensor::randn(0f32, 0.01, (192, 64, 5, 5), &d).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &path).unwrap();
        let err = Torchvision::load(&path, None, 64, &d)
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing tensor features.3.bias"), "{err}");
        tensors.insert(
            "features.3.bias".to_string(),
            Tensor::zeros(192, DType::F32, &d).unwrap(),
        );
        candle_core::safetensors::save(&tensors, &path).unwrap();
        let net = Torchvision::load(&path, None, 64, &d).unwrap();
        let x =
            candle_core::Var::from_tensor(&Tensor::randn(0f32, 1., (1, 3, 32, 32), &d).unwrap())
                .unwrap();
        let f = net.features(x.as_tensor()).unwrap();
        // 64 px input: conv1 (64 + 4 - 11) / 4 + 1 = 15, conv2 keeps 7 after the 3/2 pool.
        assert_eq!(f.dims(), &[1, 192, 7, 7]);
        let grads = f.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(x.as_tensor()).is_some());
        let bad = dir.path().join("bad.safetensors");
        let mut wrong = HashMap::new();
        wrong.insert(
            "features.0.weight".to_string(),
            Tensor::zeros((8, 3, 3, 3), DType::F32, &d).unwrap(),
        );
        candle_core::safetensors::save(&wrong, &bad).unwrap();
        let err = Torchvision::load(&bad, None, 64, &d)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.safetensors") && err.contains("[8, 3, 3, 3]"),
            "{err}"
        );
    }
}
