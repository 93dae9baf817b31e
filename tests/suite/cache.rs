//! The scheduler and the cache: what reruns, what is reused, what survives damage.

use std::collections::BTreeSet;

use bssrdf::testing::EventLog;

use super::support::{read, Scratch, DIAMOND};

fn set(ids: &[&str]) -> BTreeSet<String> {
    ids.iter().map(|s| s.to_string()).collect()
}

fn value_of(s: &Scratch, out: &str, name: &str) -> f64 {
    let json: serde_json::Value = serde_json::from_slice(&read(&s.path(&format!("{out}/{name}.json")))).unwrap();
    json["value"].as_f64().unwrap()
}

#[test]
fn second_run_is_all_cached_and_byte_identical() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    assert_eq!(EventLog::of(&first.report).ran(), set(&["a", "b", "sum", "big", "save_sum", "save_big"]));
    let second = session.run(&s.request(&[], &[]), &s.config("out2")).unwrap();
    let log = EventLog::of(&second.report);
    assert!(log.ran().is_empty(), "nothing reruns: {:?}", log.ran());
    assert_eq!(log.cached().len(), 6, "`unused` is not needed by any output");
    for f in ["sum.json", "big.json"] {
        assert_eq!(read(&s.path(&format!("out1/{f}"))), read(&s.path(&format!("out2/{f}"))));
    }
    assert_eq!(value_of(&s, "out2", "big"), 50.0);
    // run.json follows the contract.
    let run: serde_json::Value = serde_json::from_slice(&read(&s.path("out2/run.json"))).unwrap();
    assert!(run["seconds"].as_f64().is_some() && run["graph"].as_str().unwrap().ends_with("graph.ron"));
    let nodes = run["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 6);
    for n in nodes {
        assert_eq!(n["status"], "cached");
        assert_eq!(n["key"].as_str().unwrap().len(), 64);
        assert!(n["id"].is_string() && n["kind"].is_string() && n["seconds"].is_number());
    }
}

#[test]
fn set_reruns_exactly_the_node_and_its_descendants() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let run = session.run(&s.request(&["sum.bias=1"], &[]), &s.config("out")).unwrap();
    let log = EventLog::of(&run.report);
    assert_eq!(log.ran(), set(&["sum", "big", "save_sum", "save_big"]));
    assert!(log.ran_before("sum", "big") && log.ran_before("big", "save_big"));
    assert_eq!(value_of(&s, "out", "big"), 60.0);
    // Setting a parameter back to the value the first run used finds the first run's entries.
    let back = session.run(&s.request(&["sum.bias=0.0"], &[]), &s.config("out")).unwrap();
    assert!(EventLog::of(&back.report).ran().is_empty());
}

#[test]
fn swap_reruns_exactly_the_node_and_its_descendants() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let run = session.run(&s.request(&[], &["big=times_hundred"]), &s.config("out")).unwrap();
    assert_eq!(EventLog::of(&run.report).ran(), set(&["big", "save_big"]));
    assert_eq!(value_of(&s, "out", "big"), 500.0);
}

#[test]
fn file_parameters_are_keyed_by_content_not_name_or_time() {
    let graph = r#"(nodes: [
        (id: "size", kind: "file_size", params: (path: "data.bin")),
        (id: "save", kind: "save_number", inputs: (value: "size.size")),
    ])"#;
    let s = Scratch::with_graph(graph);
    std::fs::write(s.path("data.bin"), b"abc").unwrap();
    std::fs::write(s.path("copy.bin"), b"abc").unwrap();
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    // Same bytes under another name, given on the command line relative to the cwd.
    let renamed = session.run(&s.request(&["size.path=copy.bin"], &[]), &s.config("out")).unwrap();
    assert!(EventLog::of(&renamed.report).ran().is_empty());
    std::fs::write(s.path("data.bin"), b"abcd").unwrap();
    let edited = session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    assert_eq!(EventLog::of(&edited.report).ran(), set(&["size", "save"]));
    assert_eq!(value_of(&s, "out", "result"), 4.0);
}

fn entry_files(cache: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for shard in std::fs::read_dir(cache.join("objects")).unwrap() {
        for f in std::fs::read_dir(shard.unwrap().path()).unwrap() {
            out.push(f.unwrap().path());
        }
    }
    out
}

