//! Test helpers for the `solve` and `prepare` nodes: running a node the way the engine
//! does (declared defaults merged with overrides) and building small linear systems.

use bssrdf_api::node::Outputs;
use bssrdf_api::{Basis, BasisKind, ChannelSystem, DistanceUnit, LinearSystem, Matrix, Record, Value};

pub(crate) use crate::testing::{params as params_for, run};

pub(crate) fn float(x: f64) -> ron::Value {
    ron::Value::Number(x.into())
}

pub(crate) fn int(x: i64) -> ron::Value {
    ron::Value::Number(x.into())
}

pub(crate) fn string(s: &str) -> ron::Value {
    ron::Value::String(s.into())
}

/// A deterministic stream of numbers in [0, 1).
pub(crate) struct Lcg(u64);

impl Lcg {
    pub fn new(seed: u64) -> Self {
        Lcg(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03)
    }
    pub fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// An n x m matrix with entries uniform in [0, 1).
pub(crate) fn random_matrix(rows: usize, cols: usize, seed: u64) -> Matrix {
    let mut rng = Lcg::new(seed);
    Matrix { rows, cols, data: (0..rows * cols).map(|_| rng.next()).collect() }
}

/// `A x`.
pub(crate) fn mul(a: &Matrix, x: &[f64]) -> Vec<f64> {
    (0..a.rows).map(|i| a.row(i).iter().zip(x).map(|(a, x)| a * x).sum()).collect()
}

/// A piecewise-constant system with one (A, b) per channel.
pub(crate) fn system(channels: Vec<(Matrix, Vec<f64>)>) -> LinearSystem {
    let (rows, cols) = channels.first().map_or((0, 0), |(a, _)| (a.rows, a.cols));
    LinearSystem {
        basis: Basis { kind: BasisKind::PiecewiseConstant, count: cols, radius: 1.0 },
        unit: DistanceUnit::Mm,
        receivers: (0..rows as u32).collect(),
        width: rows.max(1),
        height: 1,
        channels: channels.into_iter().map(|(a, b)| ChannelSystem { a, b, projection: None }).collect(),
    }
}

pub(crate) fn profile_weights(out: &Outputs) -> Vec<Vec<f64>> {
    match &out["profile"] {
        Value::Profile(p) => p.channels.iter().map(|c| c.raw.as_ref().expect("raw weights").1.clone()).collect(),
        other => panic!("profile output is {}", other.value_type()),
    }
}

pub(crate) fn diagnostics(out: &Outputs) -> &serde_json::Value {
    match &out["diagnostics"] {
        Value::Record(Record(json)) => json,
        other => panic!("diagnostics output is {}", other.value_type()),
    }
}
