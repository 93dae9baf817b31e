//! `bssrdf._bssrdf`: the engine and the pipeline's node kinds for Python. The Python package
//! (`python/bssrdf/__init__.py`) wraps these functions in its documented API.
//!
//! Values cross as numpy arrays (grids: images and normals H x W x 3 float32, maps H x W
//! float32, masks H x W bool) and as dicts (surfaces and irradiance of arrays; light sets,
//! profiles, records as their JSON documents, the formats of `docs/command.md`). Node kinds
//! written in Python are kept in a process-wide list and registered beside the built-in ones
//! for every call; the engine runs them on its worker threads, each call taking the GIL.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use bssrdf::execute::{self, RunOptions};
use bssrdf::session::{RunConfig, Session};
use bssrdf_api::node::Outputs;
use bssrdf_api::{
    DistanceUnit, Files, Grid, Irradiance, LinearSystem, Node, NodeError, NormalMap, OutputFile, ParamSpec, ParamType,
    PortSpec, Record, RunContext, Scalar, Value, ValueType,
};
use bssrdf_nodes::external::formats;
use numpy::{PyArray1, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

/// A node kind written in Python.
struct PyKind {
    kind: &'static str,
    doc: &'static str,
    version: u32,
    inputs: Vec<(String, ValueType)>,
    outputs: Vec<(String, ValueType)>,
    params: Vec<ParamSpec>,
    function: Py<PyAny>,
}

/// The Python kinds registered so far in this process.
static PY_KINDS: Mutex<Vec<Arc<PyKind>>> = Mutex::new(Vec::new());

/// Kinds, parameter names and docs live as long as the process: a registry hands them out as
/// `&'static str`. Each registration leaks its few strings once.
fn leak(s: String) -> &'static str {
    Box::leak(s.into_boxed_str())
}

struct Shared(Arc<PyKind>);

impl Node for Shared {
    fn kind(&self) -> &'static str {
        self.0.kind
    }
    fn doc(&self) -> &'static str {
        self.0.doc
    }
    fn version(&self) -> u32 {
        self.0.version
    }
    fn inputs(&self) -> Vec<PortSpec> {
        let k = &self.0;
        k.inputs.iter().map(|(n, t)| PortSpec::named(n.clone(), *t, true, "an input of a Python node")).collect()
    }
    fn outputs(&self) -> Vec<PortSpec> {
        let k = &self.0;
        k.outputs.iter().map(|(n, t)| PortSpec::named(n.clone(), *t, true, "an output of a Python node")).collect()
    }
    fn params(&self) -> Vec<ParamSpec> {
        self.0.params.clone()
    }
    fn run(&self, ctx: &RunContext) -> Result<Outputs, NodeError> {
        let k = &self.0;
        Python::attach(|py| -> Result<Outputs, NodeError> {
            let py_err = |e: PyErr| NodeError::new(format!("the Python function raised {}", describe(py, &e)));
            let kwargs = PyDict::new(py);
            for (name, _) in &k.inputs {
                let value = ctx.inputs.get(name).ok_or_else(|| NodeError::input(name, "is not connected"))?;
                kwargs.set_item(name, to_py(py, value).map_err(py_err)?).map_err(py_err)?;
            }
            for (name, value) in &ctx.params.values {
                kwargs.set_item(name, ron_to_py(py, value).map_err(py_err)?).map_err(py_err)?;
            }
            let result = k.function.bind(py).call((), Some(&kwargs)).map_err(py_err)?;
            let mut outputs = Outputs::new();
            // A dict keyed by every output's name is the outputs; with one output, anything
            // else (a surface's dict too) is that output's value.
            let by_name = match result.downcast::<PyDict>() {
                Ok(d) => k.outputs.iter().all(|(n, _)| d.contains(n).unwrap_or(false)),
                Err(_) => false,
            };
            if k.outputs.len() == 1 && !by_name {
                let (name, ty) = &k.outputs[0];
                let value = from_py(py, *ty, &result).map_err(|e| {
                    NodeError::new(format!("its return value as output `{name}` ({ty}): {}", describe(py, &e)))
                })?;
                outputs.insert(name.clone(), value);
                return Ok(outputs);
            }
            let dict = result.downcast::<PyDict>().map_err(|_| {
                NodeError::new(
                    "the Python function must return a dict of its outputs by name (or the value of its one output)",
                )
            })?;
            for (name, ty) in &k.outputs {
                let item = dict
                    .get_item(name)
                    .map_err(py_err)?
                    .ok_or_else(|| NodeError::new(format!("the Python function returned no output `{name}` ({ty})")))?;
                let value = from_py(py, *ty, &item)
                    .map_err(|e| NodeError::new(format!("its output `{name}` ({ty}): {}", describe(py, &e))))?;
                outputs.insert(name.clone(), value);
            }
            Ok(outputs)
        })
    }
}

