//! Cache keys: what makes two runs of a node "the same".
//!
//! A node's key is a blake3 hash over, in this order:
//!
//! | enters the key | why |
//! | --- | --- |
//! | the key scheme and [`VALUE_FORMAT`], the version of the values' encoding | an entry written by code that encodes values differently must not decode as another value |
//! | the kind's name | two kinds with equal parameters compute different things |
//! | the kind's code version | bumped when a kind's output changes for the same inputs |
//! | every parameter, defaults included, in canonical RON sorted by name | a changed default changes the result as surely as a changed graph |
//! | for a `path` parameter, the blake3 of the file's bytes (of every file, by relative name, for a folder) instead of the path, and for a path list of each file in order; for a `folder` parameter, of the files the kind declares it reads only | moving or touching a file must not rerun anything; editing it must; a file the node never reads (notes beside a capture) must not |
//! | for each connected input port, sorted: the port's name and the **digest of the value** it reads ([`value_digest`]) | a node reruns exactly when a value it reads changed: when an upstream node reruns and yields the same value, everything below it stays cached (early cutoff) |
//! | only for a kind that reads upstream warnings (`Node::reads_upstream_warnings`, e.g. `save_report`): its own id, then the id and key of every upstream node in topological order | the warnings it is shown name their nodes, and so may its output; the messages follow from the upstream keys, the ids and their order do not |
//!
//! What does **not** enter: the node's id (renaming a node keeps its cache; except for the
//! kinds above), the graph file's path, modification times, the output directory, the order
//! of nodes in the file, and which other nodes exist. Keys are therefore shared across
//! graphs and sweep variants: a node common to several variants runs once.
//!
//! Because a key needs the values upstream, it is known only once they are: the scheduler
//! keys a node when its inputs have run or their digests have been read from their entries
//! (see [`crate::execute`]). [`plan_keys`] gives the *recipe* keys, which stand for the input
//! values by the recipe keys upstream instead: known before anything runs, used when there
//! is no cache (`--no-cache`: nothing to look up, so nothing to digest).
//!
//! A key names a computation, not the layout of an entry on disk: that is versioned in the
//! entry's header. An entry in an older layout is a miss and is recomputed under the same key
//! (see [`crate::store`]).

use std::fmt;
use std::path::Path;

use bssrdf_api::Value;

use crate::validate::Plan;

/// The version of the values' encoding (postcard over `bssrdf_api::Value`, whose enum
/// variants it numbers by position): bump it when a value type is added, removed, reordered
/// or changes shape.
pub const VALUE_FORMAT: u32 = 1;

/// A 32-byte blake3 digest identifying one node run.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct Key(pub [u8; 32]);

impl Key {
    pub fn hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The key [`Key::hex`] wrote, or `None` for text that is not 64 hex digits.
    pub fn from_hex(text: &str) -> Option<Key> {
        if text.len() != 64 || !text.is_ascii() {
            return None;
        }
        let mut bytes = [0u8; 32];
        for (b, pair) in bytes.iter_mut().zip(text.as_bytes().chunks(2)) {
            *b = u8::from_str_radix(std::str::from_utf8(pair).ok()?, 16).ok()?;
        }
        Some(Key(bytes))
    }
}

impl fmt::Debug for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Key({})", &self.hex()[..16])
    }
}

/// The parts a key is made of, kept for `explain`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Fingerprint {
    pub kind: String,
    pub version: u32,
    /// Parameter name -> canonical RON (for paths: `file:<hash>`).
    pub params: std::collections::BTreeMap<String, String>,
    /// Input port -> the hex digest of the value it reads (recipe keys: `upstream key hex.port`).
    pub inputs: std::collections::BTreeMap<String, String>,
    /// For a kind that reads upstream warnings: its own id, then `id=key hex` of every
    /// upstream node in topological order. Empty for every other kind.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ids: Vec<String>,
    pub key: String,
    /// The id of the node it is of: not part of the key (a node keeps its cache when
    /// renamed), only for `explain` to say whose cached result it compares with.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub node: String,
}