#[test]
fn truncated_bit_flipped_extended_and_swapped_entries_are_recomputed_with_a_warning() {
    for (damage, says) in [
        ("truncate", "truncated"),
        ("flip", "checksum"),
        ("extend", "1 bytes after its payload"),
        ("swap", "holds the result of another key"),
    ] {
        let s = Scratch::with_graph(DIAMOND);
        let session = s.session();
        session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
        let paths = entry_files(&s.path(".bssrdf-cache"));
        let originals: Vec<Vec<u8>> = paths.iter().map(|p| read(p)).collect();
        for (k, path) in paths.iter().enumerate() {
            let mut bytes = originals[k].clone();
            match damage {
                "truncate" => bytes.truncate(bytes.len() / 2),
                "flip" => {
                    let last = bytes.len() - 1;
                    bytes[last] ^= 0x10;
                }
                "extend" => bytes.push(0),
                // Each entry's file holds another, intact entry: a copy under the wrong name.
                _ => bytes = originals[(k + 1) % originals.len()].clone(),
            }
            std::fs::write(path, bytes).unwrap();
        }
        let run = session.run(&s.request(&[], &[]), &s.config("out2")).unwrap();
        let log = EventLog::of(&run.report);
        // The savers are read first; finding them damaged pulls in their inputs, and so on.
        assert!(!log.corrupt().is_empty(), "{damage}: damage must be detected");
        assert!(
            run.report.cache_warnings.iter().any(|w| w.contains("recomputing") && w.contains(says)),
            "{damage}: {:?}",
            run.report.cache_warnings
        );
        assert_eq!(value_of(&s, "out2", "big"), 50.0, "{damage}");
        assert_eq!(value_of(&s, "out2", "sum"), 5.0, "{damage}");
        // And the recomputed entries are whole again.
        let again = session.run(&s.request(&[], &[]), &s.config("out3")).unwrap();
        assert!(EventLog::of(&again.report).ran().is_empty(), "{damage}");
    }
}

