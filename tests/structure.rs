//! The library's layering, checked on the sources: which top-level module may
//! name which. Cores first, edges after, composition last:
//!
//! - `control` (the pure step) names none of `config`, `daemon`, `operator`,
//!   `tools`, `app`;
//! - `config` (the configuration file) names none of `daemon`, `operator`,
//!   `tools`, `app`;
//! - `daemon` (the loop and its threads) names none of `operator`, `tools`, `app`;
//! - `operator` and `tools` name no `app`, and `tools` no `daemon` or `operator`;
//! - only `app` (the composition roots) wires them all together.
//!
//! Rust has no per-module dependency rule, so this reads every `crate::...`
//! path (grouped `use crate::{a, b::c}` included) and every `super::super`
//! in code, comments left out, and fails naming the file and the path.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// (module, the top-level modules it must not name)
const RULES: &[(&str, &[&str])] = &[
    ("control", &["config", "daemon", "operator", "tools", "app"]),
    ("config", &["daemon", "operator", "tools", "app"]),
    ("daemon", &["operator", "tools", "app"]),
    ("operator", &["tools", "app"]),
    ("tools", &["daemon", "operator", "app"]),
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
fn crate_roots(code: &str) -> BTreeSet<String> {
    let mut roots = BTreeSet::new();
    // whitespace kept only between words: `crate :: x` and `{ a, b }` become
    // `crate::x` and `{a,b}`, while `use crate` stays two words
    let words: Vec<&str> = code.split_whitespace().collect();
    let mut compact = String::with_capacity(code.len());
    for w in words {
        let glue = |c: char| matches!(c, ':' | '{' | '}' | ',' | ';' | '(' | ')');
        if compact.ends_with(glue) || w.starts_with(glue) || compact.is_empty() {
            compact.push_str(w);
        } else {
            compact.push(' ');
            compact.push_str(w);
        }
    }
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