/// An exception as one line: its type and message.
fn describe(py: Python, e: &PyErr) -> String {
    let ty = e.get_type(py).name().map(|n| n.to_string()).unwrap_or_else(|_| "an exception".into());
    format!("{ty}: {}", e.value(py))
}

fn value_type(name: &str) -> PyResult<ValueType> {
    ValueType::ALL.iter().copied().find(|t| t.name() == name).ok_or_else(|| {
        let names: Vec<&str> = ValueType::ALL.iter().map(|t| t.name()).collect();
        PyValueError::new_err(format!("unknown value type `{name}`; the types are: {}", names.join(", ")))
    })
}

fn registry() -> bssrdf_api::Registry {
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    for kind in PY_KINDS.lock().expect("not poisoned").iter() {
        if registry.get(kind.kind).is_none() {
            registry.register(Shared(kind.clone()));
        }
    }
    registry
}

/// A parameter's declaration from its Python default.
fn param_spec(py: Python, name: &'static str, default: &Bound<PyAny>) -> PyResult<ParamSpec> {
    let doc = "a parameter of a Python node";
    if default.is_instance_of::<pyo3::types::PyBool>() {
        return Ok(ParamSpec::bool(name, default.extract()?, doc));
    }
    if default.is_instance_of::<pyo3::types::PyInt>() {
        return Ok(ParamSpec::int(name, default.extract()?, doc));
    }
    if default.is_instance_of::<pyo3::types::PyFloat>() {
        return Ok(ParamSpec::float(name, default.extract()?, doc));
    }
    if default.is_instance_of::<pyo3::types::PyString>() {
        let text: String = default.extract()?;
        return Ok(ParamSpec { name, ty: ParamType::String, default: ron::Value::String(text), doc });
    }
    if let Ok(items) = default.extract::<Vec<f64>>() {
        if default.is_instance_of::<pyo3::types::PyTuple>() && items.len() == 3 {
            return Ok(ParamSpec::vec3(name, [items[0], items[1], items[2]], doc));
        }
        return Ok(ParamSpec::float_list(name, &items, doc));
    }
    if let Ok(items) = default.extract::<Vec<String>>() {
        let v = items.into_iter().map(ron::Value::String).collect();
        return Ok(ParamSpec { name, ty: ParamType::StringList, default: ron::Value::Seq(v), doc });
    }
    let _ = py;
    Err(PyTypeError::new_err(format!(
        "parameter `{name}`: the default must be a bool, int, float, str, a 3-tuple or list of numbers, or a list \
         of str, found {}",
        default.get_type().name()?
    )))
}

/// Register a node kind whose `run` calls `function(**inputs, **params)`.
#[pyfunction]
#[pyo3(signature = (kind, function, inputs, outputs, params, version, source, doc))]
#[allow(clippy::too_many_arguments)]
fn register(
    py: Python,
    kind: String,
    function: Py<PyAny>,
    inputs: Vec<(String, String)>,
    outputs: Vec<(String, String)>,
    params: &Bound<PyDict>,
    version: u32,
    source: String,
    doc: String,
) -> PyResult<()> {
    if kind.is_empty() || !kind.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_') {
        return Err(PyValueError::new_err(format!("kind `{kind}` must be snake_case: a-z, 0-9 and _")));
    }
    let mut built_in = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut built_in);
    if built_in.get(&kind).is_some() {
        return Err(PyValueError::new_err(format!("kind `{kind}` is a built-in kind; choose another name")));
    }
    let ports = |list: Vec<(String, String)>| -> PyResult<Vec<(String, ValueType)>> {
        list.into_iter().map(|(n, t)| Ok((n, value_type(&t)?))).collect()
    };
    let (inputs, outputs) = (ports(inputs)?, ports(outputs)?);
    if outputs.is_empty() {
        return Err(PyValueError::new_err(format!("kind `{kind}` declares no output")));
    }
    let mut specs = Vec::new();
    for (name, default) in params.iter() {
        let name: String = name.extract()?;
        if inputs.iter().any(|(n, _)| *n == name) {
            return Err(PyValueError::new_err(format!("`{name}` is both an input and a parameter of `{kind}`")));
        }
        specs.push(param_spec(py, leak(name), &default)?);
    }
    // The function's source is part of its version, so editing it reruns its nodes.
    let digest = blake3::hash(source.as_bytes());
    let version =
        bssrdf_api::compose_version(version, &[u32::from_le_bytes(digest.as_bytes()[..4].try_into().unwrap())]);
    let entry =
        Arc::new(PyKind { kind: leak(kind), doc: leak(doc), version, inputs, outputs, params: specs, function });
    let mut kinds = PY_KINDS.lock().expect("not poisoned");
    kinds.retain(|k| k.kind != entry.kind);
    kinds.push(entry);
    Ok(())
}

