//! The [`Node`] trait, port declarations, the run context and the kind registry.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::param::{ParamSpec, Params};
use crate::value::{FromValue, Value, ValueType};

/// A typed input or output port.
#[derive(Clone, Debug)]
pub struct PortSpec {
    /// Fixed for most kinds; a kind whose parameters declare its ports names them at run time.
    pub name: Cow<'static, str>,
    pub ty: ValueType,
    /// Inputs only: a required input must be connected.
    pub required: bool,
    pub doc: &'static str,
}

impl PortSpec {
    pub fn input(name: &'static str, ty: ValueType, doc: &'static str) -> Self {
        PortSpec { name: Cow::Borrowed(name), ty, required: true, doc }
    }
    pub fn optional(name: &'static str, ty: ValueType, doc: &'static str) -> Self {
        PortSpec { name: Cow::Borrowed(name), ty, required: false, doc }
    }
    pub fn output(name: &'static str, ty: ValueType, doc: &'static str) -> Self {
        PortSpec { name: Cow::Borrowed(name), ty, required: true, doc }
    }
    /// A port whose name is only known at run time (declared by a parameter).
    pub fn named(name: String, ty: ValueType, required: bool, doc: &'static str) -> Self {
        PortSpec { name: Cow::Owned(name), ty, required, doc }
    }
}

/// What went wrong inside a node. The engine adds the node's id and kind.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeError {
    pub message: String,
}

impl NodeError {
    pub fn new(message: impl Into<String>) -> Self {
        NodeError { message: message.into() }
    }
    /// A problem with parameter `name`.
    pub fn param(name: &str, message: impl fmt::Display) -> Self {
        NodeError::new(format!("parameter `{name}`: {message}"))
    }
    /// A problem with the value on input port `name`.
    pub fn input(name: &str, message: impl fmt::Display) -> Self {
        NodeError::new(format!("input `{name}`: {message}"))
    }
    /// A problem with a file.
    pub fn file(path: &std::path::Path, message: impl fmt::Display) -> Self {
        NodeError::new(format!("{}: {message}", path.display()))
    }
}

impl fmt::Display for NodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for NodeError {}

/// A doubtful result of one node, as the user sees it: `[node] message`.
///
/// A node reports one with [`RunContext::warn`]; the engine keeps it with the node's cached
/// result, so a result read back from the cache carries its warnings as surely as its values.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Warning {
    /// The id of the node that reported it.
    pub node: String,
    /// One or more self-contained sentences: what is doubtful, and what the user can do.
    pub message: String,
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}] {}", self.node, self.message)
    }
}

/// Where a node's progress goes while it runs: the engine draws it as a bar on a terminal;
/// elsewhere nothing listens.
pub trait ProgressSink: Sync {
    /// `done` of `total` units of the node's work are finished.
    fn report(&self, done: u64, total: u64);
}

/// A count of the units of one long loop of a node (receivers assembled, pixels rendered),
/// from [`RunContext::progress`]. Cheap to advance from the threads of a parallel loop.
pub struct Progress<'a> {
    sink: Option<&'a dyn ProgressSink>,
    total: u64,
    done: AtomicU64,
}

impl<'a> Progress<'a> {
    /// A count nobody watches, for code run outside the engine.
    pub fn silent() -> Progress<'static> {
        Progress { sink: None, total: 0, done: AtomicU64::new(0) }
    }

    /// `units` more are finished.
    pub fn advance(&self, units: u64) {
        let done = self.done.fetch_add(units, Ordering::Relaxed) + units;
        if let Some(sink) = self.sink {
            sink.report(done.min(self.total), self.total);
        }
    }
}

