//! Versions that cannot go stale: every registered kind runs on small fixtures (the bundled
//! graphs on the bundled example, with swaps that reach the kinds they leave out), and a
//! summary of each node's outputs is compared with the committed table
//! `tests/golden/kinds.tsv` (run and node, kind, version, summary). A kind whose outputs
//! changed while its version did not fails the test, which names the kind to bump; after a
//! bump (or on purpose), regenerate the table with
//!
//! ```sh
//! BSSRDF_BLESS=1 cargo test --release --test tests golden
//! ```
//!
//! The summary of a value is, over every number in it, their count, sum, sum of magnitudes,
//! sum of squares and a sum with pseudo-random weights by position, compared within 1e-3 of
//! the magnitudes: far
//! above the rounding differences between machines (an AVX-512 kernel, another thread
//! count), far below any change of method. Files (PNG, HTML) are summarised by their names:
//! their bytes follow from values that are compared, and compression turns a rounding
//! difference into different bytes.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use bssrdf::execute::{run, RunOptions};
use bssrdf::store::Store;
use bssrdf_api::Value;

use super::controlled::session;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Loaders, merges and a command that the bundled graphs do not use, on the bundled example's files.
const EXTRA: &str = r#"(
    nodes: [
        (id: "depth", kind: "load_depth", params: (path: "EXAMPLE/depth.exr")),
        (id: "normals", kind: "load_normals", params: (path: "EXAMPLE/normal.exr")),
        (id: "key", kind: "known_light", params: (direction: (-0.45, 0.45, 0.77))),
        (id: "fill", kind: "known_light", params: (direction: (0.6, -0.2, 0.77), intensity: 0.3)),
        (id: "both", kind: "merge_lights", inputs: (a: "key.lights", b: "fill.lights")),
        (id: "estimate", kind: "load_profile", params: (path: "EXAMPLE-profile.json")),
        (id: "truth", kind: "dipole_profile", params: (material: "marble")),
        (id: "error", kind: "profile_error", inputs: (profile: "estimate.profile", reference: "truth.profile")),
        (id: "copied", kind: "command", inputs: (lights: "both.lights"),
         params: (inputs: ["lights: light_set"], outputs: ["lights: light_set"], argv: ["cp", "{input.lights}", "{output.lights}"])),
    ],
    outputs: ["depth.depth", "normals.normals", "both.lights", "error.error", "copied.lights"],
)"#;

/// The runs: (label, graph, --set, --swap). `small` is a capture of 64 x 52 pixels that the
/// first run writes, for the bases that evaluate every pair.
fn runs(extra: &std::path::Path, small: &std::path::Path) -> Vec<(String, PathBuf, Vec<String>, Vec<String>)> {
    let g = |name: &str| repo().join("graphs").join(name);
    let example = repo().join("examples/marble-ellipsoid");
    let mut runs = vec![
        (
            "make-small".to_string(),
            g("make-example.ron"),
            ["shape.width=64", "shape.height=52", "shape.mm_per_pixel=0.44", "save.name=small"]
                .map(String::from)
                .to_vec(),
            vec![],
        ),
        ("controlled".to_string(), g("controlled.ron"), vec![], vec![]),
        ("single".to_string(), g("single-image.ron"), vec![], vec![]),
        ("relight".to_string(), g("relight.ron"), vec![], vec![]),
        ("transfer".to_string(), g("transfer.ron"), vec![], vec![]),
        ("make-example".to_string(), g("make-example.ron"), vec![], vec![]),
        ("extra".to_string(), extra.to_path_buf(), vec![], vec![]),
        ("single-silhouette".to_string(), g("single-image.ron"), vec![], vec!["depth=silhouette_depth".to_string()]),
        (
            "single-depth-file".to_string(),
            g("single-image.ron"),
            vec![format!("depth.path={}", example.join("depth.exr").display()), "depth.mm_per_pixel=0.14".to_string()],
            vec!["depth=depth_from_file".to_string()],
        ),
    ];
    for basis in ["piecewise_linear_basis", "gaussian_basis", "hermite_basis", "legendre_basis"] {
        let capture = format!("capture.dir={}", small.display());
        let swaps = vec![format!("basis={basis}"), "solve=dense_solve".to_string()];
        runs.push((format!("small-{basis}"), g("controlled.ron"), vec![capture], swaps));
    }
    runs
}

