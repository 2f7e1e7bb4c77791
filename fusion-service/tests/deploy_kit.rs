//! The deploy kit's scripts, as far as this machine can run them: `package.sh` packs a release
//! archive (here from this build's fusion-service), whose own `install.sh` installs the binary,
//! the configuration and the unit under a scratch root, keeps an edited configuration on
//! upgrade, and leaves a configuration that loads; `cross-build.sh --check` reports a missing
//! Rust target or linker with the command that fixes it. (The Raspberry Pi targets cannot be
//! fetched here, so the cross build itself is not run.)

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use cirrus_fusion::config::{Config, Overrides};

fn deploy(file: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(file)
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn a_release_archive_installs_under_a_root_and_keeps_the_configuration() {
    let dir = std::env::temp_dir().join(format!("cirrus-deploy-kit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bins = dir.join("bins");
    std::fs::create_dir_all(&bins).unwrap();
    std::fs::copy(
        env!("CARGO_BIN_EXE_fusion-service"),
        bins.join("fusion-service"),
    )
    .unwrap();
    // Stripped first (as a release build would be small): the archive, its unpacked copy and
    // the installed one are three more copies on the test machine's disk.
    let _ = Command::new("strip")
        .arg(bins.join("fusion-service"))
        .status();

    run(Command::new("bash")
        .arg(deploy("package.sh"))
        .args(["test-triple"])
        .arg(&bins)
        .arg(dir.join("dist"))
        .arg("9.9.9"));
    let archive = dir.join("dist/cirrus-9.9.9-test-triple.tar.gz");
    assert!(archive.exists());
    run(Command::new("tar")
        .arg("-C")
        .arg(&dir)
        .arg("-xzf")
        .arg(&archive));
    let unpacked = dir.join("cirrus-9.9.9-test-triple");
    for f in [
        "bin/fusion-service",
        "deploy/install.sh",
        "deploy/make-certs.sh",
        "deploy/make-acl.sh",
        "deploy/fusion-service.toml",
        "deploy/cirrus-fusion-service.service",
        "deploy/zenohd.json5",
        "LICENSE-MIT",
        "LICENSE-APACHE",
        "README.md",
    ] {
        assert!(unpacked.join(f).exists(), "the archive lacks {f}");
    }
    assert!(!unpacked.join("bin/edge-node").exists(), "not in BIN_DIR");
    run(Command::new("sha256sum")
        .args(["--quiet", "-c", "SHA256SUMS"])
        .current_dir(&unpacked));

    // The archive's install.sh takes the archive's binary.
    let root = dir.join("root");
    let install = |root: &Path| {
        run(Command::new("bash")
            .arg(unpacked.join("deploy/install.sh"))
            .arg("--root")
            .arg(root)
            .arg("fusion-service"))
    };
    install(&root);
    let bin = root.join("usr/local/bin/fusion-service");
    assert_eq!(mode(&bin), 0o755);
    let help = run(Command::new(&bin).arg("--help"));
    assert!(String::from_utf8_lossy(&help.stdout).contains("demo"));
    let config = root.join("etc/cirrus/fusion-service.toml");
    assert_eq!(mode(&config), 0o640, "it may hold the MQTT password");
    assert!(root
        .join("etc/systemd/system/cirrus-fusion-service.service")
        .exists());
    let loaded = Config::load(Some(&config), &Overrides::default()).unwrap();
    assert_eq!(loaded.core.site.as_str(), "home");

    // An upgrade keeps the edited configuration.
    let edited = std::fs::read_to_string(&config)
        .unwrap()
        .replace("site = \"home\"", "site = \"cottage\"");
    std::fs::write(&config, &edited).unwrap();
    let again = install(&root);
    assert!(String::from_utf8_lossy(&again.stdout).contains("kept"));
    assert_eq!(std::fs::read_to_string(&config).unwrap(), edited);

    // Mistakes are named and exit 64.
    let bad = Command::new("bash")
        .arg(deploy("install.sh"))
        .args(["--root", "/nonexistent", "router"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown daemon 'router'"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cross_build_check_names_what_is_missing() {
    let check = |target: &str| {
        Command::new("bash")
            .arg(deploy("cross-build.sh"))
            .args(["--check", target])
            .output()
            .unwrap()
    };
    let host = check("host");
    assert!(host.status.success(), "{host:?}");
    assert!(String::from_utf8_lossy(&host.stdout).contains("host: ready"));

    let bogus = check("bogus");
    assert_eq!(bogus.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&bogus.stderr).contains("unknown target 'bogus'"));

    // The 64-bit Pi: ready where its tool chain is installed, else each missing piece is named
    // with the command that installs it.
    let pi = check("pi64");
    let said = String::from_utf8_lossy(&pi.stderr);
    if pi.status.success() {
        assert!(String::from_utf8_lossy(&pi.stdout).contains("pi64: ready"));
    } else {
        assert_eq!(pi.status.code(), Some(69), "{said}");
        assert!(
            said.contains("rustup target add aarch64-unknown-linux-gnu")
                || said.contains("apt-get install gcc-aarch64-linux-gnu"),
            "{said}"
        );
    }
}
