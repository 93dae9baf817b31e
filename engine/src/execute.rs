//! The scheduler: runs what a plan's targets need, in parallel, through the cache, with
//! early cutoff.
//!
//! A node's key covers the digests of the values it reads ([`crate::key`]), so it is known
//! once its inputs are. A coordinator, on a thread of its own, drives every needed node (a
//! target, or upstream of one) through these steps, sending reads and runs to rayon:
//!
//! 1. **Keyed** as soon as the digest of every value it reads is known: from an upstream
//!    node that ran in this run, or from the meta section of an upstream entry, read without
//!    its values ([`Store::meta`]). A keyed node whose entry exists is `cached`: its own
//!    digests and warnings are then known, and the nodes below it can be keyed in turn. So
//!    when a node reruns and yields the value it yielded before, everything below it stays
//!    cached.
//! 2. A keyed node without an entry **must run**: the values it reads are wanted. A cached
//!    value is loaded only when a running node or a target reads it. A corrupt entry is
//!    reported, removed, and its node recomputed; a damaged meta section makes its node run
//!    before anything below it is keyed.
//! 3. A node **runs** on rayon once its inputs' values are here; its outputs, their digests
//!    and its warnings are stored as soon as it is made. A node that returns an error,
//!    panics or produces an output of another type fails; the nodes that can then never be
//!    keyed or given their inputs are `skipped`, every other node goes on.
//!
//! Warnings are part of a result: a node's own warnings ([`RunContext::warn`]) are in its
//! entry's meta, so every keyed node's warnings are known whether it ran or not, and the
//! run's list ([`RunReport::warnings`]) takes each needed node's in topological order. A kind
//! that asks ([`bssrdf_api::Node::reads_upstream_warnings`]) is given those of all the nodes
//! upstream of it, which are all keyed before it runs.
//!
//! Without a store (`--no-cache`) nothing is looked up, so nothing is digested: nodes carry
//! their recipe keys ([`crate::key::plan_keys`]) and all run.
//!
//! Every decision is recorded as an [`Event`], so tests can assert what ran and in which
//! order, and `run.json` is built from the same record.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::mpsc::{channel, Sender};
use std::sync::Arc;
use std::time::Instant;

use bssrdf_api::{RunContext, Value, Warning};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::key::{changed_files, node_key, plan_keys, plan_prints, value_digest, Fingerprint, Key};
use crate::store::{Digests, Entry, Meta, Miss, Store, StoredOutputs};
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
    /// How long computing the node's result took, in this run (`ran`) or in the run that
    /// made its cache entry (`cached`); 0 for a node that did not finish.
    pub compute_seconds: f64,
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
}

impl RunOutput {
    /// The value of target `node.port`.
    pub fn value(&self, node: &str, port: &str) -> Option<&Value> {
        self.targets.iter().find(|t| t.node == node && t.port == port).map(|t| t.value.as_ref())
    }
}

/// How often a run waiting for another run's entry looks for it.
const LEASE_POLL: std::time::Duration = std::time::Duration::from_millis(50);

/// Where a needed node is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    /// Not keyed: the digest of a value it reads is not known yet.
    Waiting,
    /// Keyed, and its entry is in the cache; its values are not loaded.
    Cached,
    /// Its entry is being read.
    Loading,
    /// It must run, and waits for the values it reads.
    Queued,
    /// Another run sharing the cache holds its lease: waiting for that run's entry.
    Awaiting,
    Running,
    /// Its values are here: it ran, or its entry was read.
    Done,
    Failed,
}

/// What a job tells the coordinator.
enum Message {
    Loaded {
        i: usize,
        seconds: f64,
        result: Result<Entry, Miss>,
    },
    Ran {
        i: usize,
        seconds: f64,
        outcome: Result<(Shelf, Meta), String>,
        own: Vec<String>,
        cache_warning: Option<String>,
    },
    /// The entry another run computed under the node's lease.
    Shared {
        i: usize,
        seconds: f64,
        entry: Entry,
    },
    /// The other run's lease ended without an entry (it failed or died).
    LeaseFree {
        i: usize,
    },
}

