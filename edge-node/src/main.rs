//! `edge-node`: the process beside each UWB radio.
//!
//! Commands: `run` is the daemon (serial, replayed or simulated radio → zenoh); `filter` runs
//! the CIR target-path filter over a capture file as fast as it can; `sim` runs a simulated
//! scene and writes its capture and ground truth.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use cirrus_edge::bank::Receivers;
use cirrus_edge::cir_filter::{Cir, Outcome, Params, Radio};
// Bad configuration, parameters or scenes exit 64 before anything is opened.
use cirrus_edge::daemon::process::{self, EXIT_CONFIG};
use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_protocol::capture::{CaptureReader, CaptureWriter, Line, Record};
use cirrus_protocol::DeviceId;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "edge-node",
    version,
    about = "Cirrus edge node: the process beside each UWB radio"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one CIR filter per channel over a capture; print each target path as a JSON line.
    Filter {
        /// Capture file (uwb-capture v1, JSON Lines).
        capture: PathBuf,
        /// Filter parameters (TOML); every key optional, defaults are thesis P5 Table 1.
        #[arg(long)]
        params: Option<PathBuf>,
        /// Stop at the first bad line instead of skipping it.
        #[arg(long)]
        strict: bool,
    },
    /// Run the node: read the radio, filter, publish on zenoh, until SIGTERM or SIGINT.
    Run(Box<RunArgs>),
    /// Simulate a scene: write what its radios would report, and the ground truth.
    Sim {
        /// Scene file (TOML); see edge-node/scenes/.
        scene: PathBuf,
        /// Simulated seconds.
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Capture to write (uwb-capture v1).
        #[arg(long)]
        capture: PathBuf,
        /// Ground truth to write (JSON Lines).
        #[arg(long)]
        truth: PathBuf,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    /// Configuration file (TOML); see deploy/edge-node.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Site name.
    #[arg(long)]
    site: Option<String>,
    /// This node's device id.
    #[arg(long)]
    device: Option<u16>,
    /// Radio source: serial, replay or sim.
    #[arg(long)]
    source: Option<String>,
    /// Serial port of the radio.
    #[arg(long)]
    port: Option<String>,
    /// Capture to replay.
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Replay speed: a factor, or `max`.
    #[arg(long)]
    speed: Option<String>,
    /// Scene of the simulated radio.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// zenoh endpoint to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// With a replay or sim source: publish for every device of the capture or scene.
    #[arg(long)]
    all_devices: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => run(*args),
        Command::Sim {
            scene,
            duration,
            capture,
            truth,
        } => match load_scene(&scene) {
            Ok(scene) => exit(sim(scene, duration, &capture, &truth)),
            Err(e) => config_error(&e),
        },
        Command::Filter {
            capture,
            params,
            strict,
        } => match load_params(params.as_deref()) {
            Ok(params) => exit(filter(&capture, params, strict)),
            Err(e) => config_error(&e),
        },
    }
}

/// A configuration, parameter or scene error: say so, exit 64.
fn config_error(e: &anyhow::Error) -> ExitCode {
    eprintln!("edge-node: {e:#}");
    ExitCode::from(EXIT_CONFIG)
}

