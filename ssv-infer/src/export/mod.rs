//! ONNX export of V's inference graph (`ssv-infer export`), for runtimes that cannot link this
//! crate: ONNX Runtime, browsers, phones, C++ and C# applications.
//!
//! The graph takes the images V reads, `images` (N, 3, R, R) with values in [-1, 1] (see
//! [`crate::preprocess`]), and gives:
//! - `viewpoint_deg` (N, 3): azimuth, elevation and tilt in degrees, with the checkpoint's
//!   calibration applied, as [`crate::Prediction::viewpoint`] reports them;
//! - `raw_viewpoint_deg` (N, 3): the same in V's own frame, before the calibration;
//! - `score` (N), `style` (N, style_dim), and per angle `azimuth_log_ccss` (N, 2) and
//!   `azimuth_sign_logits` (N, 4) (likewise `elevation_`, `tilt_`): V's raw head outputs.
//!
//! Only standard operators of the default domain are used, in forms that opsets
//! [`MIN_OPSET`] to [`MAX_OPSET`] share. The model's metadata carries the preset, the input
//! resolution, the preprocessing and the calibration, so that a deployment can check what it
//! feeds the model.
//!
//! ```
//! use ssv_infer::export::{export_onnx, Batch, ExportOptions};
//! let checkpoint = ssv_core::Checkpoint::load(
//!     "assets/heads-mini.safetensors",
//!     &candle_core::Device::Cpu,
//! )
//! .unwrap();
//! let bytes = export_onnx(&checkpoint, &ExportOptions::default()).unwrap();
//! assert!(bytes.len() > 1000);
//! let fixed = ExportOptions { batch: Batch::Fixed(1), ..ExportOptions::default() };
//! assert!(export_onnx(&checkpoint, &fixed).is_ok());
//! ```

mod decode;
mod graph;

/// The ONNX messages, generated from the ONNX project's schema by `build.rs`.
#[allow(clippy::all, clippy::pedantic, missing_docs)]
mod onnx {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use std::path::Path;

use candle_core::{DType, Tensor};
use prost::Message;
use ssv_core::calibration::CalibrationMap;
use ssv_core::kernels::composed::LEAKY_SLOPE;
use ssv_core::layers::linear::FoldedLinear;
use ssv_core::layers::norm::{EPS, STDDEV_EPS};
use ssv_core::layers::FoldedConv2d;
use ssv_core::{Checkpoint, InferenceLayers};

use crate::error::InferError;
use graph::{float_tensor, Attr, Graph};
use onnx::tensor_proto::DataType;
use onnx::tensor_shape_proto::{dimension, Dimension};
use onnx::type_proto::{self, Tensor as TensorType};
use onnx::{
    GraphProto, ModelProto, OperatorSetIdProto, StringStringEntryProto, TensorShapeProto,
    TypeProto, ValueInfoProto,
};

/// The lowest opset the exported graph is valid in (Softmax, ArgMax and Slice in their
/// current forms).
pub const MIN_OPSET: i64 = 13;
/// The highest opset it is written for (checked with ONNX Runtime and onnx's checker).
pub const MAX_OPSET: i64 = 20;

/// The batch axis of the exported model's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Batch {
    /// Any batch size (the axis is named `batch`).
    Dynamic,
    /// Exactly this many images per call.
    Fixed(usize),
}

/// How to export.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExportOptions {
    /// The ONNX opset, [`MIN_OPSET`] to [`MAX_OPSET`].
    pub opset: i64,
    pub batch: Batch,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            opset: 17,
            batch: Batch::Dynamic,
        }
    }
}

/// The preprocessing the exported model expects, as its metadata states it.
pub const PREPROCESSING: &str = "RGB, 8 bits per channel, alpha composited over black; the \
centre square of the image (or a crop around the object's box), resized to RESOLUTION x \
RESOLUTION with a triangle (bilinear) filter; values x / 127.5 - 1; layout (N, 3, H, W), \
channels R, G, B";