struct Coordinator<'a> {
    plan: &'a Plan,
    store: Option<&'a Store>,
    needed: Vec<bool>,
    targets: BTreeSet<usize>,
    /// Kind, version and parameters of every node's key.
    statics: Vec<Fingerprint>,
    /// Recipe keys, used instead of content keys when there is no store.
    recipe: Option<Vec<Key>>,
    keys: Vec<Option<Key>>,
    prints: Vec<Option<Fingerprint>>,
    digests: Vec<Option<Digests>>,
    /// Each keyed node's own warnings.
    warnings: Vec<Option<Vec<String>>>,
    state: Vec<State>,
    ran: Vec<bool>,
    /// Whether a running node or a target reads the node's values.
    wanted: Vec<bool>,
    values: Vec<Option<Arc<Shelf>>>,
    seconds: Vec<f64>,
    /// What each keyed node's result cost to compute, from its run or its entry.
    compute_seconds: Vec<f64>,
    events: Vec<Event>,
    errors: Vec<String>,
    failed: BTreeMap<usize, String>,
    cache_warnings: Vec<String>,
    in_flight: usize,
    /// The leases this run holds, released once the node's entry is written.
    leases: Vec<Option<crate::lease::Lease>>,
    overall: Option<ProgressBar>,
    multi: Option<MultiProgress>,
}

pub fn run(plan: &Plan, options: &RunOptions) -> Result<RunOutput, RunError> {
    let started = Instant::now();
    let n = plan.nodes.len();
    let mut needed = vec![false; n];
    let mut stack: Vec<usize> = plan.targets.iter().map(|t| t.0).collect();
    while let Some(i) = stack.pop() {
        if !std::mem::replace(&mut needed[i], true) {
            stack.extend(plan.nodes[i].inputs.values().map(|(up, _)| *up));
        }
    }
    let (multi, overall) = progress_bars(options.progress);
    let mut c = Coordinator {
        plan,
        store: options.store,
        needed,
        targets: plan.targets.iter().map(|t| t.0).collect(),
        statics: plan_prints(plan),
        recipe: options.store.is_none().then(|| plan_keys(plan).0),
        keys: vec![None; n],
        prints: vec![None; n],
        digests: vec![None; n],
        warnings: vec![None; n],
        state: vec![State::Waiting; n],
        ran: vec![false; n],
        wanted: vec![false; n],
        values: vec![None; n],
        seconds: vec![0.0; n],
        compute_seconds: vec![0.0; n],
        events: Vec::new(),
        errors: Vec::new(),
        failed: BTreeMap::new(),
        cache_warnings: Vec::new(),
        in_flight: 0,
        leases: (0..n).map(|_| None).collect(),
        overall,
        multi,
    };
    // The coordinator blocks while it waits for jobs: on a thread of its own, never on a
    // rayon worker, so it cannot starve the pool even when `run` is called from one.
    std::thread::scope(|threads| {
        threads.spawn(|| rayon::in_place_scope(|scope| c.drive(scope))).join().expect("the coordinator does not panic")
    });
    if let Some(bar) = &c.overall {
        bar.finish_and_clear();
    }
    c.finish(started)
}

