//! Configuration files are remote input of a kind (copied, edited by hand, half-written by a
//! full disk): any text gives a configuration or an error naming a key, never a panic.
//! `CIRRUS_FUZZ_CASES` sets how many inputs each property runs (2000 by default).

use std::path::PathBuf;

use cirrus_fusion::config::{Config, Overrides};
use proptest::prelude::*;

fn cases() -> u32 {
    std::env::var("CIRRUS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

fn example() -> String {
    std::fs::read_to_string(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/fusion-service.toml"),
    )
    .unwrap()
}

/// The example with every commented key (not the indented alternatives) switched on, so that
/// mutations reach every section's checks.
fn everything() -> String {
    example()
        .lines()
        .map(|l| match l.strip_prefix("# ") {
            Some(rest)
                if !rest.starts_with(' ') && (rest.contains(" = ") || rest.starts_with('[')) =>
            {
                rest.to_string()
            }
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn load(text: &str) {
    // Without a file, relative paths stay relative (to nowhere): loading never reads the
    // example's PEM or model files.
    let _ = Config::from_toml_str(text, None, &Overrides::default());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases()))]

    #[test]
    fn any_text_is_a_configuration_or_an_error(text in "\\PC{0,400}") {
        load(&text);
    }

    #[test]
    fn any_toml_shaped_text_is_a_configuration_or_an_error(
        lines in proptest::collection::vec(
            "(\\[[a-z.]{1,12}\\]|[a-z_]{1,14} = (-?[0-9.e]{1,8}|\"[ -~]{0,12}\"|\\[[0-9., \\[\\]]{0,20}\\]|true|\\{[a-z_ =0-9\"]{0,20}\\}))",
            0..12,
        )
    ) {
        load(&lines.join("\n"));
    }

    #[test]
    fn the_example_with_one_line_changed_is_a_configuration_or_an_error(
        at in any::<prop::sample::Index>(),
        with in "\\PC{0,40}",
        full in any::<bool>(),
    ) {
        let text = if full { everything() } else { example() };
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let i = at.index(lines.len());
        lines[i] = with;
        load(&lines.join("\n"));
    }

    #[test]
    fn the_example_with_one_value_replaced_is_a_configuration_or_an_error(
        at in any::<prop::sample::Index>(),
        value in prop_oneof![
            Just("nan".to_string()), Just("inf".to_string()), Just("-inf".to_string()),
            Just("-1".to_string()), Just("0".to_string()), Just("1e308".to_string()),
            Just("18446744073709551615".to_string()), Just("\"\"".to_string()),
            Just("[]".to_string()), Just("{}".to_string()), "-?[0-9]{1,6}(\\.[0-9]{1,3})?",
        ],
    ) {
        let text = everything();
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let keyed: Vec<usize> = (0..lines.len()).filter(|&i| lines[i].contains(" = ") && !lines[i].starts_with('#')).collect();
        let i = keyed[at.index(keyed.len())];
        let key = lines[i].split(" = ").next().unwrap_or_default().to_string();
        lines[i] = format!("{key} = {value}");
        load(&lines.join("\n"));
    }
}
