//! A small builder of ONNX graphs over the ONNX protobuf types ([`super::pb`]): unique value
//! names, initializers, and one helper per operator the policy needs, written for the opsets
//! `export` supports (13 to 21: `axes` of `ReduceSum`, `Squeeze` and `Unsqueeze` are inputs
//! there, and no reduction whose `axes` moved from attribute to input at 18 is used).

use std::collections::HashMap;

use super::pb::{
    self, AttributeProto, NodeProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto::dimension,
    type_proto,
};

/// The lowest and highest opset `export` writes.
pub const OPSETS: std::ops::RangeInclusive<i64> = 13..=21;

/// The IR version that goes with an opset (ONNX's versioning table: IR 8 up to opset 18,
/// 9 for 19 and 20, 10 for 21).
pub fn ir_version(opset: i64) -> i64 {
    match opset {
        ..=18 => 8,
        19 | 20 => 9,
        _ => 10,
    }
}

/// A graph input's or output's element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
}

impl Elem {
    fn data_type(self) -> DataType {
        match self {
            Elem::F32 => DataType::Float,
            Elem::I64 => DataType::Int64,
        }
    }
}

/// One dimension of a graph input or output: fixed, or the dynamic batch axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dim {
    Batch,
    Fixed(usize),
}

/// A value's declared type and shape, for the graph's inputs and outputs.
pub fn value_info(name: &str, elem: Elem, dims: &[Dim], doc: &str) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| pb::tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Fixed(n) => dimension::Value::DimValue(*n as i64),
                // One name on every input and output, so tools know the axes are the same.
                Dim::Batch => dimension::Value::DimParam("batch".into()),
            }),
            denotation: String::new(),
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: elem.data_type() as i32,
                shape: Some(TensorShapeProto { dim }),
            })),
            denotation: String::new(),
        }),
        doc_string: doc.into(),
    }
}

/// An integer attribute.
pub fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

/// ONNX `DataType` codes used by `Cast`.
pub const TO_F32: i64 = DataType::Float as i64;
/// See [`TO_F32`].
pub const TO_F64: i64 = DataType::Double as i64;

/// Nodes and initializers of one graph under construction, in topological order (every node
/// is appended after the nodes that produce its inputs).
#[derive(Default)]
pub struct Builder {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    next: usize,
    scalars: HashMap<(u32, bool), String>,
    prefix: String,
}

/// The pieces of a finished graph.
pub struct Parts {
    pub nodes: Vec<NodeProto>,
    pub inits: Vec<TensorProto>,
}

