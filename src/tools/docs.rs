//! Man pages and shell completions, generated from the binary's own clap definitions.
//!
//! The Debian package build (`debian/build.sh`) runs `vscreen generate-docs DIR` (a
//! hidden subcommand) on the freshly built binary, so the pages and completions in the
//! package describe exactly the command line that binary parses: they cannot drift from
//! the code, because there is no second copy of it. `vscreen.toml(5)` is written the
//! same way from the configuration's types (`crate::config::DaemonConfig` and the
//! tables it holds): their serde layout, defaults and doc comments, read through
//! schemars, with the unit from each key's suffix. The layout under `DIR`:
//!
//! ```text
//! man/man1/vscreen.1, vscreen-run.1, vscreen-profile-check.1, ... (one per subcommand)
//! man/man5/vscreen.toml.5          (the configuration file, from its own types)
//! completions/bash/vscreen  completions/zsh/_vscreen  completions/fish/vscreen.fish
//! ```

use std::path::Path;

use anyhow::Context;
use clap_complete::Shell;

/// The shells a package ships completions for, and the file name each one's loader
/// looks for (bash-completion: the command's name; zsh: `_NAME`; fish: `NAME.fish`).
pub fn completion_file_name(shell: Shell, bin: &str) -> String {
    match shell {
        Shell::Zsh => format!("_{bin}"),
        Shell::Fish => format!("{bin}.fish"),
        _ => bin.to_string(),
    }
}

/// Write `man/man1/BIN.1` and one page per visible subcommand (`BIN-SUB.1`, recursively),
/// each titled with the program's name and version (`.TH vscreen-run 1 "" "vscreen 0.1.0"`).
pub fn write_man_pages(cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    fn generate(cmd: clap::Command, dir: &Path, source: &str) -> std::io::Result<()> {
        for sub in cmd.get_subcommands().filter(|s| !s.is_hide_set()) {
            generate(sub.clone(), dir, source)?;
        }
        clap_mangen::Man::new(cmd)
            .source(source)
            .manual("vscreen manual")
            .generate_to(dir)
            .map(drop)
    }
    let dir = out.join("man/man1");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let source = format!(
        "{} {}",
        cmd.get_name(),
        cmd.get_version().unwrap_or_default()
    );
    // as clap_mangen::generate_to: built, so that subcommands know their full names
    let mut cmd = cmd.disable_help_subcommand(true);
    cmd.build();
    generate(cmd, &dir, &source)
        .with_context(|| format!("writing man pages into {}", dir.display()))
}

/// Write bash, zsh and fish completions for `cmd` under `completions/SHELL/`.
pub fn write_completions(mut cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    let bin = cmd.get_name().to_string();
    for shell in [Shell::Bash, Shell::Zsh, Shell::Fish] {
        let dir = out.join("completions").join(shell.to_string());
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut text = Vec::new();
        clap_complete::generate(shell, &mut cmd, &bin, &mut text);
        let path = dir.join(completion_file_name(shell, &bin));
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The man pages (with `vscreen.toml(5)`) and completions of the `vscreen` binary.
pub fn write_all(cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    let version = cmd.get_version().unwrap_or_default().to_string();
    write_man_pages(cmd.clone(), out)?;
    write_config_page(out, &version)?;
    write_completions(cmd, out)
}

/// One field of `vscreen.toml`, as `vscreen.toml(5)` documents it.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigField {
    /// The TOML table (`bus`, `loop`, ...).
    pub section: String,
    /// The key within it.
    pub key: String,
    /// The value's kind: `integer`, `number`, `string`, `boolean`, `array`; `, optional`
    /// when it may be left out without a default value.
    pub kind: String,
    /// The default, as TOML text (`(none)` for an optional field without one).
    pub default: String,
    /// The unit, from the key's suffix (the project's convention: units in names).
    pub unit: Option<&'static str>,
    /// The field's doc comment in the source (`src/config.rs`, `src/control/params.rs`).
    pub doc: String,
}

/// Key suffixes and their units, longest first (`_nm_per_rad_s` before `_rad_s`).
const UNIT_SUFFIXES: [(&str, &str); 19] = [
    ("_nm_per_rad_s", "N*m per rad/s"),
    ("_nm_per_rad", "N*m/rad"),
    ("_nm_per_a", "N*m/A"),
    ("_nm_s", "N*m/s"),
    ("_per_rad_s", "1/(rad/s) (a fraction of the speed)"),
    ("_kg_m2", "kg*m^2"),
    ("_rad_s2", "rad/s^2"),
    ("_m_s2", "m/s^2"),
    ("_kg", "kg"),
    ("_rad_s", "rad/s"),
    ("_rad", "rad"),
    ("_nm", "N*m"),
    ("_hz", "Hz"),
    ("_bps", "bit/s"),
    ("_ms", "ms"),
    ("_s", "s"),
    ("_periods", "loop periods"),
    ("_path", "a file system path"),
    ("_dir", "a file system path"),
];

/// The unit a key's suffix names, if any.
pub fn unit_of(key: &str) -> Option<&'static str> {
    UNIT_SUFFIXES
        .iter()
        .find(|(suffix, _)| key.ends_with(suffix))
        .map(|&(_, unit)| unit)
}

