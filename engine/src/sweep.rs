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

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use bssrdf_api::{Value, Warning};

use crate::session::{Request, RunConfig, Session, SessionError};
use crate::store::write_atomic;

/// One axis of the sweep: `--vary NODE.PARAM=V1,V2` or `--swap-each NODE=K1,K2`.
#[derive(Clone, Debug, PartialEq)]
pub struct Axis {
    /// `basis.count` or `solve` (for a swap).
    pub name: String,
    pub values: Vec<String>,
    pub swap: bool,
}

impl Axis {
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
        Ok(Axis { name: name.to_string(), values, swap })
    }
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

pub struct SweepRow {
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
) -> Result<Vec<SweepRow>, SessionError> {
    if axes.is_empty() {
        return Err(SessionError::Usage("sweep needs at least one --vary or --swap-each".into()));
    }
    let store = session.open_store(base, config)?;
    let mut rows = Vec::new();
    let variants = variants(base, axes)?;
    let total = variants.len();
    let started = std::time::Instant::now();
    for (done, Variant { name: variant, request, values }) in variants.into_iter().enumerate() {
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
        rows.push(SweepRow { variant, values, fields, ran, warnings });
    }
    let all: Vec<&String> = rows.iter().flat_map(|r| r.fields.keys()).collect::<BTreeSet<_>>().into_iter().collect();
    let requested_columns = columns;
    let columns: Vec<&String> = match columns {
        Some(wanted) => wanted.iter().collect(),
        None => all.clone(),
    };
    let mut csv = String::from("variant");
    for a in axes {
        csv.push(',');
        csv.push_str(&csv_field(&a.name));
    }
    for c in &columns {
        csv.push(',');
        csv.push_str(&csv_field(c));
    }
    csv.push('\n');
    for r in &rows {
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
    let table = shown_table(axes, &rows, requested_columns);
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
    write_atomic(&path, md.as_bytes())
        .map_err(|e| SessionError::Io(format!("cannot write {}: {e}", path.display())))?;
    Ok(rows)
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
        .chain(axes.iter().map(|a| a.name.clone()))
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
