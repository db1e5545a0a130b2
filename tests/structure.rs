//! The library's layering, checked on the sources: which top-level module may
//! name which. Cores first, edges after, composition last:
//!
//! - `control` (the pure step) names none of `config`, `daemon`, `operator`,
//!   `tools`, `app`;
//! - `config` (the configuration file) names none of `daemon`, `operator`,
//!   `tools`, `app`;
//! - `daemon` (the loop and its threads) names none of `operator`, `tools`, `app`;
//! - `operator` and `tools` name no `app`, and `tools` no `daemon` or `operator`;
//! - only `app` (the composition roots) wires them all together;
//! - none of them names `hmi` (the operators' screen, a separate process that
//!   is a client of the control socket), and the HTTP stack (tokio, axum,
//!   hyper, tower, futures) is named only under `src/hmi`, so the daemon and
//!   its loop thread cannot come to wait on it (issue 15 item 5).
//!
//! Rust has no per-module dependency rule, so this reads every `crate::...`
//! path (grouped `use crate::{a, b::c}` included) and every `super::super`
//! in code, comments left out, and fails naming the file and the path.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// (module, the top-level modules it must not name)
const RULES: &[(&str, &[&str])] = &[
    (
        "control",
        &["config", "daemon", "operator", "tools", "app", "hmi"],
    ),
    ("config", &["daemon", "operator", "tools", "app", "hmi"]),
    ("daemon", &["operator", "tools", "app", "hmi"]),
    ("operator", &["tools", "app", "hmi"]),
    ("tools", &["daemon", "operator", "app", "hmi"]),
    ("app", &["hmi"]),
];

/// The HTTP stack's crates (as Rust paths name them): only `src/hmi` may.
const HTTP_CRATES: &[&str] = &[
    "tokio",
    "tokio_util",
    "axum",
    "axum_core",
    "hyper",
    "hyper_util",
    "tower",
    "tower_http",
    "tower_service",
    "http",
    "http_body",
    "http_body_util",
    "futures",
    "futures_util",
    "futures_core",
    "mio",
];

