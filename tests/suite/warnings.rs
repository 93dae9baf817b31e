//! Node warnings are part of a node's cached result: listed in `run.json` and shown to the
//! nodes downstream whether the node ran or came from the cache, even when its own entry
//! was never read or is gone.

use std::collections::BTreeSet;

use bssrdf::testing::EventLog;

use super::support::{read, Scratch};

/// `a` feeds `doubt`, which warns; `sum` and `big` are downstream of it, `save_big` writes
/// big.json and `list` writes the warnings upstream of it; `quiet` is a second branch.
const CHAIN: &str = r#"(
    nodes: [
        (id: "a", kind: "number", params: (value: 2.0)),
        (id: "doubt", kind: "doubtful", inputs: (x: "a.value")),
        (id: "sum", kind: "add", inputs: (a: "doubt.y")),
        (id: "big", kind: "times_ten", inputs: (x: "sum.sum")),
        (id: "save_big", kind: "save_number", params: (name: "big"), inputs: (value: "big.y")),
        (id: "list", kind: "save_warnings", inputs: (value: "big.y")),
        (id: "quiet", kind: "doubtful", params: (message: ""), inputs: (x: "a.value")),
        (id: "save_quiet", kind: "save_number", params: (name: "quiet"), inputs: (value: "quiet.y")),
    ],
)"#;

const MESSAGE: &str = "x is doubtful (x = 2)";

fn json(s: &Scratch, rel: &str) -> serde_json::Value {
    serde_json::from_slice(&read(&s.path(rel))).unwrap()
}

/// `run.json`'s warnings as (node, message) pairs.
fn listed(s: &Scratch, out: &str) -> Vec<(String, String)> {
    let run = json(s, &format!("{out}/run.json"));
    run["warnings"]
        .as_array()
        .expect("run.json has a warnings list")
        .iter()
        .map(|w| (w["node"].as_str().unwrap().to_string(), w["message"].as_str().unwrap().to_string()))
        .collect()
}

/// What `list` saw.
fn seen(s: &Scratch, out: &str) -> Vec<(String, String)> {
    let pairs: Vec<[String; 2]> = serde_json::from_value(json(s, &format!("{out}/warnings.json"))).unwrap();
    pairs.into_iter().map(|[n, m]| (n, m)).collect()
}

fn one(node: &str) -> Vec<(String, String)> {
    vec![(node.to_string(), MESSAGE.to_string())]
}

fn entry_of(s: &Scratch, key: &str) -> std::path::PathBuf {
    s.path(&format!(".bssrdf-cache/objects/{}/{key}", &key[..2]))
}

fn key_of(report: &bssrdf::execute::RunReport, id: &str) -> String {
    report.nodes.iter().find(|n| n.id == id).unwrap().key.clone()
}

#[test]
fn a_warning_is_listed_and_shown_downstream_whether_its_node_ran_or_was_cached() {
    let s = Scratch::with_graph(CHAIN);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    assert!(EventLog::of(&first.report).ran().contains("doubt"));
    assert_eq!(listed(&s, "out1"), one("doubt"));
    assert_eq!(seen(&s, "out1"), one("doubt"), "a node downstream is shown the warning");
    assert_eq!(first.report.warnings.len(), 1);
    assert_eq!(first.report.warnings[0].to_string(), format!("[doubt] {MESSAGE}"));

    // Everything cached: the same list, though `doubt` did not run and its entry was not read.
    let second = session.run(&s.request(&[], &[]), &s.config("out2")).unwrap();
    let log = EventLog::of(&second.report);
    assert!(log.ran().is_empty(), "{:?}", log.ran());
    assert_eq!(listed(&s, "out2"), one("doubt"));

    // A graph without warnings has an empty list.
    let quiet = session.run(&s.request(&["doubt.message=\"\""], &[]), &s.config("out3")).unwrap();
    assert!(quiet.report.warnings.is_empty());
    assert_eq!(json(&s, "out3/run.json")["warnings"], serde_json::json!([]));
    assert_eq!(seen(&s, "out3"), vec![]);
}

#[test]
fn a_node_whose_entry_is_gone_reruns_to_key_its_readers_and_warns_again() {
    let s = Scratch::with_graph(CHAIN);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    // As gc would: `doubt`'s own entry is removed. Its value's digest keys the nodes below.
    std::fs::remove_file(entry_of(&s, &key_of(&first.report, "doubt"))).unwrap();
    let cached = session.run(&s.request(&[], &[]), &s.config("out2")).unwrap();
    assert_eq!(EventLog::of(&cached.report).ran(), ["doubt".to_string()].into(), "the same value: the rest is cached");
    assert_eq!(listed(&s, "out2"), one("doubt"));
    // `big` reruns and reads `sum` from the cache; `list` reruns and shows `doubt`'s warning,
    // which `doubt`'s entry holds.
    let swapped = session.run(&s.request(&[], &["big=times_hundred"]), &s.config("out3")).unwrap();
    assert_eq!(
        EventLog::of(&swapped.report).ran(),
        ["big", "save_big", "list"].map(String::from).into_iter().collect::<BTreeSet<_>>()
    );
    assert_eq!(listed(&s, "out3"), one("doubt"));
    assert_eq!(seen(&s, "out3"), one("doubt"));
}

