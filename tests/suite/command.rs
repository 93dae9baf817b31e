//! The `command` kind in whole runs: cached by its script's bytes and not its name, a broken
//! program failing only its own branch with its stderr in the error, and a Python depth
//! estimator (`examples/command/dome_depth.py`) swapped in for `depth` in the single-image
//! graph.

use std::path::{Path, PathBuf};
use std::process::Command;

use bssrdf::execute::Status;
use bssrdf::session::{RunConfig, SessionError};

use super::controlled::session;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A graph of one command that runs `sh {script} {output.r}` and saves its record, plus, with
/// `second`, a branch of its own that does the same with `other.sh`.
fn graph(dir: &Path, second: bool) -> PathBuf {
    let branch = |id: &str, script: &str| {
        format!(
            r#"(id: "{id}", kind: "command", params: (outputs: ["r: record"], script: "{script}",
                argv: ["sh", "{{script}}", "{{output.r}}"])),
            (id: "save_{id}", kind: "save_json", params: (file: "{id}.json"), inputs: (record: "{id}.r")),"#
        )
    };
    let text = format!(
        "(nodes: [{}{}])",
        branch("method", "script.sh"),
        if second { branch("other", "other.sh") } else { String::new() }
    );
    let path = dir.join("graph.ron");
    std::fs::write(&path, text).unwrap();
    path
}

fn config(dir: &Path) -> RunConfig {
    RunConfig { out_dir: Some(dir.join("out")), cache_dir: Some(dir.join("cache")), ..Default::default() }
}

fn status(report: &bssrdf::execute::RunReport, id: &str) -> Status {
    report.nodes.iter().find(|n| n.id == id).unwrap_or_else(|| panic!("no node {id}")).status
}

#[test]
fn a_command_reruns_when_its_script_changes_and_not_when_it_moves() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::write(dir.join("script.sh"), "echo '{\"answer\": 42}' > \"$1\"\n").unwrap();
    let graph = graph(dir, false);
    let session = session();
    let run = |sets: &[String]| session.run(&session.request(&graph, sets, &[]), &config(dir)).unwrap().report;
    assert_eq!(status(&run(&[]), "method"), Status::Ran);
    let saved: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("out/method.json")).unwrap()).unwrap();
    assert_eq!(saved["answer"], 42);
    assert_eq!(status(&run(&[]), "method"), Status::Cached, "an unchanged script reruns");
    // Moved and renamed: the same bytes, so the same key.
    std::fs::create_dir(dir.join("moved")).unwrap();
    std::fs::rename(dir.join("script.sh"), dir.join("moved/renamed.sh")).unwrap();
    let moved = format!("method.script={}", dir.join("moved/renamed.sh").display());
    assert_eq!(status(&run(std::slice::from_ref(&moved)), "method"), Status::Cached, "renaming the script reran it");
    // One byte more: a new key.
    std::fs::write(dir.join("moved/renamed.sh"), "echo '{\"answer\": 43}' > \"$1\" \n").unwrap();
    assert_eq!(status(&run(&[moved]), "method"), Status::Ran, "an edited script came from the cache");
}

#[test]
fn a_broken_command_fails_its_branch_with_its_stderr_and_the_rest_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    std::fs::write(dir.join("script.sh"), "echo 'ModuleNotFoundError: numpy' >&2\nexit 1\n").unwrap();
    std::fs::write(dir.join("other.sh"), "echo '{\"fine\": true}' > \"$1\"\n").unwrap();
    let graph = graph(dir, true);
    let session = session();
    let err = match session.run(&session.request(&graph, &[], &[]), &config(dir)) {
        Err(SessionError::Run(e)) => e,
        Err(e) => panic!("not a run error: {e}"),
        Ok(_) => panic!("the broken command succeeded"),
    };
    let message = err.to_string();
    assert!(
        message.contains("`method` (command)")
            && message.contains("command `sh {script} {output.r}`")
            && message.contains("exited with status 1")
            && message.contains("ModuleNotFoundError: numpy"),
        "{message}"
    );
    assert_eq!(status(&err.report, "save_method"), Status::Skipped);
    assert_eq!(status(&err.report, "other"), Status::Ran);
    assert!(dir.join("out/other.json").is_file(), "the other branch's output was not written");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/run.json")).unwrap()).unwrap();
    let method = run["nodes"].as_array().unwrap().iter().find(|n| n["id"] == "method").unwrap();
    assert!(method["error"].as_str().unwrap().contains("ModuleNotFoundError"), "{method}");
}

