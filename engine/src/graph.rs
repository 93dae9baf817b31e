//! Graph files: the RON format, its parsing, and `--set` / `--swap` overrides.
//!
//! This is the only module that knows RON graph syntax. A graph file is
//!
//! ```ron
//! (
//!     nodes: [
//!         (id: "capture", kind: "load_capture", params: (dir: "../examples/marble")),
//!         (id: "highlights", kind: "remove_highlights",
//!          inputs: (image: "capture.image", matte: "capture.matte")),
//!     ],
//!     outputs: ["solve.diagnostics"], // optional: extra ports to compute
//! )
//! ```
//!
//! `params` holds only what differs from the kind's defaults; `inputs` maps each input port
//! to `"node_id.port"`. Validation ([`crate::validate`]) turns a [`GraphDoc`] into a plan.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::diagnostics::{Diagnostic, Diagnostics};
use crate::spans::{Pos, Spans, Step};

/// Where a parameter value came from: relative paths resolve against different folders.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    /// The graph file: relative to the graph's folder.
    File,
    /// `--set` on the command line: relative to the working directory.
    CommandLine,
}

#[derive(Clone, Debug)]
pub struct ParamDecl {
    pub value: ron::Value,
    /// The text given on the command line (`--set`), which validation checks as typed
    /// (`ParamType::check_text`: RON, or plain text for string-like parameters) and quotes
    /// when it is wrong.
    pub raw: Option<String>,
    pub origin: Origin,
}

#[derive(Clone, Debug)]
pub struct NodeDecl {
    pub id: String,
    pub kind: String,
    pub params: BTreeMap<String, ParamDecl>,
    pub inputs: BTreeMap<String, String>,
    /// Index in the file's `nodes` list, for source positions.
    pub index: usize,
    /// Set by `--swap`: the kind the file names (reported by `explain`).
    pub swapped_from: Option<String>,
}

