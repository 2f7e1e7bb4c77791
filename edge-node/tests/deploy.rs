//! The example configuration in `deploy/` is valid and says what it claims.

use std::path::PathBuf;

use cirrus_edge::cir_filter::Params;
use cirrus_edge::config::{Config, Overrides, Role, Source};
use cirrus_protocol::DeviceId;

#[test]
fn the_commented_example_configuration_parses() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/edge-node.toml");
    let c = Config::load(Some(&path), &Overrides::default()).unwrap();
    assert_eq!(c.site.as_str(), "home");
    assert_eq!((c.device, c.role), (DeviceId(1), Role::Anchor));
    assert_eq!(
        c.source,
        Source::Serial {
            port: "/dev/ttyACM0".into(),
            baud: 115_200
        }
    );
    // Its [filter] section puts the tracking profile in force.
    assert_eq!(c.filter, Params::tracking());
    assert_eq!(c.zenoh.listen, vec!["tcp/0.0.0.0:7447".to_string()]);
    assert!(!c.zenoh.multicast_scouting);
    assert!(c.record.is_none());
    // Every commented-out key is a real key: uncommenting them all still parses.
    let text = std::fs::read_to_string(&path).unwrap();
    let uncommented: String = text
        .lines()
        .map(|l| match l.strip_prefix("# ") {
            Some(rest) if rest.contains(" = ") || rest.starts_with('[') => rest.to_string(),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let e = Config::from_toml_str(&uncommented, Some(&path), &Overrides::default());
    // The uncommented file names a serial port and a replay capture at once: the source kind
    // decides, so it must still parse.
    let c = e.unwrap();
    assert!(c.record.is_some() && c.zenoh.tls.is_some());
}

#[test]
fn install_sh_installs_the_node_under_a_root() {
    use std::os::unix::fs::PermissionsExt;
    let deploy = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy");
    let root = std::env::temp_dir().join(format!("cirrus-install-edge-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let out = std::process::Command::new("bash")
        .arg(deploy.join("install.sh"))
        .arg("--root")
        .arg(&root)
        .arg("edge-node")
        .arg(env!("CARGO_BIN_EXE_edge-node"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let bin = root.join("usr/local/bin/edge-node");
    assert_eq!(
        std::fs::metadata(&bin).unwrap().permissions().mode() & 0o777,
        0o755
    );
    assert!(std::process::Command::new(&bin)
        .arg("--help")
        .output()
        .unwrap()
        .status
        .success());
    assert!(root
        .join("etc/systemd/system/cirrus-edge-node.service")
        .exists());
    let config = root.join("etc/cirrus/edge-node.toml");
    let c = Config::load(Some(&config), &Overrides::default()).unwrap();
    assert_eq!(c.device, DeviceId(1));
    let _ = std::fs::remove_dir_all(&root);
}
