#![allow(clippy::unwrap_used)] // helpers of tests: a failed unwrap is a failed test
//! The EDS plant-emulator exports, read by python canopen (`import_od`), the reader people
//! use: the same objects, names, types, access, defaults and limits as our own reader
//! finds. For the built-in drive and for the drive of each vendor fixture.
//!
//! Needs `python3` with the `canopen` package (`tests/run.sh` installs it).

use std::collections::BTreeMap;
use std::process::Command;

use can_protocol::NodeId;
use can_protocol::eds::Eds;
use can_protocol::od::Value;
use hil_tests::{Scratch, bin_path};
use serde_json::Value as Json;

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp1.toml");
const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/eds");
const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/interop/eds_objects.py");

fn export(out: &std::path::Path, node: u8, eds: Option<&str>) {
    let mut cmd = Command::new(bin_path("plant-emulator"));
    cmd.args([
        "--config",
        CONFIG,
        "--node-id",
        &node.to_string(),
        "--export-eds",
    ])
    .arg(out);
    if let Some(e) = eds {
        cmd.arg("--eds").arg(format!("{FIXTURES}/{e}"));
    }
    let o = cmd.output().expect("run plant-emulator");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// python canopen's view: (index, sub) -> the JSON line of eds_objects.py.
fn canopen_view(path: &std::path::Path, node: u8) -> BTreeMap<(u16, u8), Json> {
    let o = Command::new("python3")
        .arg(SCRIPT)
        .arg(path)
        .arg(node.to_string())
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "python canopen could not read {} (is `canopen` installed? tests/run.sh installs it): {}",
        path.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| {
            let v: Json = serde_json::from_str(l).expect("JSON line");
            (
                (
                    v["index"].as_u64().unwrap() as u16,
                    v["sub"].as_u64().unwrap() as u8,
                ),
                v,
            )
        })
        .collect()
}

fn check(name: &str, eds: Option<&str>, node: u8) {
    let dir = Scratch::new(&format!("eds-interop-{name}"));
    let path = dir.join(format!("{name}.eds"));
    export(&path, node, eds);
    let text = std::fs::read_to_string(&path).unwrap();
    let ours = Eds::parse(&text).unwrap();
    assert!(ours.warnings.is_empty(), "{:?}", ours.warnings);
    let (od, _) = ours.to_dictionary(NodeId::new(node).unwrap());
    let theirs = canopen_view(&path, node);
    let keys: Vec<(u16, u8)> = od.iter().map(|(k, _)| k).collect();
    assert_eq!(
        keys,
        theirs.keys().copied().collect::<Vec<_>>(),
        "{name}: the same objects and sub-indices"
    );
    for ((i, s), e) in od.iter() {
        let t = &theirs[&(i, s)];
        let at = format!("{name} 0x{i:04X}:{s:02X}");
        assert_eq!(t["name"].as_str().unwrap(), e.name, "{at} name");
        assert_eq!(
            t["data_type"].as_u64().unwrap(),
            u64::from(e.data_type().code()),
            "{at} data type"
        );
        assert_eq!(
            t["access"].as_str().unwrap(),
            e.access.as_str(),
            "{at} access"
        );
        assert_eq!(
            t["pdo_mappable"].as_bool().unwrap(),
            e.pdo_mappable,
            "{at} PDO mapping"
        );
        match &e.value {
            Value::VisibleString(v) if v.is_empty() => {}
            Value::VisibleString(v) => assert_eq!(t["default"].as_str(), Some(v.as_str()), "{at}"),
            Value::OctetString(_) | Value::Domain(_) | Value::Real32(_) => {}
            v => assert_eq!(t["default"].as_i64(), v.as_i64(), "{at} default"),
        }
        assert_eq!(t["min"].as_i64(), e.min, "{at} low limit");
        assert_eq!(t["max"].as_i64(), e.max, "{at} high limit");
    }
    eprintln!(
        "{name}: {} entries read alike by python canopen",
        keys.len()
    );
}

#[test]
fn built_in_drive_eds_reads_in_python_canopen() {
    check("builtin", None, 1);
    check("builtin-node5", None, 5);
}

#[test]
fn vendor_drive_eds_exports_read_in_python_canopen() {
    check("epos4", Some("maxon-epos4-50-5.eds"), 1);
    check("c5e", Some("nanotec-c5e-2-09.eds"), 3);
    check("ipos", Some("technosoft-ipos-d-v1.04.eds"), 1);
}