/// The exit status of a command that ran.
fn exit(result: Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("edge-node: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn load_params(path: Option<&Path>) -> Result<Params> {
    let Some(path) = path else {
        return Ok(Params::default());
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Params::from_toml_str(&text)
        .with_context(|| format!("bad filter parameters in {}", path.display()))
}

#[derive(serde::Serialize)]
struct TpLine {
    t: f64,
    rx: DeviceId,
    tx: DeviceId,
    tp_ns: f64,
}

fn filter(path: &Path, params: Params, strict: bool) -> Result<()> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let started = Instant::now();
    let mut lines = BufReader::with_capacity(1 << 20, file);
    let mut reader = CaptureReader::new();
    // Built when the header has told the radio's settings.
    let mut receivers: Option<Receivers> = None;
    let mut out = BufWriter::new(std::io::stdout().lock());
    let (mut bad_lines, mut unknown) = (0u64, 0u64);
    let mut filtering = Duration::ZERO;
    let mut buf = String::new();
    loop {
        buf.clear();
        if lines
            .read_line(&mut buf)
            .with_context(|| format!("cannot read {}", path.display()))?
            == 0
        {
            break;
        }
        let line = buf.strip_suffix('\n').unwrap_or(&buf);
        match reader.read_line(line) {
            Ok(Line::Header) => {
                let h = reader.header().context("header just read")?;
                let radio = Radio {
                    sample_period_ns: h.sample_period_ns,
                    preamble_symbols: h.preamble_symbols,
                };
                receivers = Some(Receivers::new(params.clone(), radio).with_context(|| {
                    format!(
                        "filter parameters do not suit the radio of {}",
                        path.display()
                    )
                })?);
            }
            Ok(Line::Record(Record::Cir(c))) => {
                let receivers = receivers.as_mut().context("capture has no header")?;
                let cir = Cir::from(&c);
                let t0 = Instant::now();
                let outcome = receivers.update(c.rx, c.tx, &cir);
                filtering += t0.elapsed();
                if let Outcome::Target(d) = outcome {
                    serde_json::to_writer(
                        &mut out,
                        &TpLine {
                            t: c.t,
                            rx: c.rx,
                            tx: c.tx,
                            tp_ns: d.delay_ns,
                        },
                    )?;
                    out.write_all(b"\n")?;
                }
            }
            Ok(Line::Record(_) | Line::Blank) => {}
            Ok(Line::Unknown { type_name }) => {
                unknown += 1;
                if unknown == 1 {
                    eprintln!(
                        "edge-node: {}: line {}: skipping records of unknown type {type_name:?}",
                        path.display(),
                        reader.lines_read()
                    );
                }
            }
            Err(e) if strict || e.is_fatal() => bail!("{}: {e}", path.display()),
            Err(e) => {
                bad_lines += 1;
                eprintln!("edge-node: {}: skipped {e}", path.display());
            }
        }
    }
    out.flush()?;
    let total = receivers.as_ref().map(Receivers::total).unwrap_or_default();
    let channels = receivers.as_ref().map_or(0, Receivers::channels);
    let secs = filtering.as_secs_f64();
    eprintln!(
        "edge-node filter: {} CIRs on {channels} channels; rejected: rxpacc {}, pre-first-path {}, amplitude {}, out-of-window {}; \
         {} target paths; {bad_lines} bad lines, {unknown} unknown records skipped; \
         filter {:.0} CIRs/s ({:.3} s), total {:.3} s",
        total.cirs,
        total.rejected_rxpacc,
        total.rejected_pre_first_path,
        total.rejected_amplitude,
        total.rejected_out_of_window,
        total.detections,
        if secs > 0.0 { total.cirs as f64 / secs } else { 0.0 },
        secs,
        started.elapsed().as_secs_f64(),
    );
    Ok(())
}

/// Ground-truth lines, members in the documented order.
#[derive(serde::Serialize)]
struct TruthDevices {
    r#type: &'static str,
    positions: BTreeMap<String, [f64; 3]>,
}

#[derive(serde::Serialize)]
struct TruthPerson<'a> {
    r#type: &'static str,
    t: f64,
    id: &'a str,
    x: f64,
    y: f64,
    moving: bool,
}

#[derive(serde::Serialize)]
struct TruthTag {
    r#type: &'static str,
    t: f64,
    id: String,
    x: f64,
    y: f64,
    heading: f64,
    z: f64,
}

fn load_scene(path: &Path) -> Result<Scene> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Scene::from_toml_str(&text).with_context(|| format!("bad scene in {}", path.display()))
}