fn session(cwd: Option<PathBuf>) -> Session {
    let mut session = Session::new(registry());
    if let Some(cwd) = cwd {
        session.cwd = cwd;
    }
    session
}

/// The catalogue of every kind as its JSON text (`bssrdf nodes --json`).
#[pyfunction]
fn catalogue() -> PyResult<String> {
    bssrdf::catalog::catalogue(&registry(), None, true).ok_or_else(|| PyRuntimeError::new_err("no catalogue"))
}

/// Every problem of a graph with these overrides, one per line; empty when it is valid.
#[pyfunction]
fn check(py: Python, graph: PathBuf, sets: Vec<String>, swaps: Vec<String>) -> String {
    py.detach(|| {
        let session = session(None);
        match session.plan(&session.request(&graph, &sets, &swaps)) {
            Ok(_) => String::new(),
            Err(e) => e.to_string(),
        }
    })
}

/// Run a graph. Returns (report JSON text, outputs by "node.port", error message or None).
#[pyfunction]
#[pyo3(signature = (graph, sets, swaps, out, cache_dir, cache_url, outputs))]
#[allow(clippy::too_many_arguments)]
fn run<'py>(
    py: Python<'py>,
    graph: PathBuf,
    sets: Vec<String>,
    swaps: Vec<String>,
    out: Option<PathBuf>,
    cache_dir: Option<PathBuf>,
    cache_url: Option<String>,
    outputs: Option<Vec<String>>,
) -> PyResult<(String, Bound<'py, PyDict>, Option<String>)> {
    let cache = Cache { dir: cache_dir, url: cache_url };
    let ran = py.detach(|| run_graph(&graph, &sets, &swaps, out.as_deref(), &cache, outputs.as_deref()));
    let (report, targets, error) = ran.map_err(PyValueError::new_err)?;
    let values = PyDict::new(py);
    for (name, value) in targets {
        values.set_item(name, to_py(py, &value)?)?;
    }
    Ok((report, values, error))
}

type Ran = (String, Vec<(String, Arc<Value>)>, Option<String>);

/// Where a run keeps its results: the local folder and the remote tier behind it.
struct Cache {
    dir: Option<PathBuf>,
    url: Option<String>,
}

