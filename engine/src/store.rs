//! The on-disk, content-addressed cache of node results.
//!
//! Layout under the cache folder:
//! - `objects/ab/abcdef...`: one entry per key: an 8-byte magic naming the entry format,
//!   the key itself (32 bytes: an entry copied or renamed under another key's name is
//!   damage, not a hit); then two sections, each its length (u64 LE), its blake3 and its bytes: the [`Meta`]
//!   (postcard): the digest of each output value by port, **the node's warnings**, which
//!   are part of its result, and the seconds its run took; the scheduler reads it alone, without the values, to key the
//!   nodes downstream and to list the warnings. Then the payload: the output values.
//! - `fingerprints/ab/abcdef....json`: what the key of the entry of that name was made of
//!   (kind, version, parameters, the digests of the values read), so `explain` can say how a
//!   node's would-be key differs from the entries the cache holds. A fingerprint lives and
//!   goes with its entry: gc removes the two together, and first a fingerprint whose entry is
//!   gone (or one of the layout before, `fingerprints/<graph hash>/<node id>.json`).
//!
//! The entry format is versioned in the header, not in the key (a key names a computation,
//! see [`crate::key`]): the magic is `BSSRDFC5` for the current format; `BSSRDFC1` entries
//! (values only), `BSSRDFC2` ones (no digests), `BSSRDFC3` ones (no key) and `BSSRDFC4`
//! ones (no run time) are
//! [`EntryState::Outdated`]: a miss,
//! recomputed under the same key, the new entry replacing the old. Any other header is
//! damage.
//!
//! Invariants: every write goes to a unique temporary file in the same folder and is
//! renamed into place, so readers (and other processes) see either no entry or a whole one.
//! Every read verifies length and checksum; a bad entry is reported, removed and treated as
//! missing, so the caller recomputes it. Reads refresh the entry's modification time, which
//! `gc` uses as last-use time. `stats` and `gc` cover every file the store writes: entries,
//! fingerprints, and temporary files a killed writer left (older than ten minutes; they go
//! first, with the fingerprints of no entry).

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::SystemTime;

use bssrdf_api::Value;

use crate::key::{Fingerprint, Key};

/// The magic of the current entry format.
const MAGIC: &[u8; 8] = b"BSSRDFC5";
/// The magics of older entry formats, which this version does not read.
const OLD_MAGICS: [&[u8; 8]; 4] = [b"BSSRDFC1", b"BSSRDFC2", b"BSSRDFC3", b"BSSRDFC4"];
/// The magic and the key the entry belongs to.
const HEADER: usize = 8 + 32;
/// A section's length and checksum.
const SECTION_HEADER: usize = 8 + 32;

/// The digest of each output value of a node run, by port ([`crate::key::value_digest`]).
pub type Digests = BTreeMap<String, Key>;

/// Output values of one node run, by port.
pub type StoredOutputs = BTreeMap<String, Value>;

/// What an entry says of its node besides the values: read alone, without the values, to
/// key the nodes downstream and to list the node's warnings.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Meta {
    /// The digest of each output value, by port.
    pub digests: Digests,
    /// The node's own warnings, in the order it reported them.
    pub warnings: Vec<String>,
    /// How long the run that made the entry took, so that a cached result still says what
    /// it cost (a sweep's timing table must not depend on what ran before it).
    pub seconds: f64,
}

/// One node's cached result.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Entry {
    pub outputs: StoredOutputs,
    pub meta: Meta,
}

/// Whether the store holds a usable entry for a key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EntryState {
    Absent,
    /// An entry in an older format: a miss, replaced when the node is recomputed.
    Outdated,
    /// An entry in the current format (whose payload is verified only when read).
    Present,
}

pub struct Store {
    root: PathBuf,
    /// The shared tier behind this folder ([`crate::remote`]), if any.
    remote: Option<std::sync::Arc<crate::remote::Remote>>,
}