/// Count, sum, sum of magnitudes, sum of squares and position-weighted sum of the numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Summary {
    n: f64,
    sum: f64,
    abs: f64,
    sq: f64,
    weighted: f64,
}

impl Summary {
    fn add(&mut self, x: f64) {
        // Pseudo-random weights in [-0.5, 0.5): a reordering moves this sum.
        self.weighted += ((self.n * 0.618_033_988_75).fract() - 0.5) * x;
        self.n += 1.0;
        self.sum += x;
        self.abs += x.abs();
        self.sq += x * x;
    }

    fn walk(&mut self, v: &serde_json::Value) {
        match v {
            serde_json::Value::Number(x) => self.add(x.as_f64().unwrap_or(0.0)),
            serde_json::Value::Bool(b) => self.add(f64::from(u8::from(*b))),
            serde_json::Value::Array(items) => items.iter().for_each(|i| self.walk(i)),
            serde_json::Value::Object(map) => map.values().for_each(|i| self.walk(i)),
            // Texts (messages, paths) and nulls are left out.
            _ => {}
        }
    }

    fn text(&self) -> String {
        format!("{}:{:.6e}:{:.6e}:{:.6e}:{:.6e}", self.n, self.sum, self.abs, self.sq, self.weighted)
    }

    fn parse(text: &str) -> Option<Summary> {
        let f: Vec<f64> = text.split(':').map(|x| x.parse().ok()).collect::<Option<_>>()?;
        (f.len() == 5).then(|| Summary { n: f[0], sum: f[1], abs: f[2], sq: f[3], weighted: f[4] })
    }

    fn close_to(&self, other: &Summary) -> bool {
        let scale = self.abs.max(other.abs) * 1e-3 + 1e-12;
        self.n == other.n
            && (self.sum - other.sum).abs() <= scale
            && (self.weighted - other.weighted).abs() <= scale
            && (self.sq - other.sq).abs() <= 2e-3 * self.sq.max(other.sq) + 1e-24
    }
}

/// One port's summary as text: numbers, or for files their names.
fn summarise(value: &Value) -> String {
    if let Value::Files(files) = value {
        let names: Vec<&str> = files.0.iter().map(|f| f.name.as_str()).collect();
        return format!("files:{}", names.join(","));
    }
    let mut s = Summary::default();
    match value {
        Value::Record(r) => s.walk(&r.0),
        _ => {
            let _ = serde::Serialize::serialize(value, &mut s);
        }
    }
    s.text()
}

/// Numbers only: a serializer that adds every number and boolean it is given to the summary
/// and skips texts, so a value is summarised without building a copy of it.
mod numbers {
    use super::Summary;
    use serde::ser::{self, Serialize};