/// The ONNX model of `checkpoint`'s V, serialized.
pub fn export_onnx(
    checkpoint: &Checkpoint,
    options: &ExportOptions,
) -> Result<Vec<u8>, InferError> {
    if !(MIN_OPSET..=MAX_OPSET).contains(&options.opset) {
        return Err(InferError::Input(format!(
            "opset {} is outside the supported {MIN_OPSET}..={MAX_OPSET}",
            options.opset
        )));
    }
    if options.batch == Batch::Fixed(0) {
        return Err(InferError::Input(
            "a fixed batch must hold at least one image".into(),
        ));
    }
    let net = checkpoint.viewpoint_net().map_err(InferError::Network)?;
    let layers = net.inference_layers().map_err(InferError::Network)?;
    let graph = build_graph(&layers, checkpoint, options).map_err(InferError::Network)?;
    let model = ModelProto {
        ir_version: match options.opset {
            ..=18 => 8,
            _ => 9,
        },
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: options.opset,
        }],
        producer_name: "ssv-infer".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: "SSV viewpoint network V: images (N, 3, R, R) in [-1, 1] -> viewpoint_deg \
(N, 3) = azimuth, elevation, tilt in degrees (calibrated)"
            .into(),
        metadata_props: metadata(checkpoint)?,
        graph: Some(graph),
        ..Default::default()
    };
    Ok(model.encode_to_vec())
}

/// Loads `model`, exports it and writes `out` atomically (a temporary file beside it, renamed).
pub fn export_onnx_file(
    model: &Path,
    out: &Path,
    options: &ExportOptions,
) -> Result<(), InferError> {
    let checkpoint = Checkpoint::load(model, &candle_core::Device::Cpu)?;
    let bytes = export_onnx(&checkpoint, options).map_err(|e| match e {
        InferError::Network(source) => InferError::Model {
            path: model.into(),
            source,
        },
        other => other,
    })?;
    let io = |source| InferError::Write {
        path: out.into(),
        source,
    };
    let tmp = out.with_extension("onnx.tmp");
    std::fs::write(&tmp, &bytes).map_err(io)?;
    std::fs::rename(&tmp, out).map_err(io)
}

fn metadata(checkpoint: &Checkpoint) -> Result<Vec<StringStringEntryProto>, InferError> {
    let mut props = vec![
        ("ssv.preset", checkpoint.config.preset.clone()),
        ("ssv.resolution", checkpoint.config.v.resolution.to_string()),
        (
            "ssv.preprocessing",
            PREPROCESSING.replace("RESOLUTION", &checkpoint.config.v.resolution.to_string()),
        ),
        ("ssv.v_config", json(&checkpoint.config.v)?),
        (
            "ssv.outputs",
            "viewpoint_deg (N, 3): azimuth, elevation, tilt in degrees, calibrated; \
raw_viewpoint_deg (N, 3): before the calibration; score (N); style (N, style_dim); \
{azimuth,elevation,tilt}_log_ccss (N, 2); {azimuth,elevation,tilt}_sign_logits (N, 4)"
                .into(),
        ),
    ];
    props.push((
        "ssv.calibration",
        match &checkpoint.calibration {
            Some(c) => json(&c.map)?,
            None => "none".into(),
        },
    ));
    Ok(props
        .into_iter()
        .map(|(key, value)| StringStringEntryProto {
            key: key.into(),
            value,
        })
        .collect())
}

/// A metadata value as JSON; the values are small and always serializable.
fn json<T: serde::Serialize>(value: &T) -> Result<String, InferError> {
    serde_json::to_string(value)
        .map_err(|e| InferError::Input(format!("cannot write the metadata: {e}")))
}

fn values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()
}

/// A float tensor input or output of the graph, (batch, rest...).
fn value_info(name: &str, batch: Batch, rest: &[usize]) -> ValueInfoProto {
    let dim = |value| Dimension {
        value: Some(value),
        ..Default::default()
    };
    let first = match batch {
        Batch::Dynamic => dimension::Value::DimParam("batch".into()),
        Batch::Fixed(n) => dimension::Value::DimValue(n as i64),
    };
    let shape = TensorShapeProto {
        dim: std::iter::once(dim(first))
            .chain(
                rest.iter()
                    .map(|&d| dim(dimension::Value::DimValue(d as i64))),
            )
            .collect(),
    };
    let tensor = TensorType {
        elem_type: DataType::Float as i32,
        shape: Some(shape),
    };
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(tensor)),
            ..Default::default()
        }),
        ..Default::default()
    }
}