/// Why an entry could not be read.
#[derive(Debug)]
pub enum Miss {
    Absent,
    /// The entry is in an older format; it stays until the recomputed entry replaces it.
    Outdated,
    /// The entry was damaged; it has been removed. The text says how.
    Corrupt(String),
}

/// What the store holds, or what `gc` removed: `bytes` counts every file the store wrote
/// (entries, fingerprints, temporary files a killed writer left behind).
#[derive(Debug, Default, Clone, Copy)]
pub struct Stats {
    pub entries: u64,
    /// Fingerprints and leftover temporary files.
    pub other_files: u64,
    pub bytes: u64,
}

/// A temporary file younger than this may be a write in progress: `gc` leaves it alone.
const TEMP_GRACE: std::time::Duration = std::time::Duration::from_secs(600);

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Store {
    pub fn open(root: impl Into<PathBuf>) -> std::io::Result<Store> {
        let root = root.into();
        fs::create_dir_all(root.join("objects"))?;
        Ok(Store { root, remote: None })
    }

    /// This store with `remote` behind it: local misses are looked up there, and entries
    /// written are uploaded to it.
    pub fn with_remote(self, remote: std::sync::Arc<crate::remote::Remote>) -> Store {
        Store { remote: Some(remote), ..self }
    }

    /// The name of `key`'s entry below the root, as the remote tier names it too.
    fn entry_name(key: &Key) -> String {
        let hex = key.hex();
        format!("objects/{}/{hex}", &hex[..2])
    }

    /// Copy `key`'s entry from the remote tier into this folder; whether one came. The copy
    /// is read and checked as any local entry is.
    fn fetch(&self, key: &Key) -> bool {
        let Some(remote) = &self.remote else { return false };
        match remote.get(&Self::entry_name(key)) {
            Ok(Some(bytes)) => write_atomic(&self.entry_path(key), &bytes).is_ok(),
            Ok(None) => false,
            Err(e) => {
                tracing::warn!("the remote cache {}: cannot read {}: {e}", remote.url(), Self::entry_name(key));
                false
            }
        }
    }

    /// Upload an entry's bytes to the remote tier.
    fn upload(&self, key: &Key, bytes: Vec<u8>) -> std::io::Result<()> {
        let Some(remote) = &self.remote else { return Ok(()) };
        remote
            .put(&Self::entry_name(key), bytes)
            .map_err(|e| std::io::Error::other(format!("the remote cache {}: cannot write: {e}", remote.url())))
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn entry_path(&self, key: &Key) -> PathBuf {
        let hex = key.hex();
        self.root.join("objects").join(&hex[..2]).join(hex)
    }

    /// Whether a current-format entry exists for `key` (reads its magic only).
    pub fn contains(&self, key: &Key) -> bool {
        self.state(key) == EntryState::Present
    }

    /// What the store holds for `key`, from the entry's magic.
    pub fn state(&self, key: &Key) -> EntryState {
        let mut magic = [0u8; 8];
        match fs::File::open(self.entry_path(key)).and_then(|mut f| f.read_exact(&mut magic)) {
            Ok(()) if &magic == MAGIC => EntryState::Present,
            Ok(()) if OLD_MAGICS.contains(&&magic) => EntryState::Outdated,
            // A damaged header is found, reported and removed when the entry is read.
            Ok(()) => EntryState::Present,
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => EntryState::Present,
            Err(_) => EntryState::Absent,
        }
    }

    /// Read and verify an entry.
    pub fn get(&self, key: &Key) -> Result<Entry, Miss> {
        let path = self.entry_path(key);
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(_) if self.fetch(key) => fs::read(&path).map_err(|_| Miss::Absent)?,
            Err(_) => return Err(Miss::Absent),
        };
        let decoded = decode_meta(&bytes, key).and_then(|(meta, rest)| {
            let (payload, rest) = section(rest, "payload")?;
            if !rest.is_empty() {
                return Err(Bad::Damaged(format!("has {} bytes after its payload", rest.len())));
            }
            let outputs = postcard::from_bytes(payload).map_err(|e| Bad::Damaged(format!("does not decode ({e})")))?;
            Ok(Entry { outputs, meta })
        });
        let entry = self.verdict(&path, decoded)?;
        touch(&path);
        Ok(entry)
    }

    /// An entry's [`Meta`], read and verified without its payload: what keys the nodes
    /// downstream. The payload is verified when [`Store::get`] reads it. Reading it is a use:
    /// it refreshes the entry for gc, since the results downstream need it to be keyed.
    pub fn meta(&self, key: &Key) -> Result<Meta, Miss> {
        let path = self.entry_path(key);
        let mut file = match fs::File::open(&path) {
            Ok(f) => f,
            Err(_) if self.fetch(key) => fs::File::open(&path).map_err(|_| Miss::Absent)?,
            Err(_) => return Err(Miss::Absent),
        };
        // The header and the first section's header, then that section.
        let mut head = vec![0u8; HEADER + SECTION_HEADER];
        let mut got = 0;
        while got < head.len() {
            match file.read(&mut head[got..]) {
                Ok(0) => break,
                Ok(k) => got += k,
                Err(_) => return Err(Miss::Absent),
            }
        }
        head.truncate(got);
        let want = if head.len() == HEADER + SECTION_HEADER && &head[..8] == MAGIC {
            u64::from_le_bytes(head[HEADER..HEADER + 8].try_into().expect("8 bytes")).min(1 << 24) as usize
        } else {
            0
        };
        let mut body = vec![0u8; want];
        let read = file.read_exact(&mut body).map(|_| body.len()).unwrap_or(0);
        head.extend_from_slice(&body[..read]);
        let meta = self.verdict(&path, decode_meta(&head, key).map(|(m, _)| m))?;
        touch(&path);
        Ok(meta)
    }

    /// A decoded entry part, or the miss it is; a damaged entry is removed.
    fn verdict<T>(&self, path: &Path, decoded: Result<T, Bad>) -> Result<T, Miss> {
        match decoded {
            Ok(v) => Ok(v),
            Err(Bad::Outdated) => Err(Miss::Outdated),
            Err(Bad::Damaged(why)) => {
                let _ = fs::remove_file(path);
                Err(Miss::Corrupt(format!("cache entry {} {why}", path.display())))
            }
        }
    }

    /// Store an entry atomically: a node's outputs, their digests and its warnings. An
    /// existing current-format entry for the key is left as it is; an older one is replaced.
    pub fn put(&self, key: &Key, outputs: &StoredOutputs, meta: &Meta) -> std::io::Result<()> {
        if self.contains(key) {
            // Made before this folder had a remote tier behind it, perhaps: share it now.
            return match &self.remote {
                Some(remote) if !remote.has(&Self::entry_name(key)).unwrap_or(true) => {
                    self.upload(key, fs::read(self.entry_path(key))?)
                }
                _ => Ok(()),
            };
        }
        let digest_bytes = postcard::to_stdvec(meta).map_err(std::io::Error::other)?;
        let payload = postcard::to_stdvec(outputs).map_err(std::io::Error::other)?;
        let mut bytes = Vec::with_capacity(HEADER + 2 * SECTION_HEADER + digest_bytes.len() + payload.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&key.0);
        for part in [&digest_bytes, &payload] {
            bytes.extend_from_slice(&(part.len() as u64).to_le_bytes());
            bytes.extend_from_slice(blake3::hash(part).as_bytes());
            bytes.extend_from_slice(part);
        }
        write_atomic(&self.entry_path(key), &bytes)?;
        self.upload(key, bytes)
    }

    fn fingerprint_path(&self, key: &Key) -> PathBuf {
        let hex = key.hex();
        self.root.join("fingerprints").join(&hex[..2]).join(format!("{hex}.json"))
    }

    /// Keep what the key of the entry `key` was made of, beside it (written after the entry:
    /// see [`Store::gc`]).
    pub fn save_fingerprint(&self, key: &Key, print: &Fingerprint) -> std::io::Result<()> {
        let bytes = serde_json::to_vec_pretty(print).map_err(std::io::Error::other)?;
        write_atomic(&self.fingerprint_path(key), &bytes)
    }

    /// The fingerprints of the current-format entries the store holds, one per entry, in
    /// the order of their keys. An entry written without one (by a run killed between the
    /// two writes) is not here.
    pub fn fingerprints(&self) -> Vec<Fingerprint> {
        let mut prints = BTreeMap::new();
        for (path, _, _) in listing(&self.root.join("fingerprints")) {
            if path.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                continue;
            }
            let Some(print) = fs::read(&path).ok().and_then(|b| serde_json::from_slice::<Fingerprint>(&b).ok()) else {
                continue;
            };
            match Key::from_hex(&print.key) {
                Some(key) if self.contains(&key) => {
                    prints.insert(key, print);
                }
                _ => {}
            }
        }
        prints.into_values().collect()
    }

    /// What gc may remove, each as a whole: an entry with its fingerprint, or a file that
    /// belongs to no entry (a leftover temporary file, a fingerprint whose entry is gone),
    /// whose last use counts as the epoch, so it goes first. Temporary files younger than
    /// [`TEMP_GRACE`] are left out.
    ///
    /// Fingerprints are listed before the entries, and a run writes an entry before its
    /// fingerprint, so a fingerprint listed has its entry listed too: one written meanwhile
    /// is not taken for a fingerprint without an entry.
    fn units(&self) -> Vec<Unit> {
        let now = SystemTime::now();
        let prints = listing(&self.root.join("fingerprints"));
        let mut loose = Vec::new();
        let mut entries = BTreeMap::new();
        for (path, size, modified) in listing(&self.root.join("objects")) {
            let name = path.file_name().unwrap_or_default().to_string_lossy().into_owned();
            if name.starts_with('.') {
                if !young(modified, now) {
                    loose.push(Unit::loose(path, size));
                }
            } else {
                let stats = Stats { entries: 1, other_files: 0, bytes: size };
                entries.insert(name, Unit { paths: vec![path], stats, last_use: modified });
            }
        }
        for (path, size, modified) in prints {
            let name = path.file_name().unwrap_or_default().to_string_lossy().into_owned();
            match name.strip_suffix(".json").and_then(|entry| entries.get_mut(entry)) {
                Some(unit) => {
                    unit.paths.push(path);
                    unit.stats.add_all(&Stats::other(size));
                }
                None if name.starts_with('.') && young(modified, now) => {}
                None => loose.push(Unit::loose(path, size)),
            }
        }
        loose.extend(entries.into_values());
        loose
    }

    pub fn stats(&self) -> Stats {
        let mut stats = Stats::default();
        for unit in self.units() {
            stats.add_all(&unit.stats);
        }
        stats
    }

    /// Remove least recently used entries, each with its fingerprint (leftover temporary
    /// files and fingerprints of no entry first), until the total size is at most
    /// `max_bytes`. Returns what was removed.
    pub fn gc(&self, max_bytes: u64) -> Stats {
        self.collect(max_bytes, true)
    }

    /// What [`Store::gc`] would remove, removing nothing.
    pub fn gc_dry_run(&self, max_bytes: u64) -> Stats {
        self.collect(max_bytes, false)
    }

    fn collect(&self, max_bytes: u64, remove: bool) -> Stats {
        let mut units = self.units();
        units.sort_by_key(|u| u.last_use);
        let mut total: u64 = units.iter().map(|u| u.stats.bytes).sum();
        let mut removed = Stats::default();
        for unit in units {
            if total <= max_bytes {
                break;
            }
            if remove {
                // The entry first: while it stays, so does its fingerprint.
                let (first, rest) = unit.paths.split_first().expect("a unit has a file");
                if fs::remove_file(first).is_err() {
                    continue;
                }
                for p in rest {
                    let _ = fs::remove_file(p);
                }
            }
            total -= unit.stats.bytes;
            removed.add_all(&unit.stats);
        }
        removed
    }
}