    #[derive(Debug)]
    pub struct Never;
    impl std::fmt::Display for Never {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("never")
        }
    }
    impl std::error::Error for Never {}
    impl ser::Error for Never {
        fn custom<T: std::fmt::Display>(_: T) -> Self {
            Never
        }
    }

    macro_rules! numbers {
        ($($name:ident: $t:ty),*) => {$(
            fn $name(self, v: $t) -> Result<(), Never> {
                self.add(v as f64);
                Ok(())
            }
        )*};
    }

    impl ser::Serializer for &mut Summary {
        type Ok = ();
        type Error = Never;
        type SerializeSeq = Self;
        type SerializeTuple = Self;
        type SerializeTupleStruct = Self;
        type SerializeTupleVariant = Self;
        type SerializeMap = Self;
        type SerializeStruct = Self;
        type SerializeStructVariant = Self;
        numbers!(serialize_i8: i8, serialize_i16: i16, serialize_i32: i32, serialize_i64: i64, serialize_u8: u8,
                 serialize_u16: u16, serialize_u32: u32, serialize_u64: u64, serialize_f32: f32, serialize_f64: f64);
        fn serialize_bool(self, v: bool) -> Result<(), Never> {
            self.add(f64::from(u8::from(v)));
            Ok(())
        }
        fn serialize_char(self, _: char) -> Result<(), Never> {
            Ok(())
        }
        fn serialize_str(self, _: &str) -> Result<(), Never> {
            Ok(())
        }
        fn serialize_bytes(self, v: &[u8]) -> Result<(), Never> {
            v.iter().for_each(|&b| self.add(b as f64));
            Ok(())
        }
        fn serialize_none(self) -> Result<(), Never> {
            Ok(())
        }
        fn serialize_some<T: ?Sized + Serialize>(self, v: &T) -> Result<(), Never> {
            v.serialize(self)
        }
        fn serialize_unit(self) -> Result<(), Never> {
            Ok(())
        }
        fn serialize_unit_struct(self, _: &'static str) -> Result<(), Never> {
            Ok(())
        }
        fn serialize_unit_variant(self, _: &'static str, i: u32, _: &'static str) -> Result<(), Never> {
            self.add(i as f64);
            Ok(())
        }
        fn serialize_newtype_struct<T: ?Sized + Serialize>(self, _: &'static str, v: &T) -> Result<(), Never> {
            v.serialize(self)
        }
        fn serialize_newtype_variant<T: ?Sized + Serialize>(
            self,
            _: &'static str,
            i: u32,
            _: &'static str,
            v: &T,
        ) -> Result<(), Never> {
            self.add(i as f64);
            v.serialize(self)
        }
        fn serialize_seq(self, _: Option<usize>) -> Result<Self, Never> {
            Ok(self)
        }
        fn serialize_tuple(self, _: usize) -> Result<Self, Never> {
            Ok(self)
        }
        fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Self, Never> {
            Ok(self)
        }
        fn serialize_tuple_variant(self, _: &'static str, i: u32, _: &'static str, _: usize) -> Result<Self, Never> {
            self.add(i as f64);
            Ok(self)
        }
        fn serialize_map(self, _: Option<usize>) -> Result<Self, Never> {
            Ok(self)
        }
        fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self, Never> {
            Ok(self)
        }
        fn serialize_struct_variant(self, _: &'static str, i: u32, _: &'static str, _: usize) -> Result<Self, Never> {
            self.add(i as f64);
            Ok(self)
        }
    }

    macro_rules! compound {
        ($($tr:ident :: $m:ident),*) => {$(
            impl ser::$tr for &mut Summary {
                type Ok = ();
                type Error = Never;
                fn $m<T: ?Sized + Serialize>(&mut self, v: &T) -> Result<(), Never> {
                    v.serialize(&mut **self)
                }
                fn end(self) -> Result<(), Never> {
                    Ok(())
                }
            }
        )*};
    }
    compound!(
        SerializeSeq::serialize_element,
        SerializeTuple::serialize_element,
        SerializeTupleStruct::serialize_field,
        SerializeTupleVariant::serialize_field
    );

    impl ser::SerializeMap for &mut Summary {
        type Ok = ();
        type Error = Never;
        fn serialize_key<T: ?Sized + Serialize>(&mut self, k: &T) -> Result<(), Never> {
            k.serialize(&mut **self)
        }
        fn serialize_value<T: ?Sized + Serialize>(&mut self, v: &T) -> Result<(), Never> {
            v.serialize(&mut **self)
        }
        fn end(self) -> Result<(), Never> {
            Ok(())
        }
    }

    macro_rules! fields {
        ($($tr:ident),*) => {$(
            impl ser::$tr for &mut Summary {
                type Ok = ();
                type Error = Never;
                fn serialize_field<T: ?Sized + Serialize>(&mut self, _: &'static str, v: &T) -> Result<(), Never> {
                    v.serialize(&mut **self)
                }
                fn end(self) -> Result<(), Never> {
                    Ok(())
                }
            }
        )*};
    }
    fields!(SerializeStruct, SerializeStructVariant);
}

