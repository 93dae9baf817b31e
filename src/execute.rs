//! The scheduler: runs what a plan's targets need, in parallel, through the cache.
//!
//! 1. Keys for every node ([`crate::key`]); the needed set is the targets and everything
//!    upstream of them.
//! 2. A needed node whose key is in the cache is `cached`; the rest must run. Cached values
//!    are loaded only where a running node or a target reads them. A corrupt entry is
//!    reported, removed, and its node moves to the must-run set (which may pull more
//!    values in), until the sets are stable.
//! 3. Must-run nodes run on rayon as soon as their inputs are ready; each result is stored
//!    in the cache when it is produced. A failing node stops its dependents, not the others:
//!    each needed node ends `ran`, `cached`, `failed` (its error kept) or `skipped` (a node
//!    upstream failed), and the targets that were made are returned with the error.
//!
//! Warnings are part of a result. A node's own warnings ([`RunContext::warn`]) are stored
//! in its entry together with those of the nodes upstream of it, by key: a node's warnings
//! follow from its key as its values do. Each result that is made or read carries its
//! node's and its upstream nodes' warnings, so every needed node's warnings are known
//! whether it ran, was loaded, or was neither (a cached node nobody reads, or one removed
//! by gc: some node downstream of it was loaded). The run's list, [`RunReport::warnings`],
//! takes each needed node's warnings in topological order; a kind that asks
//! ([`bssrdf_api::Node::reads_upstream_warnings`]) is given those of its upstream nodes.
//!
//! Every decision is recorded as an [`Event`], so tests can assert what ran and in which
//! order, and `run.json` is built from the same record.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use bssrdf_api::{RunContext, Value, Warning};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::key::{plan_keys, Fingerprint, Key};
use crate::store::{Entry, KeyedWarnings, Miss, Store, StoredOutputs};
use crate::validate::Plan;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Ran,
    Cached,
    /// The node ran and returned an error or panicked ([`NodeReport::error`] says which).
    Failed,
    /// The node had to run but could not: a node upstream of it failed.
    Skipped,
}

/// One thing the scheduler did, in order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Event {
    /// Loaded from the cache.
    Loaded(String),
    /// A cache entry was corrupt and will be recomputed.
    Corrupt(String),
    Started(String),
    Finished(String),
    Failed(String),
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct NodeReport {
    pub id: String,
    pub kind: String,
    pub status: Status,
    pub seconds: f64,
    pub key: String,
    /// Why a `failed` node failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What a run did. `nodes` lists the needed nodes in topological order.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunReport {
    pub graph: String,
    pub seconds: f64,
    pub nodes: Vec<NodeReport>,
    /// The warnings of the needed nodes, ran or cached, in the topological order of `nodes`
    /// (each node's in the order it reported them). In a failed run, also those of the
    /// failing nodes.
    pub warnings: Vec<Warning>,
    #[serde(skip)]
    pub events: Vec<Event>,
    /// Problems of the cache itself (a damaged entry recomputed, an entry that could not be
    /// written), for the command line; not part of any result.
    #[serde(skip)]
    pub cache_warnings: Vec<String>,
}

impl RunReport {
    pub fn ids_with(&self, status: Status) -> BTreeSet<String> {
        self.nodes.iter().filter(|n| n.status == status).map(|n| n.id.clone()).collect()
    }
}

/// A node failed; the message names it. The targets that did not depend on a failed
/// node were still made, and are here to be written.
pub struct RunError {
    pub messages: Vec<String>,
    /// Boxed: errors travel through many `Result`s and should stay small.
    pub report: Box<RunReport>,
    pub targets: Vec<Target>,
}

impl std::fmt::Debug for RunError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunError").field("messages", &self.messages).field("report", &self.report).finish()
    }
}

impl std::fmt::Display for RunError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.messages.join("\n"))
    }
}
impl std::error::Error for RunError {}

pub struct RunOptions<'a> {
    pub store: Option<&'a Store>,
    /// Draw progress bars on stderr (they hide themselves when stderr is not a terminal).
    pub progress: bool,
}

/// One wanted port and its value.
pub struct Target {
    /// Index of the node in the plan.
    pub index: usize,
    pub node: String,
    pub port: String,
    pub value: Arc<Value>,
}

/// The values of the targets after a run.
pub struct RunOutput {
    pub report: RunReport,
    pub targets: Vec<Target>,
    pub keys: Vec<Key>,
}

impl RunOutput {
    /// The value of target `node.port`.
    pub fn value(&self, node: &str, port: &str) -> Option<&Value> {
        self.targets.iter().find(|t| t.node == node && t.port == port).map(|t| t.value.as_ref())
    }
}

