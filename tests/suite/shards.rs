//! Sweeps in shards: disjoint slices that, started at the same moment on one cache, compute
//! every shared node once and merge into the table of an unsharded run.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use bssrdf::session::RunConfig;
use bssrdf::sweep::{Axis, Shard};

use super::controlled::session;

fn graph() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("graphs/basis-study.ron")
}

/// Deterministic result columns: the timing ones differ from run to run, and `cached` with
/// which run computed a shared node first.
fn columns() -> Vec<String> {
    ["status", "error.error_mean", "solve.channels.g.condition_number", "solve.channels.r.iterations"]
        .map(String::from)
        .to_vec()
}

fn sweep(out: &Path, cache: &Path, shard: Option<Shard>) -> bssrdf::sweep::Swept {
    let session = session();
    let axes = [Axis::vary("basis.count=6,8,10,12").unwrap()];
    let config = RunConfig { cache_dir: Some(cache.to_path_buf()), ..Default::default() };
    let request = session.request(graph(), &[], &[]);
    bssrdf::sweep::sweep(&session, &request, &axes, &config, out, Some(&columns()), shard).unwrap()
}

/// The keys each variant ran (not took from the cache), by variant folder.
fn ran_keys(out: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut keys = BTreeMap::new();
    for entry in std::fs::read_dir(out).unwrap().flatten() {
        let run = entry.path().join("run.json");
        let Ok(bytes) = std::fs::read(&run) else { continue };
        let json: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
        let ran = json["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|n| n["status"] == "ran")
            .map(|n| n["key"].as_str().unwrap().to_string())
            .collect();
        keys.insert(entry.file_name().to_string_lossy().into_owned(), ran);
    }
    keys
}

#[test]
fn two_shards_at_once_on_one_cache_run_no_key_twice_and_merge_into_the_unsharded_table() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, cache) = (tmp.path().join("sharded"), tmp.path().join("cache"));
    let swept: Vec<bssrdf::sweep::Swept> = std::thread::scope(|threads| {
        let shards: Vec<_> = (1..=2)
            .map(|index| {
                let (out, cache) = (&out, &cache);
                threads.spawn(move || sweep(out, cache, Some(Shard { index, count: 2 })))
            })
            .collect();
        shards.into_iter().map(|s| s.join().unwrap()).collect()
    });
    assert_eq!(swept.iter().filter(|s| s.merged).count().max(1), swept.iter().filter(|s| s.merged).count());
    assert!(swept.iter().any(|s| s.merged), "neither shard wrote the tables");
    assert!(out.join("shards/1-of-2.json").is_file() && out.join("shards/2-of-2.json").is_file());

    // Shard 1 ran variants 1 and 3, shard 2 variants 2 and 4: no key ran in both.
    let keys = ran_keys(&out);
    let of_shard = |owner: usize| -> BTreeSet<String> {
        keys.iter()
            .filter(|(variant, _)| {
                let count: usize = variant.trim_start_matches("basis.count-").parse().unwrap();
                (count / 2 - 3) % 2 == owner
            })
            .flat_map(|(_, k)| k.clone())
            .collect()
    };
    let (first, second) = (of_shard(0), of_shard(1));
    assert!(!first.is_empty() && !second.is_empty());
    let both: Vec<&String> = first.intersection(&second).collect();
    assert!(both.is_empty(), "keys computed by both shards: {both:?}");

    let alone = tmp.path().join("alone");
    let unsharded = sweep(&alone, &tmp.path().join("cache-alone"), None);
    assert!(unsharded.merged);
    let read = |dir: &Path| std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    assert_eq!(read(&out), read(&alone), "the merged table differs from the unsharded one");
    assert_eq!(
        std::fs::read_to_string(out.join("sweep.md")).unwrap(),
        std::fs::read_to_string(alone.join("sweep.md")).unwrap()
    );
}

#[test]
fn merging_needs_every_shard_and_says_which_are_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let first = sweep(&out, &tmp.path().join("cache"), Some(Shard { index: 1, count: 3 }));
    assert!(!first.merged && first.rows.len() == 2, "shard 1/3 of 4 variants runs the 1st and 4th");
    assert!(!out.join("sweep.csv").exists());
    let e = bssrdf::sweep::merge(std::slice::from_ref(&out)).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("2/3, 3/3"), "{e}");
    // The other two, into folders of their own, then merged from all three.
    let (b, c) = (tmp.path().join("b"), tmp.path().join("c"));
    sweep(&b, &tmp.path().join("cache"), Some(Shard { index: 2, count: 3 }));
    sweep(&c, &tmp.path().join("cache"), Some(Shard { index: 3, count: 3 }));
    let merged = bssrdf::sweep::merge(&[out.clone(), b, c]).unwrap();
    assert_eq!(merged.rows.iter().map(|r| r.index).collect::<Vec<_>>(), [0, 1, 2, 3]);
    assert!(out.join("sweep.csv").is_file());
}

#[test]
fn a_data_set_is_an_axis_whose_rows_are_variants() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = tmp.path().join("materials.csv");
    std::fs::write(&csv, "material.material,basis.count\nmarble,8\nskin1,10\nketchup,12\n").unwrap();
    let session = session();
    let axes = [Axis::dataset(&csv.display().to_string()).unwrap()];
    let config = RunConfig { cache_dir: Some(tmp.path().join("cache")), ..Default::default() };
    let request = session.request(graph(), &[], &[]);
    let out = tmp.path().join("out");
    let swept = bssrdf::sweep::sweep(&session, &request, &axes, &config, &out, None, None).unwrap();
    assert_eq!(swept.rows.len(), 3, "one variant per row, not the product");
    let table = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let header = table.lines().next().unwrap();
    assert!(header.starts_with("variant,material.material,basis.count,"), "{header}");
    assert!(table.lines().nth(2).unwrap().starts_with("material.material-skin1,skin1,10,"), "{table}");
    // Each row set both of its parameters.
    let counts: Vec<String> = swept.rows.iter().map(|r| r.fields["solve.channels.r.kept_columns"].clone()).collect();
    assert_eq!(counts, ["8", "10", "12"]);
}