fn same(a: &str, b: &str) -> bool {
    match (Summary::parse(a), Summary::parse(b)) {
        (Some(x), Some(y)) => x.close_to(&y),
        _ => a == b,
    }
}

/// (run/node) -> (kind, version of the kind and of its upstream, port summaries joined by ';').
type Table = BTreeMap<String, (String, u32, String)>;

fn measure() -> Table {
    let session = session();
    let tmp = tempfile::tempdir().unwrap();
    let extra = tmp.path().join("extra.ron");
    let example = repo().join("examples/marble-ellipsoid");
    std::fs::write(&extra, EXTRA.replace("EXAMPLE", &example.display().to_string())).unwrap();
    let store = Store::open(tmp.path().join("cache")).unwrap();
    let mut table = Table::new();
    let written = tmp.path().join("written");
    // Each run has an output folder of its own: a run replaces the files of the one before.
    for (label, graph, sets, swaps) in runs(&extra, &written.join("make-small").join("small")) {
        let mut plan = session.plan(&session.request(&graph, &sets, &swaps)).unwrap_or_else(|e| panic!("{label}: {e}"));
        // Every port of every node is a target, so every value is here to summarise.
        plan.targets = plan
            .nodes
            .iter()
            .enumerate()
            .flat_map(|(i, n)| n.ports.outputs.iter().map(move |p| (i, p.name.to_string())))
            .collect();
        let out =
            run(&plan, &RunOptions { store: Some(&store), progress: false }).unwrap_or_else(|e| panic!("{label}: {e}"));
        bssrdf::session::write_outputs(&plan, &out.report, &out.targets, &written.join(&label)).unwrap();
        for (i, node) in plan.nodes.iter().enumerate() {
            // The file names a kind declares before running are the ones it writes, so `check`
            // can refuse two nodes writing one file.
            let declared = node.kind.output_files(&node.params);
            if !declared.is_empty() {
                let mut written: Vec<String> = out
                    .targets
                    .iter()
                    .filter(|t| t.index == i)
                    .filter_map(|t| match t.value.as_ref() {
                        bssrdf_api::Value::Files(f) => Some(f.0.iter().map(|f| f.name.clone())),
                        _ => None,
                    })
                    .flatten()
                    .collect();
                let mut declared = declared;
                written.sort();
                declared.sort();
                assert_eq!(declared, written, "{label}/{}: output_files differs from the files written", node.id);
            }
            let ports: Vec<String> = out
                .targets
                .iter()
                .filter(|t| t.index == i)
                .map(|t| format!("{}={}", t.port, summarise(&t.value)))
                .collect();
            // The outputs are a function of this node's code and of every node's upstream, so
            // the row is keyed by all their versions: a bump upstream asks for a re-bless
            // here, and a change under unchanged versions is a missed bump.
            let upstream: Vec<u32> = plan.upstream(i).into_iter().map(|j| plan.nodes[j].kind.version()).collect();
            let lineage = bssrdf_api::compose_version(node.kind.version(), &upstream);
            table.insert(format!("{label}/{}", node.id), (node.kind.kind().to_string(), lineage, ports.join(";")));
        }
    }
    table
}

fn table_path() -> PathBuf {
    repo().join("tests/golden/kinds.tsv")
}

