//! A sweep on Slurm: a one-node cluster of this machine (`examples/slurm/local-cluster.sh`),
//! the job array of `examples/slurm/submit.sh` in two shards and its merge job, and the merged
//! table against an unsharded run. Skips, saying why, where Slurm is not installed or cannot
//! start (not root, no munge).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Deterministic columns: timings and `cached` differ between runs.
const COLUMNS: &str = "status,error.error_mean,solve.channels.g.condition_number,solve.channels.r.iterations";

struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(repo().join("examples/slurm/local-cluster.sh")).arg("stop").arg(&self.dir).status();
    }
}

fn start(dir: &Path) -> Result<Cluster, String> {
    for tool in ["sbatch", "squeue", "slurmctld", "slurmd", "munged"] {
        let found = std::env::var_os("PATH")
            .into_iter()
            .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
            .chain(["/usr/sbin".into(), "/usr/bin".into()])
            .any(|d| d.join(tool).is_file());
        if !found {
            return Err(format!("`{tool}` is not installed (Debian: apt-get install slurm-wlm munge)"));
        }
    }
    let o = Command::new(repo().join("examples/slurm/local-cluster.sh"))
        .arg("start")
        .arg(dir)
        .env("PATH", format!("{}:/usr/sbin", std::env::var("PATH").unwrap_or_default()))
        .output()
        .map_err(|e| format!("cannot run local-cluster.sh: {e}"))?;
    let conf = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
    let cluster = Cluster { dir: dir.to_path_buf(), conf };
    if !o.status.success() || !cluster.conf.is_file() {
        return Err(format!("the cluster did not start: {}", String::from_utf8_lossy(&o.stderr).trim()));
    }
    Ok(cluster)
}

#[test]
fn a_sweep_as_a_slurm_job_array_merges_into_the_unsharded_table() {
    let tmp = tempfile::tempdir().unwrap();
    let cluster = match start(&tmp.path().join("cluster")) {
        Ok(c) => c,
        Err(why) => {
            eprintln!("skipping: Slurm cannot be started here: {why}");
            return;
        }
    };
    let (out, cache) = (tmp.path().join("out"), tmp.path().join("cache"));
    let sweep_args = format!("--vary basis.count=6,8,10 --columns {COLUMNS}");
    let submitted = Command::new(repo().join("examples/slurm/submit.sh"))
        .arg("2")
        .current_dir(tmp.path())
        .env("SLURM_CONF", &cluster.conf)
        .env("BSSRDF", env!("CARGO_BIN_EXE_bssrdf"))
        .env("GRAPH", repo().join("graphs/basis-study.ron"))
        .env("OUT", &out)
        .env("CACHE", &cache)
        .env("SWEEP_ARGS", &sweep_args)
        .output()
        .unwrap();
    assert!(submitted.status.success(), "sbatch: {}", String::from_utf8_lossy(&submitted.stderr));
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let queue = Command::new("squeue").arg("-h").env("SLURM_CONF", &cluster.conf).output().unwrap();
        if queue.status.success() && queue.stdout.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "the jobs did not finish: {}", String::from_utf8_lossy(&queue.stdout));
        std::thread::sleep(Duration::from_millis(250));
    }
    let logs: Vec<String> = std::fs::read_dir(tmp.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".log"))
        .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
        .collect();
    assert!(out.join("shards/1-of-2.json").is_file() && out.join("shards/2-of-2.json").is_file(), "{logs:?}");
    let merged = std::fs::read_to_string(out.join("sweep.csv")).unwrap_or_else(|e| panic!("{e}: {logs:?}"));

    let alone = tmp.path().join("alone");
    let mut args = vec!["sweep", "graphs/basis-study.ron", "--vary", "basis.count=6,8,10", "--columns", COLUMNS];
    let (alone_s, cache_s) = (alone.display().to_string(), tmp.path().join("cache-alone").display().to_string());
    args.extend(["--out", &alone_s, "--cache-dir", &cache_s]);
    let o = Command::new(env!("CARGO_BIN_EXE_bssrdf")).args(&args).current_dir(repo()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(merged, std::fs::read_to_string(alone.join("sweep.csv")).unwrap());
}
