//! Bounded mutation fuzzing of everything that reads a user's files: the graph parser and
//! validator (every bundled graph), the image, matte and depth readers, and the capture
//! loader. Each seed input is mutated a fixed number of times by a fixed generator, so every
//! run tries the same inputs; each mutant must give a result or a clear error, never a panic.
//! Inputs that once broke a reader are kept in `tests/fuzz/` and tried first, as they are.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use bssrdf::session::Session;
use bssrdf_api::{Params, Registry, RunContext};
use bssrdf_nodes::imageio::{self, MatteChannel};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// SplitMix64: small, deterministic, and the same on every machine.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Tokens worth inserting into a text format: its punctuation, its keywords, and numbers at
/// the edges of what parses.
const TEXT_TOKENS: &[&str] = &[
    "(",
    ")",
    "[",
    "]",
    ",",
    ":",
    "\"",
    "\\",
    "nodes",
    "id",
    "kind",
    "params",
    "inputs",
    "outputs",
    "\"x.y\"",
    "1e309",
    "-1e309",
    "NaN",
    "inf",
    "-0",
    "0",
    "18446744073709551616",
    "-1",
    "true",
    "\"\"",
    "\u{0}",
    "é",
    "\"../../../../etc/passwd\"",
    "//",
    "/*",
    "Some(",
    "#",
    "{",
    "}",
];

/// Byte-level mutations (and, for text, token insertions): one to four of them.
fn mutate(seed: &[u8], rng: &mut Rng, text: bool) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = b.len();
        match rng.below(if text { 7 } else { 6 }) {
            0 if len > 0 => {
                let i = rng.below(len);
                b[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                b[i] = [0u8, 0xff, 0x7f, 0x80, 0x01, b'9'][rng.below(6)];
            }
            2 if len > 0 => {
                let i = rng.below(len);
                let n = (1 + rng.below(16)).min(len - i);
                b.drain(i..i + n);
            }
            3 if len > 0 => {
                let i = rng.below(len);
                let n = (1 + rng.below(64)).min(len - i);
                let copy = b[i..i + n].to_vec();
                let at = rng.below(len);
                b.splice(at..at, copy);
            }
            4 => b.truncate(rng.below(len + 1)),
            5 if len > 0 => {
                // A length or size field set to a large value: four bytes of 0xff.
                let i = rng.below(len);
                let end = (i + 4).min(len);
                b[i..end].fill(0xff);
            }
            _ => {
                let token = TEXT_TOKENS[rng.below(TEXT_TOKENS.len())].as_bytes();
                let at = rng.below(len + 1);
                b.splice(at..at, token.iter().copied());
            }
        }
    }
    b
}

