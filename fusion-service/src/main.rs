//! `fusion-service`: the mesh's knowledge — network map, tracks, presence, state queries.
//!
//! Commands: `run` is the service on zenoh (the site's node samples in; map, tracks, presence
//! and state queries out) until SIGTERM or SIGINT; `eval` runs a capture through the edge
//! filters and the fusion core as fast as it can and writes what the service would publish as
//! JSON Lines; `train-aoa` and `eval-aoa` train and score the angle-of-arrival network.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cirrus_edge::daemon::process::{self, EXIT_CONFIG};
use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::demo::{DemoEvent, DemoOptions};
use cirrus_fusion::eval::Evaluator;
use cirrus_protocol::capture::{CaptureReader, Line};
use clap::{Parser, Subcommand};

mod aoa_cli;
mod range_cli;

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
    /// A simulated home in one process: an edge node per radio, the fusion service, presence
    /// printed as it changes; Ctrl-C stops it.
    Demo {
        /// Scene file (see edge-node/scenes/); default: the built-in two-room home.
        #[arg(long)]
        scene: Option<PathBuf>,
        /// People walking about.
        #[arg(long, default_value_t = 1)]
        people: usize,
        /// Loopback port of the fusion service; default: a free one.
        #[arg(long)]
        port: Option<u16>,
        /// Loopback port of the web map; default: a free one.
        #[arg(long)]
        web_port: Option<u16>,
        /// Publish to this MQTT broker too (host:port), with Home Assistant discovery.
        #[arg(long)]
        mqtt: Option<String>,
        /// Stop after this many seconds (default: at Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Train the angle-of-arrival network (thesis P4) on the tag CIRs of captures, labelled
    /// from ground truth or, without motion capture, from a range + odometry filter.
    TrainAoa {
        /// Capture files (uwb-capture v1).
        #[arg(required = true)]
        captures: Vec<PathBuf>,
        /// Ground truth per capture, in order (`edge-node sim --truth`).
        #[arg(long, conflicts_with = "fused")]
        truth: Vec<PathBuf>,
        /// Label from the tag filter's range + odometry estimates instead (P4 §6.3).
        #[arg(long)]
        fused: bool,
        /// The model to write: weights (safetensors); its metadata goes beside it (.json).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        train: TrainArgs,
    },
    /// Score an angle-of-arrival model on captures with ground truth: MAP errors below 15°
    /// from one and from ten CIRs, calibration; or train and score leaving each capture out.
    EvalAoa {
        /// MODEL then captures; with --leave-one-out, captures only.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Ground truth per capture, in order.
        #[arg(long, required = true)]
        truth: Vec<PathBuf>,
        /// Train on all captures but one and score on that one, for each.
        #[arg(long)]
        leave_one_out: bool,
        #[command(flatten)]
        train: TrainArgs,
    },
    /// Fit the range model (thesis P1/P2: a sparse Gaussian process of the range error over
    /// the range vector in the tag's frame, and an offset per tag–anchor pair) to the ranges
    /// of captures: with the tags' true poses (P1), or without them (P2 §4), estimating each
    /// tag's trajectory with the model from its ranges and its wheel odometry or its IMU.
    CalibrateRange {
        /// Capture files (uwb-capture v1) with surveyed anchors.
        #[arg(required = true)]
        captures: Vec<PathBuf>,
        /// Ground truth per capture, in order (`edge-node sim --truth`); absent: calibrate
        /// without ground truth (the tags need odometry or an IMU).
        #[arg(long)]
        truth: Vec<PathBuf>,
        /// Without ground truth: the trajectory spline's knot spacing, s (thesis P2: 0.05).
        #[arg(long, default_value_t = 0.1)]
        knot: f64,
        /// The model to write (JSON).
        #[arg(long)]
        out: PathBuf,
        /// Pseudo-inputs (thesis: 30–70).
        #[arg(long, default_value_t = 30)]
        pseudo: usize,
        /// Random starts (the best wins).
        #[arg(long, default_value_t = 3)]
        starts: usize,
        /// L-BFGS iterations per start at most.
        #[arg(long, default_value_t = 150)]
        max_iters: u64,
        /// The kernel: p1 (1 − cos, eq. 1.5) or p2 (√(1 − cos), eq. 2.7) over the range vector
        /// in the tag's frame, or p1-anchor (eq. 1.7: the anchor's frame too; needs every
        /// anchor's surveyed attitude in the captures' headers).
        #[arg(long, default_value = "p2")]
        kernel: String,
        /// Ranges used at most (a random subset beyond).
        #[arg(long, default_value_t = 25_000)]
        max_ranges: usize,
        /// Seed of the starts and of the subset.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Height of the tags' antennas above the floor, m (with ground truth, truth files
        /// that give heights place the ranges at them instead).
        #[arg(long, default_value_t = 0.1)]
        tag_height: f64,
        /// Without ground truth, a tag with an IMU: its accelerometer's noise per axis and
        /// sample, m/s².
        #[arg(long, default_value_t = 0.05)]
        acc_std: f64,
        /// … and its gyroscope's, rad/s.
        #[arg(long, default_value_t = 0.005)]
        gyr_std: f64,
        /// A tag with an IMU whose tilt does not change (fixed to a level cart or robot):
        /// read its IMU as level, a small constant tilt then reading as an accelerometer bias that
        /// the calibration estimates. Without it a tag found steady and nearly level is read so
        /// too, and any other IMU is levelled along the starting trajectory, whose errors pass
        /// into the readings (docs/range-model.md).
        #[arg(long)]
        no_level: bool,
        /// Without ground truth, tags with an IMU and no odometry: estimate their antenna's
        /// height with the trajectory (from --tag-height), for a tag raised and lowered as it
        /// is carried. The ranges tell the height only where the anchors are at different
        /// heights.
        #[arg(long)]
        estimate_height: bool,
        /// Without ground truth: rounds of model fit and joint refinement (default 3 for
        /// p1-anchor, 1 for the others).
        #[arg(long)]
        rounds: Option<usize>,
    },
    /// Score a range model on captures with ground truth: the range error's standard
    /// deviation before and after correction, by the model's predicted confidence.
    EvalRange {
        /// The model (calibrate-range --out).
        model: PathBuf,
        /// Capture files.
        #[arg(required = true)]
        captures: Vec<PathBuf>,
        /// Ground truth per capture, in order.
        #[arg(long, required = true)]
        truth: Vec<PathBuf>,
        /// Height of the tags' antennas above the floor, m (with ground truth, truth files
        /// that give heights place the ranges at them instead).
        #[arg(long, default_value_t = 0.1)]
        tag_height: f64,
        /// Tags with an IMU and no odometry: the tag filter estimates their antenna's height
        /// (about --tag-height), as the service does with `[tags] estimate_height`.
        #[arg(long)]
        estimate_height: bool,
    },
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Hidden layer widths, comma-separated (thesis: 800,400,400).
    #[arg(long, default_value = "800,400,400", value_delimiter = ',')]
    hidden: Vec<usize>,
    /// Epochs at most (training stops earlier when the validation loss stops falling).
    #[arg(long, default_value_t = 200)]
    max_epochs: usize,
    /// Seed of the validation split, initial weights, batch order and dropout.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The tag's antenna, recorded in the model's metadata.
    #[arg(long, default_value = "unnamed")]
    antenna: String,
}

