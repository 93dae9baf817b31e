//! The `bssrdf` command as a user runs it: exit codes, messages, files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bssrdf(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bssrdf")).args(args).current_dir(cwd).output().expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn example_args<'a>(out: &'a str, cache: &'a str) -> Vec<&'a str> {
    vec!["run", "graphs/controlled.ron", "--out", out, "--cache-dir", cache]
}

#[test]
fn the_readme_example_runs_then_comes_from_the_cache_byte_for_byte() {
    let tmp = tempfile::tempdir().unwrap();
    let (out1, out2, cache) = (tmp.path().join("o1"), tmp.path().join("o2"), tmp.path().join("c"));
    let (o1, o2, c) = (out1.to_str().unwrap(), out2.to_str().unwrap(), cache.to_str().unwrap());
    let first = bssrdf(&example_args(o1, c), &repo());
    assert!(first.status.success(), "{}", stderr(&first));
    let second = bssrdf(&example_args(o2, c), &repo());
    assert!(second.status.success(), "{}", stderr(&second));
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out2.join("run.json")).unwrap()).unwrap();
    let nodes = run["nodes"].as_array().unwrap();
    assert!(nodes.len() >= 12);
    assert!(nodes.iter().all(|n| n["status"] == "cached"), "{run:#}");
    for f in ["profile.json", "profile.png", "dipole.json", "solve.json"] {
        assert_eq!(std::fs::read(out1.join(f)).unwrap(), std::fs::read(out2.join(f)).unwrap(), "{f}");
    }
}

#[test]
fn two_concurrent_runs_on_one_cache_both_finish_with_the_same_results() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("shared-cache");
    let spawn = |k: usize| {
        let out = tmp.path().join(format!("o{k}"));
        Command::new(env!("CARGO_BIN_EXE_bssrdf"))
            .args(["run", "graphs/controlled.ron", "--out"])
            .arg(&out)
            .arg("--cache-dir")
            .arg(&cache)
            .current_dir(repo())
            .spawn()
            .unwrap()
    };
    let (mut a, mut b) = (spawn(0), spawn(1));
    assert!(a.wait().unwrap().success() && b.wait().unwrap().success());
    for f in ["profile.json", "dipole.json", "solve.json"] {
        let (x, y) = (
            std::fs::read(tmp.path().join("o0").join(f)).unwrap(),
            std::fs::read(tmp.path().join("o1").join(f)).unwrap(),
        );
        assert_eq!(x, y, "{f}");
    }
    for shard in std::fs::read_dir(cache.join("objects")).unwrap() {
        for entry in std::fs::read_dir(shard.unwrap().path()).unwrap() {
            let name = entry.unwrap().file_name();
            assert!(!name.to_string_lossy().starts_with(".tmp"), "a partial file is visible: {name:?}");
        }
    }
}

#[test]
fn check_reports_every_problem_with_file_line_and_column_and_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = tmp.path().join("bad.ron");
    std::fs::write(
        &graph,
        r#"(nodes: [
    (id: "capture", kind: "load_captur"),
    (id: "basis", kind: "piecewise_constant_basis", params: (count: "many")),
])"#,
    )
    .unwrap();
    let o = bssrdf(&["check", graph.to_str().unwrap()], &repo());
    assert!(!o.status.success());
    let text = stderr(&o);
    assert!(
        text.contains("bad.ron:2:21: error: node `capture`: unknown kind `load_captur` (did you mean `load_capture`?)"),
        "{text}"
    );
    assert!(
        text.contains("bad.ron:3:62: error: node `basis`: parameter `count`: expected an int, found string \"many\""),
        "{text}"
    );
    assert!(text.contains("required input `surface`"), "{text}");
    assert!(bssrdf(&["check", "graphs/controlled.ron"], &repo()).status.success());
}

#[test]
fn a_set_value_of_the_wrong_type_is_quoted_with_the_type_expected() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o");
    let args = ["run", "graphs/controlled.ron", "--no-cache", "--set", "basis.count=abc", "--out"];
    let o = bssrdf(&[&args[..], &[out.to_str().unwrap()]].concat(), &repo());
    assert!(!o.status.success());
    let text = stderr(&o);
    assert!(text.contains("parameter `count` (from --set basis.count=abc): expected an int, got `abc`"), "{text}");
    // Valid RON of another type is quoted as given too.
    let o = bssrdf(&["check", "graphs/controlled.ron", "--set", "basis.count=2.5"], &repo());
    assert!(stderr(&o).contains("(from --set basis.count=2.5): expected an int, got `2.5`"), "{}", stderr(&o));
}

