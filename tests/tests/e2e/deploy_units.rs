//! The systemd units in `deploy/` are valid: `systemd-analyze verify` accepts each without a
//! warning, with its `ExecStart` binary pointed at an executable that exists here (the units
//! name the installed path, /usr/local/bin). Skipped where systemd-analyze is not installed.

use std::path::{Path, PathBuf};
use std::process::Command;

fn deploy() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

/// `systemd-analyze verify` of `unit` with its binary replaced by `exe`: its complaints.
fn verify(unit: &Path, exe: &Path, dir: &Path) -> Option<String> {
    let text = std::fs::read_to_string(unit).unwrap();
    let patched: String = text
        .lines()
        .map(|l| match l.strip_prefix("ExecStart=") {
            Some(cmd) => {
                let args = cmd.split_once(' ').map_or("", |(_, a)| a);
                format!("ExecStart={} {args}", exe.display())
            }
            None => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = dir.join(unit.file_name().unwrap());
    std::fs::write(&path, patched).unwrap();
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .ok()?;
    let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
    Some(if out.status.success() {
        err
    } else {
        format!("exit {}: {err}", out.status)
    })
}

#[test]
fn the_systemd_units_verify_cleanly() {
    if Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_err()
    {
        eprintln!("systemd-analyze is not installed here: the units are not verified");
        return;
    }
    let dir = std::env::temp_dir().join(format!("cirrus-units-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let exe = std::env::current_exe().unwrap();
    let units: Vec<PathBuf> = std::fs::read_dir(deploy())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "service"))
        .collect();
    assert_eq!(units.len(), 3, "{units:?}");
    for unit in &units {
        let complaints = verify(unit, &exe, &dir).unwrap();
        assert!(complaints.is_empty(), "{}: {complaints}", unit.display());
        // The hardening the deploy kit promises.
        let text = std::fs::read_to_string(unit).unwrap();
        for key in [
            "ProtectSystem=strict",
            "NoNewPrivileges=true",
            "User=cirrus",
        ] {
            assert!(text.contains(key), "{}: no {key}", unit.display());
        }
        // Cirrus' own daemons exit 64 on bad configuration (zenohd does not).
        if !text.contains("zenohd") {
            assert!(
                text.contains("RestartPreventExitStatus=64"),
                "{}: no RestartPreventExitStatus=64",
                unit.display()
            );
        }
    }
    // The check can fail: a bad value is a complaint.
    let bad = dir.join("bad.service");
    let text = std::fs::read_to_string(deploy().join("cirrus-edge-node.service")).unwrap();
    std::fs::write(
        &bad,
        text.replace("ProtectSystem=strict", "ProtectSystem=bogus"),
    )
    .unwrap();
    let out = dir.join("patched");
    std::fs::create_dir_all(&out).unwrap();
    let complaints = verify(&bad, &exe, &out).unwrap_or_default();
    assert!(complaints.contains("bogus"), "{complaints}");
}
