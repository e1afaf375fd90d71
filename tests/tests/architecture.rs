//! `docs/ARCHITECTURE.md`'s crate map names, for every workspace crate, the workspace crates it
//! depends on; `cargo metadata` says what they are. The two must agree.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

/// Workspace crates (`srpo-*`) named in `text`.
fn crate_names(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(at) = rest.find("srpo-") {
        let tail = &rest[at..];
        let end = tail
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
            .unwrap_or(tail.len());
        out.insert(tail[..end].trim_end_matches('-').to_string());
        rest = &tail[end..];
    }
    out
}

#[test]
fn the_crate_map_names_every_internal_dependency() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let doc = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md"))
        .unwrap_or_else(|e| panic!("docs/ARCHITECTURE.md: {e}"));
    // rows `| `crate` (`dir/`) | job | depends on |`
    let mut documented: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in doc.lines().filter(|l| l.starts_with("| `srpo-")) {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let name = cells[1].split('`').nth(1).unwrap_or_default().to_string();
        let deps = crate_names(cells.get(3).copied().unwrap_or_default());
        documented.insert(name, deps);
    }
    let out = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(&root)
        .output()
        .unwrap_or_else(|e| panic!("cargo metadata: {e}"));
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("cargo metadata: {e}"));
    let mut problems = Vec::new();
    for pkg in meta["packages"].as_array().into_iter().flatten() {
        let name = pkg["name"].as_str().unwrap_or_default();
        let actual: BTreeSet<String> = pkg["dependencies"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|d| d["kind"].is_null()) // normal dependencies
            .filter_map(|d| d["name"].as_str())
            .filter(|d| d.starts_with("srpo-"))
            .map(str::to_string)
            .collect();
        match documented.get(name) {
            None => problems.push(format!("{name} has no row in the crate map")),
            Some(doc) if doc != &actual => problems.push(format!(
                "{name}: the map says {doc:?}, Cargo.toml says {actual:?}"
            )),
            Some(_) => {}
        }
    }
    assert!(
        problems.is_empty(),
        "docs/ARCHITECTURE.md is out of date:\n{}",
        problems.join("\n")
    );
}