impl TrainArgs {
    fn options(self) -> aoa_cli::TrainOptions {
        aoa_cli::TrainOptions {
            hidden: self.hidden,
            max_epochs: self.max_epochs,
            seed: self.seed,
            antenna: self.antenna,
        }
    }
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
        Command::Demo {
            scene,
            people,
            port,
            web_port,
            mqtt,
            duration,
        } => demo(scene, people, [port, web_port], mqtt, duration),
        Command::TrainAoa {
            captures,
            truth,
            fused,
            out,
            train,
        } => {
            let labels = if fused {
                aoa_cli::Labels::Fused
            } else if truth.is_empty() {
                eprintln!("fusion-service: give --truth (one per capture) or --fused");
                return ExitCode::from(EXIT_CONFIG);
            } else {
                aoa_cli::Labels::Truth(truth)
            };
            exit(aoa_cli::train_aoa(
                &captures,
                labels,
                &out,
                &train.options(),
            ))
        }
        Command::EvalAoa {
            inputs,
            truth,
            leave_one_out,
            train,
        } => {
            let r = if leave_one_out {
                aoa_cli::eval_aoa(None, &inputs, truth, Some(&train.options()))
            } else {
                match inputs.split_first() {
                    Some((model, captures)) if !captures.is_empty() => {
                        aoa_cli::eval_aoa(Some(model), captures, truth, None)
                    }
                    _ => Err(anyhow::anyhow!("give MODEL and at least one capture")),
                }
            };
            exit(r)
        }
        Command::CalibrateRange {
            captures,
            truth,
            out,
            pseudo,
            starts,
            max_iters,
            kernel,
            max_ranges,
            seed,
            tag_height,
            knot,
            acc_std,
            gyr_std,
            no_level,
            estimate_height,
            rounds,
        } => {
            let kernel = match kernel.as_str() {
                "p1" => cirrus_fusion::range_model::kernel::KernelKind::P1,
                "p2" => cirrus_fusion::range_model::kernel::KernelKind::P2,
                "p1-anchor" => cirrus_fusion::range_model::kernel::KernelKind::P1Anchor,
                other => {
                    eprintln!("fusion-service: --kernel {other:?}: p1, p2 or p1-anchor");
                    return ExitCode::from(EXIT_CONFIG);
                }
            };
            exit(range_cli::calibrate_range(
                &captures,
                &truth,
                &out,
                &range_cli::CalibrateOptions {
                    pseudo,
                    starts,
                    max_iters,
                    kernel,
                    max_ranges,
                    seed,
                    tag_height_m: tag_height,
                    estimate_height,
                    knot_s: knot,
                    imu: cirrus_fusion::range_model::imu::ImuParams {
                        acc_std,
                        gyr_std,
                        level: cirrus_fusion::range_model::imu::ImuParams::default()
                            .level
                            .filter(|_| !no_level),
                        ..Default::default()
                    },
                    rounds,
                },
            ))
        }
        Command::EvalRange {
            model,
            captures,
            truth,
            tag_height,
            estimate_height,
        } => exit(range_cli::eval_range(
            &model,
            &captures,
            &truth,
            tag_height,
            estimate_height,
        )),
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

fn demo(
    scene: Option<PathBuf>,
    people: usize,
    ports: [Option<u16>; 2],
    mqtt: Option<String>,
    duration: Option<f64>,
) -> ExitCode {
    if let Some(d) = duration {
        if !(d.is_finite() && d > 0.0) {
            eprintln!("fusion-service: --duration must be a positive number of seconds");
            return ExitCode::from(EXIT_CONFIG);
        }
    }
    if people == 0 || people > 8 {
        eprintln!("fusion-service: --people must lie in 1..=8");
        return ExitCode::from(EXIT_CONFIG);
    }
    let mut free = [0u16; 2];
    for (slot, port) in free.iter_mut().zip(ports) {
        *slot = match port {
            Some(p) => p,
            None => match std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()) {
                Ok(a) => a.port(),
                Err(e) => {
                    eprintln!("fusion-service: no free loopback port: {e}");
                    return ExitCode::FAILURE;
                }
            },
        };
    }
    let [port, web_port] = free;
    let options = DemoOptions {
        scene,
        people,
        port,
        web_port,
        mqtt,
    };
    process::run(
        "fusion-service",
        Ok::<_, cirrus_edge::config::ConfigError>(options),
        |_| "warn".to_string(),
        move |options, shutdown| async move {
            let stop = async move {
                match duration {
                    Some(d) => {
                        tokio::select! {
                            () = shutdown => {}
                            () = tokio::time::sleep(std::time::Duration::from_secs_f64(d)) => {}
                        }
                    }
                    None => shutdown.await,
                }
            };
            cirrus_fusion::demo::run(options, stop, print_demo_event).await
        },
    )
}

