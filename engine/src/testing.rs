//! Helpers for tests and benchmarks that run graphs: an event log of what ran, what came
//! from the cache, and in which order, built from a run's [`RunReport`]; and [`fixtures`],
//! tiny node kinds that exercise the engine without any real pipeline node.
//!
//! ```no_run
//! # let report: bssrdf::execute::RunReport = unimplemented!();
//! let log = bssrdf::testing::EventLog::of(&report);
//! assert_eq!(log.ran(), ["basis", "solve"].map(String::from).into());
//! assert!(log.ran_before("basis", "solve"));
//! ```

use std::collections::BTreeSet;

use crate::execute::{Event, RunReport, Status};

pub struct EventLog<'a> {
    report: &'a RunReport,
}

impl<'a> EventLog<'a> {
    pub fn of(report: &'a RunReport) -> Self {
        EventLog { report }
    }
    /// Ids of the nodes that ran (computed) in this run.
    pub fn ran(&self) -> BTreeSet<String> {
        self.report.ids_with(Status::Ran)
    }
    /// Ids of the nodes that came from the cache.
    pub fn cached(&self) -> BTreeSet<String> {
        self.report.ids_with(Status::Cached)
    }
    /// Ids whose cache entry was found corrupt and recomputed.
    pub fn corrupt(&self) -> BTreeSet<String> {
        self.report
            .events
            .iter()
            .filter_map(|e| if let Event::Corrupt(id) = e { Some(id.clone()) } else { None })
            .collect()
    }
    /// Node ids in the order they started running.
    pub fn start_order(&self) -> Vec<String> {
        self.report
            .events
            .iter()
            .filter_map(|e| if let Event::Started(id) = e { Some(id.clone()) } else { None })
            .collect()
    }
    /// Whether `a` finished before `b` started.
    pub fn ran_before(&self, a: &str, b: &str) -> bool {
        let pos = |want: &dyn Fn(&Event) -> bool| self.report.events.iter().position(want);
        match (
            pos(&|e| matches!(e, Event::Finished(id) if id == a)),
            pos(&|e| matches!(e, Event::Started(id) if id == b)),
        ) {
            (Some(x), Some(y)) => x < y,
            _ => false,
        }
    }
}

/// Tiny node kinds over numbers: `number`, `add`, `times_ten`, `times_hundred`,
/// `save_number`, `file_size`, `describe`; for warnings `doubtful` (passes a number on,
/// warning of it) and `save_warnings` (writes the warnings upstream of it); for failures
/// `misbehave` (fails, panics or returns the wrong type).
pub mod fixtures {
    use bssrdf_api::{
        Files, Node, NodeError, OutputFile, Outputs, ParamSpec, Params, PortSpec, Record, Registry, RunContext, Scalar,
        Value, ValueType,
    };

    type Run = Box<dyn Fn(&RunContext) -> Result<Outputs, NodeError> + Send + Sync>;

    /// A fixture kind as data. The kinds differ only in their specs and their `run`, a
    /// closure so that one body serves `times_ten` and `times_hundred`; [`Spec::run`] makes
    /// a kind, so none is left without one.
    struct Fixture {
        spec: Spec,
        run: Run,
    }

    /// What a kind declares. Lists start empty and the hooks do what the trait's defaults
    /// do, so a kind states only what it has.
    struct Spec {
        kind: &'static str,
        doc: &'static str,
        inputs: Vec<PortSpec>,
        outputs: Vec<PortSpec>,
        params: Vec<ParamSpec>,
        check_params: fn(&Params) -> Result<(), NodeError>,
        output_files: fn(&Params) -> Vec<String>,
        reads_upstream_warnings: bool,
    }

    impl Spec {
        fn new(kind: &'static str, doc: &'static str) -> Self {
            Spec {
                kind,
                doc,
                inputs: Vec::new(),
                outputs: Vec::new(),
                params: Vec::new(),
                check_params: |_| Ok(()),
                output_files: |_| Vec::new(),
                reads_upstream_warnings: false,
            }
        }
        fn inputs(self, inputs: Vec<PortSpec>) -> Self {
            Spec { inputs, ..self }
        }
        fn outputs(self, outputs: Vec<PortSpec>) -> Self {
            Spec { outputs, ..self }
        }
        fn params(self, params: Vec<ParamSpec>) -> Self {
            Spec { params, ..self }
        }
        fn check_params(self, check_params: fn(&Params) -> Result<(), NodeError>) -> Self {
            Spec { check_params, ..self }
        }
        fn output_files(self, output_files: fn(&Params) -> Vec<String>) -> Self {
            Spec { output_files, ..self }
        }
        fn reads_upstream_warnings(self) -> Self {
            Spec { reads_upstream_warnings: true, ..self }
        }
        fn run(self, run: impl Fn(&RunContext) -> Result<Outputs, NodeError> + Send + Sync + 'static) -> Fixture {
            Fixture { spec: self, run: Box::new(run) }
        }
    }

