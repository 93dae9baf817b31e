//! Validation: a [`GraphDoc`] plus the [`Registry`] become a [`Plan`], or every problem at
//! once as [`Diagnostics`] (unknown kinds, parameters and ports, wrong parameter types,
//! dangling references, port type mismatches, missing inputs, duplicate ids, cycles).
//!
//! Validation also merges parameters over their defaults and resolves relative paths, so a
//! plan is complete: the scheduler never looks at the graph file again.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bssrdf_api::{Node, ParamType, Params, Ports, Registry, ValueType};
use petgraph::graph::{DiGraph, NodeIndex};

use crate::diagnostics::{Diagnostic, Diagnostics};
use crate::graph::{split_ref, GraphDoc, Origin};

/// A validated graph, ready to key and run.
pub struct Plan {
    pub graph_path: PathBuf,
    pub nodes: Vec<PlanNode>,
    /// Node indices in a topological order (inputs before the nodes that read them).
    pub order: Vec<usize>,
    /// The ports whose values are wanted: every `files` output, and the graph's `outputs`.
    pub targets: Vec<(usize, String)>,
    /// For each node, the nodes that read one of its outputs.
    pub dependents: Vec<Vec<usize>>,
}

/// A parameter naming a file or folder, whose contents enter the key.
#[derive(Clone, Debug)]
pub struct PathParam {
    pub name: String,
    /// For a folder parameter, the only files of it that the node reads; `None`: all of it.
    pub reads: Option<&'static [&'static str]>,
}

pub struct PlanNode {
    pub id: String,
    pub kind: Arc<dyn Node>,
    pub swapped_from: Option<String>,
    /// All parameters, defaults merged, paths resolved.
    pub params: Params,
    /// The parameters of type path or folder (their contents enter the cache key).
    pub path_params: Vec<PathParam>,
    /// Input port -> (upstream node index, upstream output port).
    pub inputs: BTreeMap<String, (usize, String)>,
    /// Its ports, as its kind declares them for these parameters ([`Node::ports`]).
    pub ports: Ports,
}

impl Plan {
    pub fn index_of(&self, id: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.id == id)
    }

    /// The nodes upstream of node `i` (those its inputs come from, and theirs,
    /// transitively), in the plan's topological order.
    pub fn upstream(&self, i: usize) -> Vec<usize> {
        let mut seen = vec![false; self.nodes.len()];
        let mut stack: Vec<usize> = self.nodes[i].inputs.values().map(|(up, _)| *up).collect();
        while let Some(u) = stack.pop() {
            if !std::mem::replace(&mut seen[u], true) {
                stack.extend(self.nodes[u].inputs.values().map(|(up, _)| *up));
            }
        }
        self.order.iter().copied().filter(|&u| seen[u]).collect()
    }
}

