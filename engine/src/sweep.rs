//! `bssrdf sweep`: run the cartesian product of parameter values and node kinds through one
//! shared cache, and tabulate the scalar fields of each variant's JSON outputs, its status
//! and the seconds each node took, as `sweep.csv` (every field) and `sweep.md` (status,
//! time, cached nodes and the results that differ between variants, unless `--columns`
//! names others). Times are what each node cost to compute, stored with its cache entry, so
//! they do not depend on what ran before; each finished variant prints one line on stderr.
//!
//! A node whose key is the same in several variants (everything upstream of the varied
//! nodes) runs once: the first variant computes it, the others find it in the cache. Its
//! warnings come with it, so each variant lists the warnings of all its nodes (in its
//! `run.json` and in [`SweepRow::warnings`]).
//!
//! Shards (`--shard I/N`): shard I runs the variants whose index in the fixed order of the
//! product is I - 1 modulo N, the same slices on any machine, and writes its rows to
//! `shards/I-of-N.json` in the output folder. Whichever shard finds all N files there when it
//! ends writes the tables an unsharded run would have written ([`merge`] does the same for
//! shards written to other folders). Shards started at the same moment on one cache compute
//! each shared node once: the first to claim its key holds a lease on it, the others wait
//! for its entry ([`crate::lease`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use bssrdf_api::{Value, Warning};

use crate::session::{Request, RunConfig, Session, SessionError};
use crate::store::write_atomic;

/// One axis of the sweep: `--vary NODE.PARAM=V1,V2` or `--swap-each NODE=K1,K2`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Axis {
    /// `basis.count` or `solve` (for a swap).
    pub name: String,
    pub values: Vec<String>,
    pub swap: bool,
    /// More parameters set with this axis, value for value: the other columns of a data set.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub linked: Vec<(String, Vec<String>)>,
}

impl Axis {
    /// `--dataset NODE.PARAM=FILE` (one value per line) or `--dataset FILE` (a CSV whose header
    /// names a NODE.PARAM per column, one variant per row). Blank lines and lines starting
    /// with `#` are skipped; a value that is a relative path to a file or folder beside the
    /// data set is made absolute, so the data set can be used from any folder.
    pub fn dataset(spec: &str) -> Result<Axis, String> {
        let (param, file) = match spec.split_once('=') {
            Some((param, file)) if param.contains('.') => (Some(param.to_string()), file),
            _ => (None, spec),
        };
        let text = std::fs::read_to_string(file).map_err(|e| format!("`{file}`: cannot read the data set: {e}"))?;
        let base = Path::new(file).parent().unwrap_or(Path::new(""));
        let resolve = |v: &str| {
            let v = v.trim();
            let beside = base.join(v);
            if !v.is_empty() && Path::new(v).is_relative() && beside.exists() {
                beside.display().to_string()
            } else {
                v.to_string()
            }
        };
        let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#'));
        let (names, rows): (Vec<String>, Vec<Vec<String>>) = match param {
            Some(param) => (vec![param], lines.map(|l| vec![resolve(l)]).collect()),
            None => {
                let header = lines.next().ok_or_else(|| format!("`{file}`: the data set is empty"))?;
                let names: Vec<String> = split_top_level(header).into_iter().map(|n| n.trim().to_string()).collect();
                if let Some(bad) = names.iter().find(|n| !n.contains('.')) {
                    return Err(format!(
                        "`{file}`: the header's column `{bad}` is not NODE.PARAM; a CSV data set names the parameter \
                         of each column in its first line (or use --dataset NODE.PARAM={file} for one value per line)"
                    ));
                }
                let mut rows = Vec::new();
                for (k, line) in lines.enumerate() {
                    let row: Vec<String> = split_top_level(line).iter().map(|v| resolve(v)).collect();
                    if row.len() != names.len() {
                        return Err(format!(
                            "`{file}`: row {} has {} values for the {} columns of the header",
                            k + 1,
                            row.len(),
                            names.len()
                        ));
                    }
                    rows.push(row);
                }
                (names, rows)
            }
        };
        if rows.is_empty() {
            return Err(format!("`{file}`: the data set has no rows"));
        }
        let column = |c: usize| rows.iter().map(|r| r[c].clone()).collect::<Vec<_>>();
        Ok(Axis {
            name: names[0].clone(),
            values: column(0),
            swap: false,
            linked: (1..names.len()).map(|c| (names[c].clone(), column(c))).collect(),
        })
    }

