//! The bssrdf engine: RON graphs of typed nodes, run by a content-hashed caching scheduler.
//!
//! The engine knows no particular node: kinds come from a [`bssrdf_api::Registry`] that the
//! binary fills from `bssrdf-nodes`. Code map:
//!
//! - [`graph`]: the RON graph format, `--set` / `--swap` (the only module that knows RON syntax)
//! - [`spans`]: line and column of every value in a graph file, for diagnostics
//! - [`validate`]: graph + registry -> [`validate::Plan`] or every problem at once
//! - [`key`]: the cache key (what enters it and why)
//! - [`store`]: the on-disk content-addressed cache (atomic writes, checksums, gc)
//! - [`execute`]: the parallel scheduler and its event log
//! - [`session`]: one call that loads, validates, runs and writes outputs (used by the CLI,
//!   `sweep`, `explain` and tests)
//! - [`explain`], [`dot`], [`catalog`], [`sweep`]: the other commands
//! - `testing` (feature `testing`): an event log of a run and fixture node kinds, for tests
//!
//! ```no_run
//! use bssrdf::session::{Session, RunConfig};
//! // The binary fills the registry with the pipeline's kinds (`bssrdf_nodes::register_all`).
//! let registry = bssrdf_api::Registry::new();
//! let session = Session::new(registry);
//! let request = session.request("graphs/controlled.ron", &["capture.dir=examples/marble-ellipsoid".into()], &[]);
//! let out = session.run(&request, &RunConfig::default()).unwrap();
//! println!("{} nodes ran", out.report.ids_with(bssrdf::execute::Status::Ran).len());
//! ```

pub mod catalog;
pub mod diagnostics;
pub mod dot;
pub mod execute;
pub mod explain;
pub mod graph;
pub mod key;
pub mod lease;
pub mod outdir;
pub mod remote;
pub mod session;
pub mod spans;
pub mod store;
pub mod sweep;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod validate;