/// Validate `doc` against `registry`. `cwd` resolves paths given with `--set`.
pub fn validate(doc: &GraphDoc, registry: &Registry, cwd: &Path) -> Result<Plan, Diagnostics> {
    let file = doc.path.as_path();
    let graph_dir = doc.path.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut diags = Diagnostics::default();
    let err = |pos, msg: String| Diagnostic::error(file, pos, msg);

    let mut first_index: HashMap<&str, usize> = HashMap::new();
    for (i, n) in doc.nodes.iter().enumerate() {
        if let Some(&first) = first_index.get(n.id.as_str()) {
            diags.push(err(
                doc.pos(n.index, Some("id"), None),
                format!("duplicate node id `{}` (first defined as node {} of the list)", n.id, first + 1),
            ));
        } else {
            first_index.insert(&n.id, i);
        }
    }

    let kinds: Vec<Option<Arc<dyn Node>>> = doc.nodes.iter().map(|n| registry.get(&n.kind).cloned()).collect();
    let mut planned = Vec::new();
    for (n, kind) in doc.nodes.iter().zip(&kinds) {
        let Some(kind) = kind else {
            let hint =
                suggest(&n.kind, registry.names()).map(|s| format!(" (did you mean `{s}`?)")).unwrap_or_default();
            diags.push(err(
                doc.pos(n.index, Some("kind"), None),
                format!("node `{}`: unknown kind `{}`{hint}; `bssrdf nodes` lists the kinds", n.id, n.kind),
            ));
            continue;
        };
        let specs = kind.params();
        let mut params = Params::default();
        for spec in &specs {
            params.values.insert(spec.name.to_string(), spec.default.clone());
        }
        for (name, decl) in &n.params {
            let pos = doc.pos(n.index, Some("params"), Some(name));
            let where_ = match (&decl.origin, &decl.raw) {
                (Origin::CommandLine, Some(raw)) => format!(" (from --set {}.{name}={raw})", n.id),
                (Origin::CommandLine, None) => " (from --set)".to_string(),
                (Origin::File, _) => String::new(),
            };
            let Some(spec) = specs.iter().find(|s| s.name == name) else {
                let known = specs.iter().map(|s| s.name).collect::<Vec<_>>();
                let hint =
                    suggest(name, known.iter().copied()).map(|s| format!(" (did you mean `{s}`?)")).unwrap_or_default();
                diags.push(err(
                    pos,
                    format!(
                        "node `{}`: unknown parameter `{name}`{where_} for kind `{}`{hint}; its parameters are: {}",
                        n.id,
                        n.kind,
                        if known.is_empty() { "none".to_string() } else { known.join(", ") }
                    ),
                ));
                continue;
            };
            let checked = match &decl.raw {
                Some(text) => spec.ty.check_text(text),
                None => spec.ty.check(&decl.value),
            };
            match checked {
                Ok(mut value) => {
                    let base = match decl.origin {
                        Origin::File => &graph_dir,
                        Origin::CommandLine => cwd,
                    };
                    let resolve = |s: &str| {
                        let resolved = if s.is_empty() { String::new() } else { base.join(s).display().to_string() };
                        ron::Value::String(resolved)
                    };
                    match (&spec.ty, &value) {
                        (ParamType::Path | ParamType::Folder(_), ron::Value::String(s)) => value = resolve(s),
                        (ParamType::PathList, ron::Value::Seq(items)) => {
                            value = ron::Value::Seq(
                                items
                                    .iter()
                                    .map(|v| match v {
                                        ron::Value::String(s) => resolve(s),
                                        other => other.clone(),
                                    })
                                    .collect(),
                            )
                        }
                        _ => {}
                    }
                    params.values.insert(name.clone(), value);
                }
                Err(e) => diags.push(err(pos, format!("node `{}`: parameter `{name}`{where_}: {e}", n.id))),
            }
        }
        // Defaults of path parameters given in no file are resolved like file values.
        let checked = kind.check_params(&params);
        if let Err(e) = &checked {
            diags.push(err(doc.pos(n.index, Some("params"), None), format!("node `{}` ({}): {e}", n.id, n.kind)));
        }
        let path_params = specs
            .iter()
            .filter_map(|s| match s.ty {
                ParamType::Path | ParamType::PathList => Some(PathParam { name: s.name.to_string(), reads: None }),
                ParamType::Folder(reads) => Some(PathParam { name: s.name.to_string(), reads: Some(reads) }),
                _ => None,
            })
            .collect();
        // Ports that parameters declare are only read from parameters that passed their check;
        // otherwise (the problem is already reported) the kind's fixed ones stand in.
        let declared = match checked {
            Ok(()) => kind
                .ports(&params)
                .map_err(|e| {
                    diags
                        .push(err(doc.pos(n.index, Some("params"), None), format!("node `{}` ({}): {e}", n.id, n.kind)))
                })
                .ok(),
            Err(_) => None,
        };
        let ports = declared.unwrap_or_else(|| Ports { inputs: kind.inputs(), outputs: kind.outputs() });
        planned.push((n, kind.clone(), params, path_params, ports));
    }

    // Ports and connections.
    let mut outputs_of: Vec<Option<Vec<bssrdf_api::PortSpec>>> = vec![None; doc.nodes.len()];
    for (n, _, _, _, ports) in &planned {
        outputs_of[n.index] = Some(ports.outputs.clone());
    }
    let output_type = |node: usize, port: &str| -> Result<ValueType, String> {
        let decl = &doc.nodes[node];
        let outs = outputs_of[node].as_ref().ok_or_else(|| format!("node `{}` has an unknown kind", decl.id))?;
        outs.iter().find(|p| p.name == port).map(|p| p.ty).ok_or_else(|| {
            let names = outs.iter().map(|p| p.name.as_ref()).collect::<Vec<_>>().join(", ");
            format!("node `{}` ({}) has no output `{port}`; its outputs are: {names}", decl.id, decl.kind)
        })
    };
    let mut edges: Vec<(usize, usize)> = Vec::new();
    let mut nodes = Vec::new();
    for (n, kind, params, path_params, ports) in planned {
        let in_specs = &ports.inputs;
        let mut inputs = BTreeMap::new();
        for (port, reference) in &n.inputs {
            let pos = doc.pos(n.index, Some("inputs"), Some(port));
            let Some(spec) = in_specs.iter().find(|p| p.name == port.as_str()) else {
                if n.swapped_from.is_some() {
                    // `--swap` keeps the connections the new kind can use; a known light has
                    // no use for the image a light detector reads.
                    tracing::debug!("node `{}`: swapped-in kind `{}` takes no input `{port}`; dropped", n.id, n.kind);
                    continue;
                }
                let names = in_specs.iter().map(|p| p.name.as_ref()).collect::<Vec<_>>().join(", ");
                diags.push(err(
                    pos,
                    format!("node `{}`: kind `{}` has no input `{port}`; its inputs are: {names}", n.id, n.kind),
                ));
                continue;
            };
            let Some((up_id, up_port)) = split_ref(reference) else {
                diags.push(err(pos, format!("node `{}`: input `{port}`: `{reference}` is not \"node_id.port\"", n.id)));
                continue;
            };
            let Some(&up) = first_index.get(up_id) else {
                diags.push(err(
                    pos,
                    format!("node `{}`: input `{port}` refers to `{reference}`, but there is no node `{up_id}`", n.id),
                ));
                continue;
            };
            match output_type(up, up_port) {
                Err(e) => diags.push(err(pos, format!("node `{}`: input `{port}`: {e}", n.id))),
                Ok(ty) if ty != spec.ty => diags.push(err(
                    pos,
                    format!("node `{}`: input `{port}` expects {} but `{reference}` is {ty}", n.id, spec.ty),
                )),
                Ok(_) => {
                    inputs.insert(port.clone(), (up, up_port.to_string()));
                    edges.push((up, n.index));
                }
            }
        }
        for spec in in_specs.iter().filter(|s| s.required && !n.inputs.contains_key(s.name.as_ref())) {
            diags.push(err(
                doc.pos(n.index, None, None),
                format!("node `{}` ({}): required input `{}` ({}) is not connected", n.id, n.kind, spec.name, spec.ty),
            ));
        }
        nodes.push(PlanNode {
            id: n.id.clone(),
            kind,
            swapped_from: n.swapped_from.clone(),
            params,
            path_params,
            inputs,
            ports,
        });
    }

    check_output_files(doc, file, &nodes, &mut diags);

    let mut targets = Vec::new();
    for (i, n) in doc.nodes.iter().enumerate() {
        for p in outputs_of[i].iter().flatten().filter(|p| p.ty == ValueType::Files) {
            targets.push((i, p.name.to_string()));
        }
        let _ = n;
    }
    for out in &doc.outputs {
        let pos = doc.spans.value(&[crate::spans::Step::Field("outputs".into())]);
        match split_ref(out).and_then(|(id, port)| first_index.get(id).map(|&i| (i, port))) {
            None => diags.push(err(pos, format!("outputs: `{out}` does not name a node's port (\"node_id.port\")"))),
            Some((i, port)) => match output_type(i, port) {
                Err(e) => diags.push(err(pos, format!("outputs: {e}"))),
                Ok(_) => targets.push((i, port.to_string())),
            },
        }
    }

    // Cycles, named node by node.
    let mut g: DiGraph<usize, ()> = DiGraph::new();
    let idx: Vec<NodeIndex> = (0..doc.nodes.len()).map(|i| g.add_node(i)).collect();
    for &(a, b) in &edges {
        g.add_edge(idx[a], idx[b], ());
    }
    for scc in petgraph::algo::tarjan_scc(&g) {
        let self_loop = scc.len() == 1 && g.contains_edge(scc[0], scc[0]);
        if scc.len() > 1 || self_loop {
            let mut ids: Vec<usize> = scc.iter().map(|&v| g[v]).collect();
            ids.sort();
            let names: Vec<String> = ids.iter().map(|&i| format!("`{}`", doc.nodes[i].id)).collect();
            diags.push(err(
                doc.pos(doc.nodes[ids[0]].index, None, None),
                format!("cycle between nodes {}: a node cannot depend on its own output", names.join(", ")),
            ));
        }
    }
    if !diags.is_empty() {
        return Err(diags);
    }
    let order =
        petgraph::algo::toposort(&g, None).expect("cycles were reported above").into_iter().map(|v| g[v]).collect();
    let mut dependents = vec![Vec::new(); nodes.len()];
    for &(a, b) in &edges {
        if !dependents[a].contains(&b) {
            dependents[a].push(b);
        }
    }
    Ok(Plan { graph_path: doc.path.clone(), nodes, order, targets, dependents })
}

/// The closest name within a small edit distance, for "did you mean" hints.
fn suggest<'a>(name: &str, candidates: impl Iterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .map(|c| (edit_distance(name, c), c))
        .filter(|(d, c)| *d <= 2.max(c.len() / 4))
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// Two nodes that would write one file of the output folder (or a node that would write
/// `run.json`, the run's own record): one would silently replace the other.
fn check_output_files(doc: &GraphDoc, file: &Path, nodes: &[PlanNode], diags: &mut Diagnostics) {
    let mut owners = crate::outdir::FileOwners::default();
    for node in nodes {
        let index = doc.nodes.iter().position(|d| d.id == node.id).unwrap_or_default();
        for name in node.kind.output_files(&node.params) {
            if let Err(problem) = owners.claim(&node.id, &name) {
                diags.push(Diagnostic::error(file, doc.pos(index, Some("params"), None), problem));
            }
        }
    }
}
