//! Failures reported truthfully: a node that fails, panics or returns the wrong type stops
//! only its dependents; the run writes what did not depend on it, `run.json` says `failed`
//! (with the message) and `skipped`, and the command exits non-zero.

use bssrdf::execute::Status;
use bssrdf::session::SessionError;

use super::support::{read, Scratch};

/// Two branches: `x -> bad -> after -> save_bad` and `x -> good -> save_good`.
const TWO_BRANCHES: &str = r#"(
    nodes: [
        (id: "x", kind: "number", params: (value: 2.0)),
        (id: "bad", kind: "misbehave", inputs: (x: "x.value")),
        (id: "after", kind: "times_ten", inputs: (x: "bad.y")),
        (id: "save_bad", kind: "save_number", params: (name: "bad"), inputs: (value: "after.y")),
        (id: "good", kind: "times_ten", inputs: (x: "x.value")),
        (id: "save_good", kind: "save_number", params: (name: "good"), inputs: (value: "good.y")),
    ],
)"#;

fn run_json(s: &Scratch) -> serde_json::Value {
    serde_json::from_slice(&read(&s.path("out/run.json"))).unwrap()
}

fn status_of(run: &serde_json::Value, id: &str) -> String {
    let node = run["nodes"].as_array().unwrap().iter().find(|n| n["id"] == id).unwrap_or_else(|| panic!("{id}"));
    node["status"].as_str().unwrap().to_string()
}

#[test]
fn each_way_of_failing_stops_only_the_dependents_and_run_json_tells_which() {
    for (how, says) in [
        ("fail", "told to fail"),
        ("panic", "failed unexpectedly: told to panic"),
        ("wrong_type", "produced record on output `y`, declared scalar"),
    ] {
        let s = Scratch::with_graph(TWO_BRANCHES);
        let session = s.session();
        let how_set = format!("bad.how=\"{how}\"");
        let err = match session.run(&s.request(&[&how_set], &[]), &s.config("out")) {
            Err(SessionError::Run(e)) => e,
            Err(e) => panic!("{how}: not a run error: {e}"),
            Ok(_) => panic!("{how}: the run succeeded"),
        };
        let message = err.to_string();
        assert!(message.contains("`bad` (misbehave)") && message.contains(says), "{how}: {message}");
        let statuses: Vec<(String, Status)> = err.report.nodes.iter().map(|n| (n.id.clone(), n.status)).collect();
        for (id, want) in [
            ("x", Status::Ran),
            ("bad", Status::Failed),
            ("after", Status::Skipped),
            ("save_bad", Status::Skipped),
            ("good", Status::Ran),
            ("save_good", Status::Ran),
        ] {
            assert!(statuses.contains(&(id.to_string(), want)), "{how}: {id} should be {want:?}: {statuses:?}");
        }
        // The other branch's output is written, the failed one's is not, and run.json says so.
        assert!(s.path("out/good.json").is_file(), "{how}: good.json was not written");
        assert!(!s.path("out/bad.json").exists(), "{how}: bad.json was written");
        let run = run_json(&s);
        assert_eq!(status_of(&run, "bad"), "failed", "{how}");
        assert_eq!(status_of(&run, "after"), "skipped", "{how}");
        assert_eq!(status_of(&run, "good"), "ran", "{how}");
        let bad = run["nodes"].as_array().unwrap().iter().find(|n| n["id"] == "bad").unwrap();
        assert!(bad["error"].as_str().unwrap_or_default().contains(says), "{how}: {bad}");
    }
}

#[test]
fn a_failed_branch_reruns_after_the_fix_and_the_other_comes_from_the_cache() {
    let s = Scratch::with_graph(TWO_BRANCHES);
    let session = s.session();
    let mut config = s.config("out");
    config.cache_dir = Some(s.path("cache"));
    assert!(session.run(&s.request(&[], &[]), &config).is_err());
    let fixed = session.run(&s.request(&["bad.how=\"none\""], &[]), &config).unwrap();
    let ids = |st| fixed.report.ids_with(st);
    // Passed on, `bad`'s value is `x`'s: `after` then computes what `good` did, and is
    // served by its entry (a key names the values read, not the node).
    assert_eq!(ids(Status::Ran), ["bad", "save_bad"].map(String::from).into());
    assert_eq!(ids(Status::Cached), ["x", "after", "good", "save_good"].map(String::from).into());
    assert!(s.path("out/bad.json").is_file());
}

