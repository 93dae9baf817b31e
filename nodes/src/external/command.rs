//! `command`: an external program as a node. Its parameters declare its typed ports and its
//! command line; the engine caches, swaps and reports it like any other kind.
//!
//! A run writes every input into a scratch folder in its exchange format ([`super::formats`]),
//! runs `argv` there with the placeholders replaced, waits at most `timeout` seconds, and
//! reads every declared output back, checking its type and contents. The program's stdout
//! and stderr go to the log line by line (target `command`); the last lines of stderr are
//! part of every error. The scratch folder is removed afterwards, whatever happened.
//!
//! The key is the engine's as for any node: the parameters (with `script` and `depends`
//! hashed by their contents, so editing a script reruns the node and renaming it does not)
//! and the digests of the inputs. The program itself (`python3`, its packages) is outside
//! the key: a result is assumed to follow from the script's bytes and the inputs alone.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use bssrdf_api::node::Outputs;
use bssrdf_api::{Node, NodeError, ParamSpec, Params, PortSpec, Ports, RunContext, ValueType};
use serde::Deserialize;

use super::formats;

pub struct CommandNode;

#[derive(Deserialize)]
struct P {
    inputs: Vec<String>,
    outputs: Vec<String>,
    argv: Vec<String>,
    script: String,
    depends: Vec<String>,
    values: Vec<String>,
    timeout: f64,
}

/// Lines of stderr quoted in an error.
const STDERR_TAIL: usize = 20;

/// How often a running program is checked for its end or its deadline.
const POLL: Duration = Duration::from_millis(5);

/// A port declaration `name: type`.
fn parse_port(param: &str, text: &str) -> Result<(String, ValueType), NodeError> {
    let (name, ty) = text.split_once(':').ok_or_else(|| {
        NodeError::param(param, format!("`{text}` is not `name: type` (for example \"matte: mask\")"))
    })?;
    let (name, ty) = (name.trim(), ty.trim());
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err(NodeError::param(param, format!("port name `{name}` must be letters, digits and _ only")));
    }
    let ty = ValueType::ALL.iter().copied().find(|t| t.name() == ty).ok_or_else(|| {
        let names: Vec<&str> = ValueType::ALL.iter().map(|t| t.name()).collect();
        NodeError::param(param, format!("unknown type `{ty}` of port `{name}`; the types are: {}", names.join(", ")))
    })?;
    Ok((name.to_string(), ty))
}

/// Parsed and checked parameters.
struct Spec {
    inputs: Vec<(String, ValueType)>,
    outputs: Vec<(String, ValueType)>,
    argv: Vec<String>,
    script: Option<PathBuf>,
    depends: Vec<PathBuf>,
    values: BTreeMap<String, String>,
    timeout: Duration,
}