/// Run the binary with its stderr going to a file, as a log redirected by a user is: what
/// the file holds.
fn stderr_to_file(args: &[&str], cwd: &Path, env: &[(&str, &str)]) -> String {
    let file = cwd.join(format!("stderr-{}.txt", std::time::SystemTime::UNIX_EPOCH.elapsed().unwrap().as_nanos()));
    let status = Command::new(env!("CARGO_BIN_EXE_bssrdf"))
        .args(args)
        .current_dir(cwd)
        .env_remove("RUST_LOG")
        .envs(env.iter().copied())
        .stderr(std::fs::File::create(&file).unwrap())
        .stdout(std::process::Stdio::null())
        .status()
        .expect("the binary runs");
    let text = std::fs::read_to_string(&file).unwrap();
    assert!(status.success(), "{args:?}: {text}");
    text
}

/// A material in object widths, sized without a width: `size` warns.
const WARNING_GRAPH: &str = r#"(nodes: [
    (id: "material", kind: "dipole_profile", params: (unit: "object_width")),
    (id: "size", kind: "profile_to_mm", params: (mm_per_unit: 0.0), inputs: (profile: "material.profile")),
    (id: "save", kind: "save_profile", inputs: (profile: "size.profile")),
])"#;

/// Two quick nodes of the pipeline: a measured material, saved.
const SMALL_GRAPH: &str = r#"(nodes: [
    (id: "material", kind: "dipole_profile", params: (material: "marble")),
    (id: "save", kind: "save_json", params: (file: "marble.json"), inputs: (record: "material.record")),
])"#;

/// `text` written to `dir/name`.
fn graph_file(dir: &Path, name: &str, text: &str) -> PathBuf {
    let graph = dir.join(name);
    std::fs::write(&graph, text).unwrap();
    graph
}

#[test]
fn logs_warnings_and_errors_redirected_to_a_file_have_no_colour_codes() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = graph_file(tmp.path(), "w.ron", WARNING_GRAPH);
    let graph = graph.to_str().unwrap();
    let run = ["run", graph, "--no-cache", "--out", "o"];
    let warned = stderr_to_file(&run, tmp.path(), &[]);
    assert!(warned.contains("warning: [size] the object's width is not known"), "{warned}");
    let logged = stderr_to_file(&[&["-v"][..], &run].concat(), tmp.path(), &[]);
    assert!(logged.contains("DEBUG") && logged.contains("warning: [size]"), "{logged}");
    let failed = bssrdf(&["check", graph, "--set", "size.mm_per_unit=wide"], tmp.path());
    assert!(!failed.status.success() && stderr(&failed).contains("error"), "{}", stderr(&failed));
    for text in [&warned, &logged, &stderr(&failed)] {
        assert!(!text.contains("\x1b["), "an escape code in\n{text}");
    }
}

#[test]
fn two_v_and_rust_log_give_trace_lines_of_the_engine_and_one_v_does_not() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = graph_file(tmp.path(), "g.ron", SMALL_GRAPH);
    let run = |flags: &[&str], env: &[(&str, &str)]| {
        let args = ["run", graph.to_str().unwrap(), "--out", "o"];
        stderr_to_file(&[&args[..], flags].concat(), tmp.path(), env)
    };
    let trace = run(&["-vv", "--cache-dir", "c"], &[]);
    assert!(trace.lines().any(|l| l.contains(" TRACE ") && l.contains("key")), "{trace}");
    assert!(trace.contains("cache miss") && trace.contains(" DEBUG "), "{trace}");
    let again = run(&["--cache-dir", "c"], &[("RUST_LOG", "bssrdf=trace")]);
    assert!(again.lines().any(|l| l.contains(" TRACE ") && l.contains("cache hit")), "{again}");
    // Nodes that run log at debug level.
    let debug = run(&["-v", "--no-cache"], &[]);
    assert!(debug.contains(" DEBUG ") && !debug.contains(" TRACE "), "{debug}");
    assert!(!run(&["--no-cache"], &[]).contains(" DEBUG "));
}