impl Builder {
    /// A fresh, unique value name.
    pub fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        if self.prefix.is_empty() {
            format!("{hint}_{}", self.next)
        } else {
            format!("{}/{hint}_{}", self.prefix, self.next)
        }
    }

    /// Names the values and nodes created until the next call after `scope` (for readers of
    /// the graph, e.g. in Netron).
    pub fn scope(&mut self, scope: &str) {
        self.prefix = scope.to_string();
    }

    /// The finished graph's nodes and initializers.
    pub fn finish(self) -> Parts {
        Parts {
            nodes: self.nodes,
            inits: self.inits,
        }
    }

    /// An f32 initializer.
    pub fn f32s(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(hint);
        self.inits.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// An i64 initializer.
    pub fn i64s(&mut self, hint: &str, dims: &[usize], data: &[i64]) -> String {
        let name = self.fresh(hint);
        self.inits.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Int64 as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// A 1-D i64 initializer.
    pub fn i64v(&mut self, hint: &str, data: &[i64]) -> String {
        self.i64s(hint, &[data.len()], data)
    }

    /// An f32 scalar initializer (shared between uses of the same value).
    pub fn scalar(&mut self, v: f32) -> String {
        self.scalar_of(v, false)
    }

    /// An f64 scalar initializer.
    pub fn scalar_f64(&mut self, v: f64) -> String {
        // Only exactly representable small constants are used in f64 (0, 1).
        self.scalar_of(v as f32, true)
    }

    fn scalar_of(&mut self, v: f32, double: bool) -> String {
        if let Some(n) = self.scalars.get(&(v.to_bits(), double)) {
            return n.clone();
        }
        let name = self.fresh("const");
        let (data_type, raw_data) = if double {
            (DataType::Double as i32, f64::from(v).to_le_bytes().to_vec())
        } else {
            (DataType::Float as i32, v.to_le_bytes().to_vec())
        };
        self.inits.push(TensorProto {
            name: name.clone(),
            dims: vec![],
            data_type,
            raw_data,
            ..Default::default()
        });
        self.scalars.insert((v.to_bits(), double), name.clone());
        name
    }

    /// A node with one output.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_ascii_lowercase());
        self.op_into(op, inputs, attrs, &[&out]);
        out
    }

    /// A node with `n` outputs.
    pub fn op_n(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        n: usize,
    ) -> Vec<String> {
        let outs: Vec<String> = (0..n)
            .map(|_| self.fresh(&op.to_ascii_lowercase()))
            .collect();
        let refs: Vec<&str> = outs.iter().map(String::as_str).collect();
        self.op_into(op, inputs, attrs, &refs);
        outs
    }

    /// A node writing the named outputs (a graph output gets its name this way).
    pub fn op_into(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        outputs: &[&str],
    ) {
        let name = self.fresh(&format!("{}_node", op.to_ascii_lowercase()));
        self.nodes.push(NodeProto {
            op_type: op.into(),
            name,
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// `Identity(x)` into the graph output `name`.
    pub fn output(&mut self, x: &str, name: &str) {
        self.op_into("Identity", &[x], vec![], &[name]);
    }

    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.op("Add", &[a, b], vec![])
    }

    pub fn sub(&mut self, a: &str, b: &str) -> String {
        self.op("Sub", &[a, b], vec![])
    }

    pub fn mul(&mut self, a: &str, b: &str) -> String {
        self.op("Mul", &[a, b], vec![])
    }

    pub fn div(&mut self, a: &str, b: &str) -> String {
        self.op("Div", &[a, b], vec![])
    }

    pub fn unary(&mut self, op: &str, x: &str) -> String {
        self.op(op, &[x], vec![])
    }

    pub fn matmul(&mut self, a: &str, b: &str) -> String {
        self.op("MatMul", &[a, b], vec![])
    }

    /// `x * x`.
    pub fn square(&mut self, x: &str) -> String {
        self.mul(x, x)
    }

    /// `x[..., start..end, ...]` along `axis`.
    pub fn slice(&mut self, x: &str, axis: i64, start: usize, end: usize) -> String {
        let s = self.i64v("start", &[start as i64]);
        let e = self.i64v("end", &[end as i64]);
        let a = self.i64v("axis", &[axis]);
        self.op("Slice", &[x, &s, &e, &a], vec![])
    }

    /// `x[..., i, ...]` along `axis`, that axis kept (size 1).
    pub fn pick(&mut self, x: &str, axis: i64, i: usize) -> String {
        self.slice(x, axis, i, i + 1)
    }

    pub fn concat(&mut self, xs: &[&str], axis: i64) -> String {
        self.op("Concat", xs, vec![int("axis", axis)])
    }

    /// `Gather(x, constant indices, axis)`.
    pub fn gather_const(&mut self, x: &str, idx: &[i64], dims: &[usize], axis: i64) -> String {
        let i = self.i64s("idx", dims, idx);
        self.op("Gather", &[x, &i], vec![int("axis", axis)])
    }

    pub fn gather_elements(&mut self, x: &str, idx: &str, axis: i64) -> String {
        self.op("GatherElements", &[x, idx], vec![int("axis", axis)])
    }

    /// `Reshape` to a shape that may hold 0 (copy the input's dimension) and one −1.
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.i64v("shape", shape);
        self.op("Reshape", &[x, &s], vec![])
    }

    pub fn unsqueeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.i64v("axes", axes);
        self.op("Unsqueeze", &[x, &a], vec![])
    }

    pub fn squeeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.i64v("axes", axes);
        self.op("Squeeze", &[x, &a], vec![])
    }

    /// `Expand(x, constant shape)` (broadcasting, so a 1 keeps the input's dimension).
    pub fn expand(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.i64v("shape", shape);
        self.op("Expand", &[x, &s], vec![])
    }

    pub fn reduce_sum(&mut self, x: &str, axes: &[i64], keepdims: bool) -> String {
        let a = self.i64v("axes", axes);
        self.op(
            "ReduceSum",
            &[x, &a],
            vec![int("keepdims", i64::from(keepdims))],
        )
    }

    /// `Clip(x, lo, hi)`.
    pub fn clip(&mut self, x: &str, lo: f32, hi: f32) -> String {
        let (l, h) = (self.scalar(lo), self.scalar(hi));
        self.op("Clip", &[x, &l, &h], vec![])
    }

    pub fn cast(&mut self, x: &str, to: i64) -> String {
        self.op("Cast", &[x], vec![int("to", to)])
    }

    /// A bool tensor as 0/1 f32.
    pub fn as_f32(&mut self, x: &str) -> String {
        self.cast(x, TO_F32)
    }

    pub fn where_(&mut self, cond: &str, a: &str, b: &str) -> String {
        self.op("Where", &[cond, a, b], vec![])
    }

    /// Comparison ops (`Greater`, `Less`, `Equal`, `GreaterOrEqual`, `LessOrEqual`, `And`).
    pub fn cmp(&mut self, op: &str, a: &str, b: &str) -> String {
        self.op(op, &[a, b], vec![])
    }

    /// `x > v` for an f32 scalar `v`.
    pub fn gt(&mut self, x: &str, v: f32) -> String {
        let c = self.scalar(v);
        self.cmp("Greater", x, &c)
    }

    pub fn and(&mut self, a: &str, b: &str) -> String {
        self.cmp("And", a, b)
    }

    pub fn not(&mut self, x: &str) -> String {
        self.unary("Not", x)
    }

    /// `x * v` for an f32 scalar `v`.
    pub fn mul_scalar(&mut self, x: &str, v: f32) -> String {
        let c = self.scalar(v);
        self.mul(x, &c)
    }

    /// `x + v` for an f32 scalar `v`.
    pub fn add_scalar(&mut self, x: &str, v: f32) -> String {
        let c = self.scalar(v);
        self.add(x, &c)
    }

    /// `Where(cond, x, 0)`.
    pub fn keep_where(&mut self, cond: &str, x: &str) -> String {
        let z = self.scalar(0.0);
        self.where_(cond, x, &z)
    }

    /// `sqrt(a² + b²)` of two same-shaped tensors, in that order (as the Rust code computes a
    /// distance).
    pub fn hypot(&mut self, a: &str, b: &str) -> String {
        let (a2, b2) = (self.square(a), self.square(b));
        let s = self.add(&a2, &b2);
        self.unary("Sqrt", &s)
    }
}
