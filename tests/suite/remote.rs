//! The remote cache tier (`--cache-url`) against a real S3-compatible server (`s3s-fs`,
//! started here on a free port): a run fills it, a run with an empty local cache reruns
//! nothing, and a damaged remote entry is recomputed, not trusted.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `s3s-fs` on PATH or in cargo's bin folder; `.ci/run` installs it and sets
/// BSSRDF_REQUIRE_S3, so there its absence fails instead of skipping.
fn s3s_fs() -> Option<PathBuf> {
    let cargo_bin = std::env::var_os("CARGO_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cargo")))
        .map(|d| d.join("bin/s3s-fs"));
    let found = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .map(|d| d.join("s3s-fs"))
        .chain(cargo_bin)
        .find(|p| p.is_file());
    if found.is_none() {
        assert!(
            std::env::var_os("BSSRDF_REQUIRE_S3").is_none(),
            "s3s-fs is required here (BSSRDF_REQUIRE_S3 is set): cargo install --locked s3s-fs --version 0.14.1 --features binary"
        );
        eprintln!(
            "skipping: s3s-fs is not installed (cargo install --locked s3s-fs --version 0.14.1 --features binary)"
        );
    }
    found
}

struct Server {
    child: Child,
    port: u16,
    root: PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const ACCESS: &str = "bssrdf-test";
const SECRET: &str = "bssrdf-test-secret";

fn start(binary: &Path, root: &Path) -> Server {
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    std::fs::create_dir_all(root.join("bucket")).unwrap();
    let child = Command::new(binary)
        .args(["--host", "127.0.0.1", "--port", &port.to_string(), "--access-key", ACCESS, "--secret-key", SECRET])
        .arg(root)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("s3s-fs starts");
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "s3s-fs did not listen on port {port}");
        std::thread::sleep(Duration::from_millis(50));
    }
    Server { child, port, root: root.to_path_buf() }
}

fn run(server: &Server, cache: &Path, out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bssrdf"))
        .args(["run", "graphs/controlled.ron", "--cache-url", "s3://bucket/shared", "--cache-dir"])
        .arg(cache)
        .arg("--out")
        .arg(out)
        .current_dir(repo())
        .env("AWS_ENDPOINT", format!("http://127.0.0.1:{}", server.port))
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", ACCESS)
        .env("AWS_SECRET_ACCESS_KEY", SECRET)
        .env("AWS_REGION", "us-east-1")
        .output()
        .expect("the binary runs")
}

fn statuses(out: &Path) -> Vec<(String, String)> {
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    run["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| (n["id"].as_str().unwrap().to_string(), n["status"].as_str().unwrap().to_string()))
        .collect()
}

fn all(statuses: &[(String, String)], status: &str) -> bool {
    statuses.iter().all(|(_, s)| s == status)
}

#[test]
fn a_run_with_an_empty_local_cache_takes_everything_from_the_remote_tier() {
    let Some(binary) = s3s_fs() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let server = start(&binary, &tmp.path().join("s3"));
    let first = run(&server, &tmp.path().join("cache-a"), &tmp.path().join("out-a"));
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert!(all(&statuses(&tmp.path().join("out-a")), "ran"));
    let objects = walk(&server.root.join("bucket/shared/objects"));
    assert!(objects.len() >= 10, "the entries were not uploaded: {objects:?}");

    // Another machine, or a cleared local cache: nothing reruns.
    let second = run(&server, &tmp.path().join("cache-b"), &tmp.path().join("out-b"));
    assert!(second.status.success(), "{}", String::from_utf8_lossy(&second.stderr));
    let second_statuses = statuses(&tmp.path().join("out-b"));
    assert!(all(&second_statuses, "cached"), "{second_statuses:?}");
    assert_eq!(
        std::fs::read(tmp.path().join("out-a/profile.json")).unwrap(),
        std::fs::read(tmp.path().join("out-b/profile.json")).unwrap()
    );

    // A damaged remote entry is checked like a local one: recomputed, not trusted. The
    // profile's files are a target, so its entry's payload is read.
    let run_a: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tmp.path().join("out-a/run.json")).unwrap()).unwrap();
    let key = run_a["nodes"].as_array().unwrap().iter().find(|n| n["id"] == "save_profile").unwrap()["key"]
        .as_str()
        .unwrap()
        .to_string();
    let victim = server.root.join("bucket/shared/objects").join(&key[..2]).join(&key);
    let mut bytes = std::fs::read(&victim).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&victim, bytes).unwrap();
    let third = run(&server, &tmp.path().join("cache-c"), &tmp.path().join("out-c"));
    assert!(third.status.success(), "{}", String::from_utf8_lossy(&third.stderr));
    let third_statuses = statuses(&tmp.path().join("out-c"));
    let ran: Vec<&String> = third_statuses.iter().filter(|(_, s)| s == "ran").map(|(id, _)| id).collect();
    assert_eq!(ran, ["save_profile"], "exactly the damaged node reruns: {third_statuses:?}");
    assert!(
        String::from_utf8_lossy(&third.stderr).contains("recomputing"),
        "{}",
        String::from_utf8_lossy(&third.stderr)
    );
    // The recomputed entry replaced the damaged one.
    let fourth = run(&server, &tmp.path().join("cache-d"), &tmp.path().join("out-d"));
    assert!(fourth.status.success() && all(&statuses(&tmp.path().join("out-d")), "cached"));
}

#[test]
fn a_bad_cache_url_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_bssrdf"))
        .args(["run", "graphs/controlled.ron", "--cache-url", "nowhere:/x", "--cache-dir"])
        .arg(tmp.path().join("cache"))
        .arg("--out")
        .arg(tmp.path().join("out"))
        .current_dir(repo())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--cache-url nowhere:/x"), "{e}");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else if !path.file_name().unwrap().to_string_lossy().starts_with('.') {
            out.push(path);
        }
    }
    out
}
