//! The output folder of a run, replaced as a whole: every file of the run is first written
//! into a staging folder inside it, and only once all of them are there are they renamed
//! into place, `run.json` last. So:
//! - a run that cannot write its outputs (a full disk, a name the file system refuses)
//!   leaves the folder exactly as the previous run left it, and says so;
//! - the files of an earlier run that this run does not write (the report of a node that
//!   failed this time) are removed, so the folder never mixes two runs: `run.json` lists the
//!   files it belongs with (`"files"`), and the next run removes those it does not replace.
//!   Files the engine did not write are never touched.
//!
//! While the renames run, `run.json` is absent: a folder without it is not a finished run.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Component, Path, PathBuf};
use std::time::{Duration, SystemTime};

/// Prefix of staging folders, so a run killed while staging leaves a folder the next run
/// recognises and removes.
const STAGING_PREFIX: &str = ".bssrdf-staging-";

/// A staging folder older than this is left over from a killed run (a live one finishes
/// staging in far less).
const STALE_STAGING: Duration = Duration::from_secs(10 * 60);

/// One file of a run's outputs, by its path relative to the output folder.
pub struct OutputFile {
    pub name: String,
    pub bytes: Vec<u8>,
}

/// The files of one run, by the node that writes each: two nodes writing one file, or a node
/// writing `run.json` (the run's own record), would silently replace one another. `check`
/// claims the names kinds declare; the session claims the files a run produced.
#[derive(Default)]
pub struct FileOwners<'a> {
    owner: BTreeMap<PathBuf, &'a str>,
}

impl<'a> FileOwners<'a> {
    /// Record that `node` writes `name`; an error naming both nodes if another already does.
    pub fn claim(&mut self, node: &'a str, name: &str) -> Result<(), String> {
        // Names that differ only by `./` are one file.
        let file = normalised(name);
        if file == Path::new("run.json") {
            return Err(format!(
                "node `{node}` writes `run.json`, the run's own record in the output folder; give it another file name"
            ));
        }
        match self.owner.insert(file.clone(), node) {
            Some(first) => Err(format!(
                "nodes `{first}` and `{node}` both write `{}` in the output folder, so one would replace the other; \
                 give them different file names (their `file` or `name` parameter)",
                file.display()
            )),
            None => Ok(()),
        }
    }
}

/// Whether `name` is a plain relative path that stays inside the folder.
pub fn is_plain_relative(name: &str) -> bool {
    let path = Path::new(name);
    !name.is_empty() && path.components().all(|c| matches!(c, Component::Normal(_)))
}

/// Replace the run's files in `out_dir` by `files` and write `run_json` (which must list
/// the names of `files` under `"files"`) beside them. On an error the folder holds the
/// previous run's files, unchanged, unless the error came while renaming (then `run.json`
/// is missing and the message says so).
pub fn replace(out_dir: &Path, files: &[OutputFile], run_json: &[u8]) -> Result<(), String> {
    let io = |what: &str, path: &Path, e: std::io::Error| format!("cannot {what} {}: {e}", path.display());
    fs::create_dir_all(out_dir).map_err(|e| io("create the output folder", out_dir, e))?;
    remove_stale_staging(out_dir);
    let nanos = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let staging = out_dir.join(format!("{STAGING_PREFIX}{}-{nanos}", std::process::id()));
    let staged = stage(&staging, files, run_json);
    if let Err(e) = staged {
        let _ = fs::remove_dir_all(&staging);
        return Err(format!(
            "{e}; nothing was changed in {}: it still holds the previous run's outputs",
            out_dir.display()
        ));
    }
    let previous = previous_files(out_dir);
    let run_path = out_dir.join("run.json");
    let commit = (|| {
        match fs::remove_file(&run_path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io("remove", &run_path, e)),
        }
        for f in files {
            let target = out_dir.join(&f.name);
            if let Some(parent) = target.parent() {
                fs::create_dir_all(parent).map_err(|e| io("create", parent, e))?;
            }
            fs::rename(staging.join(&f.name), &target).map_err(|e| io("move the output into", &target, e))?;
        }
        let written: BTreeSet<PathBuf> = files.iter().map(|f| normalised(&f.name)).collect();
        for old in previous.iter().filter(|old| !written.contains(*old)) {
            // A file of the previous run this one did not replace: it would pass for this run's.
            let _ = fs::remove_file(out_dir.join(old));
        }
        fs::rename(staging.join("run.json"), &run_path).map_err(|e| io("move run.json into", &run_path, e))
    })();
    let _ = fs::remove_dir_all(&staging);
    commit.map_err(|e| {
        format!("{e}; {} now holds part of this run's outputs and no run.json: run again", out_dir.display())
    })
}