    /// The sweep table's columns of this axis: its parameter and the linked ones.
    fn columns(&self) -> impl Iterator<Item = &String> {
        std::iter::once(&self.name).chain(self.linked.iter().map(|(n, _)| n))
    }

    pub fn vary(spec: &str) -> Result<Axis, String> {
        Self::parse(spec, false, "--vary NODE.PARAM=V1,V2,...")
    }
    pub fn swap_each(spec: &str) -> Result<Axis, String> {
        Self::parse(spec, true, "--swap-each NODE=KIND1,KIND2,...")
    }
    fn parse(spec: &str, swap: bool, usage: &str) -> Result<Axis, String> {
        let (name, list) = spec.split_once('=').ok_or_else(|| format!("`{spec}`: expected {usage}"))?;
        let values = split_top_level(list);
        if values.is_empty() || values.iter().any(|v| v.is_empty()) {
            return Err(format!("`{spec}`: expected {usage} with no empty value"));
        }
        Ok(Axis { name: name.to_string(), values, swap, linked: Vec::new() })
    }
}

/// `--shard I/N`: the I-th (from 1) of N disjoint slices of the variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub fn parse(text: &str) -> Result<Shard, String> {
        let parsed = text.split_once('/').and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)));
        match parsed {
            Some((index, count)) if count >= 1 && (1..=count).contains(&index) => Ok(Shard { index, count }),
            _ => Err(format!("`{text}`: expected I/N with 1 <= I <= N, for example --shard 1/4")),
        }
    }

    /// Whether variant `v` (from 0, in the product's order) is this shard's.
    pub fn owns(&self, v: usize) -> bool {
        v % self.count == self.index - 1
    }
}

/// What a shard writes to `shards/I-of-N.json`: enough to merge without the graph.
#[derive(serde::Serialize, serde::Deserialize)]
struct ShardFile {
    /// The sweep's identity: its axes and variants (shards of another sweep do not merge).
    sweep: String,
    shard: usize,
    shards: usize,
    variants: usize,
    axes: Vec<Axis>,
    columns: Option<Vec<String>>,
    rows: Vec<SweepRow>,
}

