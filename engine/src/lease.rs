//! Leases on keys in a shared cache: which run is computing a key now, so that runs sharing a
//! cache folder (the shards of a sweep started at the same moment, on one machine or many on
//! a shared file system) compute each key once. The others wait for its entry and read it.
//!
//! A lease is a file `leases/<key hex>` created with `create_new` (atomic on local file
//! systems and on NFS v3 and later), holding the holder's host and process id. While a run
//! holds leases, one thread of the process touches them every [`BEAT`]; a lease not touched
//! for [`STALE`], or held by a process of this host that is gone (a run stopped with Ctrl-C),
//! belongs to a run that died and is taken over.
//! A run that cannot create lease files (a read-only cache) computes without them: leases
//! only save work, a key's entry is correct whoever writes it (writes are atomic).

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, Once};
use std::time::{Duration, SystemTime};

use crate::key::Key;
use crate::store::Store;

/// How often a holder touches its leases.
pub const BEAT: Duration = Duration::from_secs(2);
/// A lease untouched for this long is its holder's that died.
pub const STALE: Duration = Duration::from_secs(20);

/// The leases this process holds, touched by the heartbeat thread.
static HELD: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());
static HEARTBEAT: Once = Once::new();

/// A held lease; dropping it releases it (after the entry is written).
#[derive(Debug)]
pub struct Lease {
    path: Option<PathBuf>,
}

impl Drop for Lease {
    fn drop(&mut self) {
        if let Some(path) = self.path.take() {
            HELD.lock().expect("not poisoned").remove(&path);
            let _ = fs::remove_file(&path);
        }
    }
}

/// The outcome of claiming a key.
#[derive(Debug)]
pub enum Claim {
    /// This run computes the key.
    Mine(Lease),
    /// Another run holds a live lease on it.
    Theirs,
}

/// This machine's name, as lease files record their holder's.
fn this_host() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .or_else(|_| std::env::var("HOSTNAME"))
        .unwrap_or_else(|_| "unknown".into())
}

fn start_heartbeat() {
    HEARTBEAT.call_once(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(BEAT);
            let held: Vec<PathBuf> = HELD.lock().expect("not poisoned").iter().cloned().collect();
            for path in held {
                if let Ok(file) = fs::File::options().append(true).open(&path) {
                    let _ = file.set_modified(SystemTime::now());
                }
            }
        });
    });
}

impl Store {
    fn lease_path(&self, key: &Key) -> PathBuf {
        self.root().join("leases").join(key.hex())
    }

    /// Whether a live lease on `key` exists (another run is computing it).
    pub fn leased(&self, key: &Key) -> bool {
        let path = self.lease_path(key);
        let Ok(meta) = fs::metadata(&path) else { return false };
        let age = meta.modified().ok().and_then(|m| SystemTime::now().duration_since(m).ok());
        if age.is_some_and(|age| age >= STALE) {
            return false;
        }
        // A holder on this host whose process is gone died without releasing it.
        let holder = fs::read_to_string(&path).unwrap_or_default();
        let mut words = holder.split_whitespace();
        match (words.next(), words.next(), words.next(), words.next()) {
            (Some("host"), Some(host), Some("pid"), Some(pid)) if host == this_host() => {
                !Path::new("/proc").is_dir() || Path::new("/proc").join(pid).exists()
            }
            _ => true,
        }
    }

    /// Claim `key` for this run: the lease, unless another run holds a live one.
    pub fn claim(&self, key: &Key) -> Claim {
        let path = self.lease_path(key);
        let unleased = || Claim::Mine(Lease { path: None });
        if fs::create_dir_all(path.parent().expect("under leases/")).is_err() {
            return unleased();
        }
        for _ in 0..2 {
            match fs::File::create_new(&path) {
                Ok(mut file) => {
                    use std::io::Write;
                    let _ = writeln!(file, "host {} pid {}", this_host(), std::process::id());
                    start_heartbeat();
                    HELD.lock().expect("not poisoned").insert(path.clone());
                    return Claim::Mine(Lease { path: Some(path) });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    if self.leased(key) {
                        return Claim::Theirs;
                    }
                    // Its holder died: take it over (once; a second failure means another
                    // run took it over first).
                    tracing::debug!("taking over the stale lease {}", path.display());
                    let _ = fs::remove_file(&path);
                }
                Err(_) => return unleased(),
            }
        }
        if self.leased(key) {
            Claim::Theirs
        } else {
            unleased()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_claim_wins_until_it_is_dropped_and_a_stale_lease_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let key = Key(*blake3::hash(b"a computation").as_bytes());
        let Claim::Mine(lease) = store.claim(&key) else { panic!("the first claim must win") };
        assert!(store.leased(&key));
        assert!(matches!(store.claim(&key), Claim::Theirs));
        drop(lease);
        assert!(!store.leased(&key));
        let Claim::Mine(lease) = store.claim(&key) else { panic!("a released key is free") };
        // A holder that stopped beating: its lease is older than STALE.
        std::mem::forget(lease);
        HELD.lock().unwrap().clear();
        let path = store.lease_path(&key);
        let old = SystemTime::now() - STALE - Duration::from_secs(1);
        fs::File::options().append(true).open(&path).unwrap().set_modified(old).unwrap();
        assert!(!store.leased(&key));
        assert!(matches!(store.claim(&key), Claim::Mine(_)), "a stale lease was not taken over");
    }

    #[test]
    fn a_lease_of_a_process_that_is_gone_is_free_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let key = Key(*blake3::hash(b"interrupted").as_bytes());
        fs::create_dir_all(dir.path().join("leases")).unwrap();
        // A fresh lease of this host held by a process id that no process has.
        let path = store.lease_path(&key);
        fs::write(&path, format!("host {} pid 4194304999\n", this_host())).unwrap();
        if Path::new("/proc").is_dir() {
            assert!(!store.leased(&key));
            assert!(matches!(store.claim(&key), Claim::Mine(_)));
        }
        // Another host's fresh lease is live: its process cannot be seen from here.
        fs::write(&path, "host elsewhere pid 1\n").unwrap();
        assert!(store.leased(&key));
    }
}