#[test]
fn a_node_error_names_the_node_and_the_file_and_fails() {
    let o = bssrdf(
        &[
            "run",
            "graphs/controlled.ron",
            "--no-cache",
            "--set",
            "capture.dir=no/such/capture",
            "--out",
            "/tmp/bssrdf-never",
        ],
        &repo(),
    );
    assert!(!o.status.success());
    let text = stderr(&o);
    assert!(text.contains("node `capture` (load_capture)") && text.contains("no/such/capture"), "{text}");
}

#[test]
fn a_warning_prints_and_is_listed_in_run_json_and_report_html_again_when_cached() {
    use bssrdf_nodes::imageio::{encode_mask_png, read_mask, MatteChannel};
    let tmp = tempfile::tempdir().unwrap();
    let example = repo().join("examples/marble-ellipsoid");
    // The example's matte with three one-pixel specks in the corners, far from the object.
    let mut matte = read_mask(&example.join("matte.png"), MatteChannel::Auto, 0.5).unwrap();
    let (w, h) = (matte.width, matte.height);
    for p in [0, w - 1, w * h - 1] {
        assert!(!matte.data[p], "the corners are background");
        matte.data[p] = true;
    }
    let damaged = tmp.path().join("specks.png");
    std::fs::write(&damaged, encode_mask_png(&matte).unwrap()).unwrap();
    let image = format!("image.path={}", example.join("image.exr").display());
    let matte = format!("matte.path={}", damaged.display());
    let cache = tmp.path().join("cache");
    let message = "removed 3 stray parts of the input `matte` (3 pixels in all), each smaller than `min_part` = \
                   0.01 of the largest part, as stray specks";
    let mut lists = Vec::new();
    let mut pages = Vec::new();
    for out in ["o1", "o2"] {
        let out = tmp.path().join(out);
        let args = ["run", "graphs/single-image.ron", "--set", &image, "--set", &matte, "--out"];
        let o =
            bssrdf(&[&args[..], &[out.to_str().unwrap(), "--cache-dir", cache.to_str().unwrap()]].concat(), &repo());
        let text = stderr(&o);
        assert!(o.status.success(), "{text}");
        assert!(text.contains(&format!("warning: [clean] {message}")), "{text}");
        let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
        let warnings = run["warnings"].as_array().unwrap().clone();
        let clean: Vec<_> = warnings.iter().filter(|w| w["node"] == "clean").collect();
        assert_eq!(clean.len(), 1, "{run:#}");
        assert!(clean[0]["message"].as_str().unwrap().starts_with(message), "{run:#}");
        let page = String::from_utf8(std::fs::read(out.join("report.html")).unwrap()).unwrap();
        let top = page.find("<h2>Warnings</h2>").expect("a warnings box");
        assert!(top < page.find("<nav>").unwrap(), "the box tops the page");
        assert!(page.contains(&format!("<span class=\"node\">[clean]</span> {message}")), "the box names the node");
        lists.push(warnings);
        pages.push(page);
        if lists.len() == 2 {
            assert!(run["nodes"].as_array().unwrap().iter().all(|n| n["status"] == "cached"), "{run:#}");
        }
    }
    assert_eq!(lists[0], lists[1], "the cached run lists the same warnings");
    assert_eq!(pages[0], pages[1]);
}

#[test]
fn a_reader_that_stops_early_ends_the_listing_quietly() {
    // `bssrdf nodes | head -3`: the pipe is closed before the listing is written.
    let mut child = Command::new(env!("CARGO_BIN_EXE_bssrdf"))
        .args(["nodes"])
        .current_dir(repo())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary runs");
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    assert!(o.status.success(), "{:?}: {}", o.status, stderr(&o));
}

#[test]
fn the_catalogue_lists_every_kind_with_ports_and_defaults() {
    let o = bssrdf(&["nodes", "--json"], &repo());
    assert!(o.status.success());
    let all: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let kinds: Vec<&str> = all.as_array().unwrap().iter().map(|k| k["kind"].as_str().unwrap()).collect();
    for k in [
        "load_capture",
        "remove_highlights",
        "subtract_indirect",
        "clean_matte",
        "irradiance_maps",
        "piecewise_constant_basis",
        "piecewise_linear_basis",
        "gaussian_basis",
        "hermite_basis",
        "legendre_basis",
        "qmr_solve",
        "dense_solve",
        "anneal_hermite",
        "scale_profile",
        "dipole_fit",
        "render",
        "save_profile",
    ] {
        assert!(kinds.contains(&k), "{k} missing from {kinds:?}");
    }
    let one = bssrdf(&["nodes", "qmr_solve"], &repo());
    let text = String::from_utf8_lossy(&one.stdout);
    assert!(text.contains("qmr_solve (version") && text.contains("system") && text.contains("tolerance"), "{text}");
    assert!(!bssrdf(&["nodes", "no_such_kind"], &repo()).status.success());
}

