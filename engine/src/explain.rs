//! `bssrdf explain`: for each node, whether it would run or come from the cache, and why
//! (cargo's `[DIRTY]` style).
//!
//! A node comes from the cache when an entry is stored under its key. The key covers the
//! values the node reads (early cutoff, [`crate::key`]), so it is known once every node
//! upstream is fresh, and the reasons are what differs between the would-be key and the
//! entries the cache holds, read from their fingerprints ([`Store::fingerprints`]), not from
//! some last run: the cache may hold this node's results from other runs, variants or graphs,
//! and any of them serves it if its key matches.
//!
//! - `[FRESH]`: the cache holds an entry under its key.
//! - `[DIRTY]`: no entry the cache holds can serve it. The reasons compare it with the held
//!   entries of its kind nearest to it: first what it is run with (code version,
//!   parameters); only when some entry matches those, the values it reads, each named only
//!   by a port whose value is known, a fresh upstream value none of those entries read.
//! - `[MAYBE]`: a node upstream must rerun, and an entry the cache holds matches everything
//!   else (parameters and the inputs that are fresh): it reruns only if the value of that
//!   upstream node changes, which is known once it has rerun.

use std::collections::BTreeMap;

use crate::key::{node_key, plan_prints, Fingerprint, Key};
use crate::store::{Digests, EntryState, Miss, Store};
use crate::validate::{Plan, PlanNode};

#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub id: String,
    pub kind: String,
    pub fresh: bool,
    /// Not fresh only because a node upstream must rerun: it reruns if that node's value
    /// changes (the reasons name the nodes).
    pub maybe: bool,
    /// Human-readable reasons (empty when fresh).
    pub reasons: Vec<String>,
}

pub fn explain(plan: &Plan, store: Option<&Store>) -> Vec<Verdict> {
    let statics = plan_prints(plan);
    let held = store.map(Store::fingerprints).unwrap_or_default();
    let n = plan.nodes.len();
    let mut keys = vec![None; n];
    let mut digests: Vec<Option<Digests>> = vec![None; n];
    let mut out = Vec::new();
    for &i in &plan.order {
        let node = &plan.nodes[i];
        let verdict = |fresh, maybe, reasons| Verdict {
            id: node.id.clone(),
            kind: node.kind.kind().to_string(),
            fresh,
            maybe,
            reasons,
        };
        let Some(store) = store else {
            out.push(verdict(false, false, vec!["the cache is off (--no-cache)".to_string()]));
            continue;
        };
        // What each input port reads: the digest of a fresh upstream value, or `None` where
        // the node upstream must rerun (its value is not known before it has).
        let reads: BTreeMap<String, Option<String>> = node
            .inputs
            .iter()
            .map(|(port, (up, up_port))| {
                (port.clone(), digests[*up].as_ref().and_then(|d| d.get(up_port)).map(Key::hex))
            })
            .collect();
        let unknown: Vec<&str> = reads.iter().filter(|(_, r)| r.is_none()).map(|(p, _)| p.as_str()).collect();
        if unknown.is_empty() {
            let reads = reads.into_iter().map(|(p, r)| (p, r.expect("every input is known"))).collect();
            let (key, print) = node_key(plan, i, &statics[i], reads, &keys);
            keys[i] = Some(key);
            match store.meta(&key) {
                Ok(meta) => {
                    digests[i] = Some(meta.digests);
                    out.push(verdict(true, false, Vec::new()));
                }
                Err(miss) => {
                    let reasons = match (miss, store.state(&key)) {
                        (_, EntryState::Outdated) => {
                            vec!["its cache entry is in an older format (written by an older bssrdf)".to_string()]
                        }
                        (Miss::Corrupt(why), _) => vec![format!("{why}; removed it")],
                        _ => why_not_held(&print, &[], &held, node).unwrap_or_else(|| {
                            vec!["its cache entry is missing (removed by gc or never written)".to_string()]
                        }),
                    };
                    out.push(verdict(false, false, reasons));
                }
            }
            continue;
        }
        // Its key waits for the values of the nodes upstream that rerun.
        let known = Fingerprint {
            inputs: reads.iter().filter_map(|(p, r)| Some((p.clone(), r.clone()?))).collect(),
            ..statics[i].clone()
        };
        match why_not_held(&known, &unknown, &held, node) {
            Some(reasons) => out.push(verdict(false, false, reasons)),
            None => {
                let mut ups: Vec<&str> = Vec::new();
                for port in &unknown {
                    let up = plan.nodes[node.inputs[*port].0].id.as_str();
                    if !ups.contains(&up) {
                        ups.push(up);
                    }
                }
                let mut names = ups.iter().map(|u| format!("`{u}`")).collect::<Vec<_>>();
                let last = names.pop().expect("a node upstream reruns");
                let names = if names.is_empty() { last } else { format!("{} or {last}", names.join(", ")) };
                out.push(verdict(false, true, vec![format!("reruns only if the value of {names} changes")]));
            }
        }
    }
    out
}

