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
        Files, Node, NodeError, OutputFile, Outputs, ParamSpec, PortSpec, Record, Registry, RunContext, Scalar, Value,
        ValueType,
    };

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

    pub struct Number;
    impl Node for Number {
        fn kind(&self) -> &'static str {
            "number"
        }
        fn doc(&self) -> &'static str {
            "A constant."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("value", ValueType::Scalar, "the constant")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![ParamSpec::float("value", 1.0, "the constant")]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            Ok(out("value", Scalar(float(ctx, "value"))))
        }
    }

    pub struct Add;
    impl Node for Add {
        fn kind(&self) -> &'static str {
            "add"
        }
        fn doc(&self) -> &'static str {
            "a + b + bias."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("a", ValueType::Scalar, "first"), PortSpec::optional("b", ValueType::Scalar, "second")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("sum", ValueType::Scalar, "the sum")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![ParamSpec::float("bias", 0.0, "added"), ParamSpec::int("count", 1, "a positive count")]
        }
        fn check_params(&self, params: &bssrdf_api::Params) -> Result<(), NodeError> {
            match params.get("count") {
                Some(ron::Value::Number(n)) if n.into_f64() >= 1.0 => Ok(()),
                _ => Err(NodeError::param("count", "must be at least 1")),
            }
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let b = ctx.optional_input::<Scalar>("b")?.map_or(0.0, |s| s.0);
            Ok(out("sum", Scalar(scalar(ctx, "a")? + b + float(ctx, "bias"))))
        }
    }

    /// `x * 10`, or `x * 100` under another kind name: for `--swap` tests.
    pub struct Times(pub &'static str, pub f64);
    impl Node for Times {
        fn kind(&self) -> &'static str {
            self.0
        }
        fn doc(&self) -> &'static str {
            "Multiplies."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("x", ValueType::Scalar, "input")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("y", ValueType::Scalar, "output")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            Ok(out("y", Scalar(scalar(ctx, "x")? * self.1)))
        }
    }

    pub struct Save;
    fn file_stem(params: &bssrdf_api::Params) -> String {
        match params.get("name") {
            Some(ron::Value::String(s)) => s.clone(),
            _ => "result".into(),
        }
    }

    impl Node for Save {
        fn kind(&self) -> &'static str {
            "save_number"
        }
        fn doc(&self) -> &'static str {
            "Writes {name}.json."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("value", ValueType::Scalar, "the number")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("files", ValueType::Files, "the file")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![ParamSpec::string("name", "result", "file stem")]
        }
        fn output_files(&self, params: &bssrdf_api::Params) -> Vec<String> {
            vec![format!("{}.json", file_stem(params))]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let name = file_stem(ctx.params);
            let v = scalar(ctx, "value")?;
            let bytes = serde_json::to_vec(&serde_json::json!({ "value": v })).unwrap();
            Ok(out("files", Files(vec![OutputFile { name: format!("{name}.json"), bytes }])))
        }
    }

    pub struct ReadFile;
    impl Node for ReadFile {
        fn kind(&self) -> &'static str {
            "file_size"
        }
        fn doc(&self) -> &'static str {
            "The size of a file in bytes."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("size", ValueType::Scalar, "bytes")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![
                ParamSpec::path("path", "the file"),
                ParamSpec::bool("append_after_reading", false, "append a byte once read, as a writer might"),
            ]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let path = ctx.params.path("path").ok_or_else(|| NodeError::param("path", "is empty"))?;
            let bytes = std::fs::read(&path).map_err(|e| NodeError::file(&path, e))?;
            if matches!(ctx.params.get("append_after_reading"), Some(ron::Value::Bool(true))) {
                let mut grown = bytes.clone();
                grown.push(b'!');
                std::fs::write(&path, grown).map_err(|e| NodeError::file(&path, e))?;
            }
            Ok(out("size", Scalar(bytes.len() as f64)))
        }
    }

    pub struct Describe;
    impl Node for Describe {
        fn kind(&self) -> &'static str {
            "describe"
        }
        fn doc(&self) -> &'static str {
            "A record from a number."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("value", ValueType::Scalar, "in")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("record", ValueType::Record, "out")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            Ok(out("record", Record(serde_json::json!({ "value": scalar(ctx, "value")? }))))
        }
    }

    /// `y = x`, with the warning `message` (none when it is empty).
    pub struct Doubtful;
    impl Node for Doubtful {
        fn kind(&self) -> &'static str {
            "doubtful"
        }
        fn doc(&self) -> &'static str {
            "Passes x on and warns of it."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("x", ValueType::Scalar, "input")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("y", ValueType::Scalar, "x")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![ParamSpec::string("message", "x is doubtful", "the warning; empty: none")]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let x = scalar(ctx, "x")?;
            match ctx.params.get("message") {
                Some(ron::Value::String(m)) if !m.is_empty() => ctx.warn(format!("{m} (x = {x})")),
                _ => {}
            }
            Ok(out("y", Scalar(x)))
        }
    }

    /// Writes `warnings.json`: the warnings upstream of it, as `[node, message]` pairs.
    pub struct SaveWarnings;
    impl Node for SaveWarnings {
        fn kind(&self) -> &'static str {
            "save_warnings"
        }
        fn doc(&self) -> &'static str {
            "Writes warnings.json, the warnings of the nodes upstream."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("value", ValueType::Scalar, "anything")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("files", ValueType::Files, "warnings.json")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![]
        }
        fn reads_upstream_warnings(&self) -> bool {
            true
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let pairs: Vec<[&str; 2]> =
                ctx.upstream_warnings().iter().map(|w| [w.node.as_str(), w.message.as_str()]).collect();
            let bytes = serde_json::to_vec(&pairs).unwrap();
            Ok(out("files", Files(vec![OutputFile { name: "warnings.json".into(), bytes }])))
        }
    }

    /// `y = x` when `how` is "none"; otherwise it returns an error ("fail"), panics
    /// ("panic") or puts a record on its scalar port ("wrong_type"): the engine must contain
    /// each.
    pub struct Misbehave;
    impl Node for Misbehave {
        fn kind(&self) -> &'static str {
            "misbehave"
        }
        fn doc(&self) -> &'static str {
            "Passes x on, or fails in the way `how` names."
        }
        fn version(&self) -> u32 {
            1
        }
        fn inputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::input("x", ValueType::Scalar, "input")]
        }
        fn outputs(&self) -> Vec<PortSpec> {
            vec![PortSpec::output("y", ValueType::Scalar, "x")]
        }
        fn params(&self) -> Vec<ParamSpec> {
            vec![ParamSpec::choice("how", &["none", "fail", "panic", "wrong_type"], "fail", "how to misbehave")]
        }
        fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
            let x = scalar(ctx, "x")?;
            match ctx.params.get("how") {
                Some(ron::Value::String(h)) if h == "fail" => Err(NodeError::new("told to fail")),
                Some(ron::Value::String(h)) if h == "panic" => panic!("told to panic"),
                Some(ron::Value::String(h)) if h == "wrong_type" => Ok(out("y", Record(serde_json::json!({ "x": x })))),
                _ => Ok(out("y", Scalar(x))),
            }
        }
    }

    pub fn registry() -> Registry {
        let mut r = Registry::new();
        r.register(Number);
        r.register(Add);
        r.register(Times("times_ten", 10.0));
        r.register(Times("times_hundred", 100.0));
        r.register(Save);
        r.register(ReadFile);
        r.register(Describe);
        r.register(Doubtful);
        r.register(SaveWarnings);
        r.register(Misbehave);
        r
    }
}
