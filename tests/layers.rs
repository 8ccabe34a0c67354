//! The import rule of ARCHITECTURE.md, read from the code: every top-level module of `src/`
//! imports (`crate::x` or `use crate::{x, ..}`) only modules of a lower layer, never its own
//! layer's siblings upward or any layer above. Comments are ignored.

use std::collections::BTreeMap;
use std::path::Path;

/// Layer of every top-level module; lower numbers sit lower. Modules in one layer may not import
/// each other unless listed in [`SIDEWAYS`].
const LAYERS: &[(&str, u8)] = &[
    ("io", 0),
    ("lanes", 0),
    ("philox", 0),
    ("plot", 0),
    ("progress", 0),
    ("sensor", 1),
    ("mounting", 1),
    ("fieldpoints", 1),
    ("dataset", 2),
    ("stages", 3),
    ("cpu", 4),
    ("gpu", 4),
    ("engine", 5),
    ("detect", 6),
    ("peakfit", 6),
    ("estimate", 7),
    ("render", 6),
    ("bench", 8),
    ("calibrate", 8),
    ("ekf", 8),
    ("precision", 8),
    ("widthfit", 8),
    ("sweep", 9),
    ("cli", 10),
];

/// Imports within one layer that the design allows (one direction only).
const SIDEWAYS: &[(&str, &str)] = &[("plot", "io"), ("sensor", "mounting"), ("fieldpoints", "sensor")];

/// The file without comments and without its `#[cfg(test)]` module (tests may reach sideways).
fn strip_comments(text: &str) -> String {
    let code = text.split("#[cfg(test)]\nmod tests").next().unwrap_or("");
    code.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// Top-level modules named after `crate::` in `text` (paths and `use crate::{a, b::c}` groups).
fn imports(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("crate::") {
        rest = &rest[i + 7..];
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                let name: String = item.trim().chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                if !name.is_empty() {
                    out.push(name);
                }
            }
        } else {
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            out.push(name);
        }
    }
    out
}

fn walk(dir: &Path, files: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            walk(&p, files);
        } else if p.extension().is_some_and(|x| x == "rs") {
            files.push(p);
        }
    }
}

#[test]
fn modules_import_only_downward() {
    let layer: BTreeMap<&str, u8> = LAYERS.iter().copied().collect();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    walk(&src, &mut files);
    let mut bad = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if top == "lib" || top == "main" {
            continue;
        }
        let Some(&mine) = layer.get(top.as_str()) else {
            bad.push(format!("{}: module `{top}` has no layer in tests/layers.rs", rel.display()));
            continue;
        };
        let text = strip_comments(&std::fs::read_to_string(f).unwrap());
        for m in imports(&text) {
            if m == top || m == "Sensor" {
                // `crate::Sensor` is the re-export of `sensor::Sensor` (layer 1).
                if m == "Sensor" && mine < 1 {
                    bad.push(format!("{}: imports Sensor from below its layer", rel.display()));
                }
                continue;
            }
            let Some(&theirs) = layer.get(m.as_str()) else { continue };
            let sideways = theirs == mine && SIDEWAYS.contains(&(top.as_str(), m.as_str()));
            if theirs > mine || (theirs == mine && !sideways) {
                bad.push(format!("{} (layer {mine}) imports `{m}` (layer {theirs})", rel.display()));
            }
        }
    }
    bad.sort();
    bad.dedup();
    assert!(bad.is_empty(), "imports against the layer rule:\n{}", bad.join("\n"));
}

#[test]
fn the_scanner_reads_paths_and_groups() {
    let t = "use crate::sensor::{A, B};\nuse crate::{io::num, plot};\nlet x = crate::gpu::Gpu::new();";
    assert_eq!(imports(t), ["sensor", "io", "plot", "gpu"]);
    assert_eq!(imports(&strip_comments("// crate::cli\nuse crate::io;")), ["io"]);
}