fn read_table() -> Option<Table> {
    let text = std::fs::read_to_string(table_path()).ok()?;
    let mut t = Table::new();
    for line in text.lines().filter(|l| !l.starts_with('#') && !l.is_empty()) {
        let f: Vec<&str> = line.split('\t').collect();
        if f.len() == 4 {
            t.insert(f[0].to_string(), (f[1].to_string(), f[2].parse().ok()?, f[3].to_string()));
        }
    }
    Some(t)
}

#[test]
fn every_kind_s_outputs_match_the_table_for_its_version() {
    let measured = measure();
    // Every registered kind is reached by some run.
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    let reached: BTreeSet<&str> = measured.values().map(|(k, _, _)| k.as_str()).collect();
    let missing: Vec<&str> = registry.names().filter(|k| !reached.contains(k)).collect();
    assert!(missing.is_empty(), "no golden run reaches the kinds {missing:?}: add one to tests/suite/golden.rs");

    if std::env::var_os("BSSRDF_BLESS").is_some() {
        let mut text = String::from("# run/node\tkind\tversion of the kind and of every node upstream\tport=count:sum:sum|x|:sum x^2:weighted sum;...\n");
        for (id, (kind, version, ports)) in &measured {
            text.push_str(&format!("{id}\t{kind}\t{version}\t{ports}\n"));
        }
        std::fs::create_dir_all(table_path().parent().unwrap()).unwrap();
        std::fs::write(table_path(), text).unwrap();
        eprintln!("wrote {}", table_path().display());
        return;
    }
    let Some(golden) = read_table() else {
        panic!("{} is missing: run BSSRDF_BLESS=1 cargo test --release --test tests golden", table_path().display())
    };
    let mut stale = Vec::new();
    let mut rebless = Vec::new();
    for (id, (kind, version, ports)) in &measured {
        let Some((old_kind, old_version, old_ports)) = golden.get(id) else {
            rebless.push(format!("{id} ({kind}) is not in the table"));
            continue;
        };
        let changed = {
            let (a, b): (Vec<&str>, Vec<&str>) = (ports.split(';').collect(), old_ports.split(';').collect());
            a.len() != b.len()
                || a.iter().zip(&b).any(|(x, y)| {
                    let (xp, xv) = x.split_once('=').unwrap_or((x, ""));
                    let (yp, yv) = y.split_once('=').unwrap_or((y, ""));
                    xp != yp || !same(xv, yv)
                })
        };
        if old_kind != kind || old_version != version {
            if changed {
                rebless.push(format!("{id}: {kind} {version} (table: {old_kind} {old_version}) gives new outputs"));
            }
        } else if changed {
            stale.push(format!(
                "{id}: the outputs of `{kind}` changed but neither its version nor that of any node upstream did: bump \
                 the version of `{kind}` (or the VERSION of the shared code it runs), or of the upstream kind that \
                 changed, then re-bless\n    now:   {ports}\n    table: {old_ports}"
            ));
        }
    }
    assert!(stale.is_empty(), "{}", stale.join("\n"));
    assert!(
        rebless.is_empty(),
        "the table is out of date; run BSSRDF_BLESS=1 cargo test --release --test tests golden:\n{}",
        rebless.join("\n")
    );
}

#[test]
fn the_summary_comparison_tolerates_rounding_and_catches_a_change() {
    let summary = |xs: &[f64]| {
        let mut s = Summary::default();
        xs.iter().for_each(|&x| s.add(x));
        s.text()
    };
    let base: Vec<f64> = (0..1000).map(|k| ((k as f64) * 0.37).sin()).collect();
    let rounded: Vec<f64> = base.iter().map(|x| x * (1.0 + 1e-6)).collect();
    let mut changed = base.clone();
    changed[500] += 2.0;
    let swapped: Vec<f64> = base.iter().rev().cloned().collect();
    assert!(same(&summary(&base), &summary(&rounded)));
    assert!(!same(&summary(&base), &summary(&changed)));
    assert!(!same(&summary(&base), &summary(&swapped)), "a reordering changes the weighted sum");
    assert!(!same(&summary(&base), &summary(&base[1..])));
}
