//! A small builder for ONNX graphs: nodes with fresh output names, weights as initializers,
//! and the standard operators V's inference graph needs, each in the form every opset from
//! [`super::MIN_OPSET`] on accepts.

use super::onnx::attribute_proto::AttributeType;
use super::onnx::tensor_proto::DataType;
use super::onnx::{AttributeProto, GraphProto, NodeProto, TensorProto};

/// The graph under construction. Every method that adds a node returns the name of its
/// (first) output.
#[derive(Default)]
pub(crate) struct Graph {
    pub(crate) proto: GraphProto,
    next: usize,
}

/// An attribute of a node.
pub(crate) enum Attr<'a> {
    Int(&'a str, i64),
    Ints(&'a str, &'a [i64]),
    Float(&'a str, f32),
    Tensor(&'a str, Box<TensorProto>),
}

impl Attr<'_> {
    fn proto(self) -> AttributeProto {
        let (name, r#type) = match &self {
            Attr::Int(name, _) => (name, AttributeType::Int),
            Attr::Ints(name, _) => (name, AttributeType::Ints),
            Attr::Float(name, _) => (name, AttributeType::Float),
            Attr::Tensor(name, _) => (name, AttributeType::Tensor),
        };
        let mut a = AttributeProto {
            name: name.to_string(),
            r#type: r#type as i32,
            ..Default::default()
        };
        match self {
            Attr::Int(_, v) => a.i = v,
            Attr::Ints(_, v) => a.ints = v.to_vec(),
            Attr::Float(_, v) => a.f = v,
            Attr::Tensor(_, t) => a.t = Some(*t),
        }
        a
    }
}

/// A float tensor of `dims` holding `values` (row-major).
pub(crate) fn float_tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        float_data: values.to_vec(),
        ..Default::default()
    }
}

/// An int64 tensor of `dims` holding `values`.
pub(crate) fn int_tensor(name: &str, dims: &[usize], values: &[i64]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Int64 as i32,
        int64_data: values.to_vec(),
        ..Default::default()
    }
}

impl Graph {
    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    /// A node `op(inputs)` with one output, named after `hint`.
    pub(crate) fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>, hint: &str) -> String {
        let out = self.fresh(hint);
        self.node_to(op, inputs, attrs, &out);
        out
    }

    /// A node `op(inputs)` writing the named output `out` (a graph output).
    pub(crate) fn node_to(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>, out: &str) {
        let node = NodeProto {
            op_type: op.into(),
            name: format!("{op}_{}", self.proto.node.len()),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            attribute: attrs.into_iter().map(Attr::proto).collect(),
            ..Default::default()
        };
        self.proto.node.push(node);
    }

    /// A weight: an initializer named after `hint`.
    pub(crate) fn weight(&mut self, hint: &str, dims: &[usize], values: &[f32]) -> String {
        let name = self.fresh(hint);
        self.proto
            .initializer
            .push(float_tensor(&name, dims, values));
        name
    }

    /// A float constant of any shape.
    pub(crate) fn constant(&mut self, dims: &[usize], values: &[f32]) -> String {
        self.weight("const", dims, values)
    }

    /// A scalar float constant.
    pub(crate) fn scalar(&mut self, value: f32) -> String {
        self.constant(&[], &[value])
    }

    /// An int64 constant (shapes, slice bounds).
    pub(crate) fn ints(&mut self, values: &[i64]) -> String {
        let name = self.fresh("ints");
        self.proto
            .initializer
            .push(int_tensor(&name, &[values.len()], values));
        name
    }

    pub(crate) fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        self.op(op, &[a, b], vec![], &op.to_lowercase())
    }

    pub(crate) fn unary(&mut self, op: &str, a: &str) -> String {
        self.op(op, &[a], vec![], &op.to_lowercase())
    }

    /// Columns `start..end` of a (N, C) tensor.
    pub(crate) fn columns(&mut self, x: &str, start: i64, end: i64) -> String {
        let (s, e, axes) = (self.ints(&[start]), self.ints(&[end]), self.ints(&[1]));
        self.op("Slice", &[x, &s, &e, &axes], vec![], "slice")
    }

    /// `Where(condition, a, b)`.
    pub(crate) fn select(&mut self, condition: &str, a: &str, b: &str) -> String {
        self.op("Where", &[condition, a, b], vec![], "where")
    }

    /// `atan2(y, x)` in (-pi, pi] from standard operators (ONNX has no Atan2): `atan(y / x)`,
    /// moved by +-pi when `x < 0`, and `sign(y) pi / 2` when `x` is zero (of either sign, where
    /// `y / x` would take the sign of the zero).
    pub(crate) fn atan2(&mut self, y: &str, x: &str) -> String {
        let zero = self.scalar(0.0);
        let atan = {
            let ratio = self.binary("Div", y, x);
            self.unary("Atan", &ratio)
        };
        let x_negative = self.binary("Less", x, &zero);
        let y_negative = self.binary("Less", y, &zero);
        let (pi, minus_pi) = (
            self.scalar(std::f32::consts::PI),
            self.scalar(-std::f32::consts::PI),
        );
        let turn = self.select(&y_negative, &minus_pi, &pi);
        let turn = self.select(&x_negative, &turn, &zero);
        let general = self.binary("Add", &atan, &turn);
        let x_zero = self.binary("Equal", x, &zero);
        let half_pi = self.scalar(std::f32::consts::FRAC_PI_2);
        let sign = self.unary("Sign", y);
        let vertical = self.binary("Mul", &sign, &half_pi);
        self.select(&x_zero, &vertical, &general)
    }
}
