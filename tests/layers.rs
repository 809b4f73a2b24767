//! The library's folders are its layers (README, "Architecture"): each may use only the
//! layers listed before it here, so the pure model never reaches for IPC, a process never
//! reaches into the operations above it, and a newcomer can read the tree top-down.
//! Doc comments may link anywhere; code may not.

use std::path::Path;

/// The layers in order: a layer may use those before it.
const LAYERS: [&str; 7] = ["model", "rt", "wire", "data", "stack", "view", "ops"];

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Every line of code under `shared` (the library root) that names a later layer.
fn violations(shared: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for (i, layer) in LAYERS.iter().enumerate() {
        let mut files = Vec::new();
        rust_files(&shared.join(layer), &mut files);
        assert!(!files.is_empty(), "{}/{layer}/ holds the layer's modules", shared.display());
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            for (n, line) in text.lines().enumerate() {
                if line.trim_start().starts_with("//") {
                    continue;
                }
                for later in &LAYERS[i + 1..] {
                    if line.contains(&format!("crate::{later}::")) || line.contains(&format!("crate::{later};")) {
                        found.push(format!("{}:{}: {layer} uses {later}: {}", f.display(), n + 1, line.trim()));
                    }
                }
            }
        }
    }
    found
}

#[test]
fn each_layer_uses_only_the_layers_before_it() {
    let found = violations(&Path::new(env!("CARGO_MANIFEST_DIR")).join("shared"));
    assert!(found.is_empty(), "layer violations:\n{}", found.join("\n"));
}

#[test]
fn a_planted_use_of_a_later_layer_is_caught_and_a_doc_link_is_not() {
    let dir = tempfile::tempdir().unwrap();
    for layer in LAYERS {
        std::fs::create_dir(dir.path().join(layer)).unwrap();
        std::fs::write(dir.path().join(layer).join("mod.rs"), "use crate::model::cycle;\n").unwrap();
    }
    std::fs::write(
        dir.path().join("model/bad.rs"),
        "//! see [`crate::ops::launcher`]\nuse crate::ops::launcher::RunOptions;\n",
    )
    .unwrap();
    let found = violations(dir.path());
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].contains("bad.rs:2: model uses ops"), "{found:?}");
}