struct Shared<'a> {
    plan: &'a Plan,
    store: Option<&'a Store>,
    values: Vec<Mutex<Option<Arc<Made>>>>,
    remaining: Vec<AtomicUsize>,
    must_run: Vec<bool>,
    keys: &'a [Key],
    prints: &'a [Fingerprint],
    events: Mutex<Vec<Event>>,
    seconds: Vec<Mutex<f64>>,
    errors: Mutex<Vec<String>>,
    /// The message of each node that failed.
    failed: Mutex<BTreeMap<usize, String>>,
    /// Warnings of nodes that failed: in the run's report, in no entry.
    failed_warnings: Mutex<BTreeMap<usize, Vec<String>>>,
    cache_warnings: Mutex<Vec<String>>,
    overall: Option<ProgressBar>,
    multi: Option<MultiProgress>,
}

pub fn run(plan: &Plan, options: &RunOptions) -> Result<RunOutput, RunError> {
    let started = Instant::now();
    let (keys, prints) = plan_keys(plan);
    let n = plan.nodes.len();
    let mut needed = vec![false; n];
    let mut stack: Vec<usize> = plan.targets.iter().map(|t| t.0).collect();
    while let Some(i) = stack.pop() {
        if !std::mem::replace(&mut needed[i], true) {
            stack.extend(plan.nodes[i].inputs.values().map(|(up, _)| *up));
        }
    }
    let cached: Vec<bool> = (0..n).map(|i| needed[i] && options.store.is_some_and(|s| s.contains(&keys[i]))).collect();
    let targets: BTreeSet<usize> = plan.targets.iter().map(|t| t.0).collect();
    let mut must_run = vec![false; n];
    let mut broken = vec![false; n];
    let mut values: Vec<Option<Arc<Made>>> = vec![None; n];
    let mut events = Vec::new();
    let mut cache_warnings = Vec::new();
    let mut load_seconds = vec![0.0; n];

    // A node runs when its value is wanted (a target, or read by a node that runs) and the
    // cache cannot give it. Decided from the targets upstream, so an entry that gc removed
    // below a cached node costs nothing. Loading may find corrupt entries, which moves
    // their nodes to the must-run set and can pull more values in: repeat until stable.
    loop {
        let mut demanded = vec![false; n];
        for &i in plan.order.iter().rev().filter(|&&i| needed[i]) {
            demanded[i] = targets.contains(&i) || plan.dependents[i].iter().any(|&d| must_run[d]);
            must_run[i] = demanded[i] && (!cached[i] || broken[i]);
        }
        let wanted: Vec<usize> = (0..n).filter(|&i| demanded[i] && !must_run[i] && values[i].is_none()).collect();
        if wanted.is_empty() {
            break;
        }
        let store = options.store.expect("only cached nodes are loaded");
        let loaded: Vec<(usize, f64, Result<Entry, Miss>)> = rayon_map(&wanted, |&i| {
            let t = Instant::now();
            let r = store.get(&keys[i]);
            (i, t.elapsed().as_secs_f64(), r)
        });
        for (i, secs, result) in loaded {
            let id = &plan.nodes[i].id;
            match result {
                Ok(entry) => {
                    values[i] = Some(Arc::new(Made::from_entry(keys[i], entry)));
                    load_seconds[i] = secs;
                    events.push(Event::Loaded(id.clone()));
                }
                Err(Miss::Corrupt(why)) => {
                    let msg = format!("node `{id}`: {why}; removed it and recomputing");
                    tracing::warn!("{msg}");
                    cache_warnings.push(msg);
                    events.push(Event::Corrupt(id.clone()));
                    broken[i] = true;
                }
                // Removed by a concurrent gc since the check: recompute.
                Err(Miss::Absent) => broken[i] = true,
                // Replaced by an older version of bssrdf since the check: recompute.
                Err(Miss::Outdated) => {
                    tracing::debug!("node `{id}`: cache entry in an older format; recomputing");
                    broken[i] = true;
                }
            }
        }
    }

    let (multi, overall) = progress_bars(options.progress, must_run.iter().filter(|&&m| m).count());
    let remaining = (0..n)
        .map(|i| {
            let ups: BTreeSet<usize> =
                plan.nodes[i].inputs.values().map(|(up, _)| *up).filter(|&up| must_run[up]).collect();
            AtomicUsize::new(ups.len())
        })
        .collect();
    let shared = Shared {
        plan,
        store: options.store,
        values: values.into_iter().map(Mutex::new).collect(),
        remaining,
        must_run: must_run.clone(),
        keys: &keys,
        prints: &prints,
        events: Mutex::new(events),
        seconds: load_seconds.into_iter().map(Mutex::new).collect(),
        errors: Mutex::new(Vec::new()),
        failed: Mutex::new(BTreeMap::new()),
        failed_warnings: Mutex::new(BTreeMap::new()),
        cache_warnings: Mutex::new(cache_warnings),
        overall,
        multi,
    };
    rayon::scope(|scope| {
        for &i in &plan.order {
            if must_run[i] && shared.remaining[i].load(Ordering::SeqCst) == 0 {
                let shared = &shared;
                scope.spawn(move |s| run_node(s, shared, i));
            }
        }
    });
    if let Some(bar) = &shared.overall {
        bar.finish_and_clear();
    }

    let values: Vec<Option<Arc<Made>>> =
        shared.values.into_iter().map(|m| m.into_inner().expect("no panics while locked")).collect();
    // Every result made or read knows the warnings of its node and of those upstream.
    let mut known = KeyedWarnings::new();
    for made in values.iter().flatten() {
        known.extend(made.warned.iter().map(|(k, w)| (*k, w.clone())));
    }
    let failed_warnings = shared.failed_warnings.into_inner().expect("no panics while locked");
    let failed = shared.failed.into_inner().expect("no panics while locked");
    let status = |i: usize| match (must_run[i], failed.get(&i), values[i].is_some()) {
        (false, _, _) => Status::Cached,
        (true, Some(_), _) => Status::Failed,
        (true, None, true) => Status::Ran,
        (true, None, false) => Status::Skipped,
    };
    let warnings = plan
        .order
        .iter()
        .filter(|&&i| needed[i])
        .flat_map(|&i| {
            let messages = known.get(&keys[i]).or_else(|| failed_warnings.get(&i));
            messages.into_iter().flatten().map(move |m| Warning { node: plan.nodes[i].id.clone(), message: m.clone() })
        })
        .collect();
    let report = RunReport {
        graph: plan.graph_path.display().to_string(),
        seconds: started.elapsed().as_secs_f64(),
        nodes: plan
            .order
            .iter()
            .filter(|&&i| needed[i])
            .map(|&i| NodeReport {
                id: plan.nodes[i].id.clone(),
                kind: plan.nodes[i].kind.kind().to_string(),
                status: status(i),
                seconds: *shared.seconds[i].lock().expect("no panics while locked"),
                key: keys[i].hex(),
                error: failed.get(&i).cloned(),
            })
            .collect(),
        warnings,
        events: shared.events.into_inner().expect("no panics while locked"),
        cache_warnings: shared.cache_warnings.into_inner().expect("no panics while locked"),
    };
    let mut errors = shared.errors.into_inner().expect("no panics while locked");
    let mut out = Vec::new();
    for (i, port) in &plan.targets {
        // A target is missing only when its node failed or was skipped: the errors say why.
        let Some(made) = values[*i].as_ref() else { continue };
        match made.values.get(port) {
            Some(v) => {
                out.push(Target { index: *i, node: plan.nodes[*i].id.clone(), port: port.clone(), value: v.clone() })
            }
            None => errors.push(format!(
                "node `{}` ({}) produced no output `{port}`",
                plan.nodes[*i].id,
                plan.nodes[*i].kind.kind()
            )),
        }
    }
    if !errors.is_empty() {
        return Err(RunError { messages: errors, report: Box::new(report), targets: out });
    }
    Ok(RunOutput { report, targets: out, keys })
}

