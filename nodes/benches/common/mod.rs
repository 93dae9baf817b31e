//! Running a node outside the engine, for the benchmarks: its declared defaults with
//! overrides, and inputs by port.

use std::collections::BTreeMap;
use std::sync::Arc;

use bssrdf_api::{Node, Params, RunContext, Value};

pub fn params(node: &dyn Node, overrides: &[(&str, ron::Value)]) -> Params {
    let mut values: BTreeMap<String, ron::Value> =
        node.params().into_iter().map(|p| (p.name.to_string(), p.default)).collect();
    for (k, v) in overrides {
        values.insert(k.to_string(), v.clone());
    }
    Params { values }
}

pub fn run(node: &dyn Node, overrides: &[(&str, ron::Value)], inputs: &[(&str, &Value)]) -> BTreeMap<String, Value> {
    let params = params(node, overrides);
    let inputs: BTreeMap<String, Arc<Value>> =
        inputs.iter().map(|(k, v)| (k.to_string(), Arc::new((*v).clone()))).collect();
    node.run(&RunContext::new("bench", &params, &inputs)).expect("bench node runs")
}