#[test]
fn concurrent_runs_on_one_cache_both_finish_correctly() {
    let s = Scratch::with_graph(DIAMOND);
    let handles: Vec<_> = (0..4)
        .map(|k| {
            let graph = s.graph();
            let root = s.dir.path().to_path_buf();
            std::thread::spawn(move || {
                let mut session = bssrdf::session::Session::new(super::support::registry());
                session.cwd = root.clone();
                let request = session.request(&graph, &[format!("sum.bias={}", k % 2)], &[]);
                let config =
                    bssrdf::session::RunConfig { out_dir: Some(root.join(format!("out{k}"))), ..Default::default() };
                session.run(&request, &config).map(|_| ()).map_err(|e| e.to_string())
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap().unwrap();
    }
    for k in 0..4 {
        assert_eq!(value_of(&s, &format!("out{k}"), "big"), 50.0 + 10.0 * (k % 2) as f64);
    }
    // No temporary file is left visible as an entry.
    for f in entry_files(&s.path(".bssrdf-cache")) {
        assert!(!f.file_name().unwrap().to_string_lossy().starts_with(".tmp"), "{}", f.display());
    }
}

#[test]
fn no_cache_runs_everything_and_stores_nothing() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let config = bssrdf::session::RunConfig { no_cache: true, ..s.config("out") };
    for _ in 0..2 {
        let run = session.run(&s.request(&[], &[]), &config).unwrap();
        assert_eq!(EventLog::of(&run.report).ran().len(), 6);
    }
    assert!(!s.path(".bssrdf-cache").exists());
}

#[test]
fn gc_removes_least_recently_used_entries_first() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let store = bssrdf::store::Store::open(s.path(".bssrdf-cache")).unwrap();
    assert_eq!(store.stats().entries, 6);
    // Every entry but the two savers' was last used an hour ago.
    let savers: Vec<String> =
        first.report.nodes.iter().filter(|n| n.id.starts_with("save_")).map(|n| n.key.clone()).collect();
    let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    let mut keep = 0;
    for path in entry_files(store.root()) {
        if savers.iter().any(|k| path.ends_with(k)) {
            keep += std::fs::metadata(&path).unwrap().len();
        } else {
            std::fs::File::options().write(true).open(&path).unwrap().set_modified(hour_ago).unwrap();
        }
    }
    // An entry's fingerprint goes and stays with it, whatever its own age.
    for dir in std::fs::read_dir(store.root().join("fingerprints")).unwrap().flatten() {
        for f in std::fs::read_dir(dir.path()).unwrap().flatten() {
            if savers.iter().any(|k| f.path().ends_with(format!("{k}.json"))) {
                keep += std::fs::metadata(f.path()).unwrap().len();
            }
            std::fs::File::options().write(true).open(f.path()).unwrap().set_modified(hour_ago).unwrap();
        }
    }
    let dry = store.gc_dry_run(keep);
    assert_eq!((dry.entries, dry.other_files, store.stats().entries), (4, 4, 6), "{dry:?}");
    store.gc(keep);
    let after = store.stats();
    assert_eq!((after.entries, after.other_files, after.bytes), (2, 2, keep), "{after:?}");
    // The nodes upstream rerun to key the savers, give the same values, and the savers' kept
    // entries serve them.
    let run = session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let log = EventLog::of(&run.report);
    assert_eq!(log.ran(), set(&["a", "b", "sum", "big"]));
    assert_eq!(log.cached(), set(&["save_sum", "save_big"]));
}

#[test]
fn a_rerun_that_gives_the_same_value_leaves_everything_below_it_cached() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    // `count` does not change what `add` computes: `sum` reruns, and its value is the same.
    let tweaked = session.run(&s.request(&["sum.count=3"], &[]), &s.config("out2")).unwrap();
    let log = EventLog::of(&tweaked.report);
    assert_eq!(log.ran(), set(&["sum"]), "only the node whose parameter changed reruns");
    assert_eq!(log.cached(), set(&["a", "b", "big", "save_sum", "save_big"]));
    let statuses: Vec<(String, String)> = tweaked
        .report
        .nodes
        .iter()
        .map(|n| (n.id.clone(), serde_json::to_value(n.status).unwrap().as_str().unwrap().to_string()))
        .collect();
    assert!(statuses.contains(&("sum".into(), "ran".into())) && statuses.contains(&("big".into(), "cached".into())));
    assert_eq!(read(&s.path("out1/big.json")), read(&s.path("out2/big.json")));
    // `explain` says, before a run, that what is below a changed node reruns only if its
    // value changes.
    let text = s.explain(&["sum.count=4"], &[]);
    assert!(text.contains("[DIRTY] sum (add): parameter `count` changed: 3 -> 4"), "{text}");
    assert!(text.contains("[MAYBE] big (times_ten): reruns only if the value of `sum` changes"), "{text}");
    // A change that does change the value reruns everything below.
    let changed = session.run(&s.request(&["sum.bias=1"], &[]), &s.config("out4")).unwrap();
    assert_eq!(EventLog::of(&changed.report).ran(), set(&["sum", "big", "save_sum", "save_big"]));
}

#[test]
fn explain_names_the_changed_parameter_and_the_dirty_upstream() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let text = s.explain(&["sum.bias=2"], &[]);
    assert!(text.contains("[FRESH] a (number)"), "{text}");
    assert!(text.contains("[DIRTY] sum (add): parameter `bias` changed: 0.0 -> 2.0"), "{text}");
    assert!(text.contains("[MAYBE] big (times_ten): reruns only if the value of `sum` changes"), "{text}");
}

