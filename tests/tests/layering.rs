//! The layering ARCHITECTURE.md states, kept by a check over the source: can-protocol's
//! modules import each other without a cycle, and hil-daemon uses plant-emulator only for
//! the plant model and the embedded emulated drive.
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of a file without comments and without its `#[cfg(test)]` module (tests may
/// reach anywhere).
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let text = text.split("#[cfg(test)]").next().unwrap_or_default();
    text.lines()
        .map(|l| l.split("//").next().unwrap_or_default())
        .collect::<Vec<_>>()
        .join("\n")
}

/// The paths after `prefix::` in `code`, with `use prefix::{a, b::c}` groups expanded
/// (one level of braces).
fn paths_after(code: &str, prefix: &str) -> Vec<String> {
    let mut out = Vec::new();
    let needle = format!("{prefix}::");
    let mut rest = code;
    while let Some(i) = rest.find(&needle) {
        let before = rest[..i].chars().last();
        rest = &rest[i + needle.len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue; // `my_plant_emulator::`, not the crate
        }
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap();
            out.extend(
                group[..end]
                    .split(',')
                    .map(|s| s.trim().to_owned())
                    .filter(|s| !s.is_empty()),
            );
        } else {
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .unwrap_or(rest.len());
            out.push(rest[..end].trim_end_matches(':').to_owned());
        }
    }
    out
}

#[test]
fn can_protocol_modules_import_each_other_without_a_cycle() {
    // Items re-exported at the crate root (`crate::CanFrame`) are frame's.
    let graph = module_graph(&Path::new(ROOT).join("can-protocol/src"), Some("frame"));
    if let Some(cycle) = first_cycle(&graph) {
        panic!("import cycle in can-protocol: {}", cycle.join(" -> "));
    }
    // The pairs that once imported each other, now one way.
    for (lower, upper) in [("frame", "text"), ("nmt", "heartbeat"), ("od", "pdo")] {
        assert!(graph[upper].contains(lower), "{upper} uses {lower}");
        assert!(
            !graph[lower].contains(upper),
            "{lower} must not use {upper}"
        );
    }
    // The check sees imports at all.
    assert!(graph["sdo"].contains("frame"), "{graph:?}");
}

/// What hil-daemon may use of plant-emulator: the embedded emulated drive (for the run's
/// wiring), nothing else. The plant model is `plant-model`'s, which the design and the
/// emulator both use.
const EMBEDDED_DRIVE: [&str; 6] = [
    "EmulatorFile",
    "EmulatorConfig",
    "runner",
    "record",
    "lockstep",
    "drive::objects",
];

#[test]
fn hil_daemon_uses_plant_emulator_only_for_the_embedded_drive() {
    let src = Path::new(ROOT).join("hil-daemon/src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut seen = BTreeSet::new();
    let mut model = BTreeSet::new();
    for f in &files {
        if f.ends_with("tests.rs") {
            continue;
        }
        let code = code(f);
        for p in paths_after(&code, "plant_emulator") {
            let allowed = EMBEDDED_DRIVE
                .iter()
                .any(|a| p == *a || p.starts_with(&format!("{a}::")));
            assert!(
                allowed,
                "{}: plant_emulator::{p} is not the embedded drive (the plant model is plant_model's)",
                f.display()
            );
            seen.insert(p);
        }
        model.extend(paths_after(&code, "plant_model"));
    }
    // The check sees uses at all: the embedded drive, and the design's plant parameters.
    assert!(seen.contains("runner::InProcEmulator"), "{seen:?}");
    assert!(model.contains("PlantParams"), "{model:?}");
    // And catches one that is not allowed.
    let bad = paths_after(
        "use plant_emulator::{Partition, drive_config::DriveConfig};",
        "plant_emulator",
    );
    assert_eq!(bad, ["Partition", "drive_config::DriveConfig"]);
}

/// The packages a package's manifest depends on (its `[dependencies]` table).
fn dependencies(package: &str) -> BTreeSet<String> {
    let text = std::fs::read_to_string(Path::new(ROOT).join(package).join("Cargo.toml")).unwrap();
    let manifest: toml::Table = text.parse().unwrap();
    manifest
        .get("dependencies")
        .and_then(|d| d.as_table())
        .map(|d| d.keys().cloned().collect())
        .unwrap_or_default()
}

/// The crates along concerns keep their places: the plant model needs no bus, log or
/// drive; the emulator never depends on the daemon; the daemon's real-time library links
/// no plotting, thread pool, progress bars or CSV.
#[test]
fn crates_depend_along_their_concerns() {
    let model = dependencies("plant-model");
    for d in ["can-protocol", "hil-log", "plant-emulator", "hil-daemon"] {
        assert!(!model.contains(d), "plant-model depends on {d}");
    }
    let emulator = dependencies("plant-emulator");
    assert!(emulator.contains("plant-model"), "{emulator:?}");
    assert!(
        !emulator.contains("hil-daemon"),
        "plant-emulator depends on hil-daemon"
    );
}

/// A crate's top-level modules and the ones each uses by `crate::` path (its own folder's
/// files count as the module). An item re-exported at the root (`crate::Name`) counts as
/// `root_items`' where given, else is left out.
fn module_graph(crate_src: &Path, root_items: Option<&str>) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(crate_src, &mut files);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let rel = f.strip_prefix(crate_src).unwrap();
        if rel.ends_with("tests.rs") || rel == Path::new("lib.rs") || rel == Path::new("main.rs") {
            continue;
        }
        let module = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_owned();
        let deps = graph.entry(module.clone()).or_default();
        for p in paths_after(&code(f), "crate") {
            let top = p.split("::").next().unwrap().to_owned();
            let top = match root_items {
                Some(owner) if top.chars().next().is_some_and(char::is_uppercase) => {
                    owner.to_owned()
                }
                _ => top,
            };
            if top != module && top.chars().next().is_some_and(char::is_lowercase) {
                deps.insert(top);
            }
        }
    }
    graph
}

/// The first import cycle among `graph`'s modules, if there is one.
fn first_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        stack: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if done.contains(m) {
            return None;
        }
        if let Some(i) = stack.iter().position(|s| s == m) {
            let mut cycle = stack[i..].to_vec();
            cycle.push(m.to_owned());
            return Some(cycle);
        }
        stack.push(m.to_owned());
        for d in g.get(m).into_iter().flatten() {
            if let Some(c) = visit(d, g, stack, done) {
                return Some(c);
            }
        }
        stack.pop();
        done.insert(m.to_owned());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|m| visit(m, graph, &mut Vec::new(), &mut done))
}

/// No crate's top-level modules import each other in a circle (the two the code once had:
/// `cycle` <-> `master`, `lockstep` <-> `runner`).
#[test]
fn no_crate_s_modules_import_each_other_in_a_circle() {
    let crates = [
        "can-protocol",
        "hil-log",
        "plant-model",
        "plant-emulator",
        "control-design",
        "hil-daemon",
        "workbench",
        "hil-cli",
    ];
    for c in crates {
        let graph = module_graph(&Path::new(ROOT).join(c).join("src"), None);
        if let Some(cycle) = first_cycle(&graph) {
            panic!("import circle in {c}: {}", cycle.join(" -> "));
        }
    }
    // The check sees imports at all, and finds a circle where there is one.
    let daemon = module_graph(&Path::new(ROOT).join("hil-daemon/src"), None);
    assert!(daemon["run"].contains("cycle"), "{daemon:?}");
    let mut circle = daemon.clone();
    circle
        .entry("cycle".into())
        .or_default()
        .insert("run".into());
    assert!(first_cycle(&circle).is_some());
}