/// The source without comments (line comments, doc comments, block comments);
/// string literals are kept as they are (none of them spells a module path).
fn strip_comments(src: &str) -> String {
    let mut out = String::with_capacity(src.len());
    let b = src.as_bytes();
    let mut i = 0;
    let mut in_str = false;
    while i < b.len() {
        if in_str {
            if b[i] == b'\\' && i + 1 < b.len() {
                out.push(b[i] as char);
                out.push(b[i + 1] as char);
                i += 2;
                continue;
            }
            if b[i] == b'"' {
                in_str = false;
            }
            out.push(b[i] as char);
            i += 1;
        } else if b[i] == b'\'' {
            // a char literal ('"', '\'', '\n') must not open a string; a
            // lifetime ('a) is left as it is
            let lit = if src[i + 1..].starts_with('\\') {
                src[i + 3..].find('\'').map(|n| n + 4)
            } else {
                let c = src[i + 1..].chars().next().map_or(0, char::len_utf8);
                src[i + 1 + c..].starts_with('\'').then_some(c + 2)
            };
            let n = lit.unwrap_or(1);
            out.push_str(&src[i..i + n]);
            i += n;
        } else if b[i] == b'"' {
            in_str = true;
            out.push('"');
            i += 1;
        } else if src[i..].starts_with("//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if src[i..].starts_with("/*") {
            let mut depth = 0;
            while i < b.len() {
                if src[i..].starts_with("/*") {
                    depth += 1;
                    i += 2;
                } else if src[i..].starts_with("*/") {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else {
            // ASCII-only paths matter here; other characters pass through whole
            let c = src[i..].chars().next().unwrap();
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// The first path segment after each `crate::` (for `crate::{a, b::c}`: a, b),
/// plus "super::super" where that appears.
/// Whitespace kept only between words: `crate :: x` and `{ a, b }` become
/// `crate::x` and `{a,b}`, while `use crate` stays two words.
fn compact(code: &str) -> String {
    let mut compact = String::with_capacity(code.len());
    for w in code.split_whitespace() {
        let glue = |c: char| matches!(c, ':' | '{' | '}' | ',' | ';' | '(' | ')');
        if compact.ends_with(glue) || w.starts_with(glue) || compact.is_empty() {
            compact.push_str(w);
        } else {
            compact.push(' ');
            compact.push_str(w);
        }
    }
    compact
}

/// The crates of `names` that `code` names as a path root: `tokio::spawn`,
/// `use axum::{...}`, `::hyper::x`, `#[tokio::main]`; not `axum::http::x`'s
/// `http` (a module of axum) nor `my_tokio::x`. Inside a group
/// (`axum::{http::X}`) `http` counts as named: strict, never lenient.
fn external_roots(code: &str, names: &[&str]) -> BTreeSet<String> {
    let compact = compact(code);
    let mut found = BTreeSet::new();
    for name in names {
        let pat = format!("{name}::");
        for (at, _) in compact.match_indices(&pat) {
            let before = &compact[..at];
            let ident = |c: char| c.is_alphanumeric() || c == '_';
            let root = match before.strip_suffix("::") {
                // `::tokio::x` is the crate; `axum::http::x` is a path inside axum
                Some(b) => !b.ends_with(|c: char| ident(c) || c == '>'),
                None => !before.ends_with(ident),
            };
            if root {
                found.insert(name.to_string());
            }
        }
        // the crate itself, not a path into it: `use tokio;`, `use tokio as t;`,
        // `extern crate tokio;`
        for form in [
            format!("use {name};"),
            format!("use {name} as "),
            format!("extern crate {name}"),
        ] {
            if compact.contains(&form) {
                found.insert(name.to_string());
            }
        }
    }
    found
}

fn crate_roots(code: &str) -> BTreeSet<String> {
    let mut roots = BTreeSet::new();
    let compact = compact(code);
    if compact.contains("super::super") {
        roots.insert("super::super".to_string());
    }
    let mut rest = compact.as_str();
    while let Some(at) = rest.find("crate::") {
        // `$crate::` in a macro is the crate as well; `vscreen_crate::` is not
        let before = rest[..at].chars().last();
        rest = &rest[at + "crate::".len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        if let Some(group) = rest.strip_prefix('{') {
            // top-level items of the group: split on commas at brace depth 0
            let mut depth = 0;
            let mut item = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        roots.insert(first_ident(&item));
                        item.clear();
                        continue;
                    }
                    _ => {}
                }
                item.push(c);
            }
            roots.insert(first_ident(&item));
        } else {
            roots.insert(first_ident(rest));
        }
    }
    roots.remove("");
    roots
}

fn first_ident(s: &str) -> String {
    s.chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

fn rust_files(p: &Path) -> Vec<PathBuf> {
    if p.is_file() {
        return vec![p.to_path_buf()];
    }
    let mut v = Vec::new();
    for e in std::fs::read_dir(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())) {
        let path = e.unwrap().path();
        if path.is_dir() {
            v.extend(rust_files(&path));
        } else if path.extension().is_some_and(|x| x == "rs") {
            v.push(path);
        }
    }
    v
}

fn module_files(module: &str) -> Vec<PathBuf> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let dir = src.join(module);
    let file = src.join(format!("{module}.rs"));
    let mut v = Vec::new();
    if dir.is_dir() {
        v.extend(rust_files(&dir));
    }
    if file.is_file() {
        v.push(file);
    }
    assert!(!v.is_empty(), "no sources for module {module}");
    v
}

#[test]
fn each_module_names_only_the_modules_below_it() {
    let mut broken = Vec::new();
    let mut files = 0;
    for (module, forbidden) in RULES {
        for f in module_files(module) {
            files += 1;
            let code = strip_comments(&std::fs::read_to_string(&f).unwrap());
            for root in crate_roots(&code) {
                if forbidden.contains(&root.as_str()) || root == "super::super" {
                    broken.push(format!("{} names crate::{root}", f.display()));
                }
            }
        }
    }
    assert!(files >= 30, "only {files} files scanned: the layout moved?");
    assert!(broken.is_empty(), "layering broken:\n{}", broken.join("\n"));
}