fn run_graph(
    graph: &Path,
    sets: &[String],
    swaps: &[String],
    out: Option<&Path>,
    cache: &Cache,
    wanted: Option<&[String]>,
) -> Result<Ran, String> {
    let session = session(None);
    let request = session.request(graph, sets, swaps);
    let mut plan = session.plan(&request).map_err(|e| e.to_string())?;
    // Every port of every node, or the ports asked for, besides the graph's own targets.
    let mut targets = plan.targets.clone();
    match wanted {
        None => {
            for (i, node) in plan.nodes.iter().enumerate() {
                targets.extend(node.ports.outputs.iter().map(|p| (i, p.name.to_string())));
            }
        }
        Some(list) => {
            for want in list {
                let (id, port) =
                    want.split_once('.').ok_or_else(|| format!("outputs: `{want}` is not \"node.port\""))?;
                let i = plan.index_of(id).ok_or_else(|| format!("outputs: the graph has no node `{id}`"))?;
                if !plan.nodes[i].ports.outputs.iter().any(|p| p.name == port) {
                    return Err(format!("outputs: node `{id}` has no output `{port}`"));
                }
                targets.push((i, port.to_string()));
            }
        }
    }
    targets.sort();
    targets.dedup();
    plan.targets = targets;
    let config = RunConfig { cache_dir: cache.dir.clone(), cache_url: cache.url.clone(), ..Default::default() };
    let store = session.open_store(&request, &config).map_err(|e| e.to_string())?;
    let outcome = execute::run(&plan, &RunOptions { store: store.as_ref(), progress: false });
    let (report, values, error) = match outcome {
        Ok(o) => (o.report, o.targets, None),
        Err(e) => {
            let message = e.to_string();
            (*e.report, e.targets, Some(message))
        }
    };
    if let Some(dir) = out {
        bssrdf::session::write_outputs(&plan, &report, &values, dir).map_err(|e| e.to_string())?;
    }
    let text = serde_json::to_string(&report).map_err(|e| e.to_string())?;
    Ok((text, values.into_iter().map(|t| (format!("{}.{}", t.node, t.port), t.value)).collect(), error))
}

/// JSON text of a Python value, numpy arrays as lists.
fn dumps(py: Python, obj: &Bound<PyAny>) -> PyResult<String> {
    // Compiled once per process: every Python node's return value passes through it.
    static DUMPS: pyo3::sync::PyOnceLock<Py<PyAny>> = pyo3::sync::PyOnceLock::new();
    let dumps = DUMPS.get_or_try_init(py, || -> PyResult<Py<PyAny>> {
        let helper = pyo3::types::PyModule::from_code(
            py,
            c"import json\ndef dumps(o):\n    return json.dumps(o, default=lambda x: x.tolist() if hasattr(x, 'tolist') else str(x))\n",
            c"bssrdf_json.py",
            c"bssrdf_json",
        )?;
        Ok(helper.getattr("dumps")?.unbind())
    })?;
    dumps.bind(py).call1((obj,))?.extract()
}

fn loads<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.getattr("loads")?.call1((text,))
}

fn json_of<'py>(py: Python<'py>, value: &impl serde::Serialize) -> PyResult<Bound<'py, PyAny>> {
    let text = serde_json::to_string(value).map_err(|e| PyValueError::new_err(e.to_string()))?;
    loads(py, &text)
}

fn rgb_array<'py>(py: Python<'py>, grid: &Grid<[f32; 3]>) -> PyResult<Bound<'py, PyAny>> {
    let flat: Vec<f32> = grid.data.iter().flatten().copied().collect();
    Ok(PyArray1::from_vec(py, flat).reshape([grid.height, grid.width, 3])?.into_any())
}

fn map_array<'py>(py: Python<'py>, grid: &Grid<f32>) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, grid.data.clone()).reshape([grid.height, grid.width])?.into_any())
}

fn mask_array<'py>(py: Python<'py>, grid: &Grid<bool>) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, grid.data.clone()).reshape([grid.height, grid.width])?.into_any())
}

/// A value as Python sees it (see the module doc).
fn to_py<'py>(py: Python<'py>, value: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match value {
        Value::Image(image) => rgb_array(py, image)?,
        Value::NormalMap(normals) => rgb_array(py, &normals.0)?,
        Value::ScalarMap(map) => map_array(py, map)?,
        Value::Mask(mask) => mask_array(py, mask)?,
        Value::Surface(s) => {
            let d = PyDict::new(py);
            d.set_item("mask", mask_array(py, &s.mask)?)?;
            d.set_item("front_depth", map_array(py, &s.front_depth)?)?;
            d.set_item("front_normals", rgb_array(py, &s.front_normals.0)?)?;
            d.set_item("back_depth", map_array(py, &s.back_depth)?)?;
            d.set_item("back_normals", rgb_array(py, &s.back_normals.0)?)?;
            d.set_item("pixel_size", s.pixel_size)?;
            d.set_item("distance_unit", s.unit.as_str())?;
            d.into_any()
        }
        Value::Irradiance(irr) => {
            let d = PyDict::new(py);
            d.set_item("eta", irr.eta)?;
            d.set_item("front", rgb_array(py, &irr.front)?)?;
            d.set_item("back", rgb_array(py, &irr.back)?)?;
            d.set_item("exit_transmittance", map_array(py, &irr.exit_transmittance)?)?;
            d.into_any()
        }
        Value::LightSet(lights) => json_of(py, lights)?,
        Value::System(system) => json_of(py, system)?,
        Value::Profile(profile) => json_of(py, &formats::profile_document(profile))?,
        Value::Scalar(Scalar(x)) => x.into_pyobject(py)?.into_any(),
        Value::Record(Record(json)) => json_of(py, json)?,
        Value::Files(Files(files)) => {
            let d = PyDict::new(py);
            for f in files {
                d.set_item(&f.name, PyBytes::new(py, &f.bytes))?;
            }
            d.into_any()
        }
    })
}