/// The parts of every node's key that are known before anything runs: kind, version and
/// parameters (files hashed), and the node's id (not hashed); inputs, ids and key left empty.
pub fn plan_prints(plan: &Plan) -> Vec<Fingerprint> {
    plan.nodes
        .iter()
        .map(|node| {
            let mut params = std::collections::BTreeMap::new();
            for (name, value) in &node.params.values {
                let text = if let Some(param) = node.path_params.iter().find(|p| &p.name == name) {
                    path_param_text(value, param.reads)
                } else {
                    ron::to_string(value).unwrap_or_default()
                };
                params.insert(name.clone(), text);
            }
            Fingerprint {
                kind: node.kind.kind().to_string(),
                version: node.kind.version(),
                params,
                inputs: Default::default(),
                ids: Vec::new(),
                key: String::new(),
                node: node.id.clone(),
            }
        })
        .collect()
}

/// What a path parameter puts in a key: the hash of the file's (or folder's) contents now;
/// for a folder of which the node reads only `reads`, of those files only.
pub fn path_param_text(value: &ron::Value, reads: Option<&[&str]>) -> String {
    match value {
        ron::Value::String(s) if !s.is_empty() => match reads {
            Some(names) if Path::new(s).is_dir() => format!("files:{}", files_hash(Path::new(s), names)),
            _ => format!("file:{}", content_hash(Path::new(s))),
        },
        // A list of files: each hashed in order.
        ron::Value::Seq(items) => {
            format!("[{}]", items.iter().map(|v| path_param_text(v, reads)).collect::<Vec<_>>().join(","))
        }
        _ => "file:none".to_string(),
    }
}

/// The path parameters of a node whose files no longer hash as `print` says: a file that
/// changed between keying the node and the end of its run, so its result may be of either
/// content and must not be stored under that key.
pub fn changed_files(node: &crate::validate::PlanNode, print: &Fingerprint) -> Vec<String> {
    node.path_params
        .iter()
        .filter(|param| {
            let now = node.params.values.get(&param.name).map(|v| path_param_text(v, param.reads));
            now.as_ref() != print.params.get(&param.name)
        })
        .map(|param| param.name.clone())
        .collect()
}

/// The key of node `i` from its static print ([`plan_prints`]), what each input port reads
/// (a value digest, or for recipe keys the upstream key and port) and the keys of the nodes
/// upstream (read only for a kind that reads upstream warnings).
pub fn node_key(
    plan: &Plan,
    i: usize,
    print: &Fingerprint,
    inputs: std::collections::BTreeMap<String, String>,
    keys: &[Option<Key>],
) -> (Key, Fingerprint) {
    let node = &plan.nodes[i];
    let ids = if node.kind.reads_upstream_warnings() {
        std::iter::once(node.id.clone())
            .chain(plan.upstream(i).into_iter().map(|u| {
                let key = keys[u].map(|k| k.hex()).unwrap_or_default();
                format!("{}={key}", plan.nodes[u].id)
            }))
            .collect()
    } else {
        Vec::new()
    };
    let mut print = Fingerprint { inputs, ids, ..print.clone() };
    let key = key_of(&print);
    print.key = key.hex();
    (key, print)
}

/// The recipe key of every node of the plan, in topological order (see the module doc).
pub fn plan_keys(plan: &Plan) -> (Vec<Key>, Vec<Fingerprint>) {
    let statics = plan_prints(plan);
    let n = plan.nodes.len();
    let mut keys: Vec<Option<Key>> = vec![None; n];
    let mut prints: Vec<Option<Fingerprint>> = vec![None; n];
    for &i in &plan.order {
        let inputs = plan.nodes[i]
            .inputs
            .iter()
            .map(|(port, (up, up_port))| {
                (port.clone(), format!("{}.{up_port}", keys[*up].expect("upstream keyed first").hex()))
            })
            .collect();
        let (key, print) = node_key(plan, i, &statics[i], inputs, &keys);
        keys[i] = Some(key);
        prints[i] = Some(print);
    }
    (
        keys.into_iter().map(|k| k.expect("every node is in the order")).collect(),
        prints.into_iter().map(|p| p.expect("every node is in the order")).collect(),
    )
}

/// The digest of a value: blake3 of its encoding, under [`VALUE_FORMAT`].
pub fn value_digest(value: &Value) -> Key {
    let mut h = blake3::Hasher::new();
    h.update(b"bssrdf-value");
    h.update(&VALUE_FORMAT.to_le_bytes());
    match postcard::to_stdvec(value) {
        Ok(bytes) => {
            h.update(&bytes);
        }
        // Never seen; a digest no other value has keeps everything downstream a miss.
        Err(e) => {
            h.update(format!("unencodable {e} {:?}", std::time::SystemTime::now()).as_bytes());
        }
    }
    Key(*h.finalize().as_bytes())
}