impl P {
    fn check(self) -> Result<Spec, NodeError> {
        let ports = |param: &str, list: &[String]| -> Result<Vec<(String, ValueType)>, NodeError> {
            let ports: Vec<_> = list.iter().map(|t| parse_port(param, t)).collect::<Result<_, _>>()?;
            for (k, (name, _)) in ports.iter().enumerate() {
                if ports[..k].iter().any(|(n, _)| n == name) {
                    return Err(NodeError::param(param, format!("port `{name}` is declared twice")));
                }
            }
            Ok(ports)
        };
        let inputs = ports("inputs", &self.inputs)?;
        let outputs = ports("outputs", &self.outputs)?;
        if outputs.is_empty() {
            return Err(NodeError::param(
                "outputs",
                "declares no output; list what the program writes, for example [\"surface: surface\"]",
            ));
        }
        if self.argv.is_empty() || self.argv[0].trim().is_empty() {
            return Err(NodeError::param(
                "argv",
                "is empty; give the program and its arguments, for example [\"python3\", \"{script}\", \"{input.matte}\", \"{output.surface}\"]",
            ));
        }
        if !(self.timeout.is_finite() && self.timeout > 0.0) {
            return Err(NodeError::param(
                "timeout",
                format!("must be a positive number of seconds, got {}", self.timeout),
            ));
        }
        let mut values = BTreeMap::new();
        for v in &self.values {
            let (k, x) = v.split_once('=').ok_or_else(|| {
                NodeError::param("values", format!("`{v}` is not `name=value` (for example \"dome=0.5\")"))
            })?;
            values.insert(k.trim().to_string(), x.to_string());
        }
        let script = (!self.script.is_empty()).then(|| PathBuf::from(&self.script));
        if let Some(script) = &script {
            if !script.is_file() {
                return Err(NodeError::param("script", format!("{} is not a file", script.display())));
            }
        }
        let depends: Vec<PathBuf> = self.depends.iter().map(PathBuf::from).collect();
        if let Some(missing) = depends.iter().find(|d| !d.exists()) {
            return Err(NodeError::param("depends", format!("{} does not exist", missing.display())));
        }
        let spec = Spec {
            inputs,
            outputs,
            argv: self.argv,
            script,
            depends,
            values,
            timeout: Duration::from_secs_f64(self.timeout.min(1e9)),
        };
        // Every placeholder must name something: a typo is an error before anything runs.
        let scratch = Path::new("");
        for arg in &spec.argv {
            spec.substitute(arg, scratch)?;
        }
        Ok(spec)
    }
}

impl Spec {
    fn input_path(&self, scratch: &Path, name: &str, ty: ValueType) -> PathBuf {
        scratch.join("in").join(formats::file_name(ty, name))
    }

    fn output_path(&self, scratch: &Path, name: &str, ty: ValueType) -> PathBuf {
        scratch.join("out").join(formats::file_name(ty, name))
    }

    /// What placeholder `{name}` stands for in a run in `scratch`.
    fn placeholder(&self, name: &str, scratch: &Path) -> Result<String, NodeError> {
        let shown = |p: PathBuf| p.display().to_string();
        let port = |ports: &[(String, ValueType)], port: &str| ports.iter().find(|(n, _)| n == port).map(|(_, t)| *t);
        let found = match name.split_once('.') {
            None if name == "script" => self.script.clone().map(shown),
            None if name == "scratch" => Some(shown(scratch.to_path_buf())),
            None if name == "params" => Some(shown(scratch.join("params.json"))),
            Some(("input", p)) => port(&self.inputs, p).map(|ty| shown(self.input_path(scratch, p, ty))),
            Some(("output", p)) => port(&self.outputs, p).map(|ty| shown(self.output_path(scratch, p, ty))),
            Some(("depends", k)) => k.parse::<usize>().ok().and_then(|k| self.depends.get(k)).cloned().map(shown),
            Some(("value", k)) => self.values.get(k).cloned(),
            _ => None,
        };
        found.ok_or_else(|| {
            NodeError::param(
                "argv",
                format!(
                    "placeholder `{{{name}}}` names nothing: use {{input.PORT}}, {{output.PORT}} of the declared ports, \
                     {{script}} (when `script` is set), {{depends.K}}, {{value.NAME}} of `values`, {{scratch}} or \
                     {{params}}; write {{{{ and }}}} for literal braces"
                ),
            )
        })
    }

    /// `arg` with its placeholders replaced.
    fn substitute(&self, arg: &str, scratch: &Path) -> Result<String, NodeError> {
        let mut out = String::new();
        let mut rest = arg;
        while let Some(open) = rest.find(['{', '}']) {
            out.push_str(&rest[..open]);
            let tail = &rest[open..];
            if tail.starts_with("{{") || tail.starts_with("}}") {
                out.push_str(&tail[..1]);
                rest = &tail[2..];
                continue;
            }
            if tail.starts_with('}') {
                return Err(NodeError::param(
                    "argv",
                    format!("`{arg}` has a `}}` without its `{{`; write }}}} for one"),
                ));
            }
            let close = tail
                .find('}')
                .ok_or_else(|| NodeError::param("argv", format!("`{arg}` has a `{{` without its `}}`")))?;
            out.push_str(&self.placeholder(&tail[1..close], scratch)?);
            rest = &tail[close + 1..];
        }
        out.push_str(rest);
        Ok(out)
    }

