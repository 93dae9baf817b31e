//! The `bssrdf` command: run, check, explain, sweep and inspect graphs of nodes.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Context, Result};
use bssrdf::execute::Status;
use bssrdf::session::{RunConfig, Session, SessionError};
use bssrdf::store::{parse_size, Store};
use bssrdf::sweep::{Axis, Shard};
use clap::{Args, Parser, Subcommand};

#[derive(Parser)]
#[command(name = "bssrdf", version, about = "BSSRDF estimation from single images, as graphs of cached nodes")]
struct Cli {
    /// More logging from bssrdf's own crates (-v: debug, -vv: trace); RUST_LOG, when set,
    /// replaces this (RUST_LOG=bssrdf=trace: everything of bssrdf's, which also covers its
    /// crates bssrdf_nodes and bssrdf_api).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct Overrides {
    /// Override a parameter: NODE.PARAM=VALUE (VALUE in RON; plain text for strings and paths).
    #[arg(long = "set", value_name = "NODE.PARAM=VALUE")]
    sets: Vec<String>,
    /// Replace a node's kind, keeping its id and connections: NODE=KIND.
    #[arg(long = "swap", value_name = "NODE=KIND")]
    swaps: Vec<String>,
}

#[derive(Args, Clone)]
struct CacheArgs {
    /// Cache folder (default: .bssrdf-cache/ beside the graph).
    #[arg(long, value_name = "DIR")]
    cache_dir: Option<PathBuf>,
    /// Run everything and store nothing.
    #[arg(long)]
    no_cache: bool,
    /// A shared tier behind the cache folder: s3://BUCKET/PREFIX (and S3-compatible stores:
    /// AWS_ENDPOINT), gs://, az://, https://; credentials from the environment.
    #[arg(long, value_name = "URL", conflicts_with = "no_cache")]
    cache_url: Option<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Run a graph: only what the outputs need, from the cache where possible.
    Run {
        graph: PathBuf,
        #[command(flatten)]
        overrides: Overrides,
        /// Output folder (default: out/ beside the graph).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        #[command(flatten)]
        cache: CacheArgs,
    },
    /// Validate a graph and report every problem with file, line and column.
    Check {
        graph: PathBuf,
        #[command(flatten)]
        overrides: Overrides,
    },
    /// Say for each node whether it would run or come from the cache, and why.
    Explain {
        graph: PathBuf,
        #[command(flatten)]
        overrides: Overrides,
        #[command(flatten)]
        cache: CacheArgs,
    },
    /// The catalogue of node kinds: ports, parameters, defaults, docs.
    Nodes {
        kind: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// The graph in Graphviz dot format.
    Dot {
        graph: PathBuf,
        #[command(flatten)]
        overrides: Overrides,
    },
    /// Run the cartesian product of parameter values and node kinds; write sweep.csv.
    Sweep {
        /// The graph (not with --merge).
        #[arg(required_unless_present = "merge")]
        graph: Option<PathBuf>,
        /// Run only the I-th (from 1) of N disjoint slices of the variants; the last shard to
        /// finish in a shared --out writes the tables.
        #[arg(long, value_name = "I/N", conflicts_with = "merge")]
        shard: Option<String>,
        /// Write the tables of the shards in these output folders (into the first), instead of running.
        #[arg(long, value_name = "DIR", num_args = 1.., conflicts_with_all = ["graph", "out"])]
        merge: Vec<PathBuf>,
        /// NODE.PARAM=V1,V2,...
        #[arg(long = "vary", value_name = "NODE.PARAM=V1,V2,...")]
        vary: Vec<String>,
        /// NODE=KIND1,KIND2,...
        #[arg(long = "swap-each", value_name = "NODE=KIND1,KIND2,...")]
        swap_each: Vec<String>,
        /// A data set as an axis: NODE.PARAM=FILE (one value per line) or FILE (a CSV whose
        /// header names a NODE.PARAM per column; one variant per row)
        #[arg(long = "dataset", value_name = "[NODE.PARAM=]FILE")]
        dataset: Vec<String>,
        #[command(flatten)]
        overrides: Overrides,
        /// Only these columns, in this order, in sweep.csv and sweep.md (default: every field in the CSV; status, time, cached nodes and the results that differ in the Markdown)
        #[arg(long, value_delimiter = ',', value_name = "COLUMN,...")]
        columns: Option<Vec<String>>,
        #[arg(long, value_name = "DIR", required_unless_present = "merge")]
        out: Option<PathBuf>,
        #[command(flatten)]
        cache: CacheArgs,
    },
    /// Inspect or trim the cache.
    Cache {
        #[command(subcommand)]
        action: CacheAction,
        /// Cache folder (default: the one `run` uses for --graph, else ./.bssrdf-cache).
        #[arg(long, value_name = "DIR", global = true)]
        cache_dir: Option<PathBuf>,
        /// The graph whose cache to use: the `.bssrdf-cache/` beside it, as `run` does.
        #[arg(long, value_name = "GRAPH", global = true)]
        graph: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum CacheAction {
    /// Number of entries and total size.
    Stats,
    /// Remove least recently used entries until the cache is at most --max-size.
    Gc {
        /// The most the cache may keep: a number and a unit, case-insensitive: kB, MB, GB, TB
        /// are powers of 1000; KiB, MiB, GiB, TiB and K, M, G, T alone powers of 1024 (1G =
        /// 1 GiB); B is bytes. A number without a unit is bytes and must be 0 (empty the
        /// cache) or at least 1048576 (1 MiB): `--max-size 500` is refused, not taken as 500
        /// bytes; write 500B for that.
        #[arg(long, value_name = "SIZE")]
        max_size: String,
        /// Say what would be removed (entries and bytes) and remove nothing.
        #[arg(long)]
        dry_run: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // -v and -vv raise the level of the project's crates only (the engine, whose target is
    // `bssrdf` as is the binary's, the node kinds and their API), not of the libraries
    // below them; RUST_LOG, when set, says everything itself. What a `command` node's program
    // prints (target `command`) is shown at every level, as a build tool shows its steps'.
    let level = match cli.verbose {
        0 => "warn",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(format!(
            "warn,command=info,bssrdf={level},bssrdf_nodes={level},bssrdf_api={level}"
        ))
    });
    // Colour only for a person at a terminal: a log redirected to a file or read by another
    // program gets no escape codes (warnings and errors are printed plain either way).
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .init();
    match run(cli.command) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn session() -> Session {
    let mut registry = bssrdf_api::Registry::new();
    bssrdf_nodes::register_all(&mut registry);
    Session::new(registry)
}

fn config(cache: &CacheArgs, out: Option<PathBuf>) -> RunConfig {
    RunConfig {
        cache_dir: cache.cache_dir.clone(),
        no_cache: cache.no_cache,
        out_dir: out,
        progress: std::io::stderr().is_terminal(),
        cache_url: cache.cache_url.clone(),
    }
}

fn run(command: Command) -> Result<ExitCode> {
    let session = session();
    match command {
        Command::Run { graph, overrides, out, cache } => {
            let request = session.request(&graph, &overrides.sets, &overrides.swaps);
            let config = config(&cache, out);
            let out_dir = session.out_dir(&request, &config);
            let output = session.run(&request, &config).map_err(|e| {
                if let SessionError::Run(failed) = &e {
                    print_warnings(&failed.report);
                    eprintln!("{}; what did not depend on it is in {}", summary(&failed.report), out_dir.display());
                }
                report(e)
            })?;
            print_warnings(&output.report);
            eprintln!("{}; outputs in {}", summary(&output.report), out_dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Check { graph, overrides } => {
            let request = session.request(&graph, &overrides.sets, &overrides.swaps);
            let plan = session.plan(&request).map_err(report)?;
            say(format_args!("{}: ok, {} nodes\n", graph.display(), plan.nodes.len()))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Explain { graph, overrides, cache } => {
            let request = session.request(&graph, &overrides.sets, &overrides.swaps);
            let config = config(&cache, None);
            let plan = session.plan(&request).map_err(report)?;
            let store = session.open_store(&request, &config).map_err(report)?;
            say(format_args!("{}\n", bssrdf::explain::format(&bssrdf::explain::explain(&plan, store.as_ref()))))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Nodes { kind, json } => {
            let text = bssrdf::catalog::catalogue(&session.registry, kind.as_deref(), json).ok_or_else(|| {
                anyhow!("unknown node kind `{}`; `bssrdf nodes` lists them", kind.unwrap_or_default())
            })?;
            say(format_args!("{text}\n"))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Dot { graph, overrides } => {
            let request = session.request(&graph, &overrides.sets, &overrides.swaps);
            let plan = session.plan(&request).map_err(report)?;
            say(format_args!("{}", bssrdf::dot::to_dot(&plan)))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Sweep { graph, shard, merge, vary, swap_each, dataset, overrides, columns, out, cache } => {
            if !merge.is_empty() {
                let merged = bssrdf::sweep::merge(&merge).map_err(report)?;
                let out = &merge[0];
                let plotted = write_sweep_plots(out, &merged.rows)?;
                let figures: &[&str] = if plotted { &["sweep.png", "sweep-log.png"] } else { &[] };
                bssrdf::sweep::write_html(out, &merged.axes, &merged.rows, merged.columns.as_deref(), figures)
                    .map_err(report)?;
                eprintln!("{} variants merged; tables in {}", merged.rows.len(), out.join("sweep.csv").display());
                return Ok(ExitCode::SUCCESS);
            }
            let (graph, out) = (graph.expect("clap requires it"), out.expect("clap requires it"));
            let shard = shard.map(|s| Shard::parse(&s)).transpose().map_err(|e| anyhow!("--shard {e}"))?;
            let mut axes = Vec::new();
            for v in &vary {
                axes.push(Axis::vary(v).map_err(|e| anyhow!("--vary {e}"))?);
            }
            for s in &swap_each {
                axes.push(Axis::swap_each(s).map_err(|e| anyhow!("--swap-each {e}"))?);
            }
            for d in &dataset {
                axes.push(Axis::dataset(d).map_err(|e| anyhow!("--dataset {e}"))?);
            }
            let request = session.request(&graph, &overrides.sets, &overrides.swaps);
            let swept =
                bssrdf::sweep::sweep(&session, &request, &axes, &config(&cache, None), &out, columns.as_deref(), shard)
                    .map_err(report)?;
            let rows = swept.rows;
            if !swept.merged {
                let shard = shard.expect("only a shard leaves the tables to others");
                eprintln!(
                    "shard {}/{}: {} variants in {}; the last shard to finish writes the tables (or: bssrdf sweep \
                     --merge {})",
                    shard.index,
                    shard.count,
                    rows.len(),
                    out.display(),
                    out.display()
                );
                return Ok(ExitCode::SUCCESS);
            }
            let plotted = write_sweep_plots(&out, &rows)?;
            let figures: &[&str] = if plotted { &["sweep.png", "sweep-log.png"] } else { &[] };
            bssrdf::sweep::write_html(&out, &axes, &rows, columns.as_deref(), figures).map_err(report)?;
            for r in &rows {
                for w in &r.warnings {
                    eprintln!("warning: {w} (variant {})", r.variant);
                }
            }
            let failed: Vec<_> =
                rows.iter().filter(|r| r.fields.get("status").is_some_and(|s| s == "failed")).collect();
            for r in &failed {
                eprintln!(
                    "warning: variant {} failed: {}",
                    r.variant,
                    r.fields.get("error").cloned().unwrap_or_default()
                );
            }
            eprintln!(
                "{} variants ({} failed); tables in {}, sweep.md and sweep.html{}",
                rows.len(),
                failed.len(),
                out.join("sweep.csv").display(),
                if plotted { "; the profiles in sweep.png and sweep-log.png" } else { "" }
            );
            // Some variants failing is a result; none succeeding is a failed sweep.
            if !rows.is_empty() && failed.len() == rows.len() {
                return Err(anyhow!("every variant of the sweep failed; the first: {}", failed[0].variant));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Cache { action, cache_dir, graph } => {
            let cache_dir = match (cache_dir, graph) {
                (Some(dir), _) => dir,
                (None, Some(graph)) => session.cache_dir(&session.request(&graph, &[], &[]), &RunConfig::default()),
                (None, None) => PathBuf::from(".bssrdf-cache"),
            };
            // Inspecting a cache never makes one: a missing folder is most often the wrong one.
            if !cache_dir.is_dir() {
                return Err(anyhow!(
                    "there is no cache folder {}: `run` keeps its cache beside the graph file (for the README's \
                     example, graphs/.bssrdf-cache); name it with --graph GRAPH or --cache-dir DIR",
                    cache_dir.display()
                ));
            }
            let store = Store::open(&cache_dir)
                .with_context(|| format!("cannot open the cache folder {}", cache_dir.display()))?;
            match action {
                CacheAction::Stats => {
                    let s = store.stats();
                    say(format_args!(
                        "{}: {} entries and {} fingerprint or leftover files, {}\n",
                        cache_dir.display(),
                        s.entries,
                        s.other_files,
                        human(s.bytes)
                    ))?;
                }
                CacheAction::Gc { max_size, dry_run } => {
                    let max = parse_size(&max_size).map_err(|e| anyhow!("--max-size {e}"))?;
                    if dry_run {
                        let (would, s) = (store.gc_dry_run(max), store.stats());
                        say(format_args!(
                            "would remove {} entries and {} fingerprint or leftover files ({}); {} entries, {} \
                             would be left; nothing removed (--dry-run)\n",
                            would.entries,
                            would.other_files,
                            human(would.bytes),
                            s.entries.saturating_sub(would.entries),
                            human(s.bytes.saturating_sub(would.bytes))
                        ))?;
                        return Ok(ExitCode::SUCCESS);
                    }
                    let removed = store.gc(max);
                    let s = store.stats();
                    say(format_args!(
                        "removed {} entries ({}); {} entries, {} left\n",
                        removed.entries,
                        human(removed.bytes),
                        s.entries,
                        human(s.bytes)
                    ))?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The warnings of a run on stderr, whatever the log level: each node's as
/// `warning: [NODE] MESSAGE` (ran or cached alike), then the cache's own.
fn print_warnings(r: &bssrdf::execute::RunReport) {
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    for w in &r.cache_warnings {
        eprintln!("warning: {w}");
    }
}

/// Write to standard output. A reader that has gone away (`bssrdf nodes | head`) ends the
/// command quietly instead of panicking as `println!` does.
fn say(text: std::fmt::Arguments) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_fmt(text).and_then(|()| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
        Err(e) => Err(anyhow!("cannot write to standard output: {e}")),
    }
}

/// "12 nodes: 3 ran, 9 cached, 0.41 s", with the failed and skipped counts when there are any.
fn summary(r: &bssrdf::execute::RunReport) -> String {
    let count = |s: Status| r.ids_with(s).len();
    let mut parts = vec![format!("{} ran", count(Status::Ran)), format!("{} cached", count(Status::Cached))];
    for (status, word) in [(Status::Failed, "failed"), (Status::Skipped, "skipped (an input failed)")] {
        if count(status) > 0 {
            parts.push(format!("{} {word}", count(status)));
        }
    }
    format!("{} nodes: {}, {:.3} s", r.nodes.len(), parts.join(", "), r.seconds)
}

fn report(e: SessionError) -> anyhow::Error {
    anyhow!("{e}")
}

fn human(bytes: u64) -> String {
    let b = bytes as f64;
    match bytes {
        0..1024 => format!("{bytes} B"),
        1024..1_048_576 => format!("{:.1} KiB", b / 1024.0),
        1_048_576..1_073_741_824 => format!("{:.1} MiB", b / 1_048_576.0),
        _ => format!("{:.2} GiB", b / 1_073_741_824.0),
    }
}

/// `sweep.png` and `sweep-log.png` in `out`: the profiles of the variants that saved a
/// `profile.json`, overlaid; false, and nothing written, when none did.
fn write_sweep_plots(out: &std::path::Path, rows: &[bssrdf::sweep::SweepRow]) -> anyhow::Result<bool> {
    let profiles: Vec<(String, serde_json::Value)> = rows
        .iter()
        .filter_map(|r| {
            let bytes = std::fs::read(out.join(&r.variant).join("profile.json")).ok()?;
            Some((r.variant.clone(), serde_json::from_slice(&bytes).ok()?))
        })
        .collect();
    for (log, name) in [(false, "sweep.png"), (true, "sweep-log.png")] {
        let Some(plot) = bssrdf_nodes::plot::sweep_plot(&profiles, log) else { return Ok(false) };
        let (png, _) = bssrdf_nodes::plot::render_png(&plot, bssrdf_nodes::plot::WIDTH, bssrdf_nodes::plot::HEIGHT)
            .map_err(|e| anyhow!("cannot draw {name}: {e}"))?;
        let path = out.join(name);
        std::fs::write(&path, png).map_err(|e| anyhow!("cannot write {}: {e}", path.display()))?;
    }
    Ok(true)
}
