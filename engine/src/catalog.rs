//! `bssrdf nodes`: the catalogue of node kinds, as text or JSON.

use bssrdf_api::{Node, Registry};
use serde_json::json;

pub fn describe_json(node: &dyn Node) -> serde_json::Value {
    let ports = |ports: Vec<bssrdf_api::PortSpec>, inputs: bool| {
        ports
            .iter()
            .map(|p| {
                let mut v = json!({"name": p.name, "type": p.ty.name(), "doc": p.doc});
                if inputs {
                    v["required"] = json!(p.required);
                }
                v
            })
            .collect::<Vec<_>>()
    };
    json!({
        "kind": node.kind(),
        "version": node.version(),
        "doc": node.doc(),
        "inputs": ports(node.inputs(), true),
        "outputs": ports(node.outputs(), false),
        "params": node.params().iter().map(|p| json!({
            "name": p.name,
            "type": p.ty.describe(),
            "default": typed(&p.default),
            "doc": p.doc,
        })).collect::<Vec<_>>(),
    })
}

/// A parameter's default as JSON of its own type: numbers, booleans, strings, lists as
/// arrays (RON text only for what JSON cannot hold).
fn typed(value: &ron::Value) -> serde_json::Value {
    serde_json::to_value(value).unwrap_or_else(|_| json!(ron::to_string(value).unwrap_or_default()))
}

pub fn describe_text(node: &dyn Node) -> String {
    let mut s = format!("{} (version {})\n  {}\n", node.kind(), node.version(), node.doc());
    let inputs = node.inputs();
    if !inputs.is_empty() {
        s.push_str("  inputs:\n");
        for p in inputs {
            let opt = if p.required { "" } else { ", optional" };
            s.push_str(&format!("    {:<14} {}{opt}: {}\n", p.name, p.ty, p.doc));
        }
    }
    s.push_str("  outputs:\n");
    for p in node.outputs() {
        s.push_str(&format!("    {:<14} {}: {}\n", p.name, p.ty, p.doc));
    }
    let params = node.params();
    if !params.is_empty() {
        s.push_str("  params:\n");
        for p in params {
            s.push_str(&format!(
                "    {:<14} {} = {}: {}\n",
                p.name,
                p.ty.describe(),
                ron::to_string(&p.default).unwrap_or_default(),
                p.doc
            ));
        }
    }
    s
}

/// The whole catalogue, or one kind; `None` if the kind is unknown.
pub fn catalogue(registry: &Registry, kind: Option<&str>, as_json: bool) -> Option<String> {
    let nodes: Vec<_> = match kind {
        Some(k) => vec![registry.get(k)?.clone()],
        None => registry.kinds().cloned().collect(),
    };
    Some(if as_json {
        let all: Vec<_> = nodes.iter().map(|n| describe_json(n.as_ref())).collect();
        serde_json::to_string_pretty(&if kind.is_some() { all[0].clone() } else { json!(all) }).unwrap_or_default()
    } else {
        nodes.iter().map(|n| describe_text(n.as_ref())).collect::<Vec<_>>().join("\n")
    })
}