    /// The command line as the user wrote it, for messages.
    fn shown(&self) -> String {
        self.argv.join(" ")
    }

    /// The JSON that `{params}` names: where everything is, and the values.
    fn params_json(&self, scratch: &Path) -> serde_json::Value {
        let files = |ports: &[(String, ValueType)], path: &dyn Fn(&str, ValueType) -> PathBuf| {
            ports
                .iter()
                .map(|(n, t)| {
                    (n.clone(), serde_json::json!({"type": t.name(), "path": path(n, *t).display().to_string()}))
                })
                .collect::<serde_json::Map<_, _>>()
        };
        serde_json::json!({
            "inputs": files(&self.inputs, &|n, t| self.input_path(scratch, n, t)),
            "outputs": files(&self.outputs, &|n, t| self.output_path(scratch, n, t)),
            "values": self.values,
            "script": self.script.as_ref().map(|p| p.display().to_string()),
            "depends": self.depends.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        })
    }
}

fn spec_of(params: &Params) -> Result<Spec, NodeError> {
    crate::io::decode::<P>(params)?.check()
}

/// Forward a program's stream to the log line by line, and keep its last lines.
fn drain(
    stream: impl Read + Send + 'static,
    node: String,
    stream_name: &'static str,
) -> std::thread::JoinHandle<Vec<String>> {
    std::thread::spawn(move || {
        let mut tail = std::collections::VecDeque::new();
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            tracing::info!(target: "command", node = %node, stream = stream_name, "{line}");
            if tail.len() == STDERR_TAIL {
                tail.pop_front();
            }
            tail.push_back(line);
        }
        tail.into()
    })
}

/// The error of a command: what happened, and the last lines of its stderr.
fn failure(spec: &Spec, what: String, stderr: &[String]) -> NodeError {
    let tail = if stderr.is_empty() {
        " Its stderr was empty.".to_string()
    } else {
        format!(" The last lines of its stderr:\n    {}", stderr.join("\n    "))
    };
    NodeError::new(format!("command `{}`: {what}.{tail}", spec.shown()))
}

