//! One entry point for everything that runs a graph: load the file, apply `--swap` then
//! `--set`, validate, open the cache, execute, write the outputs and `run.json`.
//!
//! `run.json` is a contract read by scripts:
//! `{"graph": "...", "seconds": 1.23, "nodes": [{"id", "kind", "status", "seconds", "key", "error"?}],
//! "warnings": [{"node", "message"}], "files": ["profile.json", ...]}`. `status` is `ran`, `cached`, `failed` (with the
//! node's `error`) or `skipped` (a node upstream failed); the warnings are those of every
//! needed node in the topological order of `nodes`, an empty list when there are none;
//! `files` names every file the run wrote in the output folder. A
//! failed run writes its `run.json` too, with every output that did not depend on the
//! failure.

use std::fmt;
use std::path::{Path, PathBuf};

use bssrdf_api::{Registry, Value};

use crate::diagnostics::Diagnostics;
use crate::execute::{self, RunError, RunOptions, RunOutput};
use crate::graph::GraphDoc;
use crate::outdir::{self, OutputFile};
use crate::store::Store;
use crate::validate::{validate, Plan};

pub struct Session {
    pub registry: Registry,
    pub cwd: PathBuf,
}

/// A graph and its command-line overrides.
#[derive(Clone, Debug)]
pub struct Request {
    pub graph: PathBuf,
    pub sets: Vec<String>,
    pub swaps: Vec<String>,
}

#[derive(Clone, Debug, Default)]
pub struct RunConfig {
    /// Default: `.bssrdf-cache/` beside the graph.
    pub cache_dir: Option<PathBuf>,
    pub no_cache: bool,
    /// Default: `out/` beside the graph.
    pub out_dir: Option<PathBuf>,
    pub progress: bool,
    /// A remote tier behind the cache folder ([`crate::remote`]): `s3://bucket/prefix`, ...
    pub cache_url: Option<String>,
}

#[derive(Debug)]
pub enum SessionError {
    /// The graph (or an override) is invalid: every problem found.
    Invalid(Diagnostics),
    /// A bad `--set` / `--swap` or other usage problem.
    Usage(String),
    Run(RunError),
    Io(String),
}

impl fmt::Display for SessionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SessionError::Invalid(d) => write!(f, "{d}"),
            SessionError::Usage(s) | SessionError::Io(s) => f.write_str(s),
            SessionError::Run(e) => write!(f, "{e}"),
        }
    }
}
impl std::error::Error for SessionError {}

impl Session {
    pub fn new(registry: Registry) -> Self {
        Session { registry, cwd: std::env::current_dir().unwrap_or_default() }
    }

    pub fn request(&self, graph: impl AsRef<Path>, sets: &[String], swaps: &[String]) -> Request {
        Request { graph: graph.as_ref().to_path_buf(), sets: sets.to_vec(), swaps: swaps.to_vec() }
    }

    fn graph_path(&self, request: &Request) -> PathBuf {
        let p = self.cwd.join(&request.graph);
        std::fs::canonicalize(&p).unwrap_or(p)
    }

    /// Parse, override and validate; every problem is reported at once.
    pub fn plan(&self, request: &Request) -> Result<Plan, SessionError> {
        let mut doc = GraphDoc::load(&self.graph_path(request)).map_err(SessionError::Invalid)?;
        let mut usage = Vec::new();
        for s in &request.swaps {
            if let Err(e) = doc.swap(s) {
                usage.push(e);
            }
        }
        for s in &request.sets {
            if let Err(e) = doc.set(s) {
                usage.push(e);
            }
        }
        if !usage.is_empty() {
            return Err(SessionError::Usage(usage.join("\n")));
        }
        validate(&doc, &self.registry, &self.cwd).map_err(SessionError::Invalid)
    }

    pub fn cache_dir(&self, request: &Request, config: &RunConfig) -> PathBuf {
        match &config.cache_dir {
            Some(d) => self.cwd.join(d),
            None => self.graph_dir(request).join(".bssrdf-cache"),
        }
    }

    pub fn out_dir(&self, request: &Request, config: &RunConfig) -> PathBuf {
        match &config.out_dir {
            Some(d) => self.cwd.join(d),
            None => self.graph_dir(request).join("out"),
        }
    }