#[test]
fn a_failed_run_into_an_earlier_runs_folder_leaves_none_of_that_runs_files() {
    let s = Scratch::with_graph(TWO_BRANCHES);
    let session = s.session();
    session.run(&s.request(&["bad.how=\"none\""], &[]), &s.config("out")).unwrap();
    assert!(s.path("out/bad.json").is_file() && s.path("out/good.json").is_file());
    std::fs::write(s.path("out/notes.txt"), "mine").unwrap();
    assert!(session.run(&s.request(&[], &[]), &s.config("out")).is_err());
    // The earlier bad.json would pass for this run's: it is gone, and run.json lists what is there.
    assert!(!s.path("out/bad.json").exists(), "the earlier run's bad.json stayed beside the failed run's outputs");
    assert!(s.path("out/good.json").is_file());
    assert_eq!(std::fs::read_to_string(s.path("out/notes.txt")).unwrap(), "mine");
    let run = run_json(&s);
    assert_eq!(run["files"], serde_json::json!(["good.json"]));
    assert_eq!(status_of(&run, "bad"), "failed");
}

#[test]
fn the_command_line_exits_non_zero_and_writes_the_other_branch() {
    let s = Scratch::with_graph(TWO_BRANCHES);
    // The binary knows only the pipeline's kinds: run the same shape of failure with a
    // missing file in one branch of a real graph.
    let graph = s.path("missing.ron");
    std::fs::write(
        &graph,
        r#"(
    nodes: [
        (id: "profile", kind: "load_profile", params: (path: "no-such-profile.json")),
        (id: "save_missing", kind: "save_profile", inputs: (profile: "profile.profile")),
        (id: "material", kind: "dipole_profile", params: (material: "marble")),
        (id: "save_marble", kind: "save_json", params: (file: "marble.json"), inputs: (record: "material.record")),
    ],
)"#,
    )
    .unwrap();
    let out = s.path("cli-out");
    let result = std::process::Command::new(env!("CARGO_BIN_EXE_bssrdf"))
        .args(["run", graph.to_str().unwrap(), "--no-cache", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(!result.status.success(), "exit status {:?}: {stderr}", result.status);
    assert!(stderr.contains("no-such-profile.json"), "{stderr}");
    assert!(stderr.contains("1 failed"), "{stderr}");
    assert!(out.join("marble.json").is_file(), "the other branch's output is missing: {stderr}");
    let run: serde_json::Value = serde_json::from_slice(&read(&out.join("run.json"))).unwrap();
    let status = |id: &str| run["nodes"].as_array().unwrap().iter().find(|n| n["id"] == id).unwrap()["status"].clone();
    assert_eq!(status("profile"), "failed");
    assert_eq!(status("save_missing"), "skipped");
    assert_eq!(status("save_marble"), "ran");
}

#[test]
fn two_outputs_with_one_file_name_are_an_error_before_anything_is_written() {
    for (name, says) in [("same", "nodes `first` and `second` both write `same.json`"), ("run", "writes `run.json`")] {
        let s = Scratch::with_graph(&format!(
            r#"(
    nodes: [
        (id: "x", kind: "number", params: (value: 2.0)),
        (id: "first", kind: "save_number", params: (name: "same"), inputs: (value: "x.value")),
        (id: "second", kind: "save_number", params: (name: "{name}"), inputs: (value: "x.value")),
    ],
)"#
        ));
        // Refused when the graph is checked, before anything runs.
        let planned = s.session().plan(&s.request(&[], &[])).map(|_| ()).unwrap_err().to_string();
        assert!(planned.contains(says), "{name}: {planned}");
        let message = match s.session().run(&s.request(&[], &[]), &s.config("out")) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("{name}: two outputs of one name were accepted"),
        };
        assert!(message.contains(says), "{name}: {message}");
        let written: Vec<_> = std::fs::read_dir(s.path("out")).map(|d| d.flatten().collect()).unwrap_or_default();
        assert!(written.is_empty(), "{name}: {written:?} written");
    }
}

#[test]
fn a_file_that_changes_while_the_run_reads_it_gives_no_cached_result() {
    let s = Scratch::with_graph(
        r#"(
    nodes: [
        (id: "size", kind: "file_size", params: (path: "data.txt", append_after_reading: true)),
        (id: "save", kind: "save_number", inputs: (value: "size.size")),
    ],
)"#,
    );
    std::fs::write(s.path("data.txt"), b"12345").unwrap();
    let session = s.session();
    let mut config = s.config("out");
    config.cache_dir = Some(s.path("cache"));
    let message = match session.run(&s.request(&[], &[]), &config) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a result read from a changing file was accepted"),
    };
    assert!(message.contains("changed while the run read it"), "{message}");
    // Once the file holds still, the node runs on what it holds, and only then is cached.
    let steady = ["size.append_after_reading=false"];
    let run = session.run(&s.request(&steady, &[]), &config).unwrap();
    assert!(run.report.ids_with(Status::Ran).contains("size"));
    assert_eq!(super::support::read(&s.path("out/result.json")), br#"{"value":6.0}"#.to_vec());
}