fn run_spec(spec: &Spec, ctx: &RunContext) -> Result<Outputs, NodeError> {
    let scratch = tempfile::Builder::new()
        .prefix("bssrdf-command-")
        .tempdir()
        .map_err(|e| NodeError::new(format!("cannot make a scratch folder for the command: {e}")))?;
    let dir = scratch.path();
    for sub in ["in", "out"] {
        std::fs::create_dir(dir.join(sub))
            .map_err(|e| NodeError::file(&dir.join(sub), format!("cannot create: {e}")))?;
    }
    for (name, ty) in &spec.inputs {
        let value = ctx.inputs.get(name).ok_or_else(|| NodeError::input(name, "is not connected"))?;
        formats::write_value(value, &spec.input_path(dir, name, *ty))
            .map_err(|e| NodeError::input(name, format!("cannot be written for the command: {e}")))?;
    }
    let params_path = dir.join("params.json");
    std::fs::write(&params_path, spec.params_json(dir).to_string())
        .map_err(|e| NodeError::file(&params_path, format!("cannot write: {e}")))?;
    let argv: Vec<String> = spec.argv.iter().map(|a| spec.substitute(a, dir)).collect::<Result<_, _>>()?;
    tracing::debug!(node = ctx.node_id, ?argv, "running a command");
    let mut child = Process::new(&argv[0])
        .args(&argv[1..])
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            NodeError::new(format!(
                "command `{}`: cannot start `{}`: {e}; is it installed and on PATH?",
                spec.shown(),
                argv[0]
            ))
        })?;
    let out = drain(child.stdout.take().expect("piped"), ctx.node_id.to_string(), "stdout");
    let err = drain(child.stderr.take().expect("piped"), ctx.node_id.to_string(), "stderr");
    let deadline = Instant::now() + spec.timeout;
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break Some(status),
            Ok(None) if Instant::now() >= deadline => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            Ok(None) => std::thread::sleep(POLL),
            Err(e) => return Err(NodeError::new(format!("command `{}`: cannot wait for it: {e}", spec.shown()))),
        }
    };
    let _ = out.join();
    let stderr = err.join().unwrap_or_default();
    let Some(status) = status else {
        return Err(failure(
            spec,
            format!(
                "did not finish within `timeout` = {} s and was stopped; raise the timeout if it needs longer",
                spec.timeout.as_secs_f64()
            ),
            &stderr,
        ));
    };
    if !status.success() {
        let how = match status.code() {
            Some(code) => format!("exited with status {code}"),
            None => "was killed by a signal".to_string(),
        };
        return Err(failure(spec, how, &stderr));
    }
    let mut outputs = Outputs::new();
    for (name, ty) in &spec.outputs {
        let path = spec.output_path(dir, name, *ty);
        if !path.exists() {
            return Err(failure(
                spec,
                format!("finished but did not write its output `{name}` ({ty}) to {}", path.display()),
                &stderr,
            ));
        }
        let value = formats::read_value(*ty, &path).map_err(|e| {
            failure(spec, format!("wrote its output `{name}` ({ty}), which cannot be read: {e}"), &stderr)
        })?;
        outputs.insert(name.clone(), value);
    }
    Ok(outputs)
}