/// Files gc removes together (see [`Store::units`]): an entry and its fingerprint, or one
/// file that belongs to no entry.
struct Unit {
    paths: Vec<PathBuf>,
    stats: Stats,
    last_use: SystemTime,
}

impl Unit {
    /// A file of no entry: unused since the epoch, so gc takes it first.
    fn loose(path: PathBuf, size: u64) -> Unit {
        Unit { paths: vec![path], stats: Stats::other(size), last_use: SystemTime::UNIX_EPOCH }
    }
}

/// Whether a temporary file modified at `modified` may be a write in progress.
fn young(modified: SystemTime, now: SystemTime) -> bool {
    now.duration_since(modified).unwrap_or_default() < TEMP_GRACE
}

/// The regular files two levels under `top` (`top/shard/file`): path, size, modification time.
fn listing(top: &Path) -> Vec<(PathBuf, u64, SystemTime)> {
    let mut out = Vec::new();
    let Ok(dirs) = fs::read_dir(top) else { return out };
    for dir in dirs.flatten() {
        let Ok(files) = fs::read_dir(dir.path()) else { continue };
        for f in files.flatten() {
            let Ok(meta) = f.metadata() else { continue };
            if meta.is_file() {
                out.push((f.path(), meta.len(), meta.modified().unwrap_or(SystemTime::UNIX_EPOCH)));
            }
        }
    }
    out.sort();
    out
}