/// Split on commas that are not inside brackets, parentheses or quotes, so RON values such
/// as `(0, 0, 1)` stay whole.
fn split_top_level(text: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth, mut quoted) = (Vec::new(), String::new(), 0i32, false);
    for c in text.chars() {
        match c {
            '"' => quoted = !quoted,
            '(' | '[' | '{' if !quoted => depth += 1,
            ')' | ']' | '}' if !quoted => depth -= 1,
            ',' if !quoted && depth == 0 => {
                out.push(std::mem::take(&mut cur).trim().to_string());
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur.trim().to_string());
    out
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct SweepRow {
    /// The variant's place in the product's order.
    pub index: usize,
    pub variant: String,
    pub values: Vec<String>,
    pub fields: BTreeMap<String, String>,
    pub ran: usize,
    /// The variant's node warnings, ran or cached, in topological order (each once).
    pub warnings: Vec<Warning>,
}

/// One combination of the axes' values: its folder name, its request and its values.
struct Variant {
    name: String,
    request: Request,
    values: Vec<String>,
}

/// Every combination of the axes' values, or an error, before anything runs, when two of
/// them would make one folder name (values that differ only in characters a folder name
/// cannot hold, `a/b` and `a_b`): the second would replace the first's outputs.
fn variants(base: &Request, axes: &[Axis]) -> Result<Vec<Variant>, SessionError> {
    let mut combos: Vec<Vec<usize>> = vec![vec![]];
    for axis in axes {
        combos = combos
            .into_iter()
            .flat_map(|c| (0..axis.values.len()).map(move |v| [c.clone(), vec![v]].concat()))
            .collect();
    }
    let mut named: BTreeMap<String, String> = BTreeMap::new();
    let mut out = Vec::new();
    for combo in combos {
        let mut request = base.clone();
        let mut label = Vec::new();
        let mut values = Vec::new();
        let mut settings = Vec::new();
        for (axis, &v) in axes.iter().zip(&combo) {
            let value = &axis.values[v];
            let setting = format!("{}={value}", axis.name);
            if axis.swap {
                request.swaps.push(setting.clone());
            } else {
                request.sets.push(setting.clone());
            }
            settings.push(setting);
            label.push(format!("{}-{}", axis.name, value));
            values.push(value.clone());
            for (name, linked) in &axis.linked {
                let setting = format!("{name}={}", linked[v]);
                request.sets.push(setting.clone());
                settings.push(setting);
                values.push(linked[v].clone());
            }
        }
        let name: String = label
            .join("__")
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' })
            .collect();
        let described = settings.join(" ");
        if let Some(first) = named.insert(name.clone(), described.clone()) {
            return Err(SessionError::Usage(format!(
                "the variants `{first}` and `{described}` would both be written to the folder `{name}` (a folder \
                 name keeps only letters, digits, `-`, `_` and `.`), so one would replace the other; change one of \
                 the values"
            )));
        }
        out.push(Variant { name, request, values });
    }
    Ok(out)
}

/// Run every variant into `out_dir/<variant>/` and write `out_dir/sweep.csv`.
pub fn sweep(
    session: &Session,
    base: &Request,
    axes: &[Axis],
    config: &RunConfig,
    out_dir: &Path,
    columns: Option<&[String]>,
    shard: Option<Shard>,
) -> Result<Swept, SessionError> {
    if axes.is_empty() {
        return Err(SessionError::Usage("sweep needs at least one --vary, --swap-each or --dataset".into()));
    }
    let store = session.open_store(base, config)?;
    let mut rows = Vec::new();
    let variants = variants(base, axes)?;
    let identity = {
        let names: Vec<&str> = variants.iter().map(|v| v.name.as_str()).collect();
        let text = serde_json::to_string(&(axes, &names)).unwrap_or_default();
        blake3::hash(text.as_bytes()).to_hex()[..16].to_string()
    };
    let count = variants.len();
    let mine: Vec<(usize, Variant)> =
        variants.into_iter().enumerate().filter(|(v, _)| shard.is_none_or(|s| s.owns(*v))).collect();
    let total = mine.len();
    let started = std::time::Instant::now();
    for (done, (index, Variant { name: variant, request, values })) in mine.into_iter().enumerate() {
        let variant_started = std::time::Instant::now();
        let dir = out_dir.join(&variant);
        let mut fields = BTreeMap::new();
        let mut ran = 0;
        let mut warnings = Vec::new();
        let result =
            session.plan(&request).and_then(|plan| session.run_plan(&plan, store.as_ref(), &dir, config.progress));
        match result {
            Ok(output) => {
                fields.insert("status".to_string(), "ok".to_string());
                for target in &output.targets {
                    let value = &target.value;
                    if let Value::Files(files) = value.as_ref() {
                        for f in files.0.iter().filter(|f| f.name.ends_with(".json")) {
                            if let Ok(json) = serde_json::from_slice::<serde_json::Value>(&f.bytes) {
                                let stem = f.name.trim_end_matches(".json").replace('/', ".");
                                flatten(&stem, &json, &mut fields);
                            }
                        }
                    }
                    if let Value::Record(r) = value.as_ref() {
                        flatten(&format!("{}.{}", target.node, target.port), &r.0, &mut fields);
                    }
                }
                // What each node cost to compute, whether it ran now or came from the cache,
                // so a timing table does not depend on what ran before; `wall_seconds` is
                // what this variant took here.
                let compute: f64 = output.report.nodes.iter().map(|n| n.compute_seconds).sum();
                fields.insert("seconds".to_string(), format!("{compute:.4}"));
                fields.insert("wall_seconds".to_string(), format!("{:.4}", output.report.seconds));
                for n in &output.report.nodes {
                    fields.insert(format!("seconds.{}", n.id), format!("{:.4}", n.compute_seconds));
                }
                let cached = output.report.ids_with(crate::execute::Status::Cached);
                fields.insert("cached".to_string(), cached.len().to_string());
                ran = output.report.ids_with(crate::execute::Status::Ran).len();
                warnings = output.report.warnings.clone();
                tracing::info!("variant {variant}: {ran} nodes ran");
            }
            Err(e) => {
                // One failing variant (a solver that does not converge) is a result, not the
                // end of the sweep.
                let message = e.to_string();
                if let SessionError::Run(failed) = &e {
                    warnings = failed.report.warnings.clone();
                }
                tracing::warn!("variant {variant} failed: {message}");
                fields.insert("status".to_string(), "failed".to_string());
                fields.insert("error".to_string(), message.lines().next().unwrap_or_default().to_string());
            }
        }
        let mut seen = BTreeSet::new();
        warnings.retain(|w: &Warning| seen.insert((w.node.clone(), w.message.clone())));
        progress_line(done + 1, total, &variant, &fields, variant_started.elapsed().as_secs_f64(), started);
        rows.push(SweepRow { index, variant, values, fields, ran, warnings });
    }
    let Some(shard) = shard else {
        write_tables(axes, &rows, out_dir, columns)?;
        return Ok(Swept { rows, merged: true });
    };
    let file = ShardFile {
        sweep: identity.clone(),
        shard: shard.index,
        shards: shard.count,
        variants: count,
        axes: axes.to_vec(),
        columns: columns.map(<[String]>::to_vec),
        rows,
    };
    let dir = out_dir.join("shards");
    std::fs::create_dir_all(&dir).map_err(|e| SessionError::Io(format!("cannot create {}: {e}", dir.display())))?;
    let path = dir.join(format!("{}-of-{}.json", shard.index, shard.count));
    let text = serde_json::to_vec_pretty(&file).map_err(|e| SessionError::Io(e.to_string()))?;
    write_atomic(&path, &text).map_err(|e| SessionError::Io(format!("cannot write {}: {e}", path.display())))?;
    // The last shard to finish finds every file and writes the tables.
    match gather(&[out_dir.to_path_buf()], Some(&identity)) {
        Ok(merged) => {
            write_tables(&merged.axes, &merged.rows, out_dir, merged.columns.as_deref())?;
            Ok(Swept { rows: merged.rows, merged: true })
        }
        Err(_) => Ok(Swept { rows: file.rows, merged: false }),
    }
}

/// The rows a sweep (or shard) ran, and whether they are the whole sweep's, whose tables
/// were written.
pub struct Swept {
    pub rows: Vec<SweepRow>,
    pub merged: bool,
}

/// The shards of one sweep, merged: its axes, columns and every row in the product's order.
pub struct Merged {
    pub axes: Vec<Axis>,
    pub columns: Option<Vec<String>>,
    pub rows: Vec<SweepRow>,
}

/// Merge the shard files in `dirs` (each `DIR/shards/*.json`) into the tables an unsharded
/// sweep writes, in the first folder. Every shard of one sweep must be there.
pub fn merge(dirs: &[PathBuf]) -> Result<Merged, SessionError> {
    let first = dirs.first().ok_or_else(|| SessionError::Usage("--merge needs at least one folder".into()))?;
    let merged = gather(dirs, None).map_err(SessionError::Usage)?;
    write_tables(&merged.axes, &merged.rows, first, merged.columns.as_deref())?;
    Ok(merged)
}

/// Read the shard files of `dirs` (of the sweep `identity`, or of the one sweep they hold)
/// and check they are all of it, each variant once.
fn gather(dirs: &[PathBuf], identity: Option<&str>) -> Result<Merged, String> {
    let mut files: Vec<(PathBuf, ShardFile)> = Vec::new();
    for dir in dirs {
        let shards = dir.join("shards");
        let entries = std::fs::read_dir(&shards).map_err(|e| format!("cannot list {}: {e}", shards.display()))?;
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_some_and(|e| e == "json") {
                let bytes = std::fs::read(&path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
                let file: ShardFile = serde_json::from_slice(&bytes)
                    .map_err(|e| format!("{} is not a shard file of bssrdf sweep: {e}", path.display()))?;
                if identity.is_none_or(|id| id == file.sweep) {
                    files.push((path, file));
                }
            }
        }
    }
    let Some((_, head)) = files.first() else { return Err("no shard files found".into()) };
    let (sweep, shards, variants) = (head.sweep.clone(), head.shards, head.variants);
    if let Some((path, _)) = files.iter().find(|(_, f)| f.sweep != sweep || f.shards != shards) {
        return Err(format!(
            "{} is of another sweep (or another number of shards) than {}; merge the shards of one sweep",
            path.display(),
            files[0].0.display()
        ));
    }
    let present: BTreeSet<usize> = files.iter().map(|(_, f)| f.shard).collect();
    let missing: Vec<String> = (1..=shards).filter(|s| !present.contains(s)).map(|s| format!("{s}/{shards}")).collect();
    if !missing.is_empty() {
        return Err(format!("the shards {} have not written their rows yet", missing.join(", ")));
    }
    let (axes, columns) = (head.axes.clone(), head.columns.clone());
    let mut rows: Vec<SweepRow> = Vec::new();
    let mut seen = BTreeSet::new();
    for (_, file) in files {
        for row in file.rows {
            if seen.insert(row.index) {
                rows.push(row);
            }
        }
    }
    if rows.len() != variants {
        return Err(format!("the shards hold {} of the sweep's {variants} variants", rows.len()));
    }
    rows.sort_by_key(|r| r.index);
    Ok(Merged { axes, columns, rows })
}

/// `sweep.csv` (every field, or `columns`) and `sweep.md` in `out_dir`.
fn write_tables(
    axes: &[Axis],
    rows: &[SweepRow],
    out_dir: &Path,
    columns: Option<&[String]>,
) -> Result<(), SessionError> {
    let all: Vec<&String> = rows.iter().flat_map(|r| r.fields.keys()).collect::<BTreeSet<_>>().into_iter().collect();
    let requested_columns = columns;
    let columns: Vec<&String> = match columns {
        Some(wanted) => wanted.iter().collect(),
        None => all.clone(),
    };
    let mut csv = String::from("variant");
    for name in axes.iter().flat_map(Axis::columns) {
        csv.push(',');
        csv.push_str(&csv_field(name));
    }
    for c in &columns {
        csv.push(',');
        csv.push_str(&csv_field(c));
    }
    csv.push('\n');
    for r in rows {
        csv.push_str(&csv_field(&r.variant));
        for v in &r.values {
            csv.push(',');
            csv.push_str(&csv_field(v));
        }
        for c in &columns {
            csv.push(',');
            csv.push_str(&csv_field(r.fields.get(*c).map(String::as_str).unwrap_or("")));
        }
        csv.push('\n');
    }
    let path = out_dir.join("sweep.csv");
    write_atomic(&path, csv.as_bytes())
        .map_err(|e| SessionError::Io(format!("cannot write {}: {e}", path.display())))?;
    let table = shown_table(axes, rows, requested_columns);
    let mut md = String::new();
    for (n, line) in table.iter().enumerate() {
        md.push('|');
        for cell in line {
            md.push_str(&format!(" {cell} |"));
        }
        md.push('\n');
        if n == 0 {
            md.push_str(&format!("|{}\n", " --- |".repeat(line.len())));
        }
    }
    let path = out_dir.join("sweep.md");
    write_atomic(&path, md.as_bytes()).map_err(|e| SessionError::Io(format!("cannot write {}: {e}", path.display())))
}

/// The table `sweep.md` and `sweep.html` show, header first: the variant, the axes' values
/// and the columns asked for, or without `--columns` the headline ones.
fn shown_table(axes: &[Axis], rows: &[SweepRow], requested: Option<&[String]>) -> Vec<Vec<String>> {
    let all: Vec<&String> = rows.iter().flat_map(|r| r.fields.keys()).collect::<BTreeSet<_>>().into_iter().collect();
    let columns: Vec<&String> = match requested {
        Some(wanted) => wanted.iter().collect(),
        None => headline_columns(rows, &all),
    };
    let header = std::iter::once("variant".to_string())
        .chain(axes.iter().flat_map(Axis::columns).cloned())
        .chain(columns.iter().map(|c| c.to_string()))
        .collect();
    let body = rows.iter().map(|r| {
        std::iter::once(r.variant.clone())
            .chain(r.values.iter().cloned())
            .chain(columns.iter().map(|c| r.fields.get(*c).map(|v| pretty_number(v)).unwrap_or_else(|| "-".into())))
            .collect()
    });
    std::iter::once(header).chain(body).collect()
}

/// `sweep.html` in `out_dir`: the table of `sweep.md`, each variant linked to its
/// `report.html` where it wrote one, its warnings, and the `figures` (image files in
/// `out_dir`, such as the overlay of the variants' profiles) above the table.
pub fn write_html(
    out_dir: &Path,
    axes: &[Axis],
    rows: &[SweepRow],
    columns: Option<&[String]>,
    figures: &[&str],
) -> Result<(), SessionError> {
    let escape = |t: &str| t.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;");
    let table = shown_table(axes, rows, columns);
    let mut html = String::from(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>Sweep</title><style>\
         body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}\
         td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child{text-align:left}\
         tr.failed{background:#fdd}img{max-width:48%;margin-right:1%}ul{color:#840}</style></head><body>\n\
         <h1>Sweep</h1>\n",
    );
    for f in figures {
        html.push_str(&format!("<img src=\"{}\" alt=\"{}\">", escape(f), escape(f)));
    }
    html.push_str("\n<table>\n<tr>");
    for h in &table[0] {
        html.push_str(&format!("<th>{}</th>", escape(h)));
    }
    html.push_str("</tr>\n");
    for (row, cells) in rows.iter().zip(&table[1..]) {
        let failed = row.fields.get("status").is_some_and(|s| s == "failed");
        html.push_str(if failed { "<tr class=\"failed\">" } else { "<tr>" });
        for (n, cell) in cells.iter().enumerate() {
            let report = Path::new(&row.variant).join("report.html");
            if n == 0 && out_dir.join(&report).is_file() {
                html.push_str(&format!(
                    "<td><a href=\"{}\">{}</a></td>",
                    escape(&report.to_string_lossy()),
                    escape(cell)
                ));
            } else {
                html.push_str(&format!("<td>{}</td>", escape(cell)));
            }
        }
        html.push_str("</tr>\n");
    }
    html.push_str("</table>\n");
    let warned: Vec<&SweepRow> = rows.iter().filter(|r| !r.warnings.is_empty()).collect();
    if !warned.is_empty() {
        html.push_str("<h2>Warnings</h2>\n");
        for r in warned {
            html.push_str(&format!("<h3>{}</h3>\n<ul>", escape(&r.variant)));
            for w in &r.warnings {
                html.push_str(&format!("<li>[{}] {}</li>", escape(&w.node), escape(&w.message)));
            }
            html.push_str("</ul>\n");
        }
    }
    html.push_str("</body></html>\n");
    let path = out_dir.join("sweep.html");
    write_atomic(&path, html.as_bytes()).map_err(|e| SessionError::Io(format!("cannot write {}: {e}", path.display())))
}

/// Most result columns `sweep.md` shows by default (`sweep.csv` has them all).
const HEADLINE_COLUMNS: usize = 8;

/// The columns of `sweep.md` without `--columns`: status, time and cached nodes, then the
/// results that differ between variants (a result every variant shares says nothing about
/// the comparison), per-node times and file metadata left to the CSV.
fn headline_columns<'a>(rows: &[SweepRow], all: &[&'a String]) -> Vec<&'a String> {
    let fixed = ["status", "error", "seconds", "cached"];
    let mut out: Vec<&String> = fixed.iter().filter_map(|f| all.iter().find(|c| c.as_str() == *f).copied()).collect();
    let varies = |c: &String| {
        let mut values = rows.iter().map(|r| r.fields.get(c));
        let first = values.next().flatten();
        values.any(|v| v != first)
    };
    out.extend(
        all.iter()
            .filter(|c| !fixed.contains(&c.as_str()) && c.as_str() != "wall_seconds" && !c.starts_with("seconds."))
            .filter(|c| rows.iter().all(|r| r.fields.get(c.as_str()).is_none_or(|v| v.parse::<f64>().is_ok())))
            .filter(|c| varies(c))
            .take(HEADLINE_COLUMNS)
            .copied(),
    );
    out
}