impl Node for CommandNode {
    fn kind(&self) -> &'static str {
        "command"
    }
    fn doc(&self) -> &'static str {
        "Run an external program as a node: a method of your own (a depth estimator, a light \
         detector, a solver) in any language, cached, swapped in (`--swap depth=command`) and \
         reported like a built-in kind. `inputs` and `outputs` declare its ports as \
         \"name: type\"; each input is written to a scratch folder in a standard format (images, \
         maps and surfaces as OpenEXR, masks as PNG, the rest as JSON: docs/command.md), `argv` \
         is run there with {input.NAME}, {output.NAME}, {script}, {depends.K}, {value.NAME}, \
         {scratch} and {params} (a JSON file listing them all) replaced, and every output is read \
         back and checked. `script` and `depends` enter the key by their contents: editing them \
         reruns the node, moving them does not. A non-zero exit, a timeout, a missing or \
         unreadable output is an error that quotes the end of the program's stderr; its stdout \
         and stderr go to the log (RUST_LOG=command=info)."
    }
    fn version(&self) -> u32 {
        // The formats read profiles as load_profile does, and derive normals as shape/ does.
        bssrdf_api::compose_version(
            1,
            &[
                formats::VERSION,
                crate::imageio::VERSION,
                crate::shape::VERSION,
                crate::io::load_profile::LoadProfile.version(),
                crate::io::save_profile::SaveProfile.version(),
            ],
        )
    }
    fn inputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn outputs(&self) -> Vec<PortSpec> {
        vec![]
    }
    fn ports(&self, params: &Params) -> Result<Ports, NodeError> {
        let spec = spec_of(params)?;
        let ports = |list: Vec<(String, ValueType)>, required| {
            list.into_iter()
                .map(|(n, t)| PortSpec::named(n, t, required, "declared by the node's parameters"))
                .collect()
        };
        Ok(Ports { inputs: ports(spec.inputs, true), outputs: ports(spec.outputs, true) })
    }
    fn params(&self) -> Vec<ParamSpec> {
        vec![
            ParamSpec::string_list("inputs", &[], "input ports, each \"name: type\" (for example \"matte: mask\")"),
            ParamSpec::string_list(
                "outputs",
                &[],
                "output ports, each \"name: type\" (for example \"surface: surface\")",
            ),
            ParamSpec::string_list(
                "argv",
                &[],
                "the program and its arguments, with placeholders {input.NAME}, {output.NAME}, {script}, \
                 {depends.K}, {value.NAME}, {scratch}, {params}",
            ),
            ParamSpec::path("script", "the program's main file ({script}): hashed into the key by its contents"),
            ParamSpec::path_list(
                "depends",
                "other files the result depends on ({depends.K}): hashed by their contents",
            ),
            ParamSpec::string_list("values", &[], "settings \"name=value\" for {value.NAME} and params.json"),
            ParamSpec::float("timeout", 600.0, "seconds before the program is stopped and the node fails"),
        ]
    }
    fn check_params(&self, params: &Params) -> Result<(), NodeError> {
        spec_of(params).map(|_| ())
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let spec = spec_of(ctx.params)?;
        run_spec(&spec, ctx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{num, run, string};
    use bssrdf_api::{Scalar, Value};

    fn list(items: &[&str]) -> ron::Value {
        ron::Value::Seq(items.iter().map(|s| string(s)).collect())
    }

    /// A `sh -c SCRIPT` command with one scalar input `x` and one scalar output `y`.
    fn shell(script: &str, extra: &[(&str, ron::Value)]) -> Result<Outputs, NodeError> {
        let mut params = vec![
            ("inputs", list(&["x: scalar"])),
            ("outputs", list(&["y: scalar"])),
            ("argv", list(&["sh", "-c", script, "sh", "{input.x}", "{output.y}"])),
        ];
        params.extend(extra.iter().cloned());
        run(&CommandNode, &params, vec![("x", Value::Scalar(Scalar(2.5)))])
    }

    fn mask() -> Value {
        Value::from(crate::pairs::testing::sphere(15, 1.0, 6.0).mask)
    }

    /// `cp` of a mask input `m` to the output `output` ("name: type").
    fn copy_mask(output: &str) -> Result<Outputs, NodeError> {
        let port = output.split(':').next().unwrap();
        let argv = ["cp".to_string(), "{input.m}".to_string(), format!("{{output.{port}}}")];
        let params = [
            ("inputs", list(&["m: mask"])),
            ("outputs", list(&[output])),
            ("argv", list(&argv.iter().map(String::as_str).collect::<Vec<_>>())),
        ];
        run(&CommandNode, &params, vec![("m", mask())])
    }

    #[test]
    fn a_program_reads_its_inputs_and_writes_its_outputs() {
        let out = shell(r#"x=$(cat "$1"); echo "$x" > /dev/stderr; echo "[$x, 1]" > "$2.tmp"; echo 4.25 > "$2""#, &[])
            .unwrap();
        assert_eq!(out["y"], Value::Scalar(Scalar(4.25)));
        assert_eq!(copy_mask("n: mask").unwrap()["n"], mask());
    }

    #[test]
    fn a_failing_program_is_an_error_with_its_exit_status_and_its_stderr() {
        let e = shell("echo first >&2; echo 'Traceback: no module named numpy' >&2; exit 3", &[]).unwrap_err().message;
        assert!(e.contains("command `sh -c") && e.contains("exited with status 3"), "{e}");
        assert!(e.contains("no module named numpy") && e.contains("first"), "{e}");
    }

    #[test]
    fn a_program_past_its_timeout_is_stopped() {
        let started = Instant::now();
        let e = shell("echo waiting >&2; exec sleep 30", &[("timeout", num(0.3))]).unwrap_err().message;
        assert!(e.contains("did not finish within `timeout` = 0.3 s") && e.contains("waiting"), "{e}");
        assert!(started.elapsed() < Duration::from_secs(20), "the program was not stopped");
    }

    #[test]
    fn a_missing_or_malformed_output_is_an_error_naming_the_port() {
        let e = shell("true", &[]).unwrap_err().message;
        assert!(e.contains("did not write its output `y` (scalar)") && e.contains("y.json"), "{e}");
        let e = shell(r#"echo '"three"' > "$2""#, &[]).unwrap_err().message;
        assert!(e.contains("output `y` (scalar), which cannot be read") && e.contains("is not a number"), "{e}");
        // An output of another type than declared: a mask where a surface is due.
        let e = copy_mask("s: surface").unwrap_err().message;
        assert!(e.contains("output `s` (surface), which cannot be read") && e.contains("s.exr"), "{e}");
    }

    #[test]
    fn a_program_that_cannot_start_says_so() {
        let e = run(
            &CommandNode,
            &[("outputs", list(&["y: scalar"])), ("argv", list(&["no-such-program-anywhere", "{output.y}"]))],
            vec![],
        )
        .unwrap_err()
        .message;
        assert!(e.contains("cannot start `no-such-program-anywhere`") && e.contains("PATH"), "{e}");
    }

    #[test]
    fn bad_declarations_are_errors_before_anything_runs() {
        let check = |params: &[(&str, ron::Value)]| {
            CommandNode.check_params(&crate::testing::params(&CommandNode, params)).unwrap_err().message
        };
        let argv = ("argv", list(&["true"]));
        let out = ("outputs", list(&["y: scalar"]));
        let e = check(std::slice::from_ref(&argv));
        assert!(e.contains("`outputs`") && e.contains("declares no output"), "{e}");
        let e = check(&[argv.clone(), ("outputs", list(&["y: scalr"]))]);
        assert!(e.contains("unknown type `scalr`") && e.contains("scalar"), "{e}");
        let e = check(&[argv.clone(), ("outputs", list(&["y"]))]);
        assert!(e.contains("is not `name: type`"), "{e}");
        let e = check(&[argv.clone(), ("outputs", list(&["y: scalar", "y: image"]))]);
        assert!(e.contains("declared twice"), "{e}");
        let e = check(&[out.clone(), ("argv", list(&["cat", "{input.x}"]))]);
        assert!(e.contains("placeholder `{input.x}` names nothing"), "{e}");
        let e = check(&[out.clone(), ("argv", list(&["cat", "{script}"]))]);
        assert!(e.contains("placeholder `{script}`"), "{e}");
        let e = check(&[out.clone(), ("argv", list(&["echo", "{oops"]))]);
        assert!(e.contains("without its `}`"), "{e}");
        let e = check(&[out.clone(), argv.clone(), ("timeout", num(0.0))]);
        assert!(e.contains("`timeout`"), "{e}");
        let e = check(&[out.clone(), argv.clone(), ("script", string("/no/such/script.py"))]);
        assert!(e.contains("`script`") && e.contains("/no/such/script.py"), "{e}");
        let e = check(&[out, argv, ("values", list(&["dome"]))]);
        assert!(e.contains("`values`") && e.contains("name=value"), "{e}");
    }

    #[test]
    fn placeholders_are_replaced_and_double_braces_kept() {
        let p = crate::testing::params(
            &CommandNode,
            &[
                ("inputs", list(&["m: mask"])),
                ("outputs", list(&["s: surface"])),
                ("argv", list(&["x"])),
                ("values", list(&["dome=0.5"])),
            ],
        );
        let spec = spec_of(&p).unwrap();
        let at = Path::new("/scratch");
        let got = spec.substitute("--in={input.m} --out={output.s} {{k}} {value.dome} {params}", at).unwrap();
        assert_eq!(got, "--in=/scratch/in/m.png --out=/scratch/out/s.exr {k} 0.5 /scratch/params.json");
        let ports = CommandNode.ports(&p).unwrap();
        assert_eq!((ports.inputs[0].name.as_ref(), ports.inputs[0].ty), ("m", ValueType::Mask));
        assert_eq!((ports.outputs[0].name.as_ref(), ports.outputs[0].ty), ("s", ValueType::Surface));
    }
}