impl Graph {
    /// A convolution with the folded weight, with or without its bias.
    fn conv(&mut self, x: &str, conv: &FoldedConv2d, bias: bool) -> candle_core::Result<String> {
        let w = conv.weight();
        let weight = self.weight("conv_weight", w.dims(), &values(w)?);
        let mut inputs = vec![x.to_string(), weight];
        if bias {
            let b = conv.bias();
            inputs.push(self.weight("conv_bias", b.dims(), &values(b)?));
        }
        let p = conv.padding() as i64;
        let inputs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        Ok(self.op(
            "Conv",
            &inputs,
            vec![Attr::Ints("pads", &[p, p, p, p])],
            "conv",
        ))
    }

    /// Instance norm without affine, then leaky ReLU.
    fn norm_act(&mut self, x: &str, channels: usize) -> String {
        let scale = self.constant(&[channels], &vec![1.0; channels]);
        let shift = self.constant(&[channels], &vec![0.0; channels]);
        let normed = self.op(
            "InstanceNormalization",
            &[x, &scale, &shift],
            vec![Attr::Float("epsilon", EPS as f32)],
            "instance_norm",
        );
        self.leaky_relu(&normed)
    }

    fn leaky_relu(&mut self, x: &str) -> String {
        self.op(
            "LeakyRelu",
            &[x],
            vec![Attr::Float("alpha", LEAKY_SLOPE as f32)],
            "leaky_relu",
        )
    }

    /// The x0.5 bilinear downsample with align_corners = false: 2x2 average pooling.
    fn halve(&mut self, x: &str) -> String {
        self.op(
            "AveragePool",
            &[x],
            vec![
                Attr::Ints("kernel_shape", &[2, 2]),
                Attr::Ints("strides", &[2, 2]),
            ],
            "halve",
        )
    }

    /// `x W^T + b` for a (N, in) input.
    fn linear(&mut self, x: &str, linear: &FoldedLinear) -> candle_core::Result<String> {
        let (w, b) = (linear.weight(), linear.bias());
        let weight = self.weight("linear_weight", w.dims(), &values(w)?);
        let bias = self.weight("linear_bias", b.dims(), &values(b)?);
        Ok(self.op(
            "Gemm",
            &[x, &weight, &bias],
            vec![Attr::Int("transB", 1)],
            "linear",
        ))
    }

    /// Appends the constant channel `value` to a (N, C, H, W) map, whatever N is.
    fn append_constant_channel(&mut self, x: &str, value: f32) -> String {
        let shape = self.unary("Shape", x);
        let (zero, one, two, four) = (
            self.ints(&[0]),
            self.ints(&[1]),
            self.ints(&[2]),
            self.ints(&[4]),
        );
        let n = self.op("Slice", &[&shape, &zero, &one], vec![], "batch");
        let hw = self.op("Slice", &[&shape, &two, &four], vec![], "spatial");
        let channel_shape = self.op(
            "Concat",
            &[&n, &one, &hw],
            vec![Attr::Int("axis", 0)],
            "channel_shape",
        );
        let channel = self.op(
            "ConstantOfShape",
            &[&channel_shape],
            vec![Attr::Tensor(
                "value",
                Box::new(float_tensor("value", &[1], &[value])),
            )],
            "stddev_channel",
        );
        self.op(
            "Concat",
            &[x, &channel],
            vec![Attr::Int("axis", 1)],
            "with_stddev",
        )
    }
}