fn run_node<'s>(scope: &rayon::Scope<'s>, shared: &'s Shared<'s>, i: usize) {
    let plan = shared.plan;
    let node = &plan.nodes[i];
    let label = format!("`{}` ({})", node.id, node.kind.kind());
    shared.events.lock().expect("no panics while locked").push(Event::Started(node.id.clone()));
    let spinner = shared.multi.as_ref().map(|m| {
        let bar = m.add(ProgressBar::new_spinner());
        bar.set_style(ProgressStyle::with_template("  {spinner} {msg} {elapsed}").expect("valid template"));
        bar.set_message(label.clone());
        bar.enable_steady_tick(std::time::Duration::from_millis(120));
        bar
    });
    let mut inputs = BTreeMap::new();
    // The warnings of every node upstream, by key: what each input's result carries.
    let mut upstream = KeyedWarnings::new();
    for (port, (up, up_port)) in &node.inputs {
        let made = shared.values[*up].lock().expect("no panics while locked").clone();
        if let Some(made) = made {
            if let Some(v) = made.values.get(up_port) {
                inputs.insert(port.clone(), v.clone());
            }
            upstream.extend(made.warned.iter().map(|(k, w)| (*k, w.clone())));
        }
    }
    let shown: Vec<Warning> = if node.kind.reads_upstream_warnings() {
        plan.upstream(i)
            .into_iter()
            .flat_map(|u| {
                let messages = upstream.get(&shared.keys[u]).into_iter().flatten();
                messages.map(move |m| Warning { node: plan.nodes[u].id.clone(), message: m.clone() })
            })
            .collect()
    } else {
        Vec::new()
    };
    let t = Instant::now();
    let ctx = RunContext::new(&node.id, &node.params, &inputs).with_upstream_warnings(&shown);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| node.kind.run(&ctx)));
    let own = ctx.into_warnings();
    let secs = t.elapsed().as_secs_f64();
    if let Some(bar) = spinner {
        bar.finish_and_clear();
    }
    *shared.seconds[i].lock().expect("no panics while locked") = secs;
    let outcome = match result {
        Ok(Ok(outputs)) => check_outputs(node, outputs),
        Ok(Err(e)) => Err(format!("node {label}: {e}")),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            Err(format!("node {label} failed unexpectedly: {what} (this is a bug in the node; please report it)"))
        }
    };
    match outcome {
        Ok(outputs) => {
            if let Some(store) = shared.store {
                if let Err(e) = store.put(&shared.keys[i], &outputs, &own, &upstream) {
                    let msg = format!("node {label}: could not write its cache entry: {e}");
                    tracing::warn!("{msg}");
                    shared.cache_warnings.lock().expect("no panics while locked").push(msg);
                }
                let _ = store.save_fingerprint(&plan.graph_path, &node.id, &shared.prints[i]);
            }
            tracing::debug!("ran {label} in {secs:.3} s");
            let made = Made::new(shelve(outputs), upstream, shared.keys[i], own);
            *shared.values[i].lock().expect("no panics while locked") = Some(Arc::new(made));
            shared.events.lock().expect("no panics while locked").push(Event::Finished(node.id.clone()));
            if let Some(bar) = &shared.overall {
                bar.inc(1);
            }
            for &d in &plan.dependents[i] {
                if shared.must_run[d] && shared.remaining[d].fetch_sub(1, Ordering::SeqCst) == 1 {
                    scope.spawn(move |s| run_node(s, shared, d));
                }
            }
        }
        Err(msg) => {
            shared.events.lock().expect("no panics while locked").push(Event::Failed(node.id.clone()));
            shared.failed.lock().expect("no panics while locked").insert(i, msg.clone());
            shared.errors.lock().expect("no panics while locked").push(msg);
            if !own.is_empty() {
                shared.failed_warnings.lock().expect("no panics while locked").insert(i, own);
            }
        }
    }
}