impl Stats {
    /// One file that is not an entry.
    fn other(bytes: u64) -> Stats {
        Stats { entries: 0, other_files: 1, bytes }
    }

    fn add_all(&mut self, other: &Stats) {
        self.entries += other.entries;
        self.other_files += other.other_files;
        self.bytes += other.bytes;
    }
}

/// Why bytes are not a current entry.
enum Bad {
    Outdated,
    Damaged(String),
}

/// Last-use time for gc; failing to touch is harmless.
fn touch(path: &Path) {
    if let Ok(f) = fs::File::options().append(true).open(path) {
        let _ = f.set_modified(SystemTime::now());
    }
}

/// The header and the meta section of the entry of `key`: the meta and the bytes after.
fn decode_meta<'a>(bytes: &'a [u8], key: &Key) -> Result<(Meta, &'a [u8]), Bad> {
    if bytes.len() >= 8 && OLD_MAGICS.iter().any(|m| &bytes[..8] == *m) {
        return Err(Bad::Outdated);
    }
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(Bad::Damaged("has no valid header (truncated or not a cache entry)".into()));
    }
    if bytes.len() < HEADER {
        return Err(Bad::Damaged("is truncated inside its header".into()));
    }
    if bytes[8..HEADER] != key.0 {
        let other = Key(bytes[8..HEADER].try_into().expect("32 bytes"));
        return Err(Bad::Damaged(format!(
            "holds the result of another key ({}): it was copied or renamed into this name",
            &other.hex()[..16]
        )));
    }
    let (meta, rest) = section(&bytes[HEADER..], "digests and warnings")?;
    let meta = postcard::from_bytes(meta).map_err(|e| Bad::Damaged(format!("has undecodable digests ({e})")))?;
    Ok((meta, rest))
}