#[test]
fn explain_compares_with_the_entries_the_cache_holds_not_with_the_last_run() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out1")).unwrap();
    // Every node's last run is on another value of `a`; the first run's entries stay.
    session.run(&s.request(&["a.value=5"], &[]), &s.config("out2")).unwrap();
    let text = s.explain(&["sum.bias=2"], &[]);
    let line = |text: &str, id: &str| text.lines().find(|l| l.contains(&format!("] {id} ("))).unwrap().to_string();
    assert_eq!(line(&text, "a"), "[FRESH] a (number)", "{text}");
    // `a` and `b` are fresh and the cache holds `sum`'s result on their values: only the
    // parameter differs, and no input is said to have changed.
    assert_eq!(line(&text, "sum"), "[DIRTY] sum (add): parameter `bias` changed: 0.0 -> 2.0", "{text}");
    assert_eq!(line(&text, "big"), "[MAYBE] big (times_ten): reruns only if the value of `sum` changes", "{text}");
    // A node with no result of its own is compared with the nearest of its kind, named.
    assert!(line(&text, "unused").starts_with("[DIRTY] unused (number): compared with the result of node `"), "{text}");
    // Without `sum`'s result on those values (gc took it), that is the reason: not a change.
    let key = &first.report.nodes.iter().find(|n| n.id == "sum").unwrap().key;
    std::fs::remove_file(s.path(".bssrdf-cache/objects").join(&key[..2]).join(key)).unwrap();
    let text = s.explain(&[], &[]);
    let sum = line(&text, "sum");
    assert!(
        sum.starts_with(
            "[DIRTY] sum (add): the cache holds no result of these parameters made from the values it reads now"
        ) && sum.contains("other values of `a`")
            && !sum.contains("changed"),
        "{text}"
    );
    assert_eq!(line(&text, "big"), "[MAYBE] big (times_ten): reruns only if the value of `sum` changes", "{text}");
}

#[test]
fn sweep_runs_shared_nodes_once_and_tabulates_json_outputs() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let axes = [
        bssrdf::sweep::Axis::vary("sum.bias=0,1,2").unwrap(),
        bssrdf::sweep::Axis::swap_each("big=times_ten,times_hundred").unwrap(),
    ];
    let rows =
        bssrdf::sweep::sweep(&session, &s.request(&[], &[]), &axes, &s.config("unused"), &s.path("sweep"), None, None)
            .unwrap()
            .rows;
    assert_eq!(rows.len(), 6);
    // `a` and `b` ran in the first variant only; every later variant reuses them.
    assert!(rows[1..].iter().all(|r| r.ran <= 4), "{:?}", rows.iter().map(|r| r.ran).collect::<Vec<_>>());
    let csv = String::from_utf8(read(&s.path("sweep/sweep.csv"))).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[0].starts_with("variant,sum.bias,big,big.value,cached,seconds,"), "{csv}");
    let header: Vec<&str> = lines[0].split(',').collect();
    let row: Vec<&str> =
        lines.iter().find(|l| l.starts_with("sum.bias-2__big-times_hundred,")).unwrap().split(',').collect();
    let field = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
    assert_eq!((field("big.value"), field("sum.value"), field("status")), ("700.0", "7.0", "ok"));
    // A node from the cache is timed by the run that computed it, the same in every row.
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let a_times: BTreeSet<&str> = lines[1..].iter().map(|l| l.split(',').nth(column("seconds.a")).unwrap()).collect();
    assert_eq!(a_times.len(), 1, "{csv}");
    assert_ne!(field("cached"), "0", "{csv}");
    // The Markdown table: status, time, cached nodes and the results that differ.
    let md = String::from_utf8(read(&s.path("sweep/sweep.md"))).unwrap();
    let md_header = md.lines().next().unwrap();
    for column in ["status", "seconds", "cached", "big.value", "sum.value"] {
        assert!(md_header.contains(&format!(" {column} |")), "{md_header}");
    }
    assert!(!md_header.contains("seconds.a") && !md_header.contains("wall_seconds"), "{md_header}");
    assert!(s.path("sweep/sum.bias-2__big-times_hundred/big.json").is_file());
    // The page shows the same table, one row per variant, and the figures it is given.
    bssrdf::sweep::write_html(&s.path("sweep"), &axes, &rows, None, &["sweep.png"]).unwrap();
    let html = String::from_utf8(read(&s.path("sweep/sweep.html"))).unwrap();
    assert!(html.contains("<img src=\"sweep.png\""), "{html}");
    assert_eq!(html.matches("<tr>").count(), 1 + rows.len(), "{html}");
    assert!(html.contains("<th>big.value</th>") && html.contains("<td>sum.bias-2__big-times_hundred</td>"), "{html}");
}