fn key_of(print: &Fingerprint) -> Key {
    let mut h = blake3::Hasher::new();
    // Length-prefix every field so no two different fingerprints hash the same bytes.
    let mut field = |bytes: &[u8]| {
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    field(b"bssrdf-key-2");
    field(&VALUE_FORMAT.to_le_bytes());
    field(print.kind.as_bytes());
    field(&print.version.to_le_bytes());
    for (name, value) in &print.params {
        field(name.as_bytes());
        field(value.as_bytes());
    }
    for (port, upstream) in &print.inputs {
        field(port.as_bytes());
        field(upstream.as_bytes());
    }
    if !print.ids.is_empty() {
        field(b"ids");
        field(&(print.ids.len() as u64).to_le_bytes());
        for id in &print.ids {
            field(id.as_bytes());
        }
    }
    Key(*h.finalize().as_bytes())
}

/// blake3 of a file's bytes, or of a folder's files by relative name; a missing path hashes
/// to a marker (the node itself reports the missing file when it runs).
pub fn content_hash(path: &Path) -> String {
    let mut h = blake3::Hasher::new();
    hash_into(path, Path::new(""), &mut h);
    h.finalize().to_hex().to_string()
}

/// blake3 of the files `names` of `folder`, each by name (a missing one as missing), hashed
/// as [`content_hash`] hashes a folder's entries.
pub fn files_hash(folder: &Path, names: &[&str]) -> String {
    let mut h = blake3::Hasher::new();
    for name in names {
        hash_entry(&folder.join(name), Path::new(name), &mut h, 1);
    }
    h.finalize().to_hex().to_string()
}

/// Folders nested deeper than this inside a hashed folder are not descended into.
const MAX_FOLDER_DEPTH: usize = 16;

fn hash_into(path: &Path, rel: &Path, h: &mut blake3::Hasher) {
    hash_entry(path, rel, h, 0)
}

/// One entry of a hashed path. The path given (depth 0) is followed if it is a link; inside a
/// folder, a link to a folder is hashed by its target's name and not followed (a link to `.`
/// would loop), a link to a file is read through, and anything that is not a regular file or
/// folder (a FIFO, a socket, a device) is hashed by its name only, never opened: reading it
/// could block for ever. Files are hashed as they are read, in constant memory.
fn hash_entry(path: &Path, rel: &Path, h: &mut blake3::Hasher, depth: usize) {
    let name = rel.to_string_lossy();
    let own = if depth == 0 { std::fs::metadata(path) } else { std::fs::symlink_metadata(path) };
    let Ok(own) = own else {
        h.update(b"missing:");
        h.update(name.as_bytes());
        return;
    };
    let meta = if own.file_type().is_symlink() {
        match std::fs::metadata(path) {
            Ok(target) if target.is_dir() => {
                h.update(b"link:");
                h.update(name.as_bytes());
                h.update(&[0]);
                h.update(std::fs::read_link(path).unwrap_or_default().to_string_lossy().as_bytes());
                return;
            }
            Ok(target) => target,
            Err(_) => {
                h.update(b"broken link:");
                h.update(name.as_bytes());
                return;
            }
        }
    } else {
        own
    };
    if meta.is_dir() {
        if depth >= MAX_FOLDER_DEPTH {
            h.update(b"deep:");
            h.update(name.as_bytes());
            return;
        }
        let mut entries: Vec<_> = std::fs::read_dir(path).into_iter().flatten().flatten().map(|e| e.path()).collect();
        entries.sort();
        for e in entries {
            let child = e.file_name().map(|n| rel.join(n)).unwrap_or_default();
            hash_entry(&e, &child, h, depth + 1);
        }
    } else if meta.is_file() {
        let mut file_hash = blake3::Hasher::new();
        match std::fs::File::open(path).and_then(|f| file_hash.update_reader(f).map(|_| ())) {
            Ok(()) => {
                h.update(name.as_bytes());
                h.update(&[0]);
                h.update(file_hash.finalize().as_bytes());
            }
            Err(_) => {
                h.update(b"unreadable:");
                h.update(name.as_bytes());
            }
        }
    } else {
        h.update(b"special:");
        h.update(name.as_bytes());
    }
}