    fn graph_dir(&self, request: &Request) -> PathBuf {
        self.graph_path(request).parent().map(Path::to_path_buf).unwrap_or_default()
    }

    pub fn open_store(&self, request: &Request, config: &RunConfig) -> Result<Option<Store>, SessionError> {
        if config.no_cache {
            return Ok(None);
        }
        let dir = self.cache_dir(request, config);
        let store = Store::open(&dir)
            .map_err(|e| SessionError::Io(format!("cannot open the cache folder {}: {e}", dir.display())))?;
        match &config.cache_url {
            None => Ok(Some(store)),
            Some(url) => {
                let remote = crate::remote::Remote::open(url).map_err(SessionError::Usage)?;
                Ok(Some(store.with_remote(std::sync::Arc::new(remote))))
            }
        }
    }

    /// Plan, run, and write outputs and `run.json` into the output folder.
    pub fn run(&self, request: &Request, config: &RunConfig) -> Result<RunOutput, SessionError> {
        let plan = self.plan(request)?;
        let store = self.open_store(request, config)?;
        self.run_plan(&plan, store.as_ref(), &self.out_dir(request, config), config.progress)
    }

    pub fn run_plan(
        &self,
        plan: &Plan,
        store: Option<&Store>,
        out_dir: &Path,
        progress: bool,
    ) -> Result<RunOutput, SessionError> {
        match execute::run(plan, &RunOptions { store, progress }) {
            Ok(output) => {
                write_outputs(plan, &output.report, &output.targets, out_dir)?;
                Ok(output)
            }
            // What did not depend on the failure is written, and run.json says what failed.
            Err(failed) => {
                write_outputs(plan, &failed.report, &failed.targets, out_dir)?;
                Err(SessionError::Run(failed))
            }
        }
    }
}

/// Two outputs of one run may not share a file name, and none may be `run.json`
/// ([`outdir::FileOwners`]). Checked before anything is written: `check` has already refused
/// what the kinds declare, this catches what they did not.
fn check_file_names(plan: &Plan, targets: &[execute::Target]) -> Result<(), SessionError> {
    let mut owners = outdir::FileOwners::default();
    for target in targets {
        let node = &plan.nodes[target.index].id;
        let names: Vec<String> = match target.value.as_ref() {
            Value::Files(files) => files.0.iter().map(|f| f.name.clone()).collect(),
            Value::Record(_) => vec![format!("{node}.{}.json", target.port)],
            _ => Vec::new(),
        };
        for name in names {
            owners.claim(node, &name).map_err(SessionError::Io)?;
        }
    }
    Ok(())
}

/// Write every target into `out_dir`: `files` values as the files they name, records of the
/// graph's `outputs` list as `<node>.<port>.json`; then `run.json`, which lists them under
/// `"files"`. The folder is replaced as a whole ([`outdir::replace`]): a run that cannot
/// write leaves the previous run's outputs as they were, and an earlier run's files that
/// this one does not write are removed.
pub fn write_outputs(
    plan: &Plan,
    report: &execute::RunReport,
    targets: &[execute::Target],
    out_dir: &Path,
) -> Result<(), SessionError> {
    check_file_names(plan, targets)?;
    let mut files = Vec::new();
    for target in targets {
        let (node, port) = (&plan.nodes[target.index], &target.port);
        match target.value.as_ref() {
            Value::Files(produced) => {
                for f in &produced.0 {
                    if !outdir::is_plain_relative(&f.name) {
                        return Err(SessionError::Io(format!(
                            "node `{}` wants to write `{}`, which is not a plain relative path inside the output folder",
                            node.id, f.name
                        )));
                    }
                    files.push(OutputFile { name: f.name.clone(), bytes: f.bytes.clone() });
                }
            }
            Value::Record(r) => {
                let text = serde_json::to_string_pretty(&r.0).unwrap_or_default();
                files.push(OutputFile { name: format!("{}.{port}.json", node.id), bytes: text.into_bytes() });
            }
            _ => {}
        }
    }
    let mut run = serde_json::to_value(report).unwrap_or_default();
    if let Some(fields) = run.as_object_mut() {
        fields.insert("files".into(), files.iter().map(|f| f.name.clone()).collect());
    }
    let text = serde_json::to_string_pretty(&run).unwrap_or_default();
    outdir::replace(out_dir, &files, text.as_bytes()).map_err(SessionError::Io)
}