/// Everything a node sees when it runs: its parameters and its connected inputs, the
/// warnings of the nodes upstream of it (for kinds that ask, see
/// [`Node::reads_upstream_warnings`]), a place to report its own, and one for its progress.
///
/// Made with [`RunContext::new`], so that new fields do not break its callers.
pub struct RunContext<'a> {
    pub node_id: &'a str,
    pub params: &'a Params,
    pub inputs: &'a BTreeMap<String, Arc<Value>>,
    upstream_warnings: &'a [Warning],
    /// A mutex, not a cell: a node may warn from the threads of its own parallel loops.
    warnings: Mutex<Vec<String>>,
    progress: Option<&'a dyn ProgressSink>,
}

impl<'a> RunContext<'a> {
    /// A context with no upstream warnings and none reported yet.
    pub fn new(node_id: &'a str, params: &'a Params, inputs: &'a BTreeMap<String, Arc<Value>>) -> Self {
        RunContext { node_id, params, inputs, upstream_warnings: &[], warnings: Mutex::new(Vec::new()), progress: None }
    }

    /// The same context, reporting the node's progress to `sink`.
    pub fn with_progress(self, sink: &'a dyn ProgressSink) -> Self {
        RunContext { progress: Some(sink), ..self }
    }

    /// A count of `total` units for the node's longest loop, shown to the user while the
    /// node runs (a node that takes more than a second should report one).
    pub fn progress(&self, total: u64) -> Progress<'a> {
        Progress { sink: self.progress, total, done: AtomicU64::new(0) }
    }

    /// The same context, showing `warnings` as those of the nodes upstream.
    pub fn with_upstream_warnings(self, warnings: &'a [Warning]) -> Self {
        RunContext { upstream_warnings: warnings, ..self }
    }

    /// Decode the parameters into the node's typed struct.
    pub fn params<T: serde::de::DeserializeOwned>(&self) -> Result<T, NodeError> {
        self.params.decode().map_err(|e| NodeError::new(format!("parameters: {e}")))
    }

    /// A connected input of type T; an error naming the port if absent or mistyped.
    pub fn input<T: FromValue>(&self, port: &str) -> Result<&T, NodeError> {
        self.optional_input(port)?.ok_or_else(|| NodeError::input(port, "not connected"))
    }

    /// An input that may be left unconnected.
    pub fn optional_input<T: FromValue>(&self, port: &str) -> Result<Option<&T>, NodeError> {
        match self.inputs.get(port) {
            None => Ok(None),
            Some(v) => T::from_value(v)
                .map(Some)
                .ok_or_else(|| NodeError::input(port, format!("expected {}, got {}", T::TYPE, v.value_type()))),
        }
    }

    /// Report a result that is computed but doubtful: an input that loses information, a
    /// value clamped or repaired, a fit that does not fit. `message` is shown to the user as
    /// `warning: [node] message`, so it should say, in whole sentences, what is doubtful
    /// (naming the parameter, port or file) and what the user can do about it.
    ///
    /// Warnings are part of the node's result: the engine stores them with its cache entry
    /// and replays them whenever the result is reused, so they must follow from the
    /// parameters and inputs alone, like the outputs. A message the node already reported
    /// is not repeated. Errors stay errors: a result that cannot be trusted at all is a
    /// [`NodeError`].
    pub fn warn(&self, message: impl Into<String>) {
        let message = message.into();
        let mut warnings = self.warnings.lock().unwrap_or_else(|e| e.into_inner());
        if !warnings.contains(&message) {
            warnings.push(message);
        }
    }

    /// The messages reported so far with [`RunContext::warn`], in order.
    pub fn warnings(&self) -> Vec<String> {
        self.warnings.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The messages reported, consuming the context.
    pub fn into_warnings(self) -> Vec<String> {
        self.warnings.into_inner().unwrap_or_else(|e| e.into_inner())
    }

    /// The warnings of every node upstream of this one (the nodes its inputs come from, and
    /// theirs, transitively), in the graph's topological order; cached or not, each is
    /// there. Empty unless the kind's [`Node::reads_upstream_warnings`] is true.
    pub fn upstream_warnings(&self) -> &'a [Warning] {
        self.upstream_warnings
    }
}