/// A parsed graph file.
#[derive(Debug)]
pub struct GraphDoc {
    pub path: PathBuf,
    pub nodes: Vec<NodeDecl>,
    pub outputs: Vec<String>,
    pub spans: Spans,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGraph {
    nodes: Vec<RawNode>,
    #[serde(default)]
    outputs: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawNode {
    id: String,
    kind: String,
    #[serde(default = "unit")]
    params: ron::Value,
    #[serde(default = "unit")]
    inputs: ron::Value,
}

fn unit() -> ron::Value {
    ron::Value::Unit
}

impl GraphDoc {
    /// Read and parse a graph file; every problem found is returned at once.
    pub fn load(path: &Path) -> Result<GraphDoc, Diagnostics> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Diagnostics::one(Diagnostic::error(path, None, format!("cannot read graph file: {e}"))))?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<GraphDoc, Diagnostics> {
        let raw: RawGraph = ron::from_str(text).map_err(|e| {
            let pos = Pos { line: e.position.line, col: e.position.col };
            Diagnostics::one(Diagnostic::error(path, Some(pos), format!("RON syntax: {}", e.code)))
        })?;
        let spans = Spans::index(text);
        let mut diags = Diagnostics::default();
        let mut nodes = Vec::new();
        for (index, raw_node) in raw.nodes.into_iter().enumerate() {
            let at =
                |field: &str| spans.key(&[Step::Field("nodes".into()), Step::Index(index), Step::Field(field.into())]);
            let params = match as_map(raw_node.params) {
                Ok(m) => {
                    m.into_iter().map(|(k, value)| (k, ParamDecl { value, raw: None, origin: Origin::File })).collect()
                }
                Err(()) => {
                    diags.push(Diagnostic::error(
                        path,
                        at("params"),
                        format!("node `{}`: `params` must be a map like (name: value, ...)", raw_node.id),
                    ));
                    BTreeMap::new()
                }
            };
            let mut inputs = BTreeMap::new();
            match as_map(raw_node.inputs) {
                Ok(m) => {
                    for (port, v) in m {
                        match v {
                            ron::Value::String(s) => {
                                inputs.insert(port, s);
                            }
                            _ => diags.push(Diagnostic::error(
                                path,
                                at("inputs"),
                                format!("node `{}`: input `{port}` must be a string \"node_id.port\"", raw_node.id),
                            )),
                        }
                    }
                }
                Err(()) => diags.push(Diagnostic::error(
                    path,
                    at("inputs"),
                    format!("node `{}`: `inputs` must be a map like (port: \"node_id.port\", ...)", raw_node.id),
                )),
            }
            nodes.push(NodeDecl { id: raw_node.id, kind: raw_node.kind, params, inputs, index, swapped_from: None });
        }
        diags.into_result(GraphDoc { path: path.to_path_buf(), nodes, outputs: raw.outputs, spans })
    }

    pub fn node_mut(&mut self, id: &str) -> Option<&mut NodeDecl> {
        self.nodes.iter_mut().find(|n| n.id == id)
    }

    /// Source position of something inside node `index`: `field` then an optional key.
    pub fn pos(&self, index: usize, field: Option<&str>, key: Option<&str>) -> Option<Pos> {
        let mut path = vec![Step::Field("nodes".into()), Step::Index(index)];
        if let Some(f) = field {
            path.push(Step::Field(f.into()));
        }
        if let Some(k) = key {
            path.push(Step::Field(k.into()));
        }
        self.spans.key(&path)
    }

    /// Apply `--swap NODE=KIND`: the node keeps its id and connections; its parameters
    /// from the file are dropped so the new kind's defaults apply.
    pub fn swap(&mut self, spec: &str) -> Result<(), String> {
        let (id, kind) = spec
            .split_once('=')
            .ok_or_else(|| format!("--swap {spec}: expected NODE=KIND, for example --swap basis=legendre_basis"))?;
        let path = self.path.display().to_string();
        let node = self.node_mut(id).ok_or_else(|| format!("--swap {spec}: graph {path} has no node `{id}`"))?;
        node.swapped_from = Some(std::mem::replace(&mut node.kind, kind.to_string()));
        node.params.clear();
        Ok(())
    }

    /// Apply `--set NODE.PARAM=VALUE`. VALUE is RON (`()` here when it is not); its text is
    /// kept, and validation checks it against the parameter's type, taking text that is not
    /// RON as a string for string-typed parameters.
    pub fn set(&mut self, spec: &str) -> Result<(), String> {
        let (target, text) = spec
            .split_once('=')
            .ok_or_else(|| format!("--set {spec}: expected NODE.PARAM=VALUE, for example --set basis.count=30"))?;
        let (id, param) = target
            .split_once('.')
            .ok_or_else(|| format!("--set {spec}: expected NODE.PARAM=VALUE, for example --set basis.count=30"))?;
        let path = self.path.display().to_string();
        let node = self.node_mut(id).ok_or_else(|| format!("--set {spec}: graph {path} has no node `{id}`"))?;
        let value = ron::from_str::<ron::Value>(text).unwrap_or(ron::Value::Unit);
        node.params
            .insert(param.to_string(), ParamDecl { value, raw: Some(text.to_string()), origin: Origin::CommandLine });
        Ok(())
    }
}

fn as_map(value: ron::Value) -> Result<BTreeMap<String, ron::Value>, ()> {
    match value {
        ron::Value::Unit => Ok(BTreeMap::new()),
        ron::Value::Map(m) => m
            .into_iter()
            .map(|(k, v)| match k {
                ron::Value::String(s) => Ok((s, v)),
                _ => Err(()),
            })
            .collect(),
        _ => Err(()),
    }
}

/// Split `"node.port"` into its two parts.
pub fn split_ref(reference: &str) -> Option<(&str, &str)> {
    reference.split_once('.').filter(|(a, b)| !a.is_empty() && !b.is_empty())
}
