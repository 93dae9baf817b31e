//! `save_json`: a record as a pretty-printed JSON file.

use bssrdf_api::node::Outputs;
use bssrdf_api::{
    Files, Node, NodeError, OutputFile, ParamSpec, Params, PortSpec, Record, RunContext, Value, ValueType,
};
use serde::Deserialize;

pub struct SaveJson;

#[derive(Deserialize)]
struct P {
    file: String,
}

impl P {
    fn check(&self) -> Result<String, NodeError> {
        super::output_name("file", &self.file)
    }
}

impl Node for SaveJson {
    fn kind(&self) -> &'static str {
        "save_json"
    }
    fn doc(&self) -> &'static str {
        "Save a record (diagnostics, fitted parameters) as pretty-printed JSON under the output \
         folder, at the relative path `file` (written as given, so name it .json)."
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::input("record", ValueType::Record, "the record to save")]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![PortSpec::output("files", ValueType::Files, "the JSON file")]
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![ParamSpec::string("file", "out.json", "file name relative to the output folder")]
    }
    fn output_files(&self, params: &Params) -> Vec<String> {
        super::declared_files(params, |p: P| p.check().map(|file| vec![file]))
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        super::decode::<P>(params)?.check().map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let file = ctx.params::<P>()?.check()?;
        let record = ctx.input::<Record>("record")?;
        let bytes = super::json_bytes(&file, &record.0)?;
        Ok(Outputs::from([("files".to_string(), Value::from(Files(vec![OutputFile { name: file, bytes }])))]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::testutil::{run, s};

    #[test]
    fn writes_pretty_json_that_parses_back() {
        let record = serde_json::json!({"albedo": [0.99, 0.98, 0.97], "ok": true, "name": "apple"});
        let out =
            run(&SaveJson, &[("file", s("fit/params.json"))], vec![("record", Value::from(Record(record.clone())))])
                .unwrap();
        let Value::Files(files) = &out["files"] else { panic!() };
        assert_eq!(files.0.len(), 1);
        assert_eq!(files.0[0].name, "fit/params.json");
        let text = std::str::from_utf8(&files.0[0].bytes).unwrap();
        assert!(text.contains("\n  \"albedo\""), "{text}");
        assert_eq!(serde_json::from_str::<serde_json::Value>(text).unwrap(), record);
    }

    #[test]
    fn escaping_names_are_refused() {
        let rec = Value::from(Record(serde_json::json!({})));
        let err = run(&SaveJson, &[("file", s("/etc/x.json"))], vec![("record", rec)]).unwrap_err().message;
        assert!(err.contains("parameter `file`"), "{err}");
    }
}