/// A contiguous float32 (or bool) copy of an array-like and its shape.
fn array<T: numpy::Element + Copy>(py: Python, obj: &Bound<PyAny>, dtype: &str) -> PyResult<(Vec<usize>, Vec<T>)> {
    let np = py.import("numpy")?;
    let arr = np.getattr("ascontiguousarray")?.call1((obj, dtype))?;
    let arr = arr.downcast::<numpy::PyArrayDyn<T>>()?.readonly();
    Ok((arr.shape().to_vec(), arr.as_slice()?.to_vec()))
}

fn rgb_grid(py: Python, obj: &Bound<PyAny>, what: &str) -> PyResult<Grid<[f32; 3]>> {
    let (shape, data) = array::<f32>(py, obj, "float32")?;
    match shape[..] {
        [h, w, 3] => Ok(Grid::from_vec(w, h, data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())),
        _ => Err(PyValueError::new_err(format!("{what} must be an H x W x 3 array, found shape {shape:?}"))),
    }
}

fn map_grid(py: Python, obj: &Bound<PyAny>, what: &str) -> PyResult<Grid<f32>> {
    let (shape, data) = array::<f32>(py, obj, "float32")?;
    match shape[..] {
        [h, w] => Ok(Grid::from_vec(w, h, data)),
        _ => Err(PyValueError::new_err(format!("{what} must be an H x W array, found shape {shape:?}"))),
    }
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?.ok_or_else(|| PyValueError::new_err(format!("the dict has no `{key}`")))
}

fn rgb_finite(p: &[f32; 3]) -> bool {
    p.iter().all(|c| c.is_finite())
}

/// `grid` unchanged if every number in it is finite, as the command kind's readers demand.
fn finite<T>(grid: Grid<T>, what: &str, is_finite: impl Fn(&T) -> bool) -> PyResult<Grid<T>> {
    match grid.data.iter().position(|p| !is_finite(p)) {
        None => Ok(grid),
        Some(i) => Err(PyValueError::new_err(format!(
            "{what}: the value at pixel (row {}, col {}) is not a finite number",
            i / grid.width.max(1),
            i % grid.width.max(1)
        ))),
    }
}

