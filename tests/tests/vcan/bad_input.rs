//! Bad input on the command line and in files, with the live interface there: each case
//! is a clear error naming what was wrong, a non-zero exit, and no output file left behind
//! as if it were complete, from both binaries.

use hil_tests::{Scratch, refused, vcan_iface};

const EXP2: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/paper-exp2.toml");

#[test]
#[ignore = "needs a vcan interface: run tests/run.sh"]
fn bad_configs_and_flags_are_refused_by_both_binaries() {
    let dir = Scratch::new("bad-input");
    let mcap = dir.join("never.mcap");
    let m = mcap.to_str().expect("utf-8");
    let iface = vcan_iface();
    let paper = std::fs::read_to_string(EXP2).expect("config");
    // (what, the config, what the error must name, does the emulator check it too). The
    // emulator reads the same file but checks only its own sections ([plant], [drive],
    // [emulator], cycle.period_us); the daemon checks everything.
    let files = [
        (
            "unknown key in the daemon's section",
            paper.replace("period_us = 1000", "period_us = 1000\nperiod_ms = 1"),
            "period_ms",
            false,
        ),
        (
            "unknown key in the plant's section",
            paper.replace("j_m_kgm2 = 0.01", "j_m_kgm2 = 0.01\nj_m_kg = 0.01"),
            "j_m_kg",
            true,
        ),
        (
            "missing required value",
            paper.replace("period_us = 1000", ""),
            "period_us",
            false,
        ),
        (
            "negative inertia",
            paper.replace("j_m_kgm2 = 0.01", "j_m_kgm2 = -0.01"),
            "j_m_kgm2",
            true,
        ),
        (
            "period of 0",
            paper.replace("period_us = 1000", "period_us = 0"),
            "period_us",
            true,
        ),
    ];
    for (what, text, needle, emulator_too) in &files {
        assert_ne!(text, &paper, "{what}: the case edits the config");
        let path = dir.join("bad.toml");
        std::fs::write(&path, text).expect("write config");
        let c = path.to_str().expect("utf-8");
        refused(
            "hil-daemon",
            &["run", "--config", c, "--iface", &iface, "--mcap", m],
            needle,
            &mcap,
        );
        if *emulator_too {
            refused(
                "plant-emulator",
                &["--config", c, "--iface", &iface, "--mcap", m],
                needle,
                &mcap,
            );
        }
    }
    for bad_node in ["0", "128"] {
        refused(
            "hil-daemon",
            &[
                "run",
                "--config",
                EXP2,
                "--iface",
                &iface,
                "--node-id",
                bad_node,
                "--mcap",
                m,
            ],
            bad_node,
            &mcap,
        );
        refused(
            "plant-emulator",
            &[
                "--config",
                EXP2,
                "--iface",
                &iface,
                "--node-id",
                bad_node,
                "--mcap",
                m,
            ],
            bad_node,
            &mcap,
        );
    }
    for args in [
        vec![
            "run",
            "--config",
            EXP2,
            "--iface",
            "nosuchcan7",
            "--mcap",
            m,
        ],
        vec![
            "run", "--config", EXP2, "--iface", &iface, "--pace", "fast", "--mcap", m,
        ],
    ] {
        let needle = if args.contains(&"fast") {
            "fast"
        } else {
            "nosuchcan7"
        };
        refused("hil-daemon", &args, needle, &mcap);
    }
    refused(
        "plant-emulator",
        &["--config", EXP2, "--iface", "nosuchcan7", "--mcap", m],
        "nosuchcan7",
        &mcap,
    );
    refused(
        "plant-emulator",
        &[
            "--config", EXP2, "--iface", &iface, "--clock", "lunar", "--mcap", m,
        ],
        "lunar",
        &mcap,
    );
    // An MCAP that is not an MCAP: analyze names the file; --plot writes no figure.
    let notes = dir.join("notes.mcap");
    std::fs::write(&notes, b"this is a text file, not an MCAP").expect("write");
    let png = dir.join("never.png");
    refused(
        "hil-daemon",
        &[
            "analyze",
            notes.to_str().expect("utf-8"),
            "--plot",
            png.to_str().expect("utf-8"),
        ],
        "notes.mcap",
        &png,
    );
}
