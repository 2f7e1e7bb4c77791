//! `edge-node filter` as a user runs it: a capture file in, JSON lines out, a summary on stderr,
//! and clear failures for bad parameters and bad lines.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use cirrus_protocol::capture::{CaptureDevice, CaptureWriter, CirRecord, Header, Record};
use cirrus_protocol::link::{Complex16, FpIndex};
use cirrus_protocol::{DeviceId, Name};

fn edge_node(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args(args)
        .output()
        .unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-filter-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A pulse of the receive filter's width (σ = 0.75 ns) peaking `at_ns` after the first path.
fn pulse(tau_ns: f64, at_ns: f64, amplitude: f64) -> f64 {
    let t = tau_ns - at_ns;
    amplitude * (-t * t / (2.0 * 0.75 * 0.75)).exp()
}

/// Two channels into device 3; the first-path index moves over its sub-sample grid from CIR to
/// CIR, as it does on real radios. From CIR 100 on, the channel from device 1 carries an echo
/// 12 ns after the first path whose amplitude alternates 0 / 900 — a variance a moving person
/// would cause. The channel from device 2 stays static.
fn capture(path: &Path, bad_line_at: Option<usize>) {
    let header = Header {
        site: Name::new("lab").unwrap(),
        radio: "dw1000".into(),
        sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
        preamble_symbols: 128,
        devices: (1..=3)
            .map(|id| CaptureDevice {
                id: DeviceId(id),
                pos: None,
                attitude: None,
            })
            .collect(),
    };
    let (mut w, mut text) = CaptureWriter::new(&header).unwrap();
    text.push('\n');
    let mut noise = 12345u32;
    for n in 0..200usize {
        for tx in [1u16, 2] {
            let fp = 745.0 + (n % 16) as f64 / 16.0;
            let samples: Vec<Complex16> = (0..48)
                .map(|k| {
                    noise = noise.wrapping_mul(1_103_515_245).wrapping_add(12345);
                    let jitter = f64::from((noise >> 16) % 21) - 10.0;
                    let tau = (740.0 + k as f64 - fp) * cirrus_protocol::DW1000_SAMPLE_PERIOD_NS;
                    let echo = if tx == 1 && n >= 100 && n % 2 == 0 {
                        900.0
                    } else {
                        0.0
                    };
                    let v = 40.0 + pulse(tau, 1.5, 4000.0) + pulse(tau, 12.0, echo) + jitter;
                    #[allow(clippy::cast_possible_truncation)]
                    Complex16::new(v.round() as i16, jitter as i16)
                })
                .collect();
            let t = n as f64 * 0.005 + f64::from(tx) * 0.001;
            let r = Record::Cir(CirRecord {
                t,
                rx: DeviceId(3),
                tx: DeviceId(tx),
                fp_index: FpIndex::from_samples(fp).unwrap(),
                rxpacc: 120,
                first_index: 740,
                samples,
            });
            text.push_str(&w.record(&r).unwrap());
            text.push('\n');
            if bad_line_at == Some(n) && tx == 2 {
                text.push_str("{\"type\":\"cir\",\"t\":\"soon\"}\n");
            }
        }
    }
    std::fs::write(path, text).unwrap();
}

/// A parameter file for one test (`name`): tests run in parallel and must not share files.
fn params(name: &str, warmup: u64) -> PathBuf {
    let p = scratch(&format!("params-{name}.toml"));
    std::fs::write(
        &p,
        format!("# short warm-up for a short capture\nwarmup = {warmup}\n"),
    )
    .unwrap();
    p
}

#[test]
fn prints_each_target_path_as_a_json_line() {
    let cap = scratch("two-channels.jsonl");
    capture(&cap, None);
    let out = edge_node(&[
        "filter",
        cap.to_str().unwrap(),
        "--params",
        params("json-lines", 60).to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() > 50, "{} target paths", lines.len());
    for l in &lines {
        let keys: Vec<&str> = l.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            ["rx", "t", "tp_ns", "tx"],
            "exactly the documented members"
        );
        // Only the channel with the moving echo, and only once it moves.
        assert_eq!((l["rx"].as_u64(), l["tx"].as_u64()), (Some(3), Some(1)));
        assert!(l["t"].as_f64().unwrap() >= 0.5, "{l}");
        // The echo peaks 12 ns after the first path; its leading edge (where its variance first
        // stands out of the noise, about two pulse σ earlier) is what the filter reports.
        let tp = l["tp_ns"].as_f64().unwrap();
        assert!((9.0..=12.5).contains(&tp), "tp_ns {tp}");
    }
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(stderr.contains("400 CIRs on 2 channels"), "{stderr}");
    assert!(
        stderr.contains(&format!("{} target paths", lines.len())),
        "{stderr}"
    );
}

#[test]
fn default_parameters_warm_up_for_1000_cirs() {
    // 200 CIRs per channel never leave the thesis' 1000-CIR warm-up: no output at all.
    let cap = scratch("warm.jsonl");
    capture(&cap, None);
    let out = edge_node(&["filter", cap.to_str().unwrap()]);
    assert!(out.status.success());
    assert!(out.stdout.is_empty());
}

#[test]
fn bad_parameters_name_the_key_and_the_file() {
    let cap = scratch("any.jsonl");
    capture(&cap, None);
    let p = scratch("bad.toml");
    std::fs::write(&p, "beta = 1.3\nn_seg = 40\n").unwrap();
    let out = edge_node(&[
        "filter",
        cap.to_str().unwrap(),
        "--params",
        p.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(64), "EX_USAGE");
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("n_seg") && stderr.contains("bad.toml"),
        "{stderr}"
    );
    // A typo is a bad key, not a silent default.
    std::fs::write(&p, "bta = 1.3\n").unwrap();
    let out = edge_node(&[
        "filter",
        cap.to_str().unwrap(),
        "--params",
        p.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(64));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("bta") && stderr.contains("bad.toml"),
        "{stderr}"
    );
}

#[test]
fn bad_lines_are_skipped_or_stop_the_run() {
    let cap = scratch("bad-line.jsonl");
    capture(&cap, Some(50));
    let ok = edge_node(&[
        "filter",
        cap.to_str().unwrap(),
        "--params",
        params("bad-lines", 60).to_str().unwrap(),
    ]);
    assert!(ok.status.success());
    let stderr = String::from_utf8(ok.stderr).unwrap();
    // Line 1 header, two records per step: the bad line follows step 50's pair → line 104.
    assert!(stderr.contains("line 104, field `t`"), "{stderr}");
    assert!(stderr.contains("1 bad lines"), "{stderr}");
    let strict = edge_node(&["filter", cap.to_str().unwrap(), "--strict"]);
    assert_eq!(strict.status.code(), Some(1));
    assert!(String::from_utf8(strict.stderr)
        .unwrap()
        .contains("line 104"));
}
