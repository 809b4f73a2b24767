//! What the compiler cannot hold about the tree's shape (ARCHITECTURE.md, "Invariants").
//! The layers are crates, so an upward import does not compile; two things remain:
//!
//! - **no circle of modules inside a crate**: no file reaches, through `use` and paths, a
//!   module that reaches back to it (a module and its own submodules excepted: a folder's
//!   `mod.rs` and its children are one concept);
//! - **no file over 600 lines without a reason**: a longer file starts with a line
//!   `// Long file: <why>`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The most lines a file may have without giving a reason.
const MAX_LINES: usize = 600;
/// How a longer file gives its reason, on its first line.
const LONG_FILE_MARK: &str = "// Long file: ";

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a file of the crate rooted at `root` (`lib.rs`): `a/b.rs` and
/// `a/b/mod.rs` are `["a", "b"]`.
fn module_of(root: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(root).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("lib" | "mod")) {
        parts.pop();
    }
    parts
}

/// Every path a file names that starts at `crate::`, `super::` or `self::`, resolved to an
/// absolute module path (braces of `use` groups expanded, comments skipped).
fn named_paths(text: &str, module: &[String]) -> Vec<Vec<String>> {
    let code: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .map(|l| l.split(" // ").next().unwrap_or(l))
        .collect::<Vec<_>>()
        .join("\n");
    let mut found = Vec::new();
    let bytes: Vec<char> = code.chars().collect();
    let is_ident = |c: char| c.is_alphanumeric() || c == '_';
    let mut i = 0;
    while i < bytes.len() {
        let starts_word = i == 0 || !(is_ident(bytes[i - 1]) || bytes[i - 1] == ':');
        let rest: String = bytes[i..bytes.len().min(i + 7)].iter().collect();
        let head = ["crate::", "super::", "self::"].into_iter().find(|h| rest.starts_with(h));
        if let (true, Some(head)) = (starts_word, head) {
            let mut j = i + head.len();
            // read the path up to a brace group or the end of the path
            let mut segments = vec![head.trim_end_matches("::").to_string()];
            loop {
                if bytes.get(j) == Some(&'{') {
                    let close = (j..bytes.len()).find(|&k| bytes[k] == '}').unwrap_or(bytes.len());
                    let group: String = bytes[j + 1..close].iter().collect();
                    for item in group.split(',') {
                        let first = item.trim().split("::").next().unwrap_or("").trim();
                        let first = first.split_whitespace().next().unwrap_or("").to_string();
                        if !first.is_empty() && first != "self" {
                            let mut s = segments.clone();
                            s.push(first);
                            found.push(resolve(&s, module));
                        }
                    }
                    j = close;
                    break;
                }
                let start = j;
                while j < bytes.len() && is_ident(bytes[j]) {
                    j += 1;
                }
                if j > start {
                    segments.push(bytes[start..j].iter().collect());
                }
                if bytes[j..].iter().take(2).collect::<String>() == "::" {
                    j += 2;
                    continue;
                }
                break;
            }
            found.push(resolve(&segments, module));
            i = j.max(i + 1);
        } else {
            i += 1;
        }
    }
    found
}

/// Makes `crate::a::b`, `super::b`, `self::b` absolute for a file of module `module` (for
/// `a/mod.rs` and `a/b.rs` alike, `super` is the module's parent).
fn resolve(segments: &[String], module: &[String]) -> Vec<String> {
    let mut base: Vec<String> = match segments[0].as_str() {
        "crate" => Vec::new(),
        "self" => module.to_vec(),
        _ => {
            let mut m = module.to_vec();
            m.pop();
            m
        }
    };
    let mut rest = &segments[1..];
    while rest.first().map(String::as_str) == Some("super") {
        base.pop();
        rest = &rest[1..];
    }
    base.extend(rest.iter().cloned());
    base
}

/// The circles of modules among the files of the crate rooted at `root` (each circle as its
/// files), with a module and its own submodules not counted as reaching each other.
fn circles(root: &Path) -> Vec<Vec<String>> {
    let mut files = Vec::new();
    rust_files(root, &mut files);
    let modules: BTreeMap<Vec<String>, PathBuf> = files.iter().map(|f| (module_of(root, f), f.clone())).collect();
    let mut edges: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = BTreeMap::new();
    for (module, file) in &modules {
        let text = std::fs::read_to_string(file).unwrap();
        for path in named_paths(&text, module) {
            // the longest prefix that is a module of this crate
            let Some(target) = (1..=path.len()).rev().map(|n| path[..n].to_vec()).find(|p| modules.contains_key(p))
            else {
                continue;
            };
            let related = target.starts_with(module) || module.starts_with(&target);
            if !related {
                edges.entry(module.clone()).or_default().insert(target);
            }
        }
    }
    // strongly connected components (Tarjan), those of more than one module are circles
    struct Walk<'a> {
        edges: &'a BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        index: BTreeMap<Vec<String>, usize>,
        low: BTreeMap<Vec<String>, usize>,
        stack: Vec<Vec<String>>,
        on_stack: BTreeSet<Vec<String>>,
        found: Vec<Vec<String>>,
    }
    fn visit(w: &mut Walk, v: &Vec<String>) {
        let n = w.index.len();
        w.index.insert(v.clone(), n);
        w.low.insert(v.clone(), n);
        w.stack.push(v.clone());
        w.on_stack.insert(v.clone());
        for t in w.edges.get(v).cloned().unwrap_or_default() {
            if !w.index.contains_key(&t) {
                visit(w, &t);
                let low = w.low[v].min(w.low[&t]);
                w.low.insert(v.clone(), low);
            } else if w.on_stack.contains(&t) {
                let low = w.low[v].min(w.index[&t]);
                w.low.insert(v.clone(), low);
            }
        }
        if w.low[v] == w.index[v] {
            let mut component = Vec::new();
            while let Some(t) = w.stack.pop() {
                w.on_stack.remove(&t);
                let done = &t == v;
                component.push(t);
                if done {
                    break;
                }
            }
            if component.len() > 1 {
                w.found.push(component.iter().map(|m| format!("crate::{}", m.join("::"))).collect());
            }
        }
    }
    let mut w = Walk {
        edges: &edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        found: Vec::new(),
    };
    for m in modules.keys() {
        if !w.index.contains_key(m) {
            visit(&mut w, m);
        }
    }
    w.found
}