/// The kept regression inputs of one reader, by file extension, from `tests/fuzz/`.
fn regressions(ext: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(repo().join("tests/fuzz"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .collect();
    out.sort();
    out
}

/// Run `read` on `path` and fail the test, naming the input kept for reproduction, if it panics.
fn no_panic(what: &str, path: &Path, keep: &Path, read: impl FnOnce(&Path)) {
    if catch_unwind(AssertUnwindSafe(|| read(path))).is_err() {
        let kept = keep.join(path.file_name().unwrap());
        let _ = std::fs::copy(path, &kept);
        panic!("{what} panicked on a mutated input, kept as {} (move it into tests/fuzz/)", kept.display());
    }
}

/// Write `count` mutants of `seed` as `mutant-K.EXT` and read each; the number tried.
#[allow(clippy::too_many_arguments)]
fn try_mutants(
    seed: &[u8],
    count: usize,
    ext: &str,
    text: bool,
    rng: &mut Rng,
    dir: &Path,
    what: &str,
    read: impl Fn(&Path),
) -> usize {
    for k in 0..count {
        let path = dir.join(format!("mutant-{k}.{ext}"));
        std::fs::write(&path, mutate(seed, rng, text)).unwrap();
        no_panic(what, &path, dir, &read);
    }
    count
}

/// The 24 x 16 pixels of `grid` from (90, 90) on: a seed small enough to decode fast.
fn crop<T: Copy>(grid: &bssrdf_api::Grid<T>) -> bssrdf_api::Grid<T> {
    let data =
        (0..16).flat_map(|r| (0..24).map(move |c| (r, c))).map(|(r, c)| grid.data[(90 + r) * grid.width + 90 + c]);
    bssrdf_api::Grid::from_vec(24, 16, data.collect())
}

fn registry() -> Registry {
    let mut registry = Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    registry
}

#[test]
fn mutated_graph_files_give_errors_never_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let mut session = Session::new(registry());
    session.cwd = tmp.path().to_path_buf();
    let mut seeds: Vec<PathBuf> = std::fs::read_dir(repo().join("graphs"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "ron"))
        .collect();
    seeds.sort();
    assert!(seeds.len() >= 5, "the bundled graphs are missing: {seeds:?}");
    let plan = |path: &Path| {
        // Ok or Err are both answers; only a panic is a failure.
        let _ = session.plan(&session.request(path, &[], &[]));
    };
    for kept in regressions("ron") {
        no_panic("the graph loader", &kept, tmp.path(), plan);
    }
    let mut rng = Rng(0x6772_6170_6873);
    let mut tried = 0;
    for seed in &seeds {
        let bytes = std::fs::read(seed).unwrap();
        tried += try_mutants(&bytes, 1000, "ron", true, &mut rng, tmp.path(), "the graph loader", plan);
    }
    println!("{tried} mutated graph files, no panic");
}

#[test]
fn mutated_images_mattes_and_depth_maps_give_errors_never_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let example = repo().join("examples/marble-ellipsoid");
    // Small seeds in every format the readers take, so that each mutant decodes quickly.
    let small = tmp.path().join("seeds");
    std::fs::create_dir(&small).unwrap();
    let image = imageio::read_rgb(&example.join("image.exr")).unwrap();
    let small_image = crop(&image);
    std::fs::write(small.join("image.exr"), imageio::encode_rgb_exr(&small_image).unwrap()).unwrap();
    let rgb8: Vec<u8> = small_image.data.iter().flat_map(|p| p.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)).collect();
    let png = imageio::encode_png_rgb8(24, 16, &rgb8).unwrap();
    std::fs::write(small.join("image.png"), &png).unwrap();
    let gray: Vec<u8> = rgb8.chunks(3).map(|p| if p[1] > 8 { 255 } else { 0 }).collect();
    std::fs::write(small.join("matte.png"), imageio::encode_png_gray8(24, 16, &gray).unwrap()).unwrap();
    let depth = imageio::read_single_channel_exr(&example.join("depth.exr")).unwrap();
    let depth_crop = crop(&depth);
    std::fs::write(small.join("depth.exr"), imageio::encode_scalar_exr(&depth_crop, "Y").unwrap()).unwrap();
    if let Some(hdr) = ["groundtruth/apple-sphere-key/image.hdr"]
        .iter()
        .map(|p| repo().join("../shared").join(p))
        .find(|p| p.is_file())
    {
        std::fs::copy(hdr, small.join("image.hdr")).unwrap();
    }

    type Reader = fn(&Path);
    let readers: [(&str, &str, Reader); 5] = [
        ("image.exr", "read_rgb", |p| drop(imageio::read_rgb(p))),
        ("image.png", "read_rgb", |p| drop(imageio::read_rgb(p))),
        ("image.hdr", "read_rgb", |p| drop(imageio::read_rgb(p))),
        ("matte.png", "read_mask", |p| drop(imageio::read_mask(p, MatteChannel::Auto, 0.5))),
        ("depth.exr", "read_single_channel_exr", |p| drop(imageio::read_single_channel_exr(p))),
    ];
    let mut rng = Rng(0x696d_6167_6573);
    let mut tried = 0;
    for (seed, what, read) in readers {
        let seed_path = small.join(seed);
        let ext = seed.rsplit('.').next().unwrap();
        for kept in regressions(ext) {
            no_panic(what, &kept, tmp.path(), read);
        }
        let Ok(bytes) = std::fs::read(&seed_path) else {
            println!("skipping {seed}: no seed file (../shared is missing)");
            continue;
        };
        tried += try_mutants(&bytes, 600, ext, false, &mut rng, tmp.path(), what, read);
    }
    println!("{tried} mutated image files, no panic");
}

#[test]
fn mutated_capture_folders_give_errors_never_panics() {
    let tmp = tempfile::tempdir().unwrap();
    let example = repo().join("examples/marble-ellipsoid");
    let registry = registry();
    let kind = registry.get("load_capture").expect("load_capture is registered");
    let case = std::fs::read(example.join("case.json")).unwrap();
    let mut rng = Rng(0x6361_7365);
    let capture = tmp.path().join("capture");
    std::fs::create_dir(&capture).unwrap();
    for f in ["image.exr", "matte.png", "depth.exr", "normal.exr"] {
        std::fs::copy(example.join(f), capture.join(f)).unwrap();
    }
    let load = |dir: &Path| {
        let mut params = Params { values: Default::default() };
        params.values.insert("dir".into(), ron::Value::String(dir.to_string_lossy().into_owned()));
        let inputs = Default::default();
        let ctx = RunContext::new("capture", &params, &inputs);
        let _ = kind.run(&ctx);
    };
    for k in 0..300 {
        std::fs::write(capture.join("case.json"), mutate(&case, &mut rng, true)).unwrap();
        if catch_unwind(AssertUnwindSafe(|| load(&capture))).is_err() {
            let kept = tmp.path().join(format!("case-{k}.json"));
            std::fs::copy(capture.join("case.json"), &kept).unwrap();
            panic!("load_capture panicked on a mutated case.json, kept as {}", kept.display());
        }
    }
}