/// The values a node produced, by output port name.
pub type Outputs = BTreeMap<String, Value>;

/// A kind's version from its own number and the versions of the shared code it runs (FNV-1a
/// over their little-endian bytes): a change of any of them changes the result.
pub const fn compose_version(own: u32, shared: &[u32]) -> u32 {
    let mut h: u32 = 0x811c_9dc5;
    let mut k = 0;
    while k <= shared.len() {
        let v = if k == 0 { own } else { shared[k - 1] };
        let bytes = v.to_le_bytes();
        let mut b = 0;
        while b < 4 {
            h ^= bytes[b] as u32;
            h = h.wrapping_mul(0x0100_0193);
            b += 1;
        }
        k += 1;
    }
    h
}

/// The input and output ports of one node.
#[derive(Clone, Debug)]
pub struct Ports {
    pub inputs: Vec<PortSpec>,
    pub outputs: Vec<PortSpec>,
}

/// A node kind. Implementations are stateless: everything a run depends on comes in
/// through parameters and inputs, which is what makes the cache key sound.
pub trait Node: Send + Sync + 'static {
    /// `snake_case` name, unique in the registry.
    fn kind(&self) -> &'static str;
    /// One paragraph: what the node computes, and which assumptions it makes.
    fn doc(&self) -> &'static str;
    /// Bumped whenever the outputs or the warnings for the same inputs and parameters change.
    /// A kind that runs shared code composes that code's own version constants into it
    /// ([`compose_version`]), so changing the shared code changes every such kind's version.
    fn version(&self) -> u32;
    fn inputs(&self) -> Vec<PortSpec>;
    fn outputs(&self) -> Vec<PortSpec>;
    /// The ports of a node with these (checked) parameters: `inputs()` and `outputs()` for
    /// every kind whose ports are fixed. A kind whose parameters declare its ports (`command`)
    /// overrides it; its `inputs()` and `outputs()` then list what the catalogue shows.
    fn ports(&self, _params: &Params) -> Result<Ports, NodeError> {
        Ok(Ports { inputs: self.inputs(), outputs: self.outputs() })
    }
    fn params(&self) -> Vec<ParamSpec>;
    /// Check parameter values beyond their types (ranges, consistency), for `bssrdf check`.
    /// The default decodes nothing and accepts everything.
    fn check_params(&self, _params: &Params) -> Result<(), NodeError> {
        Ok(())
    }
    /// Whether the kind reads [`RunContext::upstream_warnings`]. The engine gives the list
    /// only to kinds that say so, and folds the ids of their upstream nodes into their key:
    /// the warnings follow from the upstream keys, but the node ids they carry do not.
    fn reads_upstream_warnings(&self) -> bool {
        false
    }
    /// The names of the files a run with these (checked) parameters writes, where they follow
    /// from the parameters alone, as a save node's do; empty where they do not. `check`
    /// refuses two nodes that would write one file before anything runs (the run checks the
    /// files it actually got too, so a name left out here is still caught, later).
    fn output_files(&self, _params: &Params) -> Vec<String> {
        Vec::new()
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError>;
}

/// The node kinds known to the engine, by name.
#[derive(Default, Clone)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Arc<dyn Node>>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }
    /// Add a kind. Panics on a duplicate name: that is a programming error in a registry
    /// function, caught by the catalogue test.
    pub fn register(&mut self, node: impl Node) {
        let name = node.kind();
        assert!(self.kinds.insert(name, Arc::new(node)).is_none(), "node kind `{name}` registered twice");
    }
    pub fn get(&self, kind: &str) -> Option<&Arc<dyn Node>> {
        self.kinds.get(kind)
    }
    pub fn kinds(&self) -> impl Iterator<Item = &Arc<dyn Node>> {
        self.kinds.values()
    }
    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.kinds.keys().copied()
    }
}