#[test]
fn stats_and_gc_cover_fingerprints_and_leftover_temporary_files() {
    let s = Scratch::with_graph(DIAMOND);
    s.session().run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let root = s.path(".bssrdf-cache");
    let store = bssrdf::store::Store::open(&root).unwrap();
    let shard = std::fs::read_dir(root.join("objects")).unwrap().next().unwrap().unwrap().path();
    // A temporary file a killed writer left an hour ago, and one being written now.
    let (stale, fresh) = (shard.join(".tmp-stale"), shard.join(".tmp-fresh"));
    std::fs::write(&stale, vec![0u8; 1000]).unwrap();
    std::fs::write(&fresh, vec![0u8; 1000]).unwrap();
    let hour_ago = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    std::fs::File::options().write(true).open(&stale).unwrap().set_modified(hour_ago).unwrap();
    let stats = store.stats();
    assert_eq!(stats.entries, 6);
    // Six fingerprints and the stale file; the fresh one may be a write in progress.
    assert_eq!(stats.other_files, 7, "{stats:?}");
    store.gc(0);
    let left = store.stats();
    assert_eq!((left.entries, left.other_files, left.bytes), (0, 0, 0), "{left:?}");
    assert!(!stale.exists() && fresh.exists());
    let fingerprints: usize = std::fs::read_dir(root.join("fingerprints"))
        .unwrap()
        .flatten()
        .map(|d| std::fs::read_dir(d.path()).unwrap().count())
        .sum();
    assert_eq!(fingerprints, 0);
}

#[test]
fn hashing_a_folder_with_a_fifo_and_a_link_loop_ends_and_still_sees_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let capture = dir.path().join("capture");
    std::fs::create_dir(&capture).unwrap();
    std::fs::write(capture.join("image.txt"), b"pixels").unwrap();
    // Two links back to the folder: followed, they would loop for ever.
    std::os::unix::fs::symlink(".", capture.join("self")).unwrap();
    std::os::unix::fs::symlink("..", capture.join("parent")).unwrap();
    std::os::unix::fs::symlink("image.txt", capture.join("alias.txt")).unwrap();
    // A FIFO: opening it would block until a writer came.
    let fifo = std::process::Command::new("mkfifo").arg(capture.join("pipe")).status().is_ok_and(|s| s.success());
    if !fifo {
        eprintln!("note: mkfifo is not available; the FIFO case is not checked");
    }
    let before = bssrdf::key::content_hash(&capture);
    assert_eq!(before, bssrdf::key::content_hash(&capture), "hashing is deterministic");
    std::fs::write(capture.join("image.txt"), b"other pixels").unwrap();
    assert_ne!(before, bssrdf::key::content_hash(&capture), "an edited file changes the hash");
}

#[test]
fn sweep_values_that_make_the_same_folder_name_are_refused_before_anything_runs() {
    let s = Scratch::with_graph(DIAMOND);
    let axes = [bssrdf::sweep::Axis::vary(r#"save_sum.name="x y","x_y""#).unwrap()];
    let err = bssrdf::sweep::sweep(
        &s.session(),
        &s.request(&[], &[]),
        &axes,
        &s.config("unused"),
        &s.path("sweep"),
        None,
        None,
    )
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(err.contains("`save_sum.name=\"x y\"` and `save_sum.name=\"x_y\"` would both be written to the folder `save_sum.name-_x_y_`"), "{err}");
    assert!(!s.path("sweep").exists(), "a variant ran before the collision was refused");
}

#[test]
fn a_cached_node_reports_what_computing_it_cost_in_the_run_that_did() {
    let s = Scratch::with_graph(DIAMOND);
    let session = s.session();
    let first = session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    let again = session.run(&s.request(&[], &[]), &s.config("out")).unwrap();
    for (ran, cached) in first.report.nodes.iter().zip(&again.report.nodes) {
        assert_eq!(ran.id, cached.id);
        assert_eq!(format!("{:?}", cached.status), "Cached", "{}", cached.id);
        assert!(ran.compute_seconds > 0.0 && ran.compute_seconds == ran.seconds, "{}", ran.id);
        // Bit for bit the first run's figure, not the time loading took.
        assert_eq!(cached.compute_seconds.to_bits(), ran.compute_seconds.to_bits(), "{}", cached.id);
    }
}