/// A node must produce every declared output, each of its declared type.
fn check_outputs(node: &crate::validate::PlanNode, outputs: StoredOutputs) -> Result<StoredOutputs, String> {
    for spec in node.kind.outputs() {
        match outputs.get(spec.name) {
            None => {
                return Err(format!(
                    "node `{}` ({}) did not produce its output `{}`",
                    node.id,
                    node.kind.kind(),
                    spec.name
                ))
            }
            Some(v) if v.value_type() != spec.ty => {
                return Err(format!(
                    "node `{}` ({}) produced {} on output `{}`, declared {}",
                    node.id,
                    node.kind.kind(),
                    v.value_type(),
                    spec.name,
                    spec.ty
                ))
            }
            Some(_) => {}
        }
    }
    Ok(outputs)
}

fn progress_bars(enabled: bool, count: usize) -> (Option<MultiProgress>, Option<ProgressBar>) {
    if !enabled || count == 0 {
        return (None, None);
    }
    let multi = MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
    let bar = multi.add(ProgressBar::new(count as u64));
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} nodes {elapsed}").expect("valid template"));
    (Some(multi), Some(bar))
}

/// Output values by port, shared without copying between the nodes that read them.
type Shelf = BTreeMap<String, Arc<Value>>;

/// A node's result, made or read from the cache.
struct Made {
    values: Shelf,
    /// The warnings of the node and of the nodes upstream of it, by key (only those that
    /// reported any).
    warned: KeyedWarnings,
}

impl Made {
    fn new(values: Shelf, mut upstream: KeyedWarnings, key: Key, own: Vec<String>) -> Made {
        if !own.is_empty() {
            upstream.insert(key, own);
        }
        Made { values, warned: upstream }
    }

    fn from_entry(key: Key, entry: Entry) -> Made {
        Made::new(shelve(entry.outputs), entry.upstream, key, entry.warnings)
    }
}

fn shelve(outputs: StoredOutputs) -> Shelf {
    outputs.into_iter().map(|(k, v)| (k, Arc::new(v))).collect()
}

fn rayon_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync + Send) -> Vec<R> {
    use rayon::prelude::*;
    items.par_iter().map(f).collect()
}