#[test]
fn the_scanner_sees_paths_in_every_form() {
    let code = strip_comments(
        "use crate::can::Frame;\n\
         use crate::{control::law, operator::{server, notify}};\n\
         // crate::tools in a comment is not a dependency\n\
         /* nor crate::app here */\n\
         fn f() { crate :: daemon::rt::apply(); let s = \"x\"; let q = '\"'; }\n\
         fn g<'a>(c: &'a str) -> char { '\\'' } // crate::tools\n\
         mod m { use super::super::x; }\n",
    );
    let roots = crate_roots(&code);
    let want: BTreeSet<String> = ["can", "control", "operator", "daemon", "super::super"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(roots, want);
}

/// Every `.rs` file under `src/`, as (path relative to `src/`, code without comments).
fn all_sources() -> Vec<(PathBuf, String)> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut v: Vec<_> = rust_files(&src)
        .into_iter()
        .map(|f| {
            let code = strip_comments(&std::fs::read_to_string(&f).unwrap());
            (f.strip_prefix(&src).unwrap().to_path_buf(), code)
        })
        .collect();
    v.sort();
    v
}

#[test]
fn the_http_stack_is_named_only_under_src_hmi() {
    let mut inside = BTreeSet::new();
    let mut broken = Vec::new();
    let sources = all_sources();
    for (rel, code) in &sources {
        let found = external_roots(code, HTTP_CRATES);
        if rel.starts_with("hmi") {
            inside.extend(found);
        } else {
            for c in found {
                broken.push(format!("src/{} names {c}::", rel.display()));
            }
        }
    }
    assert!(sources.len() >= 50, "only {} files scanned", sources.len());
    // the scan sees the HMI's own use of the stack, so it would see it elsewhere
    for c in ["tokio", "axum", "futures_util"] {
        assert!(
            inside.contains(c),
            "src/hmi no longer names {c}: {inside:?}"
        );
    }
    assert!(
        broken.is_empty(),
        "the HTTP stack outside src/hmi (issue 15 item 5: only the HMI process serves HTTP):\n{}",
        broken.join("\n")
    );
    // and no other crate of the workspace depends on it
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut manifests = vec![root.join("firmware-sim/Cargo.toml")];
    for e in std::fs::read_dir(root.join("crates")).unwrap() {
        let m = e.unwrap().path().join("Cargo.toml");
        if m.is_file() {
            manifests.push(m);
        }
    }
    for m in &manifests {
        let toml: toml::Table = std::fs::read_to_string(m).unwrap().parse().unwrap();
        for section in ["dependencies", "dev-dependencies", "build-dependencies"] {
            let Some(deps) = toml.get(section).and_then(|d| d.as_table()) else {
                continue;
            };
            for dep in deps.keys() {
                assert!(
                    !HTTP_CRATES.contains(&dep.replace('-', "_").as_str()),
                    "{} depends on {dep} ({section})",
                    m.display()
                );
            }
        }
    }
}

#[test]
fn the_daemon_and_its_loop_do_not_name_the_hmi() {
    // the loop (daemon, control) and the daemon's composition (app) by the
    // rules above; here also that the library's only door to hmi is lib.rs
    // and main.rs (the `vscreen hmi` subcommand), no `use vscreen::hmi`
    // or `crate::hmi` anywhere else outside src/hmi
    let mut broken = Vec::new();
    for (rel, code) in all_sources() {
        if rel.starts_with("hmi") || rel == Path::new("lib.rs") || rel == Path::new("main.rs") {
            continue;
        }
        let c = compact(&code);
        if crate_roots(&code).contains("hmi") || c.contains("vscreen::hmi") {
            broken.push(format!("src/{}", rel.display()));
        }
    }
    assert!(
        broken.is_empty(),
        "these name the HMI:\n{}",
        broken.join("\n")
    );
}

#[test]
fn the_http_scanner_sees_roots_not_inner_paths() {
    let code = strip_comments(
        "use axum::{Router, routing::get};\n\
         #[tokio :: main] async fn f() { ::hyper::x(); }\n\
         use my_tokio::x; // tower::Service in a comment\n\
         extern crate mio;\n\
         fn g() -> Vec<futures_util::X> { y::http::z() }\n",
    );
    let found = external_roots(&code, HTTP_CRATES);
    let want: BTreeSet<String> = ["axum", "tokio", "hyper", "futures_util", "mio"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    assert_eq!(found, want);
}