/// One line per event on stdout, for people watching the demo.
#[allow(clippy::print_stdout)]
fn print_demo_event(e: DemoEvent) {
    let now = cirrus_edge::daemon::sources::unix_now();
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let secs = now as u64 % 86_400;
    let clock = format!("{:02}:{:02}:{:02}", secs / 3600, secs / 60 % 60, secs % 60);
    match e {
        DemoEvent::Started {
            endpoint,
            url,
            nodes,
            site,
        } => {
            println!(
                "{clock} site {site}: {nodes} simulated edge nodes and the fusion service \
                 on {endpoint} (zenoh; query cirrus/{site}/state/**). Ctrl-C stops."
            );
            println!("{clock} live map: {url}");
            println!("{clock} the radios warm up (about 6 s) and locate themselves …");
        }
        DemoEvent::Map(m) => {
            let devices: Vec<String> = m
                .devices
                .iter()
                .map(|d| format!("{} ({:.2}, {:.2})", d.id, d.x, d.y))
                .collect();
            println!("{clock} map: {}", devices.join(", "));
        }
        DemoEvent::NewTrack(t) => {
            println!(
                "{clock} track {} appeared at ({:.1}, {:.1})",
                t.id, t.x, t.y
            );
        }
        DemoEvent::Presence(o) => {
            let people = if o.count == 1 { "person" } else { "people" };
            let state = if o.occupied { "occupied" } else { "vacant" };
            println!("{clock} {}: {state}, {} {people}", o.zone, o.count);
        }
        DemoEvent::Tag(p) => {
            println!(
                "{clock} tag {} at ({:.1}, {:.1}), heading {:.0}°",
                p.tag,
                p.x,
                p.y,
                p.heading_rad.to_degrees()
            );
        }
    }
    let _ = std::io::Write::flush(&mut std::io::stdout());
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
    if !ev.core().params().tags.ids.is_empty() {
        let t = ev.core().tag_counts();
        eprintln!(
            "fusion-service: tags: {} AOA ({} applied by IMU filters), {} range and {} odometry updates, {} inputs dropped",
            t.aoa, t.imu_aoa, t.ranges, t.odometry, t.dropped
        );
    }
    Ok(())
}