#[test]
fn the_json_catalogue_gives_every_default_in_its_own_type() {
    let o = bssrdf(&["nodes", "--json"], &repo());
    let all: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for kind in all.as_array().unwrap() {
        for p in kind["params"].as_array().unwrap() {
            let (ty, default) = (p["type"].as_str().unwrap(), &p["default"]);
            let numbers =
                |n: usize| default.as_array().is_some_and(|a| a.iter().all(|x| x.is_number()) && a.len() >= n);
            let ok = match ty {
                "int" => default.is_i64() || default.is_u64(),
                "float" => default.is_number(),
                "bool" => default.is_boolean(),
                "string" | "path" | "folder" => default.is_string(),
                "(x, y, z)" => numbers(3) && default.as_array().unwrap().len() == 3,
                "[float, ...]" => numbers(0),
                "[string, ...]" | "[path, ...]" => default.as_array().is_some_and(|a| a.iter().all(|x| x.is_string())),
                _ if ty.starts_with("one of ") => default.is_string(),
                _ => panic!("a parameter type the test does not know: {ty}"),
            };
            assert!(ok, "{}.{}: {ty} with default {default}", kind["kind"], p["name"]);
            seen.insert(ty.split(' ').next().unwrap().to_string());
        }
    }
    for ty in ["int", "float", "bool", "string", "path", "one", "(x,", "[float,", "[string,", "[path,"] {
        assert!(seen.contains(ty), "no parameter of type {ty}: {seen:?}");
    }
    let one = bssrdf(&["nodes", "qmr_solve", "--json"], &repo());
    let qmr: serde_json::Value = serde_json::from_slice(&one.stdout).unwrap();
    let tolerance = qmr["params"].as_array().unwrap().iter().find(|p| p["name"] == "tolerance").unwrap();
    assert!(tolerance["default"].is_f64(), "{tolerance}");
}

#[test]
fn dot_draws_every_edge() {
    let o = bssrdf(&["dot", "graphs/controlled.ron"], &repo());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.starts_with("digraph") && text.contains("\"basis\" -> \"solve\" [label=\"system -> system\""),
        "{text}"
    );
}

#[test]
fn the_readme_says_what_renders_the_output_of_dot() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let row = readme.lines().find(|l| l.starts_with("| `bssrdf dot")).expect("the command table has `bssrdf dot`");
    assert!(row.contains("Graphviz's `dot`") && row.contains("package `graphviz`"), "{row}");
}

#[test]
fn cache_stats_and_gc_report_sizes() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("c");
    let out = tmp.path().join("o");
    assert!(bssrdf(&example_args(out.to_str().unwrap(), cache.to_str().unwrap()), &repo()).status.success());
    let stats = bssrdf(&["cache", "stats", "--cache-dir", cache.to_str().unwrap()], &repo());
    assert!(String::from_utf8_lossy(&stats.stdout).contains("entries"), "{}", stderr(&stats));
    let gc = bssrdf(&["cache", "gc", "--max-size", "0", "--cache-dir", cache.to_str().unwrap()], &repo());
    assert!(
        String::from_utf8_lossy(&gc.stdout).contains("0 entries, 0 B left"),
        "{}",
        String::from_utf8_lossy(&gc.stdout)
    );
    assert!(!bssrdf(&["cache", "gc", "--max-size", "lots", "--cache-dir", cache.to_str().unwrap()], &repo())
        .status
        .success());
}

/// [`SMALL_GRAPH`] run once into the cache folder `dir/c`.
fn small_cache(dir: &Path) -> PathBuf {
    let graph = graph_file(dir, "g.ron", SMALL_GRAPH);
    let o = bssrdf(&["run", graph.to_str().unwrap(), "--out", "o", "--cache-dir", "c"], dir);
    assert!(o.status.success(), "{}", stderr(&o));
    dir.join("c")
}