/// Write every file and `run.json` into a fresh staging folder.
fn stage(staging: &Path, files: &[OutputFile], run_json: &[u8]) -> Result<(), String> {
    let io = |path: &Path, e: std::io::Error| format!("cannot write {}: {e}", path.display());
    fs::create_dir_all(staging).map_err(|e| io(staging, e))?;
    for f in files {
        let path = staging.join(&f.name);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
        }
        fs::write(&path, &f.bytes).map_err(|e| io(&path, e))?;
    }
    let path = staging.join("run.json");
    fs::write(&path, run_json).map_err(|e| io(&path, e))
}

/// The files the previous run in `out_dir` wrote, from its `run.json`; none when there is
/// no readable one (an older `run.json` without the list leaves its files alone).
fn previous_files(out_dir: &Path) -> BTreeSet<PathBuf> {
    let Ok(text) = fs::read(out_dir.join("run.json")) else { return BTreeSet::new() };
    let Ok(json) = serde_json::from_slice::<serde_json::Value>(&text) else { return BTreeSet::new() };
    let names = json.get("files").and_then(|f| f.as_array()).cloned().unwrap_or_default();
    names
        .iter()
        .filter_map(|n| n.as_str())
        .filter(|n| is_plain_relative(n) && *n != "run.json")
        .map(normalised)
        .collect()
}

fn normalised(name: &str) -> PathBuf {
    Path::new(name).components().collect()
}

fn remove_stale_staging(out_dir: &Path) {
    let Ok(entries) = fs::read_dir(out_dir) else { return };
    for entry in entries.flatten() {
        let stale = entry.file_name().to_string_lossy().starts_with(STAGING_PREFIX)
            && entry
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age > STALE_STAGING);
        if stale {
            let _ = fs::remove_dir_all(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(name: &str, text: &str) -> OutputFile {
        OutputFile { name: name.into(), bytes: text.as_bytes().to_vec() }
    }

    fn run_json(names: &[&str]) -> Vec<u8> {
        serde_json::to_vec(&serde_json::json!({ "files": names })).unwrap()
    }

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("bssrdf-outdir-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_later_run_removes_the_files_of_the_earlier_one_it_does_not_replace_and_nothing_else() {
        let dir = scratch("replace");
        replace(&dir, &[file("a.json", "1"), file("sub/b.png", "2")], &run_json(&["a.json", "sub/b.png"])).unwrap();
        fs::write(dir.join("notes.txt"), "mine").unwrap();
        replace(&dir, &[file("a.json", "3")], &run_json(&["a.json"])).unwrap();
        assert_eq!(fs::read_to_string(dir.join("a.json")).unwrap(), "3");
        assert!(!dir.join("sub/b.png").exists(), "the earlier run's file stayed beside the new run's");
        assert_eq!(fs::read_to_string(dir.join("notes.txt")).unwrap(), "mine", "a file the engine did not write");
        let entries: Vec<String> =
            fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert!(!entries.iter().any(|e| e.starts_with(STAGING_PREFIX)), "{entries:?}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_that_cannot_write_its_files_leaves_the_previous_run_untouched() {
        let dir = scratch("unwritable");
        replace(&dir, &[file("a.json", "1"), file("b.json", "2")], &run_json(&["a.json", "b.json"])).unwrap();
        let before = fs::read(dir.join("run.json")).unwrap();
        // A name longer than any file system takes fails while staging, as a full disk would.
        let long = "x".repeat(300);
        let err = replace(&dir, &[file("a.json", "new"), file(&long, "3")], &run_json(&["a.json", &long])).unwrap_err();
        assert!(err.contains("nothing was changed") && err.contains("previous run's outputs"), "{err}");
        assert_eq!(fs::read_to_string(dir.join("a.json")).unwrap(), "1");
        assert_eq!(fs::read_to_string(dir.join("b.json")).unwrap(), "2");
        assert_eq!(fs::read(dir.join("run.json")).unwrap(), before);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_listed_name_that_leaves_the_folder_is_never_removed() {
        let dir = scratch("escape");
        let outside = dir.with_extension("outside");
        fs::write(&outside, "keep").unwrap();
        fs::create_dir_all(&dir).unwrap();
        let name = format!("../{}", outside.file_name().unwrap().to_string_lossy());
        fs::write(dir.join("run.json"), run_json(&[&name, "/etc/hostname"])).unwrap();
        replace(&dir, &[], &run_json(&[])).unwrap();
        assert_eq!(fs::read_to_string(&outside).unwrap(), "keep");
        fs::remove_file(&outside).unwrap();
        fs::remove_dir_all(&dir).unwrap();
    }
}