/// Whether `python3` has what the example scripts import; `.ci/run` installs them and sets
/// BSSRDF_REQUIRE_PYTHON, so there a missing package fails instead of skipping.
fn python_ready() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import numpy, OpenEXR, PIL"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        assert!(
            std::env::var_os("BSSRDF_REQUIRE_PYTHON").is_none(),
            "python3 with numpy, OpenEXR and Pillow is required here (BSSRDF_REQUIRE_PYTHON is set)"
        );
        eprintln!("skipping: python3 with numpy, OpenEXR and Pillow is not available");
    }
    ok
}

#[test]
fn a_python_depth_estimator_swaps_in_for_depth_and_is_cached() {
    if !python_ready() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // A copy of the example, so that editing it below leaves the repository's alone.
    for file in ["dome_depth.py", "bssrdf_files.py"] {
        std::fs::copy(repo().join("examples/command").join(file), dir.join(file)).unwrap();
    }
    let sets = |dome: &str| -> Vec<String> {
        vec![
            r#"depth.inputs=["matte: mask"]"#.into(),
            r#"depth.outputs=["surface: surface"]"#.into(),
            format!("depth.script={}", dir.join("dome_depth.py").display()),
            format!(r#"depth.depends=["{}"]"#, dir.join("bssrdf_files.py").display()),
            r#"depth.argv=["python3", "{script}", "{input.matte}", "{output.surface}", "--dome", "{value.dome}"]"#
                .into(),
            format!(r#"depth.values=["dome={dome}"]"#),
        ]
    };
    let session = session();
    let swaps = ["depth=command".to_string()];
    let graph = repo().join("graphs/single-image.ron");
    let run = |sets: &[String]| {
        session.run(&session.request(&graph, sets, &swaps), &config(dir)).unwrap_or_else(|e| panic!("{e}")).report
    };
    assert_eq!(status(&run(&sets("1.0")), "depth"), Status::Ran);
    let profile: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("out/profile.json")).unwrap()).unwrap();
    let rd = profile["channels"][0]["rd"].as_array().unwrap();
    assert!(rd[0].as_f64().unwrap() > 0.0, "the profile is empty: {profile}");
    let depth = bssrdf_nodes::imageio::read_exr_channels_within(&dir.join("out/depth.exr"), Default::default());
    assert!(depth.is_ok(), "no depth.exr: {:?}", depth.err());
    let again = run(&sets("1.0"));
    assert_eq!(status(&again, "depth"), Status::Cached);
    assert_eq!(status(&again, "solve"), Status::Cached);
    // Another setting reruns the method and what follows it.
    assert_eq!(status(&run(&sets("0.8")), "depth"), Status::Ran);
    // So does an edit of the helper it imports, declared in `depends`.
    let helper = dir.join("bssrdf_files.py");
    let text = std::fs::read_to_string(&helper).unwrap();
    std::fs::write(&helper, text + "\n# edited\n").unwrap();
    assert_eq!(status(&run(&sets("0.8")), "depth"), Status::Ran);
}

#[test]
fn the_ports_a_command_declares_are_checked_like_any_kind_s() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let text = r#"(nodes: [
        (id: "image", kind: "load_image", params: (path: "../examples/marble-ellipsoid/image.exr")),
        (id: "method", kind: "command", inputs: (matte: "image.image"),
         params: (inputs: ["matte: mask"], outputs: ["surface: surface"], argv: ["true"])),
        (id: "irradiance", kind: "irradiance_maps", inputs: (surface: "method.depth")),
    ])"#;
    let graph = dir.join("graph.ron");
    std::fs::write(&graph, text.replace("..", &repo().display().to_string())).unwrap();
    let session = session();
    let err = session.plan(&session.request(&graph, &[], &[])).err().expect("the graph is refused").to_string();
    assert!(err.contains("input `matte` expects mask but `image.image` is image"), "{err}");
    assert!(err.contains("has no output `depth`; its outputs are: surface"), "{err}");
    assert!(err.contains("required input `lights`"), "{err}");
}