/// A Python value as a value of type `ty` (see the module doc), checked as a file of the
/// `command` kind would be.
fn from_py(py: Python, ty: ValueType, obj: &Bound<PyAny>) -> PyResult<Value> {
    let value_err = |e: NodeError| PyValueError::new_err(e.message);
    Ok(match ty {
        ValueType::Image => Value::from(finite(rgb_grid(py, obj, "an image")?, "the image", rgb_finite)?),
        ValueType::NormalMap => {
            Value::NormalMap(NormalMap(finite(rgb_grid(py, obj, "a normal map")?, "the normal map", rgb_finite)?))
        }
        ValueType::ScalarMap => {
            Value::from(finite(map_grid(py, obj, "a scalar map")?, "the scalar map", |v| v.is_finite())?)
        }
        ValueType::Mask => {
            let (shape, data) = array::<bool>(py, obj, "bool")?;
            match shape[..] {
                [h, w] => Value::from(Grid::from_vec(w, h, data)),
                _ => return Err(PyValueError::new_err(format!("a mask must be an H x W array, found {shape:?}"))),
            }
        }
        ValueType::Surface => {
            let d = obj.downcast::<PyDict>()?;
            let mask = map_grid(py, &item(d, "mask")?, "`mask`")?;
            let front = map_grid(py, &item(d, "front_depth")?, "`front_depth`")?;
            let optional_map = |key: &str| -> PyResult<Option<Vec<f32>>> {
                d.get_item(key)?.filter(|v| !v.is_none()).map(|v| map_grid(py, &v, key).map(|g| g.data)).transpose()
            };
            let optional_rgb = |key: &str| -> PyResult<Option<Vec<[f32; 3]>>> {
                d.get_item(key)?.filter(|v| !v.is_none()).map(|v| rgb_grid(py, &v, key).map(|g| g.data)).transpose()
            };
            let unit = match item(d, "distance_unit")?.extract::<String>()?.as_str() {
                "mm" => DistanceUnit::Mm,
                "object_width" => DistanceUnit::ObjectWidth,
                other => {
                    return Err(PyValueError::new_err(format!(
                        "`distance_unit` must be \"mm\" or \"object_width\", found {other:?}"
                    )))
                }
            };
            let parts = formats::SurfaceParts {
                width: mask.width,
                height: mask.height,
                mask: mask.data,
                front: front.data,
                front_normals: optional_rgb("front_normals")?,
                back: optional_map("back_depth")?,
                back_normals: optional_rgb("back_normals")?,
                pixel_size: item(d, "pixel_size")?.extract()?,
                unit,
            };
            Value::Surface(formats::surface_from_parts(parts).map_err(PyValueError::new_err)?)
        }
        ValueType::Irradiance => {
            let d = obj.downcast::<PyDict>()?;
            Value::Irradiance(Irradiance {
                eta: item(d, "eta")?.extract()?,
                front: rgb_grid(py, &item(d, "front")?, "`front`")?,
                back: rgb_grid(py, &item(d, "back")?, "`back`")?,
                exit_transmittance: map_grid(py, &item(d, "exit_transmittance")?, "`exit_transmittance`")?,
            })
        }
        ValueType::LightSet => {
            let lights: bssrdf_api::LightSet = serde_json::from_str(&dumps(py, obj)?)
                .map_err(|e| PyValueError::new_err(format!("not a light set {{\"lights\": [...]}}: {e}")))?;
            Value::LightSet(lights)
        }
        ValueType::System => {
            let system: LinearSystem = serde_json::from_str(&dumps(py, obj)?)
                .map_err(|e| PyValueError::new_err(format!("not a linear system: {e}")))?;
            Value::System(system)
        }
        ValueType::Profile => {
            let text = dumps(py, obj)?;
            Value::Profile(formats::profile_from_json(Path::new("the returned profile"), &text).map_err(value_err)?)
        }
        ValueType::Scalar => Value::Scalar(Scalar(obj.extract()?)),
        ValueType::Record => Value::Record(Record(
            serde_json::from_str(&dumps(py, obj)?).map_err(|e| PyValueError::new_err(e.to_string()))?,
        )),
        ValueType::Files => {
            let d = obj.downcast::<PyDict>()?;
            let mut files = Vec::new();
            for (name, bytes) in d.iter() {
                files.push(OutputFile { name: name.extract()?, bytes: bytes.extract()? });
            }
            Value::Files(Files(files))
        }
    })
}

fn ron_to_py<'py>(py: Python<'py>, value: &ron::Value) -> PyResult<Bound<'py, PyAny>> {
    use ron::value::Number;
    Ok(match value {
        ron::Value::Bool(b) => pyo3::types::PyBool::new(py, *b).to_owned().into_any(),
        ron::Value::Number(Number::F32(x)) => (x.get() as f64).into_pyobject(py)?.into_any(),
        ron::Value::Number(Number::F64(x)) => x.get().into_pyobject(py)?.into_any(),
        ron::Value::Number(n) => {
            let x = n.into_f64();
            if x.fract() == 0.0 && x.abs() < 9e15 {
                (x as i64).into_pyobject(py)?.into_any()
            } else {
                x.into_pyobject(py)?.into_any()
            }
        }
        ron::Value::String(s) => s.into_pyobject(py)?.into_any(),
        ron::Value::Seq(items) => {
            PyList::new(py, items.iter().map(|v| ron_to_py(py, v)).collect::<PyResult<Vec<_>>>()?)?.into_any()
        }
        other => ron::to_string(other).unwrap_or_default().into_pyobject(py)?.into_any(),
    })
}

#[pymodule]
fn _bssrdf(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(check, m)?)?;
    m.add_function(wrap_pyfunction!(catalogue, m)?)?;
    m.add_function(wrap_pyfunction!(register, m)?)?;
    Ok(())
}