#[test]
fn gc_takes_sizes_with_units_refuses_a_small_bare_number_and_can_dry_run() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = small_cache(tmp.path());
    let c = cache.to_str().unwrap();
    let gc = |args: &[&str]| bssrdf(&[&["cache", "gc", "--cache-dir", c][..], args].concat(), tmp.path());
    let stdout = |o: &Output| String::from_utf8_lossy(&o.stdout).into_owned();
    let entries = || {
        let o = bssrdf(&["cache", "stats", "--cache-dir", c], tmp.path());
        stdout(&o).split(": ").nth(1).unwrap().split(' ').next().unwrap().parse::<u64>().unwrap()
    };
    assert_eq!(entries(), 2);
    // 500 bytes would empty the cache: a bare number that small is refused, nothing removed.
    let o = gc(&["--max-size", "500"]);
    assert!(!o.status.success() && stderr(&o).contains("`500` has no unit"), "{}", stderr(&o));
    assert_eq!(entries(), 2);
    for size in ["1G", "100MB", "500k", "2GiB", "1048576", "64KIB"] {
        let o = gc(&["--max-size", size]);
        assert!(o.status.success() && stdout(&o).starts_with("removed 0 entries"), "{size}: {}", stderr(&o));
    }
    let o = gc(&["--max-size", "0", "--dry-run"]);
    assert!(o.status.success() && stdout(&o).starts_with("would remove 2 entries"), "{}", stdout(&o));
    assert!(stdout(&o).contains("nothing removed"), "{}", stdout(&o));
    assert_eq!(entries(), 2, "--dry-run removed entries");
    let o = gc(&["--max-size", "0"]);
    assert!(stdout(&o).contains("removed 2 entries") && stdout(&o).contains("0 entries, 0 B left"), "{}", stdout(&o));
    let help = stdout(&bssrdf(&["cache", "gc", "--help"], tmp.path()));
    assert!(help.contains("powers of 1024") && help.contains("--dry-run") && help.contains("1 MiB"), "{help}");
}

#[test]
fn a_damaged_cache_entry_is_reported_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (cache, out) = (tmp.path().join("c"), tmp.path().join("o"));
    let (o, c) = (out.to_str().unwrap(), cache.to_str().unwrap());
    assert!(bssrdf(&example_args(o, c), &repo()).status.success());
    let mut damaged = 0;
    for shard in std::fs::read_dir(cache.join("objects")).unwrap() {
        for f in std::fs::read_dir(shard.unwrap().path()).unwrap() {
            let path = f.unwrap().path();
            let mut bytes = std::fs::read(&path).unwrap();
            bytes.push(0);
            std::fs::write(&path, bytes).unwrap();
            damaged += 1;
        }
    }
    assert!(damaged > 0);
    let again = bssrdf(&example_args(o, c), &repo());
    assert!(again.status.success(), "{}", stderr(&again));
    let text = stderr(&again);
    let lines: Vec<&str> = text.lines().filter(|l| l.contains("bytes after its payload")).collect();
    assert!(!lines.is_empty(), "{text}");
    // Each damaged entry is named on one line only (not once by the log and again in the summary).
    let entries: Vec<&str> =
        lines.iter().filter_map(|l| l.split("cache entry ").nth(1)?.split_whitespace().next()).collect();
    let unique: std::collections::BTreeSet<&str> = entries.iter().copied().collect();
    assert_eq!(unique.len(), lines.len(), "a cache warning printed more than once:\n{text}");
}

#[test]
fn a_file_the_capture_does_not_read_reruns_nothing_and_one_it_reads_reruns_its_readers() {
    let tmp = tempfile::tempdir().unwrap();
    let capture = tmp.path().join("capture");
    std::fs::create_dir(&capture).unwrap();
    for f in std::fs::read_dir(repo().join("examples/marble-ellipsoid")).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), capture.join(f.file_name())).unwrap();
    }
    let (cache, out) = (tmp.path().join("c"), tmp.path().join("o"));
    let dir_set = format!("capture.dir=\"{}\"", capture.display());
    let args = ["run", "graphs/controlled.ron", "--set", &dir_set, "--out", out.to_str().unwrap()];
    let run = |extra: &[&str]| {
        let mut all: Vec<&str> = args.to_vec();
        all.extend(["--cache-dir", cache.to_str().unwrap()]);
        all.extend(extra);
        let o = bssrdf(&all, &repo());
        assert!(o.status.success(), "{}", stderr(&o));
        let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
        run["nodes"].as_array().unwrap().iter().filter(|n| n["status"] == "ran").count()
    };
    assert!(run(&[]) > 0);
    std::fs::write(capture.join("notes.txt"), "taken on a cloudy day").unwrap();
    std::fs::create_dir(capture.join("old-renders")).unwrap();
    assert_eq!(run(&[]), 0, "a file the capture never reads reran nodes");
    let mut case = std::fs::read_to_string(capture.join("case.json")).unwrap();
    case = case.replacen('{', "{\n  \"note\": \"edited\",", 1);
    std::fs::write(capture.join("case.json"), case).unwrap();
    assert!(run(&[]) > 0, "an edited case.json reran nothing");
}