fn build_graph(
    layers: &InferenceLayers,
    checkpoint: &Checkpoint,
    options: &ExportOptions,
) -> candle_core::Result<GraphProto> {
    let v = &checkpoint.config.v;
    let r = v.resolution;
    let mut g = Graph::default();
    g.proto.name = "ssv_viewpoint_net".into();
    g.proto
        .input
        .push(value_info("images", options.batch, &[3, r, r]));

    let mut xs = "images".to_string();
    if layers.pool_before_stem {
        xs = g.halve(&xs);
    }
    xs = g.conv(&xs, &layers.stem, true)?;
    for [conv1, conv2] in &layers.blocks {
        let ys = g.conv(&xs, conv1, false)?;
        let ys = g.norm_act(&ys, conv1.weight().dim(0)?);
        let ys = g.conv(&ys, conv2, false)?;
        let ys = g.norm_act(&ys, conv2.weight().dim(0)?);
        xs = g.halve(&ys);
    }
    xs = g.append_constant_channel(&xs, STDDEV_EPS.sqrt() as f32);
    let ys = g.conv(&xs, &layers.final_conv1, false)?;
    let ys = g.norm_act(&ys, layers.final_conv1.weight().dim(0)?);
    let ys = g.conv(&ys, &layers.final_conv2, true)?;
    let ys = g.leaky_relu(&ys);
    let features = g.op("Flatten", &[&ys], vec![Attr::Int("axis", 1)], "features");

    let score = g.linear(&features, &layers.score)?;
    let flat = g.ints(&[-1]);
    g.node_to("Reshape", &[&score, &flat], vec![], "score");
    let style = g.linear(&features, &layers.style)?;
    g.node_to("Identity", &[&style], vec![], "style");

    let mut raw = Vec::new();
    for (name, head) in ["azimuth", "elevation", "tilt"].iter().zip(&layers.angles) {
        let hidden = g.linear(&features, &head.fc)?;
        let hidden = g.unary("Relu", &hidden);
        let logits = g.linear(&hidden, &head.log_ccss)?;
        let log_ccss = format!("{name}_log_ccss");
        g.node_to(
            "LogSoftmax",
            &[&logits],
            vec![Attr::Int("axis", 1)],
            &log_ccss,
        );
        let sign = g.linear(&hidden, &head.sign)?;
        let sign_logits = format!("{name}_sign_logits");
        g.node_to("Identity", &[&sign], vec![], &sign_logits);
        raw.push(g.decode_angle(&log_ccss, &sign_logits));
    }
    let raw_refs: Vec<&str> = raw.iter().map(String::as_str).collect();
    let raw_rad = g.op("Concat", &raw_refs, vec![Attr::Int("axis", 1)], "raw_rad");
    let to_deg = g.scalar(180.0 / std::f32::consts::PI);
    g.node_to("Mul", &[&raw_rad, &to_deg], vec![], "raw_viewpoint_deg");
    match checkpoint.calibration.as_ref().map(|c| &c.map) {
        None => g.node_to("Identity", &["raw_viewpoint_deg"], vec![], "viewpoint_deg"),
        Some(CalibrationMap::Linear {
            azimuth,
            elevation,
            tilt,
        }) => {
            let maps = [azimuth, elevation, tilt];
            let slopes = g.constant(&[3], &maps.map(|m| m.slope as f32));
            let intercepts = g.constant(&[3], &maps.map(|m| m.intercept_deg as f32));
            let scaled = g.binary("Mul", "raw_viewpoint_deg", &slopes);
            g.node_to("Add", &[&scaled, &intercepts], vec![], "viewpoint_deg");
        }
        Some(CalibrationMap::Rotation { matrix }) => {
            let angles = g.rotate_viewpoint(&raw, matrix);
            let refs: Vec<&str> = angles.iter().map(String::as_str).collect();
            let rad = g.op(
                "Concat",
                &refs,
                vec![Attr::Int("axis", 1)],
                "calibrated_rad",
            );
            g.node_to("Mul", &[&rad, &to_deg], vec![], "viewpoint_deg");
        }
    }

    let batch = options.batch;
    let style_dim = v.style_dim;
    g.proto.output = vec![
        value_info("viewpoint_deg", batch, &[3]),
        value_info("raw_viewpoint_deg", batch, &[3]),
        value_info("score", batch, &[]),
        value_info("style", batch, &[style_dim]),
    ];
    for name in ["azimuth", "elevation", "tilt"] {
        g.proto
            .output
            .push(value_info(&format!("{name}_log_ccss"), batch, &[2]));
        g.proto
            .output
            .push(value_info(&format!("{name}_sign_logits"), batch, &[4]));
    }
    Ok(g.proto)
}