#[test]
fn renaming_a_node_that_warned_renames_it_in_the_list_and_downstream() {
    let s = Scratch::with_graph(CHAIN);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    let rename =
        |id: &str| CHAIN.replace("\"doubt\"", &format!("\"{id}\"")).replace("\"doubt.y\"", &format!("\"{id}.y\""));
    std::fs::write(s.graph(), rename("suspect")).unwrap();
    let renamed = session.run(&s.request(&[], &[]), &s.config("out2")).unwrap();
    // Keys hold no ids, except for kinds that show upstream warnings, which name nodes.
    assert_eq!(EventLog::of(&renamed.report).ran(), ["list".to_string()].into());
    assert_eq!(listed(&s, "out2"), one("suspect"));
    assert_eq!(seen(&s, "out2"), one("suspect"));
    // `explain` says why: the list is named after `list` (its fingerprint), so it compares.
    std::fs::write(s.graph(), rename("suspect2")).unwrap();
    let text = s.explain(&[], &[]);
    assert!(text.contains("[DIRTY] list (save_warnings): its id or the ids or order of its upstream nodes"), "{text}");
    assert!(text.contains("[FRESH] suspect2 (doubtful)"), "{text}");
}

#[test]
fn a_failing_run_still_reports_the_warnings_of_its_other_nodes() {
    let graph = r#"(
        nodes: [
            (id: "a", kind: "number", params: (value: 2.0)),
            (id: "doubt", kind: "doubtful", inputs: (x: "a.value")),
            (id: "save", kind: "save_number", inputs: (value: "doubt.y")),
            (id: "size", kind: "file_size", params: (path: "missing.bin")),
            (id: "save_size", kind: "save_number", params: (name: "size"), inputs: (value: "size.size")),
        ],
    )"#;
    let s = Scratch::with_graph(graph);
    let err = match s.session().run(&s.request(&[], &[]), &s.config("out")) {
        Err(bssrdf::session::SessionError::Run(e)) => e,
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("`big` reads a missing file"),
    };
    assert!(err.to_string().contains("missing.bin"), "{err}");
    let warnings: Vec<String> = err.report.warnings.iter().map(|w| w.to_string()).collect();
    assert_eq!(warnings, [format!("[doubt] {MESSAGE}")]);
}

/// Every entry file of the cache.
fn entries(s: &Scratch) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for shard in std::fs::read_dir(s.path(".bssrdf-cache/objects")).unwrap() {
        for f in std::fs::read_dir(shard.unwrap().path()).unwrap() {
            out.push(f.unwrap().path());
        }
    }
    out
}

#[test]
fn entries_of_the_older_format_are_misses_recomputed_and_replaced() {
    let s = Scratch::with_graph(CHAIN);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    // The header of the format before warnings, over any payload: it is never decoded.
    for path in entries(&s) {
        let mut bytes = read(&path);
        bytes[..8].copy_from_slice(b"BSSRDFC1");
        std::fs::write(&path, bytes).unwrap();
    }
    let text = s.explain(&[], &[]);
    let request = s.request(&[], &[]);
    assert!(text.contains("[DIRTY] a (number): its cache entry is in an older format"), "{text}");
    // No entry of the current format is left to serve the nodes below, whatever `a` gives.
    assert!(text.contains("[DIRTY] doubt (doubtful): the cache holds no usable result of kind `doubtful`"), "{text}");
    let rerun = session.run(&request, &s.config("out2")).unwrap();
    let log = EventLog::of(&rerun.report);
    assert_eq!(log.ran().len(), 8, "every entry is outdated: {:?}", log.ran());
    assert!(log.corrupt().is_empty() && rerun.report.cache_warnings.is_empty(), "outdated is not damaged");
    assert_eq!(listed(&s, "out2"), one("doubt"));
    assert!(entries(&s).iter().all(|p| read(p).starts_with(b"BSSRDFC5")), "the entries are replaced");
    let again = session.run(&request, &s.config("out3")).unwrap();
    assert!(EventLog::of(&again.report).ran().is_empty());
    assert_eq!(listed(&s, "out3"), one("doubt"));
}

#[test]
fn every_variant_of_a_sweep_lists_the_warnings_of_its_shared_nodes() {
    let s = Scratch::with_graph(CHAIN);
    let session = s.session();
    let axes = [bssrdf::sweep::Axis::vary("sum.bias=0,1,2").unwrap()];
    let rows =
        bssrdf::sweep::sweep(&session, &s.request(&[], &[]), &axes, &s.config("unused"), &s.path("sweep"), None, None)
            .unwrap()
            .rows;
    assert_eq!(rows.len(), 3);
    assert!(rows[1..].iter().all(|r| r.ran <= 4), "`doubt` runs once");
    for r in &rows {
        let warnings: Vec<String> = r.warnings.iter().map(|w| w.to_string()).collect();
        assert_eq!(warnings, [format!("[doubt] {MESSAGE}")], "{}", r.variant);
        assert_eq!(listed(&s, &format!("sweep/{}", r.variant)), one("doubt"));
    }
}