    impl Node for Fixture {
        fn kind(&self) -> &'static str {
            self.spec.kind
        }
        fn doc(&self) -> &'static str {
            self.spec.doc
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            self.spec.inputs.clone()
        }
        fn outputs(&self) -> Vec<PortSpec> {
            self.spec.outputs.clone()
        }
        fn params(&self) -> Vec<ParamSpec> {
            self.spec.params.clone()
        }
        fn check_params(&self, params: &Params) -> Result<(), NodeError> {
            (self.spec.check_params)(params)
        }
        fn reads_upstream_warnings(&self) -> bool {
            self.spec.reads_upstream_warnings
        }
        fn output_files(&self, params: &Params) -> Vec<String> {
            (self.spec.output_files)(params)
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            (self.run)(ctx)
        }
    }

    fn scalar(ctx: &RunContext, port: &str) -> Result<f64, NodeError> {
        Ok(ctx.input::<Scalar>(port)?.0)
    }

    fn float(ctx: &RunContext, name: &str) -> f64 {
        match ctx.params.get(name) {
            Some(ron::Value::Number(n)) => n.into_f64(),
            _ => 0.0,
        }
    }

    fn out(port: &str, v: impl Into<Value>) -> Outputs {
        [(port.to_string(), v.into())].into()
    }

    fn number() -> Fixture {
        Spec::new("number", "A constant.")
            .outputs(vec![PortSpec::output("value", ValueType::Scalar, "the constant")])
            .params(vec![ParamSpec::float("value", 1.0, "the constant")])
            .run(|ctx| Ok(out("value", Scalar(float(ctx, "value")))))
    }

    fn add() -> Fixture {
        Spec::new("add", "a + b + bias.")
            .inputs(vec![
                PortSpec::input("a", ValueType::Scalar, "first"),
                PortSpec::optional("b", ValueType::Scalar, "second"),
            ])
            .outputs(vec![PortSpec::output("sum", ValueType::Scalar, "the sum")])
            .params(vec![ParamSpec::float("bias", 0.0, "added"), ParamSpec::int("count", 1, "a positive count")])
            .check_params(|params| match params.get("count") {
                Some(ron::Value::Number(n)) if n.into_f64() >= 1.0 => Ok(()),
                _ => Err(NodeError::param("count", "must be at least 1")),
            })
            .run(|ctx| {
                let b = ctx.optional_input::<Scalar>("b")?.map_or(0.0, |s| s.0);
                Ok(out("sum", Scalar(scalar(ctx, "a")? + b + float(ctx, "bias"))))
            })
    }

    /// `x * 10`, or `x * 100` under another kind name: for `--swap` tests.
    fn times(kind: &'static str, factor: f64) -> Fixture {
        Spec::new(kind, "Multiplies.")
            .inputs(vec![PortSpec::input("x", ValueType::Scalar, "input")])
            .outputs(vec![PortSpec::output("y", ValueType::Scalar, "output")])
            .run(move |ctx| Ok(out("y", Scalar(scalar(ctx, "x")? * factor))))
    }

    fn file_stem(params: &Params) -> String {
        match params.get("name") {
            Some(ron::Value::String(s)) => s.clone(),
            _ => "result".into(),
        }
    }

    fn save_number() -> Fixture {
        Spec::new("save_number", "Writes {name}.json.")
            .inputs(vec![PortSpec::input("value", ValueType::Scalar, "the number")])
            .outputs(vec![PortSpec::output("files", ValueType::Files, "the file")])
            .params(vec![ParamSpec::string("name", "result", "file stem")])
            .output_files(|params| vec![format!("{}.json", file_stem(params))])
            .run(|ctx| {
                let name = file_stem(ctx.params);
                let v = scalar(ctx, "value")?;
                let bytes = serde_json::to_vec(&serde_json::json!({ "value": v })).unwrap();
                Ok(out("files", Files(vec![OutputFile { name: format!("{name}.json"), bytes }])))
            })
    }

    fn file_size() -> Fixture {
        Spec::new("file_size", "The size of a file in bytes.")
            .outputs(vec![PortSpec::output("size", ValueType::Scalar, "bytes")])
            .params(vec![
                ParamSpec::path("path", "the file"),
                ParamSpec::bool("append_after_reading", false, "append a byte once read, as a writer might"),
            ])
            .run(|ctx| {
                let path = ctx.params.path("path").ok_or_else(|| NodeError::param("path", "is empty"))?;
                let bytes = std::fs::read(&path).map_err(|e| NodeError::file(&path, e))?;
                if matches!(ctx.params.get("append_after_reading"), Some(ron::Value::Bool(true))) {
                    let mut grown = bytes.clone();
                    grown.push(b'!');
                    std::fs::write(&path, grown).map_err(|e| NodeError::file(&path, e))?;
                }
                Ok(out("size", Scalar(bytes.len() as f64)))
            })
    }

    fn describe() -> Fixture {
        Spec::new("describe", "A record from a number.")
            .inputs(vec![PortSpec::input("value", ValueType::Scalar, "in")])
            .outputs(vec![PortSpec::output("record", ValueType::Record, "out")])
            .run(|ctx| Ok(out("record", Record(serde_json::json!({ "value": scalar(ctx, "value")? })))))
    }

    /// `y = x`, with the warning `message` (none when it is empty).
    fn doubtful() -> Fixture {
        Spec::new("doubtful", "Passes x on and warns of it.")
            .inputs(vec![PortSpec::input("x", ValueType::Scalar, "input")])
            .outputs(vec![PortSpec::output("y", ValueType::Scalar, "x")])
            .params(vec![ParamSpec::string("message", "x is doubtful", "the warning; empty: none")])
            .run(|ctx| {
                let x = scalar(ctx, "x")?;
                match ctx.params.get("message") {
                    Some(ron::Value::String(m)) if !m.is_empty() => ctx.warn(format!("{m} (x = {x})")),
                    _ => {}
                }
                Ok(out("y", Scalar(x)))
            })
    }

    /// Writes `warnings.json`: the warnings upstream of it, as `[node, message]` pairs.
    fn save_warnings() -> Fixture {
        Spec::new("save_warnings", "Writes warnings.json, the warnings of the nodes upstream.")
            .inputs(vec![PortSpec::input("value", ValueType::Scalar, "anything")])
            .outputs(vec![PortSpec::output("files", ValueType::Files, "warnings.json")])
            .reads_upstream_warnings()
            .run(|ctx| {
                let pairs: Vec<[&str; 2]> =
                    ctx.upstream_warnings().iter().map(|w| [w.node.as_str(), w.message.as_str()]).collect();
                let bytes = serde_json::to_vec(&pairs).unwrap();
                Ok(out("files", Files(vec![OutputFile { name: "warnings.json".into(), bytes }])))
            })
    }

    /// `y = x` when `how` is "none"; otherwise it returns an error ("fail"), panics
    /// ("panic") or puts a record on its scalar port ("wrong_type"): the engine must contain
    /// each.
    fn misbehave() -> Fixture {
        Spec::new("misbehave", "Passes x on, or fails in the way `how` names.")
            .inputs(vec![PortSpec::input("x", ValueType::Scalar, "input")])
            .outputs(vec![PortSpec::output("y", ValueType::Scalar, "x")])
            .params(vec![ParamSpec::choice(
                "how",
                &["none", "fail", "panic", "wrong_type"],
                "fail",
                "how to misbehave",
            )])
            .run(|ctx| {
                let x = scalar(ctx, "x")?;
                match ctx.params.get("how") {
                    Some(ron::Value::String(h)) if h == "fail" => Err(NodeError::new("told to fail")),
                    Some(ron::Value::String(h)) if h == "panic" => panic!("told to panic"),
                    Some(ron::Value::String(h)) if h == "wrong_type" => {
                        Ok(out("y", Record(serde_json::json!({ "x": x }))))
                    }
                    _ => Ok(out("y", Scalar(x))),
                }
            })
    }

    pub fn registry() -> Registry {
        let mut r = Registry::new();
        for fixture in [
            number(),
            add(),
            times("times_ten", 10.0),
            times("times_hundred", 100.0),
            save_number(),
            file_size(),
            describe(),
            doubtful(),
            save_warnings(),
            misbehave(),
        ] {
            r.register(fixture);
        }
        r
    }
}