fn toml_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Null => "(none)".into(),
        serde_json::Value::String(s) => format!("{s:?}"),
        serde_json::Value::Array(a) => {
            let items: Vec<String> = a.iter().map(toml_text).collect();
            format!("[{}]", items.join(", "))
        }
        other => other.to_string(),
    }
}

fn kind_of(prop: &serde_json::Value) -> String {
    let types: Vec<&str> = match &prop["type"] {
        serde_json::Value::String(t) => vec![t.as_str()],
        serde_json::Value::Array(ts) => ts.iter().filter_map(|t| t.as_str()).collect(),
        _ => vec![],
    };
    let main: Vec<&str> = types.iter().copied().filter(|t| *t != "null").collect();
    let mut kind = main.join(" or ");
    if kind.is_empty() {
        kind = "value".into();
    }
    if types.contains(&"null") {
        kind.push_str(", optional");
    }
    kind
}

/// Tables and keys in the order the configuration types declare them: the order
/// serde serializes the defaults in (the schema's maps, and TOML's, are sorted by
/// name). Read from the compact JSON text with a small scanner: object keys at depth 1
/// are tables, at depth 2 their keys. Optional fields without a default are not in
/// that text; they sort after the rest of their table.
fn declared_order() -> Vec<(String, String)> {
    let text = serde_json::to_string(&crate::config::DaemonConfig::default()).unwrap_or_default();
    let mut order = Vec::new();
    let (mut depth, mut section) = (0usize, String::new());
    let mut chars = text.chars().peekable();
    let mut expect_key = false;
    while let Some(c) = chars.next() {
        match c {
            '{' => {
                depth += 1;
                expect_key = true;
            }
            '}' => depth = depth.saturating_sub(1),
            '[' => depth += 1,
            ']' => depth = depth.saturating_sub(1),
            ',' => expect_key = true,
            '"' => {
                let mut s = String::new();
                while let Some(c) = chars.next() {
                    match c {
                        '\\' => {
                            chars.next();
                        }
                        '"' => break,
                        c => s.push(c),
                    }
                }
                if expect_key && chars.peek() == Some(&':') {
                    match depth {
                        1 => section = s,
                        2 => order.push((section.clone(), s)),
                        _ => {}
                    }
                }
                expect_key = false;
            }
            _ => {}
        }
    }
    order
}

/// A doc comment as plain text for a man page: rustdoc's backticks and link brackets
/// removed, lines joined.
fn plain(doc: &str) -> String {
    let text = doc.replace("[`", "").replace("`]", "").replace('`', "");
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Every field of the daemon's configuration, in file order, from the configuration
/// types themselves (their serde layout, defaults and doc comments, via schemars): the
/// same structs that parse and validate `vscreen.toml`.
pub fn config_fields() -> Vec<ConfigField> {
    let schema = schemars::schema_for!(crate::config::DaemonConfig).to_value();
    let defs = &schema["$defs"];
    let mut fields = Vec::new();
    let Some(sections) = schema["properties"].as_object() else {
        return fields;
    };
    for (section, prop) in sections {
        let name = prop["$ref"]
            .as_str()
            .and_then(|r| r.strip_prefix("#/$defs/"))
            .unwrap_or_default();
        let section_default = &prop["default"];
        let Some(props) = defs[name]["properties"].as_object() else {
            continue;
        };
        for (key, p) in props {
            let default = p
                .get("default")
                .or_else(|| section_default.get(key))
                .unwrap_or(&serde_json::Value::Null);
            fields.push(ConfigField {
                section: section.clone(),
                key: key.clone(),
                kind: kind_of(p),
                default: toml_text(default),
                unit: unit_of(key),
                doc: plain(p["description"].as_str().unwrap_or_default()),
            });
        }
    }
    let order = declared_order();
    let rank = |f: &ConfigField| {
        let section = order.iter().position(|(s, _)| *s == f.section);
        let key = order
            .iter()
            .position(|(s, k)| *s == f.section && *k == f.key);
        (section.unwrap_or(usize::MAX), key.unwrap_or(usize::MAX))
    };
    fields.sort_by_key(rank);
    fields
}

/// The tables in declaration order with their descriptions, from `DaemonConfig`'s own
/// doc comments.
fn section_docs() -> Vec<(String, String)> {
    let schema = schemars::schema_for!(crate::config::DaemonConfig).to_value();
    let mut sections: Vec<(String, String)> = schema["properties"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| {
                    (
                        k.clone(),
                        plain(v["description"].as_str().unwrap_or_default()),
                    )
                })
                .collect()
        })
        .unwrap_or_default();
    let order = declared_order();
    sections.sort_by_key(|(s, _)| order.iter().position(|(o, _)| o == s).unwrap_or(usize::MAX));
    sections
}

