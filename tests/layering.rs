//! The module layering holds: no module of `src/` refers to a module above it
//! (cli → server/train/client → engine/eval → infer → guided → geometric → flow/data/timing →
//! weights/model_info → net → init/pair → plain leaves). Imports are read from the sources.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Layer of each top-level module; a module may only refer to modules of lower layers.
const LAYERS: &[(&str, u32)] = &[
    ("error", 0),
    ("alloc", 0),
    ("device", 0),
    ("threads", 0),
    ("simd", 0),
    ("proto", 0),
    ("schedule", 0),
    ("geometry", 0),
    ("warp", 0),
    ("imageio", 0),
    ("init", 1),
    ("pair", 1),
    ("net", 2),
    ("weights", 3),
    ("model_info", 3),
    ("flow", 4),
    ("data", 2),
    ("timing", 4),
    ("geometric", 5),
    ("guided", 6),
    ("infer", 7),
    ("engine", 8),
    ("eval", 8),
    ("train", 9),
    ("server", 9),
    ("client", 10),
    ("video", 1),
    ("rig", 5),
    ("video_correct", 9),
    ("cli", 11),
];

/// Edges the layers allow but the design forbids: optical flow is independent of the DRSC
/// network (shared init helpers live in `init`).
const FORBIDDEN: &[(&str, &str)] = &[("flow", "net")];

fn rs_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rs_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Top-level modules named in `crate::x` paths and `use crate::{x, y::z}` lists of a source
/// (comments skipped).
fn referenced(src: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in src.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + 7..];
            if let Some(list) = rest.strip_prefix('{') {
                let end = list.find('}').unwrap_or(list.len());
                for item in list[..end].split(',') {
                    let name: String = item
                        .trim()
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                        .collect();
                    if name.starts_with(|c: char| c.is_ascii_lowercase()) {
                        out.insert(name);
                    }
                }
            } else {
                let name: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                if name.starts_with(|c: char| c.is_ascii_lowercase()) {
                    out.insert(name);
                }
            }
        }
    }
    out
}

#[test]
fn no_module_imports_one_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let layer: BTreeMap<&str, u32> = LAYERS.iter().copied().collect();
    let mut files = Vec::new();
    rs_files(&src, &mut files);
    let mut violations = Vec::new();
    let mut seen = BTreeSet::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" || module == "main" {
            continue;
        }
        let Some(&own) = layer.get(module.as_str()) else {
            panic!("src/{module} has no layer in tests/layering.rs: place it");
        };
        seen.insert(module.clone());
        for dep in referenced(&std::fs::read_to_string(f).unwrap()) {
            if dep == module || dep == "self" || dep == "super" {
                continue;
            }
            if FORBIDDEN.contains(&(module.as_str(), dep.as_str())) {
                violations.push(format!(
                    "{} refers to crate::{dep} (forbidden)",
                    rel.display()
                ));
            }
            match layer.get(dep.as_str()) {
                Some(&l) if l < own => {}
                Some(&l) => violations.push(format!(
                    "{} (layer {own}) refers to crate::{dep} (layer {l})",
                    rel.display()
                )),
                None => violations.push(format!("{}: unknown module crate::{dep}", rel.display())),
            }
        }
    }
    assert!(seen.len() > 15, "only {} modules found", seen.len());
    assert!(
        violations.is_empty(),
        "layering violations:\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_reference_reader_sees_use_lists_and_paths() {
    let r = referenced(
        "use crate::{infer::Correct, Error};\nlet x = crate::engine::Job; // crate::cli\n",
    );
    assert_eq!(
        r.into_iter().collect::<Vec<_>>(),
        vec!["engine".to_string(), "infer".to_string()]
    );
}
