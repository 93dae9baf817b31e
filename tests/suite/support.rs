//! A scratch folder with a graph in it, run with the engine's fixture node kinds.

use std::path::{Path, PathBuf};

use bssrdf::session::{Request, RunConfig, Session};
pub use bssrdf::testing::fixtures::registry;

/// A temporary folder holding `graph.ron`.
pub struct Scratch {
    pub dir: tempfile::TempDir,
}

impl Scratch {
    pub fn with_graph(text: &str) -> Scratch {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("graph.ron"), text).unwrap();
        Scratch { dir }
    }
    pub fn graph(&self) -> PathBuf {
        self.dir.path().join("graph.ron")
    }
    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
    pub fn session(&self) -> Session {
        let mut s = Session::new(registry());
        s.cwd = self.dir.path().to_path_buf();
        s
    }
    pub fn request(&self, sets: &[&str], swaps: &[&str]) -> Request {
        let own = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        self.session().request(self.graph(), &own(sets), &own(swaps))
    }
    pub fn config(&self, out: &str) -> RunConfig {
        RunConfig { out_dir: Some(self.path(out)), ..RunConfig::default() }
    }
    /// What `bssrdf explain` says of the graph with these overrides, against its cache.
    pub fn explain(&self, sets: &[&str], swaps: &[&str]) -> String {
        let (session, request) = (self.session(), self.request(sets, swaps));
        let plan = session.plan(&request).unwrap();
        let store = session.open_store(&request, &RunConfig::default()).unwrap();
        bssrdf::explain::format(&bssrdf::explain::explain(&plan, store.as_ref()))
    }
}

pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A diamond with a tail: `a` and `b` feed `sum`, `sum` feeds `big`, both `sum` and `big`
/// are saved; `unused` is wanted by no output.
pub const DIAMOND: &str = r#"(
    nodes: [
        (id: "a", kind: "number", params: (value: 2.0)),
        (id: "b", kind: "number", params: (value: 3.0)),
        (id: "sum", kind: "add", inputs: (a: "a.value", b: "b.value")),
        (id: "big", kind: "times_ten", inputs: (x: "sum.sum")),
        (id: "save_sum", kind: "save_number", params: (name: "sum"), inputs: (value: "sum.sum")),
        (id: "save_big", kind: "save_number", params: (name: "big"), inputs: (value: "big.y")),
        (id: "unused", kind: "number"),
    ],
)"#;
