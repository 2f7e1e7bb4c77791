//! Configuration files are remote input of a kind (copied, edited by hand, half-written by a
//! full disk): any text gives a configuration or an error naming a key, never a panic — for
//! both daemons. `CIRRUS_FUZZ_CASES` sets how many inputs each property runs (2000 by default).

use std::path::PathBuf;

use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("CIRRUS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

/// A daemon's example configuration of `deploy/` and its loader.
#[derive(Debug, Clone, Copy)]
enum Daemon {
    Edge,
    Fusion,
}

impl Daemon {
    fn example(self) -> String {
        let file = match self {
            Daemon::Edge => "edge-node.toml",
            Daemon::Fusion => "fusion-service.toml",
        };
        std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../deploy")
                .join(file),
        )
        .unwrap()
    }

    /// Without a file, relative paths stay relative (to nowhere): loading never reads the
    /// example's PEM or model files.
    fn load(self, text: &str) {
        match self {
            Daemon::Edge => {
                let _ = cirrus_edge::config::Config::from_toml_str(
                    text,
                    None,
                    &cirrus_edge::config::Overrides::default(),
                );
            }
            Daemon::Fusion => {
                let _ = cirrus_fusion::config::Config::from_toml_str(
                    text,
                    None,
                    &cirrus_fusion::config::Overrides::default(),
                );
            }
        }
    }

    /// The example with every commented key (not the indented alternatives) switched on, so
    /// that mutations reach every section's checks.
    fn everything(self) -> String {
        self.example()
            .lines()
            .map(|l| match l.strip_prefix("# ") {
                Some(rest)
                    if !rest.starts_with(' ')
                        && (rest.contains(" = ") || rest.starts_with('[')) =>
                {
                    rest.to_string()
                }
                _ => l.to_string(),
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

fn daemon() -> impl Strategy<Value = Daemon> {
    prop_oneof![Just(Daemon::Edge), Just(Daemon::Fusion)]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases()))]

    #[test]
    fn any_text_is_a_configuration_or_an_error(d in daemon(), text in "\\PC{0,400}") {
        d.load(&text);
    }

    #[test]
    fn any_toml_shaped_text_is_a_configuration_or_an_error(
        d in daemon(),
        lines in proptest::collection::vec(
            "(\\[[a-z.]{1,12}\\]|[a-z_]{1,14} = (-?[0-9.e]{1,8}|\"[ -~]{0,12}\"|\\[[0-9., \\[\\]]{0,20}\\]|true|\\{[a-z_ =0-9\"]{0,20}\\}))",
            0..12,
        )
    ) {
        d.load(&lines.join("\n"));
    }

    #[test]
    fn the_example_with_one_line_changed_is_a_configuration_or_an_error(
        d in daemon(),
        at in any::<prop::sample::Index>(),
        with in "\\PC{0,40}",
        full in any::<bool>(),
    ) {
        let text = if full { d.everything() } else { d.example() };
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let i = at.index(lines.len());
        lines[i] = with;
        d.load(&lines.join("\n"));
    }

    #[test]
    fn the_example_with_one_value_replaced_is_a_configuration_or_an_error(
        d in daemon(),
        at in any::<prop::sample::Index>(),
        value in prop_oneof![
            Just("nan".to_string()), Just("inf".to_string()), Just("-inf".to_string()),
            Just("-1".to_string()), Just("0".to_string()), Just("1e308".to_string()),
            Just("18446744073709551615".to_string()), Just("\"\"".to_string()),
            Just("[]".to_string()), Just("{}".to_string()), "-?[0-9]{1,6}(\\.[0-9]{1,3})?",
        ],
    ) {
        let text = d.everything();
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let keyed: Vec<usize> = (0..lines.len())
            .filter(|&i| lines[i].contains(" = ") && !lines[i].starts_with('#'))
            .collect();
        let i = keyed[at.index(keyed.len())];
        let key = lines[i].split(" = ").next().unwrap_or_default().to_string();
        lines[i] = format!("{key} = {value}");
        d.load(&lines.join("\n"));
    }
}