#[test]
fn cache_commands_find_the_cache_run_used_and_never_make_one() {
    let tmp = tempfile::tempdir().unwrap();
    let graph = graph_file(tmp.path(), "g.ron", SMALL_GRAPH);
    let (g, out) = (graph.to_str().unwrap(), tmp.path().join("o"));
    assert!(bssrdf(&["run", g, "--out", out.to_str().unwrap()], tmp.path()).status.success());
    // From another folder, the graph names the cache `run` used (beside it).
    let stats = bssrdf(&["cache", "stats", "--graph", g], &repo());
    let text = String::from_utf8_lossy(&stats.stdout).into_owned();
    assert!(stats.status.success() && text.contains(" 2 entries"), "{text}{}", stderr(&stats));
    let missing = tmp.path().join("no-cache-here");
    let refused = bssrdf(&["cache", "stats", "--cache-dir", missing.to_str().unwrap()], tmp.path());
    assert!(!refused.status.success() && stderr(&refused).contains("there is no cache folder"), "{}", stderr(&refused));
    assert!(!missing.exists(), "cache stats made a cache folder");
}

#[test]
fn a_sweep_prints_one_line_per_variant_and_overlays_their_profiles() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, cache) = (tmp.path().join("sweep"), tmp.path().join("c"));
    let args = [
        "sweep",
        "graphs/controlled.ron",
        "--vary",
        "basis.count=8,12",
        "--out",
        out.to_str().unwrap(),
        "--cache-dir",
        cache.to_str().unwrap(),
    ];
    let run = bssrdf(&args, &repo());
    let log = stderr(&run);
    assert!(run.status.success(), "{log}");
    // stderr is a pipe here: plain lines, one per finished variant, no colour codes.
    assert!(log.contains("[1/2] basis.count-8: ok in ") && log.contains("[2/2] basis.count-12: ok in "), "{log}");
    assert!(!log.contains('\x1b'), "{log}");
    for plot in ["sweep.png", "sweep-log.png"] {
        let png = image::open(out.join(plot)).unwrap_or_else(|e| panic!("{plot}: {e}")).to_rgb8();
        // Not blank: the curves' colours are on the chart.
        assert!(png.pixels().filter(|p| p.0 != [255, 255, 255]).count() > 1000, "{plot}");
    }
}

/// The portable build of the pair kernels (no SIMD dispatch, `BSSRDF_SIMD=portable`) gives the
/// vector builds' result: the same profile and dipole to rounding.
#[test]
fn the_portable_kernels_give_the_vector_kernels_result() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |simd: &str| -> serde_json::Value {
        let out = tmp.path().join(simd);
        let o = Command::new(env!("CARGO_BIN_EXE_bssrdf"))
            .args(["run", "graphs/controlled.ron", "--no-cache", "--out"])
            .arg(&out)
            .current_dir(repo())
            .env("BSSRDF_SIMD", simd)
            .output()
            .unwrap();
        assert!(o.status.success(), "{simd}: {}", stderr(&o));
        serde_json::from_slice(&std::fs::read(out.join("dipole.json")).unwrap()).unwrap()
    };
    let (portable, vector) = (run("portable"), run("best"));
    for field in ["reduced_albedo", "reduced_extinction_per_mm"] {
        for c in 0..3 {
            let (a, b) = (portable[field][c].as_f64().unwrap(), vector[field][c].as_f64().unwrap());
            assert!((a - b).abs() <= 1e-6 * b.abs(), "{field}[{c}]: portable {a}, vector {b}");
        }
    }
}
