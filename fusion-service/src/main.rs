//! `fusion-service`: the mesh's knowledge — network map, tracks, presence, state queries.
//!
//! Commands: `run` is the service on zenoh (the site's node samples in; map, tracks, presence
//! and state queries out) until SIGTERM or SIGINT; `eval` runs a capture through the edge
//! filters and the fusion core as fast as it can and writes what the service would publish as
//! JSON Lines.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cirrus_edge::daemon::process::{self, EXIT_CONFIG};
use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::eval::Evaluator;
use cirrus_protocol::capture::{CaptureReader, Line};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "fusion-service",
    version,
    about = "Cirrus fusion service: network map, person tracking, presence, state queries"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the service: read the site's nodes from zenoh, publish the network map, tracks and
    /// presence, answer state queries, until SIGTERM or SIGINT.
    Run(RunArgs),
    /// Run the edge filters and the fusion core over a capture, deterministically; write the
    /// map, tracks and presence changes as JSON Lines.
    Eval {
        /// Capture file (uwb-capture v1, JSON Lines).
        capture: PathBuf,
        /// Configuration (TOML); see deploy/fusion-service.toml.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output file (JSON Lines).
        #[arg(long)]
        out: PathBuf,
        /// Tracker: default or thesis (overrides the configuration's `mode`).
        #[arg(long)]
        mode: Option<String>,
        /// Stop at the first bad line instead of skipping it.
        #[arg(long)]
        strict: bool,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    /// Configuration file (TOML); see deploy/fusion-service.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Site name.
    #[arg(long)]
    site: Option<String>,
    /// Tracker: default or thesis.
    #[arg(long)]
    mode: Option<String>,
    /// zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// zenoh endpoint to connect to (repeatable), e.g. an edge node's tcp/192.168.1.21:7447.
    #[arg(long)]
    connect: Vec<String>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => run(args),
        Command::Eval {
            capture,
            config,
            out,
            mode,
            strict,
        } => {
            let flags = Overrides {
                mode,
                ..Overrides::default()
            };
            match load(config.as_deref(), &flags, &capture) {
                Ok(c) => exit(eval(&capture, &c, &out, strict)),
                Err(e) => {
                    eprintln!("fusion-service: {e:#}");
                    ExitCode::from(EXIT_CONFIG)
                }
            }
        }
    }
}

fn run(args: RunArgs) -> ExitCode {
    let flags = Overrides {
        site: args.site,
        mode: args.mode,
        listen: args.listen,
        connect: args.connect,
    };
    process::run(
        "fusion-service",
        Config::load(args.config.as_deref(), &flags),
        |c| c.log.clone(),
        cirrus_fusion::daemon::run,
    )
}

/// The configuration; without a file, the site is the capture's.
fn load(file: Option<&Path>, flags: &Overrides, capture: &Path) -> Result<Config> {
    let mut flags = flags.clone();
    if file.is_none() {
        flags.site = Some(capture_site(capture)?);
    }
    Ok(Config::load(file, &flags)?)
}

fn capture_site(path: &Path) -> Result<String> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut first = String::new();
    BufReader::new(file)
        .read_line(&mut first)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut reader = CaptureReader::new();
    reader
        .read_line(first.trim_end())
        .with_context(|| format!("{}: line 1", path.display()))?;
    Ok(reader
        .header()
        .with_context(|| format!("{}: no header on line 1", path.display()))?
        .site
        .to_string())
}

fn exit(result: Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fusion-service: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn eval(path: &Path, config: &Config, out_path: &Path, strict: bool) -> Result<()> {
    let started = Instant::now();
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut lines = BufReader::with_capacity(1 << 20, file);
    let out_file =
        File::create(out_path).with_context(|| format!("cannot create {}", out_path.display()))?;
    let mut out = BufWriter::new(out_file);
    let mut reader = CaptureReader::new();
    let mut evaluator: Option<Evaluator> = None;
    let mut events = Vec::new();
    let (mut records, mut written, mut bad) = (0u64, 0u64, 0u64);
    let mut buf = String::new();
    let mut write = |events: &mut Vec<_>, out: &mut BufWriter<File>| -> Result<()> {
        for e in events.drain(..) {
            let e: &cirrus_fusion::eval::EvalEvent = &e;
            serde_json::to_writer(&mut *out, &e.to_json())?;
            out.write_all(b"\n")?;
            written += 1;
        }
        Ok(())
    };
    loop {
        buf.clear();
        if lines
            .read_line(&mut buf)
            .with_context(|| format!("cannot read {}", path.display()))?
            == 0
        {
            break;
        }
        match reader.read_line(buf.trim_end_matches('\n')) {
            Ok(Line::Header) => {
                let h = reader.header().context("header just read")?;
                if h.site != config.core.site {
                    eprintln!(
                        "fusion-service: warning: the capture's site is {}, the configuration's {}",
                        h.site, config.core.site
                    );
                }
                evaluator = Some(Evaluator::new(config, h).with_context(|| {
                    format!(
                        "filter parameters do not suit the radio of {}",
                        path.display()
                    )
                })?);
            }
            Ok(Line::Record(r)) => {
                let ev = evaluator.as_mut().context("capture has no header")?;
                ev.update(&r, &mut events);
                records += 1;
                write(&mut events, &mut out)?;
            }
            Ok(Line::Blank | Line::Unknown { .. }) => {}
            Err(e) if strict || e.is_fatal() => bail!("{}: {e}", path.display()),
            Err(e) => {
                bad += 1;
                eprintln!("fusion-service: {}: skipped {e}", path.display());
            }
        }
    }
    let Some(mut ev) = evaluator else {
        bail!("{}: no header", path.display());
    };
    ev.finish(&mut events);
    write(&mut events, &mut out)?;
    out.flush()?;
    let c = ev.core().counts();
    eprintln!(
        "fusion-service: {records} records ({bad} bad lines skipped), {} target paths tracked \
         ({} before a map, {} late, {} invalid), {} ranges, {written} lines written in {:.2} s",
        c.target_paths,
        c.unlocated,
        c.late,
        c.invalid,
        c.ranges,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