fn sim(scene: Scene, duration: f64, capture: &Path, truth: &Path) -> Result<()> {
    if !(duration.is_finite() && duration > 0.0) {
        bail!("--duration must be a positive number of seconds");
    }
    let started = Instant::now();
    let header = scene.capture_header().context("scene")?;
    let positions: BTreeMap<String, [f64; 3]> = scene
        .devices
        .iter()
        .map(|d| (d.id.to_string(), d.pos))
        .collect();
    let mut simulator = Simulator::new(scene).context("scene")?;
    let open = |p: &Path| -> Result<BufWriter<File>> {
        Ok(BufWriter::with_capacity(
            1 << 20,
            File::create(p).with_context(|| format!("cannot create {}", p.display()))?,
        ))
    };
    let (mut cap, mut tru) = (open(capture)?, open(truth)?);
    let (mut writer, line) =
        CaptureWriter::new(&header).map_err(|e| anyhow::anyhow!("capture header: {e}"))?;
    writeln!(cap, "{line}")?;
    serde_json::to_writer(
        &mut tru,
        &TruthDevices {
            r#type: "devices",
            positions,
        },
    )?;
    tru.write_all(b"\n")?;
    let mut failure: Option<anyhow::Error> = None;
    let mut write = |e: Event| {
        if failure.is_some() {
            return;
        }
        let r: Result<()> = (|| {
            match e {
                Event::Person(p) => {
                    let line = TruthPerson {
                        r#type: "person",
                        t: p.t,
                        id: &p.id,
                        x: p.x,
                        y: p.y,
                        moving: p.moving,
                    };
                    serde_json::to_writer(&mut tru, &line)?;
                    tru.write_all(b"\n")?;
                }
                Event::Tag(p) => {
                    let line = TruthTag {
                        r#type: "tag",
                        t: p.t,
                        id: p.id.to_string(),
                        x: p.x,
                        y: p.y,
                        heading: p.heading,
                        z: p.z,
                    };
                    serde_json::to_writer(&mut tru, &line)?;
                    tru.write_all(b"\n")?;
                }
                radio => {
                    if let Some(record) = radio.into_record() {
                        let line = writer.record(&record).map_err(|e| anyhow::anyhow!("{e}"))?;
                        writeln!(cap, "{line}")?;
                    }
                }
            }
            Ok(())
        })();
        if let Err(e) = r {
            failure = Some(e);
        }
    };
    simulator.run_until(duration, &mut write);
    if let Some(e) = failure {
        return Err(e)
            .with_context(|| format!("writing {} / {}", capture.display(), truth.display()));
    }
    cap.flush()?;
    tru.flush()?;
    let s = simulator.stats();
    let wall = started.elapsed().as_secs_f64();
    eprintln!(
        "edge-node sim: {duration} s simulated in {wall:.2} s ({:.1}× real time); {} frames, {} CIRs, {} ranges; \
         receptions {}: {:.1}% overlapped (ALOHA), lost {} (receiver busy {}), corrupted {}, late first path {}",
        duration / wall,
        s.frames,
        s.cirs,
        s.ranges,
        s.receptions,
        100.0 * s.overlapped as f64 / s.receptions.max(1) as f64,
        s.lost_collision + s.lost_receiver_busy,
        s.lost_receiver_busy,
        s.corrupted,
        s.late_first_path,
    );
    Ok(())
}

fn run(args: RunArgs) -> ExitCode {
    let flags = cirrus_edge::config::Overrides {
        site: args.site,
        device: args.device,
        source: args.source,
        port: args.port,
        capture: args.capture,
        speed: args.speed,
        scene: args.scene,
        listen: args.listen,
        connect: args.connect,
        all_devices: args.all_devices,
    };
    process::run(
        "edge-node",
        cirrus_edge::config::Config::load(args.config.as_deref(), &flags),
        |c| c.log.clone(),
        cirrus_edge::daemon::run,
    )
}
