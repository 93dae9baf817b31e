//! `bssrdf explain`: for each needed node, whether it would run or come from the cache, and
//! why, compared with the fingerprint of its last run (cargo's `[DIRTY]` style).

use crate::key::{plan_keys, Fingerprint};
use crate::store::{EntryState, Store};
use crate::validate::Plan;

#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub id: String,
    pub kind: String,
    pub fresh: bool,
    /// Human-readable reasons (empty when fresh).
    pub reasons: Vec<String>,
}

pub fn explain(plan: &Plan, store: Option<&Store>) -> Vec<Verdict> {
    let (keys, prints) = plan_keys(plan);
    let mut dirty = vec![false; plan.nodes.len()];
    let mut out = Vec::new();
    for &i in &plan.order {
        let node = &plan.nodes[i];
        let fresh = store.is_some_and(|s| s.contains(&keys[i]));
        let mut reasons = Vec::new();
        if !fresh {
            dirty[i] = true;
            match store {
                None => reasons.push("the cache is off (--no-cache)".to_string()),
                Some(s) => match s.load_fingerprint(&plan.graph_path, &node.id) {
                    None => reasons.push("never run with this cache".to_string()),
                    Some(old) => reasons.extend(differences(&old, &prints[i], plan, i, &dirty)),
                },
            }
            if reasons.is_empty() {
                reasons.push(match store.map(|s| s.state(&keys[i])) {
                    Some(EntryState::Outdated) => {
                        "its cache entry is in an older format (written by an older bssrdf)".to_string()
                    }
                    _ => "its cache entry is missing (removed by gc or never written)".to_string(),
                });
            }
        }
        out.push(Verdict { id: node.id.clone(), kind: node.kind.kind().to_string(), fresh, reasons });
    }
    out
}

fn differences(old: &Fingerprint, new: &Fingerprint, plan: &Plan, i: usize, dirty: &[bool]) -> Vec<String> {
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
            if dirty[*upstream] {
                r.push(format!("input `{port}` changed: upstream `{up_id}` is dirty"));
            } else {
                r.push(format!("input `{port}` changed: now connected to a different result of `{up_id}`"));
            }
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

/// Print verdicts as `[FRESH] id (kind)` / `[DIRTY] id (kind): reason; reason`.
pub fn format(verdicts: &[Verdict]) -> String {
    verdicts
        .iter()
        .map(|v| {
            if v.fresh {
                format!("[FRESH] {} ({})", v.id, v.kind)
            } else {
                format!("[DIRTY] {} ({}): {}", v.id, v.kind, v.reasons.join("; "))
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}