/// Why no entry the cache holds (`held`, their fingerprints) can serve `node`, whose
/// would-be fingerprint is `new`; the ports in `unknown` read values not known yet (not in
/// `new.inputs`), which any value may match. `None` if an entry may serve it.
fn why_not_held(new: &Fingerprint, unknown: &[&str], held: &[Fingerprint], node: &PlanNode) -> Option<Vec<String>> {
    let nearest = held
        .iter()
        .filter(|old| old.kind == new.kind)
        .map(|old| (recipe_differences(old, new), input_differences(old, new, unknown), old))
        .min_by_key(|(recipe, inputs, old)| (recipe.len(), inputs.len(), old.node != node.id));
    let Some((mut recipe, mut inputs, old)) = nearest else {
        let swapped = match &node.swapped_from {
            Some(from) => format!(", which --swap put in place of `{from}`"),
            None => String::new(),
        };
        return Some(vec![format!(
            "the cache holds no usable result of kind `{}`{swapped} (never run with this cache, removed by gc, \
             or written by an older bssrdf)",
            new.kind
        )]);
    };
    // The nearest result may be another node's (of the same kind): say so, once.
    let whose = |reasons: &mut Vec<String>| {
        if !old.node.is_empty() && old.node != node.id {
            reasons[0] = format!(
                "compared with the result of node `{}`, its kind's nearest in the cache: {}",
                old.node, reasons[0]
            );
        }
    };
    // Nothing the cache holds was made with these parameters: whatever the inputs.
    if !recipe.is_empty() {
        whose(&mut recipe);
        return Some(recipe);
    }
    if !inputs.is_empty() {
        whose(&mut inputs);
        return Some(inputs);
    }
    if unknown.is_empty() && old.ids != new.ids {
        return Some(vec![
            "its id or the ids or order of its upstream nodes changed (the warnings it shows name them)".into(),
        ]);
    }
    None
}

/// What `new` is run with that `old` was not: code version and parameters.
fn recipe_differences(old: &Fingerprint, new: &Fingerprint) -> Vec<String> {
    let mut r = Vec::new();
    if old.version != new.version {
        r.push(format!("code version changed: {} -> {}", old.version, new.version));
    }
    for (name, value) in &new.params {
        match old.params.get(name) {
            Some(o) if o == value => {}
            Some(o) if value.starts_with("file:") || value.starts_with("files:") => {
                r.push(format!("contents of parameter `{name}` changed ({o} -> {value})"))
            }
            Some(o) => r.push(format!("parameter `{name}` changed: {o} -> {value}")),
            None => r.push(format!("new parameter `{name}` = {value}")),
        }
    }
    r
}

/// How the inputs of `new` differ from those `old` read, leaving out the ports in `unknown`
/// (any value may match them, but they must be connected in `old` too). Every value in
/// `new.inputs` is fresh, so a difference is about the entry, never a change of the input:
/// the cache holds no result made from that value.
fn input_differences(old: &Fingerprint, new: &Fingerprint, unknown: &[&str]) -> Vec<String> {
    let mut r = Vec::new();
    let mut other_values = Vec::new();
    for (port, read) in &new.inputs {
        match old.inputs.get(port) {
            Some(o) if o == read => {}
            Some(_) => other_values.push(format!("`{port}`")),
            None => r.push(format!("input `{port}` is connected now; the cached result was made without it")),
        }
    }
    for port in unknown {
        if !old.inputs.contains_key(*port) {
            r.push(format!("input `{port}` is connected now; the cached result was made without it"));
        }
    }
    for port in old.inputs.keys().filter(|p| !new.inputs.contains_key(*p) && !unknown.contains(&p.as_str())) {
        r.push(format!("input `{port}` was disconnected"));
    }
    if !other_values.is_empty() {
        r.insert(
            0,
            format!(
                "the cache holds no result of these parameters made from the values it reads now (those are \
                 cached; the nearest result read other values of {}): it never ran on them, or gc removed that \
                 result",
                other_values.join(", ")
            ),
        );
    }
    r
}

/// Print verdicts as `[FRESH] id (kind)` / `[DIRTY] id (kind): reason; reason` /
/// `[MAYBE] id (kind): reruns only if ...`.
pub fn format(verdicts: &[Verdict]) -> String {
    verdicts
        .iter()
        .map(|v| {
            if v.fresh {
                format!("[FRESH] {} ({})", v.id, v.kind)
            } else if v.maybe {
                format!("[MAYBE] {} ({}): {}", v.id, v.kind, v.reasons.join("; "))
            } else {
                format!("[DIRTY] {} ({}): {}", v.id, v.kind, v.reasons.join("; "))
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}