/// One length-prefixed, checksummed section: its bytes and the bytes after it.
fn section<'a>(bytes: &'a [u8], what: &str) -> Result<(&'a [u8], &'a [u8]), Bad> {
    if bytes.len() < SECTION_HEADER {
        return Err(Bad::Damaged(format!("is truncated before its {what}")));
    }
    let len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    let body = &bytes[SECTION_HEADER..];
    if (body.len() as u64) < len {
        return Err(Bad::Damaged(format!("is truncated: {} of {len} bytes of its {what}", body.len())));
    }
    let (body, rest) = body.split_at(len as usize);
    if blake3::hash(body).as_bytes() != &bytes[8..SECTION_HEADER] {
        return Err(Bad::Damaged(format!("fails the checksum of its {what} (damaged)")));
    }
    Ok((body, rest))
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir)?;
    let nanos = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let tmp = dir.join(format!(".tmp-{}-{}-{nanos}", std::process::id(), TEMP_COUNTER.fetch_add(1, Ordering::Relaxed)));
    let result = (|| {
        let mut f = fs::File::create(&tmp)?;
        // No fsync: a torn entry after a crash fails its checksum and is recomputed.
        f.write_all(bytes)?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// The smallest size `parse_size` takes without a unit (other than 0): a plain number is
/// bytes, and a few hundred bytes would empty any cache; `500` meant as 500 MB must not.
pub const SMALLEST_BARE_SIZE: u64 = 1 << 20;

/// Parse a size: a number, then a unit, case-insensitive: `B`; `kB`, `MB`, `GB`, `TB`
/// (powers of 1000); `KiB`, `MiB`, `GiB`, `TiB` and `K`, `M`, `G`, `T` alone (powers of
/// 1024). A number without a unit is bytes, and must be 0 or at least
/// [`SMALLEST_BARE_SIZE`]; a smaller number of bytes is written with `B` (`500B`).
pub fn parse_size(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (num, unit) = (&t[..split], t[split..].trim());
    let bad = || format!("`{text}` is not a size like 100MB, 1G, 500k, 2GiB or 1048576 (bytes)");
    let value: f64 = num.parse().map_err(|_| bad())?;
    let unit = unit.to_ascii_lowercase();
    let mult: u64 = match unit.as_str() {
        "" | "b" => 1,
        "k" | "ki" | "kib" => 1 << 10,
        "m" | "mi" | "mib" => 1 << 20,
        "g" | "gi" | "gib" => 1 << 30,
        "t" | "ti" | "tib" => 1 << 40,
        "kb" => 1_000,
        "mb" => 1_000_000,
        "gb" => 1_000_000_000,
        "tb" => 1_000_000_000_000,
        _ => return Err(bad()),
    };
    let bytes = value * mult as f64;
    if !bytes.is_finite() || bytes >= u64::MAX as f64 {
        return Err(bad());
    }
    let bytes = bytes as u64;
    if unit.is_empty() && bytes != 0 && bytes < SMALLEST_BARE_SIZE {
        return Err(format!(
            "`{text}` has no unit, so it is {bytes} bytes, which would empty the cache: write a unit \
             ({num}M, {num}MB, {num}G), `{num}B` if you mean bytes, or 0 to empty the cache"
        ));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::parse_size;

    #[test]
    fn sizes_take_decimal_and_binary_units_in_any_case() {
        for (text, bytes) in [
            ("100MB", 100_000_000),
            ("100mb", 100_000_000),
            ("1G", 1 << 30),
            ("1g", 1 << 30),
            ("1GB", 1_000_000_000),
            ("500k", 500 << 10),
            ("500kB", 500_000),
            ("2GiB", 2 << 30),
            ("2 gib", 2 << 30),
            ("1.5M", 3 << 19),
            ("1048576", 1 << 20),
            ("5000000", 5_000_000),
            ("0", 0),
            ("500B", 500),
            ("1T", 1 << 40),
        ] {
            assert_eq!(parse_size(text), Ok(bytes), "{text}");
        }
    }

    #[test]
    fn a_small_number_without_a_unit_is_refused_and_nonsense_named() {
        let e = parse_size("500").unwrap_err();
        assert!(e.contains("`500` has no unit") && e.contains("500M") && e.contains("500B"), "{e}");
        for bad in ["lots", "-1G", "1X", "G", "", "1.2.3M", "1e999G"] {
            let e = parse_size(bad).unwrap_err();
            assert!(e.contains(&format!("`{bad}`")), "{bad}: {e}");
        }
    }
}