/// The layer crates: every folder under `shared/` with a `Cargo.toml`.
fn crates(repo: &Path) -> Vec<PathBuf> {
    let mut all: Vec<PathBuf> = std::fs::read_dir(repo.join("shared"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("Cargo.toml").is_file())
        .collect();
    all.sort();
    all
}

/// Files over [`MAX_LINES`] lines whose first line gives no reason.
fn long_files(dirs: &[PathBuf]) -> Vec<String> {
    let mut found = Vec::new();
    for dir in dirs {
        let mut files = Vec::new();
        rust_files(dir, &mut files);
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            let lines = text.lines().count();
            let reason = text.lines().next().and_then(|l| l.strip_prefix(LONG_FILE_MARK)).is_some_and(|r| r.len() > 10);
            if lines > MAX_LINES && !reason {
                found.push(format!("{}: {lines} lines, and no `{LONG_FILE_MARK}<why>` first line", f.display()));
            }
        }
    }
    found
}

#[test]
fn no_crate_has_a_circle_of_modules() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let crates = crates(repo);
    assert!(crates.len() >= 8, "the layer crates under shared/: {crates:?}");
    let mut all = Vec::new();
    for c in &crates {
        for circle in circles(c) {
            all.push(format!("{}: {}", c.display(), circle.join(" -> ")));
        }
    }
    let cli = repo.join("services/finstack");
    all.extend(circles(&cli).into_iter().map(|c| format!("{}: {}", cli.display(), c.join(" -> "))));
    assert!(all.is_empty(), "circles:\n{}", all.join("\n"));
}

#[test]
fn no_file_is_over_600_lines_without_a_reason() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dirs: Vec<PathBuf> = ["shared", "services", "tests", "benches"].iter().map(|d| repo.join(d)).collect();
    let found = long_files(&dirs);
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn a_planted_circle_and_a_planted_long_file_are_caught() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("top")).unwrap();
    std::fs::write(root.join("lib.rs"), "pub mod a;\npub mod b;\npub mod top;\npub mod c;\n").unwrap();
    // a -> b through a use group, b -> a through super: a circle
    std::fs::write(root.join("a.rs"), "use crate::{b::Thing, c};\npub struct Other;\n").unwrap();
    std::fs::write(root.join("b.rs"), "// not this: crate::c::X\nuse super::a::Other;\npub struct Thing;\n").unwrap();
    // a folder and its children reaching each other is no circle; c is reached by a alone
    std::fs::write(root.join("top/mod.rs"), "mod view;\npub use view::render;\nuse crate::c::X;\n").unwrap();
    std::fs::write(root.join("top/view.rs"), "use super::*;\npub fn render() { super::helper(); }\n").unwrap();
    std::fs::write(root.join("c.rs"), "pub struct X;\n").unwrap();
    let found = circles(root);
    assert_eq!(found.len(), 1, "{found:?}");
    let mut circle = found[0].clone();
    circle.sort();
    assert_eq!(circle, ["crate::a", "crate::b"]);

    let long = "fn f() {}\n".repeat(MAX_LINES + 1);
    std::fs::write(root.join("long.rs"), &long).unwrap();
    std::fs::write(root.join("explained.rs"), format!("{LONG_FILE_MARK}one table of many rows, read as one.\n{long}"))
        .unwrap();
    let found = long_files(&[root.to_path_buf()]);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("long.rs"), "{found:?}");
}

/// The most bytes README.md may have (issue 35): the README holds today's figures, and
/// docs/history.md the rest (older runs, older builds' figures, timed re-runs).
const MAX_README_BYTES: usize = 25 * 1024;

#[test]
fn the_readme_stays_under_25_kb() {
    let readme = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    let bytes = std::fs::read(&readme).unwrap().len();
    assert!(
        bytes < MAX_README_BYTES,
        "{}: {bytes} bytes, not under {MAX_README_BYTES}: keep the current build's figures there and move \
         older runs, older builds' figures and timed re-runs to docs/history.md",
        readme.display()
    );
}