impl<'a> Coordinator<'a> {
    fn drive<'s>(&mut self, scope: &rayon::Scope<'s>)
    where
        'a: 's,
    {
        let (tx, rx) = channel::<Message>();
        for &i in &self.plan.order {
            if self.needed[i] && self.plan.nodes[i].inputs.is_empty() {
                self.key(i, scope, &tx);
            }
        }
        while self.in_flight > 0 {
            let message = rx.recv().expect("a job in flight holds a sender");
            self.in_flight -= 1;
            self.handle(message, scope, &tx);
        }
    }

    /// What each input port of node `i` reads, for its key, if every one is known.
    fn inputs_of(&self, i: usize) -> Option<BTreeMap<String, String>> {
        self.plan.nodes[i]
            .inputs
            .iter()
            .map(|(port, (up, up_port))| {
                let read = match &self.recipe {
                    Some(recipe) => format!("{}.{up_port}", recipe[*up].hex()),
                    None => self.digests[*up].as_ref()?.get(up_port)?.hex(),
                };
                Some((port.clone(), read))
            })
            .collect()
    }

    /// Key node `i` (its inputs' digests are known) and look it up.
    fn key<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        let Some(inputs) = self.inputs_of(i) else { return };
        let (key, print) = node_key(self.plan, i, &self.statics[i], inputs, &self.keys);
        let key = self.recipe.as_ref().map_or(key, |recipe| recipe[i]);
        let node = &self.plan.nodes[i];
        tracing::trace!("node `{}` ({}): key {} from {:?}", node.id, node.kind.kind(), key.hex(), print.inputs);
        self.keys[i] = Some(key);
        self.prints[i] = Some(print);
        self.look_up(i, scope, tx);
    }

    /// Keyed node `i`: cached if the store has its entry, else it must run.
    fn look_up<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        let key = self.keys[i].expect("keyed");
        let Some(store) = self.store else { return self.must_run(i, scope, tx) };
        match store.meta(&key) {
            Ok(meta) => {
                tracing::trace!("node `{}`: cache hit, key {}", self.plan.nodes[i].id, key.hex());
                self.state[i] = State::Cached;
                self.learn(i, meta, scope, tx);
                if self.wanted[i] || self.targets.contains(&i) {
                    self.want(i, scope, tx);
                }
            }
            Err(miss) => {
                tracing::trace!("node `{}`: cache miss ({miss:?}), key {}; it runs", self.plan.nodes[i].id, key.hex());
                self.note_miss(i, &miss);
                self.must_run(i, scope, tx)
            }
        }
    }

    /// Node `i`'s digests and warnings are known: key the nodes below it that can be now.
    fn learn<'s>(&mut self, i: usize, meta: Meta, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        let first = self.digests[i].is_none();
        self.digests[i] = Some(meta.digests);
        self.warnings[i] = Some(meta.warnings);
        self.compute_seconds[i] = meta.seconds;
        if !first {
            return;
        }
        for &d in &self.plan.dependents[i] {
            if self.needed[d] && self.keys[d].is_none() {
                self.key(d, scope, tx);
            }
        }
    }

    fn note_miss(&mut self, i: usize, miss: &Miss) {
        let id = &self.plan.nodes[i].id;
        match miss {
            Miss::Corrupt(why) => {
                let msg = format!("node `{id}`: {why}; removed it and recomputing");
                tracing::debug!("{msg}");
                self.cache_warnings.push(msg);
                self.events.push(Event::Corrupt(id.clone()));
            }
            Miss::Outdated => tracing::debug!("node `{id}`: cache entry in an older format; recomputing"),
            Miss::Absent => {}
        }
    }

    /// Node `i` is keyed and must run: want what it reads, and start it when all is here.
    fn must_run<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        if let (Some(store), Some(key)) = (self.store, self.keys[i]) {
            match store.claim(&key) {
                crate::lease::Claim::Mine(lease) => self.leases[i] = Some(lease),
                crate::lease::Claim::Theirs => return self.await_entry(i, store, key, tx),
            }
        }
        self.state[i] = State::Queued;
        let ups: Vec<usize> = self.plan.nodes[i].inputs.values().map(|(up, _)| *up).collect();
        for up in ups {
            self.want(up, scope, tx);
        }
        self.start_if_ready(i, scope, tx);
    }

    /// Another run computes node `i`: wait, on a thread of its own (not a rayon worker, which
    /// this run's nodes need), for its entry, or for its lease to end without one.
    fn await_entry(&mut self, i: usize, store: &Store, key: Key, tx: &Sender<Message>) {
        tracing::debug!("node `{}`: another run holds its lease; waiting for its entry", self.plan.nodes[i].id);
        self.state[i] = State::Awaiting;
        self.in_flight += 1;
        let (root, tx) = (store.root().to_path_buf(), tx.clone());
        std::thread::spawn(move || {
            let t = Instant::now();
            let Ok(store) = Store::open(&root) else {
                let _ = tx.send(Message::LeaseFree { i });
                return;
            };
            loop {
                std::thread::sleep(LEASE_POLL);
                if let Ok(entry) = store.get(&key) {
                    let _ = tx.send(Message::Shared { i, seconds: t.elapsed().as_secs_f64(), entry });
                    return;
                }
                if !store.leased(&key) {
                    let _ = tx.send(Message::LeaseFree { i });
                    return;
                }
            }
        });
    }

    /// Some node reads `i`'s values: load them if they are only in the cache.
    fn want<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        self.wanted[i] = true;
        if self.state[i] != State::Cached {
            return;
        }
        self.state[i] = State::Loading;
        let store = self.store.expect("only cached nodes are loaded");
        let key = self.keys[i].expect("a cached node is keyed");
        tracing::trace!("node `{}`: loading its values from the cache, key {}", self.plan.nodes[i].id, key.hex());
        let tx = tx.clone();
        self.in_flight += 1;
        scope.spawn(move |_| {
            let t = Instant::now();
            let result = store.get(&key);
            let _ = tx.send(Message::Loaded { i, seconds: t.elapsed().as_secs_f64(), result });
        });
    }

    fn start_if_ready<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        if self.state[i] != State::Queued {
            return;
        }
        let node = &self.plan.nodes[i];
        let mut inputs = BTreeMap::new();
        for (port, (up, up_port)) in &node.inputs {
            let Some(values) = &self.values[*up] else { return };
            if let Some(v) = values.get(up_port) {
                inputs.insert(port.clone(), v.clone());
            }
        }
        let shown: Vec<Warning> = if node.kind.reads_upstream_warnings() {
            let plan = self.plan;
            let warnings = &self.warnings;
            plan.upstream(i)
                .into_iter()
                .flat_map(|u| {
                    let messages = warnings[u].iter().flatten();
                    messages.map(move |m| Warning { node: plan.nodes[u].id.clone(), message: m.clone() })
                })
                .collect()
        } else {
            Vec::new()
        };
        self.state[i] = State::Running;
        tracing::trace!("node `{}`: its inputs are here; starting it", node.id);
        self.events.push(Event::Started(node.id.clone()));
        if let Some(bar) = &self.overall {
            bar.inc_length(1);
        }
        let node_bar = self.multi.as_ref().map(|m| NodeBar::new(m, &format!("`{}` ({})", node.id, node.kind.kind())));
        let (store, key, print) = (self.store, self.keys[i].expect("keyed"), self.prints[i].clone());
        let tx = tx.clone();
        self.in_flight += 1;
        scope.spawn(move |_| {
            let t = Instant::now();
            let ctx = RunContext::new(&node.id, &node.params, &inputs).with_upstream_warnings(&shown);
            let ctx = match &node_bar {
                Some(bar) => ctx.with_progress(bar),
                None => ctx,
            };
            let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| node.kind.run(&ctx)));
            let own = ctx.into_warnings();
            let seconds = t.elapsed().as_secs_f64();
            if let Some(bar) = node_bar {
                bar.bar.finish_and_clear();
            }
            let label = format!("`{}` ({})", node.id, node.kind.kind());
            let outcome = match result {
                Ok(Ok(outputs)) => check_outputs(node, outputs).and_then(|outputs| {
                    // A file replaced while the run went on (a capture being re-exported)
                    // would store one content's result under the other's key.
                    let changed = print.as_ref().map(|p| changed_files(node, p)).unwrap_or_default();
                    match changed.first() {
                        None => Ok(outputs),
                        Some(name) => Err(format!(
                            "node {label}: the file of parameter `{name}` changed while the run read it, so \
                             its result could be of either version and is not kept; run again once the file \
                             is written"
                        )),
                    }
                }),
                Ok(Err(e)) => Err(format!("node {label}: {e}")),
                Err(panic) => {
                    let what = panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default();
                    Err(format!(
                        "node {label} failed unexpectedly: {what} (this is a bug in the node; please report it)"
                    ))
                }
            };
            let mut cache_warning = None;
            let outcome = outcome.map(|outputs| {
                // Digests only where something can be looked up by them.
                let digests = match store {
                    Some(_) => outputs.iter().map(|(port, v)| (port.clone(), value_digest(v))).collect(),
                    None => Digests::new(),
                };
                let meta = Meta { digests, warnings: own.clone(), seconds };
                if let Some(store) = store {
                    // The entry, then what its key was made of (for `explain`).
                    match store.put(&key, &outputs, &meta) {
                        Err(e) => {
                            let msg = format!("node {label}: could not write its cache entry: {e}");
                            tracing::debug!("{msg}");
                            cache_warning = Some(msg);
                        }
                        Ok(()) => {
                            if let Some(print) = &print {
                                let _ = store.save_fingerprint(&key, print);
                            }
                        }
                    }
                }
                tracing::debug!("ran {label} in {seconds:.3} s");
                (shelve(outputs), meta)
            });
            let _ = tx.send(Message::Ran { i, seconds, outcome, own, cache_warning });
        });
    }

    fn handle<'s>(&mut self, message: Message, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        match message {
            Message::Loaded { i, seconds, result: Ok(entry) } => self.loaded(i, seconds, entry.outputs, scope, tx),
            Message::Loaded { i, result: Err(miss), .. } => {
                // Damaged, or removed by a concurrent gc since its meta was read: recompute.
                self.note_miss(i, &miss);
                self.must_run(i, scope, tx);
            }
            // Its digests were not known here yet: learn them first, then it is a loaded node.
            Message::Shared { i, seconds, entry } => {
                self.learn(i, entry.meta, scope, tx);
                self.loaded(i, seconds, entry.outputs, scope, tx);
            }
            // Look it up again: the entry may have come after all; if not, claim it.
            Message::LeaseFree { i } => self.look_up(i, scope, tx),
            Message::Ran { i, seconds, outcome, own, cache_warning } => {
                // The entry is written (or could not be): the key is free for other runs.
                self.leases[i] = None;
                self.seconds[i] = seconds;
                self.cache_warnings.extend(cache_warning);
                let id = self.plan.nodes[i].id.clone();
                match outcome {
                    Ok((values, meta)) => {
                        self.events.push(Event::Finished(id));
                        if let Some(bar) = &self.overall {
                            bar.inc(1);
                        }
                        self.values[i] = Some(Arc::new(values));
                        self.state[i] = State::Done;
                        self.ran[i] = true;
                        self.learn(i, meta, scope, tx);
                        self.wake_readers(i, scope, tx);
                    }
                    Err(msg) => {
                        self.events.push(Event::Failed(id));
                        self.state[i] = State::Failed;
                        self.warnings[i] = Some(own);
                        self.failed.insert(i, msg.clone());
                        self.errors.push(msg);
                    }
                }
            }
        }
    }

    /// `i`'s values were read from the cache: keep them and wake its readers.
    fn loaded<'s>(
        &mut self,
        i: usize,
        seconds: f64,
        outputs: StoredOutputs,
        scope: &rayon::Scope<'s>,
        tx: &Sender<Message>,
    ) where
        'a: 's,
    {
        self.seconds[i] = seconds;
        self.events.push(Event::Loaded(self.plan.nodes[i].id.clone()));
        self.values[i] = Some(Arc::new(shelve(outputs)));
        self.state[i] = State::Done;
        self.wake_readers(i, scope, tx);
    }

    /// `i`'s values are here: start the nodes waiting for them.
    fn wake_readers<'s>(&mut self, i: usize, scope: &rayon::Scope<'s>, tx: &Sender<Message>)
    where
        'a: 's,
    {
        for &d in &self.plan.dependents[i] {
            self.start_if_ready(d, scope, tx);
        }
    }

    fn finish(self, started: Instant) -> Result<RunOutput, RunError> {
        let plan = self.plan;
        let needed: Vec<usize> = plan.order.iter().copied().filter(|&i| self.needed[i]).collect();
        let status = |i: usize| match self.state[i] {
            State::Failed => Status::Failed,
            State::Done if self.ran[i] => Status::Ran,
            State::Done | State::Cached => Status::Cached,
            // Never keyed, or never given its inputs: something upstream failed.
            State::Waiting | State::Queued | State::Awaiting | State::Loading | State::Running => Status::Skipped,
        };
        let warnings = needed
            .iter()
            .flat_map(|&i| {
                let messages = self.warnings[i].iter().flatten();
                messages.map(move |m| Warning { node: plan.nodes[i].id.clone(), message: m.clone() })
            })
            .collect();
        let report = RunReport {
            graph: plan.graph_path.display().to_string(),
            seconds: started.elapsed().as_secs_f64(),
            nodes: needed
                .iter()
                .map(|&i| NodeReport {
                    id: plan.nodes[i].id.clone(),
                    kind: plan.nodes[i].kind.kind().to_string(),
                    status: status(i),
                    seconds: self.seconds[i],
                    compute_seconds: self.compute_seconds[i],
                    key: self.keys[i].map(|k| k.hex()).unwrap_or_default(),
                    error: self.failed.get(&i).cloned(),
                })
                .collect(),
            warnings,
            events: self.events,
            cache_warnings: self.cache_warnings,
        };
        let mut errors = self.errors;
        let mut out = Vec::new();
        for (i, port) in &plan.targets {
            // A target is missing only when its node failed or was skipped: the errors say why.
            let Some(values) = self.values[*i].as_ref() else { continue };
            match values.get(port) {
                Some(v) => out.push(Target {
                    index: *i,
                    node: plan.nodes[*i].id.clone(),
                    port: port.clone(),
                    value: v.clone(),
                }),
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
        Ok(RunOutput { report, targets: out })
    }
}

/// A node must produce every declared output, each of its declared type.
fn check_outputs(node: &crate::validate::PlanNode, outputs: StoredOutputs) -> Result<StoredOutputs, String> {
    for spec in &node.ports.outputs {
        match outputs.get(spec.name.as_ref()) {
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

/// A running node's line under the overall bar: a spinner with its elapsed time, which
/// becomes a bar with an estimate of the time left once the node reports its progress.
struct NodeBar {
    bar: ProgressBar,
    counting: std::sync::atomic::AtomicBool,
}

impl NodeBar {
    fn new(multi: &MultiProgress, label: &str) -> NodeBar {
        let bar = multi.add(ProgressBar::new_spinner());
        bar.set_style(ProgressStyle::with_template("  {spinner} {msg} {elapsed}").expect("valid template"));
        bar.set_message(label.to_string());
        bar.enable_steady_tick(std::time::Duration::from_millis(120));
        NodeBar { bar, counting: std::sync::atomic::AtomicBool::new(false) }
    }
}

impl bssrdf_api::ProgressSink for NodeBar {
    fn report(&self, done: u64, total: u64) {
        if !self.counting.swap(true, std::sync::atomic::Ordering::Relaxed) {
            self.bar.set_style(
                ProgressStyle::with_template("  {msg} {bar:24} {percent:>3}% {elapsed}, about {eta} left")
                    .expect("valid template"),
            );
        }
        if self.bar.length() != Some(total) {
            self.bar.set_length(total);
        }
        self.bar.set_position(done);
    }
}

fn progress_bars(enabled: bool) -> (Option<MultiProgress>, Option<ProgressBar>) {
    if !enabled {
        return (None, None);
    }
    let multi = MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
    // Its length grows as nodes are found to need running.
    let bar = multi.add(ProgressBar::new(0));
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} nodes {elapsed}").expect("valid template"));
    (Some(multi), Some(bar))
}

/// Output values by port, shared without copying between the nodes that read them.
type Shelf = BTreeMap<String, Arc<Value>>;

fn shelve(outputs: StoredOutputs) -> Shelf {
    outputs.into_iter().map(|(k, v)| (k, Arc::new(v))).collect()
}
