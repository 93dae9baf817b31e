//! `bssrdf explain`: for each node, whether it would run or come from the cache, and why,
//! compared with the fingerprint of its last run (cargo's `[DIRTY]` style).
//!
//! A key covers the values a node reads (early cutoff, [`crate::key`]), and the value of a
//! node that must rerun is not known before it runs: a node below one is `[MAYBE]`, rerun
//! only if that upstream node's new value differs from the old.

use std::collections::BTreeMap;

use crate::key::{node_key, plan_prints, Fingerprint};
use crate::store::{Digests, EntryState, Miss, Store};
use crate::validate::Plan;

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
    let n = plan.nodes.len();
    let mut keys = vec![None; n];
    let mut digests: Vec<Option<Digests>> = vec![None; n];
    let mut dirty = vec![false; n];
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
            dirty[i] = true;
            out.push(verdict(false, false, vec!["the cache is off (--no-cache)".to_string()]));
            continue;
        };
        let reads: Option<BTreeMap<String, String>> = node
            .inputs
            .iter()
            .map(|(port, (up, up_port))| Some((port.clone(), digests[*up].as_ref()?.get(up_port)?.hex())))
            .collect();
        let Some(reads) = reads else {
            dirty[i] = true;
            let mut ups: Vec<&str> =
                node.inputs.values().filter(|(up, _)| dirty[*up]).map(|(up, _)| plan.nodes[*up].id.as_str()).collect();
            ups.dedup();
            let names = ups.iter().map(|u| format!("`{u}`")).collect::<Vec<_>>().join(", ");
            out.push(verdict(false, true, vec![format!("reruns only if the value of {names} changes")]));
            continue;
        };
        let (key, print) = node_key(plan, i, &statics[i], reads, &keys);
        keys[i] = Some(key);
        match store.meta(&key) {
            Ok(meta) => {
                digests[i] = Some(meta.digests);
                out.push(verdict(true, false, Vec::new()));
            }
            Err(miss) => {
                dirty[i] = true;
                let mut reasons = match store.load_fingerprint(&plan.graph_path, &node.id) {
                    None => vec!["never run with this cache".to_string()],
                    Some(old) => differences(&old, &print, plan, i),
                };
                if reasons.is_empty() {
                    reasons.push(match (miss, store.state(&key)) {
                        (_, EntryState::Outdated) => {
                            "its cache entry is in an older format (written by an older bssrdf)".to_string()
                        }
                        (Miss::Corrupt(why), _) => format!("{why}; removed it"),
                        _ => "its cache entry is missing (removed by gc or never written)".to_string(),
                    });
                }
                out.push(verdict(false, false, reasons));
            }
        }
    }
    out
}

fn differences(old: &Fingerprint, new: &Fingerprint, plan: &Plan, i: usize) -> Vec<String> {
    let mut r = Vec::new();
    if old.kind != new.kind {
        r.push(format!("kind changed: {} -> {}", old.kind, new.kind));
        return r;
    }
    if old.version != new.version {
        r.push(format!("code version changed: {} -> {}", old.version, new.version));
    }
    for (name, value) in &new.params {
        match old.params.get(name) {
            Some(o) if o == value => {}
            Some(o) if value.starts_with("file:") => {
                r.push(format!("contents of parameter `{name}` changed ({o} -> {value})"))
            }
            Some(o) => r.push(format!("parameter `{name}` changed: {o} -> {value}")),
            None => r.push(format!("new parameter `{name}` = {value}")),
        }
    }
    for (port, up) in &new.inputs {
        if old.inputs.get(port) != Some(up) {
            let (upstream, _) = &plan.nodes[i].inputs[port];
            let up_id = &plan.nodes[*upstream].id;
            r.push(format!("input `{port}` changed: `{up_id}` now gives it a different value"));
        }
    }
    for port in old.inputs.keys().filter(|p| !new.inputs.contains_key(*p)) {
        r.push(format!("input `{port}` was disconnected"));
    }
    if r.is_empty() && old.ids != new.ids {
        r.push("its id or the ids or order of its upstream nodes changed (the warnings it shows name them)".into());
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