/// One line per finished variant on stderr, for a terminal and a log alike: `[k/N] VARIANT:
/// ok in S s`, or the first line of its error, with an estimate of the time left.
fn progress_line(
    done: usize,
    total: usize,
    variant: &str,
    fields: &BTreeMap<String, String>,
    seconds: f64,
    started: std::time::Instant,
) {
    let outcome = match fields.get("error") {
        Some(error) => format!("failed: {error}"),
        None => format!("ok in {seconds:.1} s"),
    };
    let left = started.elapsed().as_secs_f64() / done as f64 * (total - done) as f64;
    let eta = if done < total { format!(" (about {left:.0} s left)") } else { String::new() };
    eprintln!("[{done}/{total}] {variant}: {outcome}{eta}");
}

/// Numbers with four significant digits for the Markdown table; other text as it is.
fn pretty_number(v: &str) -> String {
    match v.parse::<f64>() {
        Ok(x) if x != 0.0 && (x.abs() >= 1e5 || x.abs() < 1e-3) => format!("{x:.3e}"),
        Ok(x) => format!("{}", (x * 1e4).round() / 1e4),
        Err(_) => v.replace('|', "/"),
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Scalars of a JSON value as `prefix.field` columns. Arrays of up to four numbers become
/// `.r .g .b` (three) or `.0 .1 ...`; arrays of objects with a `channel` field are keyed by it;
/// long arrays (sampled curves) are left out.
pub fn flatten(prefix: &str, value: &serde_json::Value, out: &mut BTreeMap<String, String>) {
    use serde_json::Value as J;
    match value {
        J::Number(n) => {
            out.insert(prefix.to_string(), n.to_string());
        }
        J::Bool(b) => {
            out.insert(prefix.to_string(), b.to_string());
        }
        J::String(s) if s.len() <= 40 => {
            out.insert(prefix.to_string(), s.clone());
        }
        J::Object(map) => {
            for (k, v) in map {
                flatten(&format!("{prefix}.{k}"), v, out);
            }
        }
        J::Array(items) if items.len() <= 4 && items.iter().all(J::is_number) => {
            let names = ["r", "g", "b"];
            for (i, v) in items.iter().enumerate() {
                let suffix = if items.len() == 3 { names[i].to_string() } else { i.to_string() };
                flatten(&format!("{prefix}.{suffix}"), v, out);
            }
        }
        J::Array(items) if items.len() <= 8 => {
            for (i, v) in items.iter().enumerate() {
                let key = v.get("channel").and_then(J::as_str).map(str::to_string).unwrap_or_else(|| i.to_string());
                flatten(&format!("{prefix}.{key}"), v, out);
            }
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_data_set_is_one_axis_of_linked_columns_with_paths_beside_it_made_absolute() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("capture-a")).unwrap();
        let csv = dir.path().join("set.csv");
        std::fs::write(&csv, "# two captures\ncapture.dir, basis.count\ncapture-a, 10\n\nelsewhere, \"(1, 2)\"\n")
            .unwrap();
        let axis = Axis::dataset(&csv.display().to_string()).unwrap();
        assert_eq!(axis.name, "capture.dir");
        assert_eq!(axis.values, [dir.path().join("capture-a").display().to_string(), "elsewhere".to_string()]);
        assert_eq!(axis.linked, [("basis.count".to_string(), vec!["10".to_string(), "\"(1, 2)\"".to_string()])]);
        let list = dir.path().join("list.txt");
        std::fs::write(&list, "capture-a\nb\n").unwrap();
        let axis = Axis::dataset(&format!("image.path={}", list.display())).unwrap();
        assert_eq!((axis.name.as_str(), axis.values.len(), axis.linked.len()), ("image.path", 2, 0));
        std::fs::write(&csv, "dir,basis.count\na,1\n").unwrap();
        assert!(Axis::dataset(&csv.display().to_string()).unwrap_err().contains("column `dir` is not NODE.PARAM"));
        std::fs::write(&csv, "capture.dir,basis.count\na\n").unwrap();
        assert!(Axis::dataset(&csv.display().to_string()).unwrap_err().contains("row 1 has 1 values"));
    }

    #[test]
    fn shards_are_disjoint_slices_that_cover_every_variant() {
        for count in 1..6 {
            let shards: Vec<Shard> =
                (1..=count).map(|index| Shard::parse(&format!("{index}/{count}")).unwrap()).collect();
            for v in 0..23 {
                assert_eq!(shards.iter().filter(|s| s.owns(v)).count(), 1, "variant {v} of {count} shards");
            }
        }
        for bad in ["0/2", "3/2", "1/0", "a/b", "2", ""] {
            let e = Shard::parse(bad).unwrap_err();
            assert!(e.contains("expected I/N"), "{bad}: {e}");
        }
    }
}
