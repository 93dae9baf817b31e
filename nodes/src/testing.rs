//! The one harness of the node tests: a node is run as the engine runs it. Parameters are
//! merged and checked as validation merges them (the declared defaults, each override
//! through its `ParamType::check`, an unknown name refused), then `check_params`, then
//! `run`; every output its ports declare must be produced, with its declared type. The stage
//! modules' `testing` helpers re-export these and add their own fixtures.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, Params, RunContext, Value};

/// The node's declared defaults with `overrides` on top, each checked and normalised by its
/// parameter type (an int given for a float becomes a float) as the engine's validation does.
pub fn params(node: &dyn Node, overrides: &[(&str, ron::Value)]) -> Params {
    let specs = node.params();
    let mut values: BTreeMap<String, ron::Value> =
        specs.iter().map(|p| (p.name.to_string(), p.default.clone())).collect();
    for (name, value) in overrides {
        let spec = specs
            .iter()
            .find(|p| p.name == *name)
            .unwrap_or_else(|| panic!("`{name}` is not a parameter of {}", node.kind()));
        let checked = spec.ty.check(value).unwrap_or_else(|e| panic!("{}.{name}: {e}", node.kind()));
        values.insert(name.to_string(), checked);
    }
    Params { values }
}

/// Check the parameters, then run the node on `inputs`.
pub fn run(
    node: &dyn Node,
    overrides: &[(&str, ron::Value)],
    inputs: Vec<(&str, Value)>,
) -> Result<Outputs, NodeError> {
    run_warned(node, overrides, inputs).map(|(out, _)| out)
}

/// [`run`], and the warnings the node reported.
pub fn run_warned(
    node: &dyn Node,
    overrides: &[(&str, ron::Value)],
    inputs: Vec<(&str, Value)>,
) -> Result<(Outputs, Vec<String>), NodeError> {
    let params = params(node, overrides);
    node.check_params(&params)?;
    let inputs: BTreeMap<String, Arc<Value>> = inputs.into_iter().map(|(k, v)| (k.to_string(), Arc::new(v))).collect();
    let ctx = RunContext::new("test", &params, &inputs);
    let out = node.run(&ctx)?;
    for port in node.ports(&params)?.outputs {
        let value = out
            .get(port.name.as_ref())
            .unwrap_or_else(|| panic!("{} did not produce output `{}`", node.kind(), port.name));
        assert_eq!(value.value_type(), port.ty, "{}: output `{}` has the wrong type", node.kind(), port.name);
    }
    Ok((out, ctx.into_warnings()))
}

pub fn num(x: f64) -> ron::Value {
    ron::Value::Number(x.into())
}

pub fn int(x: i64) -> ron::Value {
    ron::Value::Number(x.into())
}

pub fn vec3(v: [f64; 3]) -> ron::Value {
    ron::Value::Seq(v.iter().map(|x| num(*x)).collect())
}

pub fn string(s: &str) -> ron::Value {
    ron::Value::String(s.into())
}

/// A capture of the shared ground truth (`../shared/groundtruth` or `groundtruth-shapes`),
/// or `None`, with a message, where the shared data is absent.
pub fn groundtruth(case: &str) -> Option<PathBuf> {
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    let found = ["groundtruth", "groundtruth-shapes"]
        .iter()
        .map(|folder| shared.join(folder).join(case))
        .find(|dir| dir.join("case.json").is_file());
    if found.is_none() {
        println!("skipping: {case} is not in {}", shared.display());
    }
    found
}