/// `vscreen.toml(5)`: every table and field with its kind, unit, default and doc.
pub fn config_page(version: &str) -> String {
    use roff::{bold, italic, roman, Roff};
    let mut page = Roff::new();
    page.control(
        "TH",
        [
            "vscreen.toml",
            "5",
            "",
            &format!("vscreen {version}"),
            "vscreen manual",
        ],
    );
    page.control("SH", ["NAME"]);
    page.text([roman(
        "vscreen.toml - configuration of the vscreen drive controller daemon",
    )]);
    page.control("SH", ["SYNOPSIS"]);
    page.text([bold("/etc/vscreen/vscreen.toml")]);
    page.control("SH", ["DESCRIPTION"]);
    page.text([roman(
        "The daemon (vscreen run --config FILE, and the vscreen.service unit) reads one \
         TOML file. Every table and field has a default, so an empty file is a 1 kHz \
         daemon on can0 driving ODrive node 0 (firmware 0.6) with the reference \
         prototype's model. Unknown tables and fields are refused, so a typo never \
         silently falls back to a default, and a value out of range is refused naming \
         the field by its TOML path (for example loop.rate_hz). Units are SI and are \
         named by each key's suffix (_s seconds, _hz hertz, _nm newton metres, _rad_s \
         radians per second, ...). Check a file with vscreen profile check --config \
         FILE PROFILE.toml.",
    )]);
    let fields = config_fields();
    for (section, doc) in section_docs() {
        page.control("SH", [format!("[{section}]").as_str()]);
        if !doc.is_empty() {
            page.text([roman(doc)]);
        }
        for f in fields.iter().filter(|f| f.section == section) {
            page.control("TP", []);
            page.text([
                bold(f.key.clone()),
                roman(" ("),
                italic(f.kind.clone()),
                roman(")"),
            ]);
            page.text([roman(f.doc.clone())]);
            page.control("br", []);
            let numeric = f.kind.starts_with("integer") || f.kind.starts_with("number");
            let line = match (f.unit, numeric) {
                (Some(unit), _) => format!("Unit: {unit}. Default: {}.", f.default),
                (None, true) => format!("Unit: none (dimensionless). Default: {}.", f.default),
                (None, false) => format!("Default: {}.", f.default),
            };
            page.text([roman(line)]);
        }
    }
    page.control("SH", ["EXAMPLE"]);
    page.text([roman(
        "The file the package installs as /etc/vscreen/vscreen.toml:",
    )]);
    page.control("nf", []);
    page.control("RS", ["4"]);
    for line in include_str!("../../systemd/vscreen.toml.example").lines() {
        page.text([roman(line)]);
    }
    page.control("RE", []);
    page.control("fi", []);
    page.control("SH", ["FILES"]);
    for (path, what) in [
        (
            "/etc/vscreen/vscreen.toml",
            "this file (a conffile of the package)",
        ),
        (
            "/usr/share/vscreen/profiles/",
            "the shipped torque profiles",
        ),
        ("/etc/vscreen/profiles/", "the operators' own profiles"),
        (
            "/var/lib/vscreen/",
            "the daemon's state: the active profile, the change record",
        ),
    ] {
        page.control("TP", []);
        page.text([bold(path)]);
        page.text([roman(what)]);
    }
    page.control("SH", ["SEE ALSO"]);
    page.text([roman(
        "vscreen(1), vscreen-run(1), vscreen-profile-check(1), systemd.exec(5)",
    )]);
    page.render()
}

/// Write `man/man5/vscreen.toml.5`.
pub fn write_config_page(out: &Path, version: &str) -> anyhow::Result<()> {
    let dir = out.join("man/man5");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("vscreen.toml.5");
    std::fs::write(&path, config_page(version))
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_come_in_declaration_order() {
        let order = declared_order();
        assert_eq!(
            order.first(),
            Some(&("bus".into(), "iface".into())),
            "{order:?}"
        );
        let fields = config_fields();
        assert_eq!(
            (fields[0].section.as_str(), fields[0].key.as_str()),
            ("bus", "iface")
        );
    }

    #[test]
    fn units_come_from_the_longest_suffix() {
        assert_eq!(unit_of("kp_nm_per_rad_s"), Some("N*m per rad/s"));
        assert_eq!(unit_of("slew_nm_s"), Some("N*m/s"));
        assert_eq!(unit_of("torque_ramp_rate_nm_s"), Some("N*m/s"));
        assert_eq!(unit_of("speed_rad_s"), Some("rad/s"));
        assert_eq!(unit_of("decel_rad_s2"), Some("rad/s^2"));
        assert_eq!(unit_of("zero_offset_rad"), Some("rad"));
        assert_eq!(unit_of("timeout_s"), Some("s"));
        assert_eq!(unit_of("gear_ratio"), None);
        assert_eq!(
            plain("see [`crate::x`] and `a`\n  b"),
            "see crate::x and a b"
        );
    }
}
