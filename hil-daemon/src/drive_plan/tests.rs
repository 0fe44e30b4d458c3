use super::*;
use can_protocol::drive_config::ExpectedIdentity;
use plant_emulator::drive::objects;

macro_rules! fixture {
    ($name:literal) => {
        include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/fixtures/eds/",
            $name
        ))
    };
}

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

fn input<'a>(drive: &'a DriveConfig, keys: &'a BTreeSet<String>) -> PlanInput<'a> {
    PlanInput {
        node: node(drive.node_id),
        master: node(127),
        drive,
        drive_keys: keys,
        period_us: 1000,
        sync_producer: true,
        drive_heartbeat_ms: 100,
        master_heartbeat_ms: 100,
    }
}

fn keys(k: &[&str]) -> BTreeSet<String> {
    k.iter().map(|s| (*s).to_owned()).collect()
}

fn eds_facts(text: &str, n: u8) -> DriveFacts {
    DriveFacts::from_eds(&Eds::parse(text).unwrap(), node(n), "test")
}

/// The facts of the built-in emulated drive, as its own dictionary gives them.
fn builtin_facts() -> DriveFacts {
    let d = DriveConfig::default();
    let od = objects::dictionary(node(1), &d, 1000);
    DriveFacts {
        entries: od
            .iter()
            .map(|(k, e)| {
                (
                    k,
                    Fact {
                        value: e.value.as_i64(),
                        writable: Some(e.access.writable()),
                        ..Fact::default()
                    },
                )
            })
            .collect(),
        source: "built-in".into(),
        from_drive: true,
    }
}

#[test]
fn the_built_in_drive_needs_no_fallback() {
    let d = DriveConfig::default();
    let k = keys(&[]);
    let p = plan(&input(&d, &k), &builtin_facts());
    assert!(p.usable(), "{:?}", p.missing);
    assert!(p.fallbacks.is_empty(), "{:?}", p.fallbacks);
    assert!(p.warnings.is_empty(), "{:?}", p.warnings);
    assert_eq!(p.scaling.rated_torque_nm, 10.0);
    assert_eq!(p.scaling.max_torque_permille, 3000);
    // Target torque 0 comes before the mode, the mode last.
    let at = |i: u16| p.writes.iter().position(|w| w.index == i).unwrap();
    assert!(at(0x6071) < at(0x1600));
    assert_eq!(p.writes.last().unwrap().index, 0x6060);
    assert!(
        p.writes
            .iter()
            .any(|w| w.index == 0x1006 && w.value == Value::U32(1000))
    );
}

#[test]
fn a_follower_tells_its_drive_the_sync_period_as_a_producer_does() {
    // The drive consumes SYNC either way: 0x1006 (its SYNC watch) and 0x60C2 (its
    // interpolation) are its own, whoever produces the SYNC.
    let d = DriveConfig::default();
    let k = keys(&[]);
    let mut i = input(&d, &k);
    i.sync_producer = false;
    i.period_us = 2000;
    let p = plan(&i, &builtin_facts());
    assert!(
        p.writes
            .iter()
            .any(|w| w.index == 0x1006 && w.value == Value::U32(2000)),
        "{:?}",
        p.writes
    );
    let producer = plan(&input(&d, &k), &builtin_facts());
    let indices = |p: &Plan| {
        p.writes
            .iter()
            .map(|w| (w.index, w.sub))
            .collect::<Vec<_>>()
    };
    assert_eq!(indices(&p), indices(&producer));
}

#[test]
fn remap_follows_cia_301_keeping_bit_30() {
    let d = DriveConfig::default();
    let k = keys(&[]);
    let p = plan(&input(&d, &k), &builtin_facts());
    let tpdo1: Vec<(u16, u8, Value)> = p
        .writes
        .iter()
        .filter(|w| w.why == "TPDO1 remap")
        .map(|w| (w.index, w.sub, w.value.clone()))
        .collect();
    assert_eq!(
        tpdo1,
        vec![
            (0x1800, 1, Value::U32(0xC000_0181)),
            (0x1A00, 0, Value::U8(0)),
            (0x1A00, 1, Value::U32(0x6041_0010)),
            (0x1A00, 2, Value::U32(0x6064_0020)),
            (0x1A00, 3, Value::U32(0x6077_0010)),
            (0x1A00, 0, Value::U8(3)),
            (0x1800, 2, Value::U8(1)),
            (0x1800, 1, Value::U32(0x4000_0181)),
        ]
    );
    // Nanotec's TPDO1 allows RTR (bit 30 clear): it stays clear.
    let d = DriveConfig {
        node_id: 3,
        ..DriveConfig::default()
    };
    let k = keys(&["rated_torque_mnm"]);
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("nanotec-c5e-2-09.eds"), 3),
    );
    assert!(
        p.writes
            .iter()
            .any(|w| (w.index, w.sub, &w.value) == (0x1800, 1, &Value::U32(0x183)))
    );
}

#[test]
fn epos4_usable_with_its_fallbacks() {
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        ..DriveConfig::default()
    };
    let k = keys(&["velocity_unit", "max_torque_permille"]);
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("maxon-epos4-50-5.eds"), 1),
    );
    assert!(p.usable(), "{:?}", p.missing);
    assert!(
        p.fallbacks
            .iter()
            .any(|f| f.contains("no 0x1006") && f.contains("0x60C2"))
    );
    assert!(p.fallbacks.iter().any(|f| f.contains("no 0x6072")));
    assert!(!p.writes.iter().any(|w| w.index == 0x1006));
    assert!(
        p.writes
            .iter()
            .any(|w| w.index == 0x60C2 && w.sub == 2 && w.value == Value::I8(-3))
    );
    // 0.001 rpm where 0x60A9 is writable.
    assert!(
        p.writes
            .iter()
            .any(|w| w.index == 0x60A9 && w.value == Value::U32(0xFDB4_4700))
    );
    assert!((p.scaling.velocity_units_per_rad_s - 60_000.0 / std::f64::consts::TAU).abs() < 1e-9);
    // No event-timer sub-index on its TPDOs: none written.
    assert!(!p.writes.iter().any(|w| w.index == 0x1800 && w.sub == 5));
    // Without the config key for the missing 0x6072, the key to set is named.
    let k = keys(&["velocity_unit"]);
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("maxon-epos4-50-5.eds"), 1),
    );
    assert!(
        p.missing
            .iter()
            .any(|m| m.contains("drive.max_torque_permille")),
        "{:?}",
        p.missing
    );
}

#[test]
fn c5e_usable_torque_limit_raised_other_pdos_disabled() {
    let d = DriveConfig {
        node_id: 3,
        write_max_torque_permille: Some(3000),
        ..DriveConfig::default()
    };
    let k = keys(&["rated_torque_mnm"]);
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("nanotec-c5e-2-09.eds"), 3),
    );
    assert!(p.usable(), "{:?}", p.missing);
    assert!(p.fallbacks.iter().any(|f| f.contains("no 0x6076")));
    assert!(
        p.writes
            .iter()
            .any(|w| w.index == 0x6072 && w.value == Value::U16(3000))
    );
    assert_eq!(p.scaling.max_torque_permille, 3000);
    for i in [0x1401u16, 0x1402, 0x1403, 0x1802, 0x1803] {
        assert!(
            p.writes
                .iter()
                .any(|w| w.index == i && w.why.contains("disabled")),
            "0x{i:04X}"
        );
    }
    // Without raising it, the factory 100 per mille is kept, and said to be too low.
    let d = DriveConfig {
        node_id: 3,
        ..DriveConfig::default()
    };
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("nanotec-c5e-2-09.eds"), 3),
    );
    assert_eq!(p.scaling.max_torque_permille, 100);
    assert!(
        p.warnings.iter().any(|w| w.contains("1.00 Nm")),
        "{:?}",
        p.warnings
    );
    // Without drive.rated_torque_mnm there is no torque scale: the key is named.
    let p = plan(
        &input(&d, &keys(&[])),
        &eds_facts(fixture!("nanotec-c5e-2-09.eds"), 3),
    );
    assert!(
        p.missing
            .iter()
            .any(|m| m.contains("drive.rated_torque_mnm"))
    );
}

#[test]
fn ipos_refused_naming_0x6502() {
    let d = DriveConfig::default();
    let k = keys(&["rated_torque_mnm", "max_torque_permille"]);
    let p = plan(
        &input(&d, &k),
        &eds_facts(fixture!("technosoft-ipos-d-v1.04.eds"), 1),
    );
    assert!(!p.usable());
    assert_eq!(p.missing.len(), 1, "{:?}", p.missing);
    assert!(p.missing[0].contains("0x6502") && p.missing[0].contains("0x001F0065"));
    assert!(p.warnings.iter().any(|w| w.contains("no 0x1016")));
}

#[test]
fn identity_policy_warns_or_refuses() {
    let mut d = DriveConfig {
        expect: Some(ExpectedIdentity {
            device_type: None,
            vendor_id: Some(0x26C),
            product_code: None,
            revision: None,
            policy: IdentityPolicy::Warn,
        }),
        ..DriveConfig::default()
    };
    let k = keys(&[]);
    let p = plan(&input(&d, &k), &builtin_facts());
    assert!(p.usable());
    assert!(
        p.warnings
            .iter()
            .any(|w| w.contains("0x1018:01") && w.contains("0x0000026C"))
    );
    if let Some(e) = &mut d.expect {
        e.policy = IdentityPolicy::Refuse;
    }
    let p = plan(&input(&d, &k), &builtin_facts());
    assert!(
        p.missing
            .iter()
            .any(|m| m.contains("drive.expect.vendor_id"))
    );
}

#[test]
fn velocity_from_position_and_coarse_units() {
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        velocity_prefix: Some(0),
        ..DriveConfig::default()
    };
    let k = keys(&[]);
    let p = plan(&input(&d, &k), &builtin_facts());
    assert!(
        p.warnings.iter().any(|w| w.contains("coarse")),
        "{:?}",
        p.warnings
    );
    assert!(p.fallbacks.iter().any(|f| f.contains("no 0x60A9")));
    let d = DriveConfig {
        velocity_feedback: VelocitySource::Position,
        ..d
    };
    let p = plan(&input(&d, &k), &builtin_facts());
    assert!(p.scaling.velocity_from_position);
    assert!(!p.warnings.iter().any(|w| w.contains("coarse")));
}

#[test]
fn a_sync_window_is_turned_off() {
    let d = DriveConfig::default();
    let k = keys(&[]);
    let with_window = |us: i64, writable: bool| {
        let mut f = builtin_facts();
        f.entries.insert(
            (0x1007, 0),
            Fact {
                value: Some(us),
                writable: Some(writable),
                ..Fact::default()
            },
        );
        plan(&input(&d, &k), &f)
    };
    let sync_window = |p: &Plan| {
        p.writes
            .iter()
            .filter(|w| w.index == 0x1007)
            .map(|w| w.value.clone())
            .collect::<Vec<_>>()
    };
    // The built-in drive's window is 0 (none), as a drive leaves its factory: untouched.
    assert!(sync_window(&plan(&input(&d, &k), &builtin_facts())).is_empty());
    // 200 us (a commissioning tool's), or as long as the period (1000 us): 0, none (the
    // safe stop's command comes just before the next SYNC, after either).
    for us in [200, 1000] {
        let p = with_window(us, true);
        assert_eq!(sync_window(&p), [Value::U32(0)], "{us} us");
        assert!(p.warnings.is_empty(), "{:?}", p.warnings);
    }
    // Read-only: said, not written.
    let p = with_window(200, false);
    assert!(sync_window(&p).is_empty());
    assert!(
        p.warnings
            .iter()
            .any(|w| w.contains("0x1007") && w.contains("200 us")),
        "{:?}",
        p.warnings
    );
}

#[test]
fn the_daemons_watch_goes_into_its_own_or_a_free_consumer_entry() {
    // EPOS4: two 0x1016 entries.
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        ..DriveConfig::default()
    };
    let k = keys(&["velocity_unit", "max_torque_permille"]);
    let with = |entries: [u32; 2]| {
        let mut f = eds_facts(fixture!("maxon-epos4-50-5.eds"), 1);
        assert_eq!(f.value(0x1016, 0), Some(2));
        for (sub, v) in [1u8, 2].into_iter().zip(entries) {
            f.entries.get_mut(&(0x1016, sub)).unwrap().value = Some(i64::from(v));
        }
        plan(&input(&d, &k), &f)
    };
    let ours = 0x007F_012C; // node 127 within 300 ms: the daemon's, at 3 x 100 ms
    let watch = |p: &Plan| {
        let w: Vec<_> = p.writes.iter().filter(|w| w.index == 0x1016).collect();
        assert_eq!(w.len(), 1, "{:?}", p.writes);
        (w[0].sub, w[0].value.clone())
    };
    let warned = |p: &Plan, needle: &str| p.warnings.iter().any(|w| w.contains(needle));
    // Both free: the first.
    let p = with([0, 0]);
    assert_eq!(watch(&p), (1, Value::U32(ours)));
    assert!(!warned(&p, "0x1016"), "{:?}", p.warnings);
    // A PLC (node 10) in the first: the second, and the PLC's watch said.
    let p = with([0x000A_01F4, 0]);
    assert_eq!(watch(&p).0, 2);
    assert!(
        warned(&p, "also watches node 10's heartbeat (0x1016:01, 500 ms)"),
        "{:?}",
        p.warnings
    );
    // The daemon's own from an earlier run, in the second: that one again.
    let p = with([0x000A_01F4, 0x007F_0064]);
    assert_eq!(watch(&p), (2, Value::U32(ours)));
    // Both taken by others: the first is replaced, and the warning says whose.
    let p = with([0x000A_01F4, 0x000B_01F4]);
    assert_eq!(watch(&p).0, 1);
    assert!(
        warned(
            &p,
            "no free entry: sub 1's watch of node 10's heartbeat is replaced"
        ),
        "{:?}",
        p.warnings
    );
    assert!(
        warned(&p, "also watches node 11's heartbeat"),
        "{:?}",
        p.warnings
    );
}

#[test]
fn halt_left_set_is_cleared_just_before_the_mode() {
    let d = DriveConfig::default();
    let k = keys(&[]);
    let with_controlword = |word: i64| {
        let mut f = builtin_facts();
        f.entries.insert(
            (0x6040, 0),
            Fact {
                value: Some(word),
                writable: Some(true),
                ..Fact::default()
            },
        );
        plan(&input(&d, &k), &f)
    };
    // Halt (bit 8) left set, with enable operation or alone: 0 (disable voltage), the
    // write before the mode.
    for word in [0x0100, 0x010F] {
        let p = with_controlword(word);
        let n = p.writes.len();
        assert_eq!(p.writes[n - 1].index, 0x6060, "0x{word:04X}");
        assert_eq!(
            (p.writes[n - 2].index, &p.writes[n - 2].value),
            (0x6040, &Value::U16(0)),
            "0x{word:04X}"
        );
        assert!(
            p.writes[n - 2].why.contains("bit 8"),
            "{}",
            p.writes[n - 2].why
        );
        assert!(
            p.warnings
                .iter()
                .any(|w| w.contains("halt (bit 8) left set")),
            "{:?}",
            p.warnings
        );
    }
    // Without halt (as the built-in drive boots, 0): not written.
    for p in [
        with_controlword(0x000F),
        plan(&input(&d, &k), &builtin_facts()),
    ] {
        assert!(p.writes.iter().all(|w| w.index != 0x6040), "{:?}", p.writes);
        assert!(p.warnings.is_empty(), "{:?}", p.warnings);
    }
}

/// The facts of maxon's EPOS4 EDS with the motor data of an EPOS4 50/15's DCF: nominal
/// current 4 760 mA, torque constant 107 746 uNm/A, and 0x6076 = `rated` uNm.
fn epos4_50_15(rated: i64, torque_constant: i64) -> DriveFacts {
    let mut f = eds_facts(fixture!("maxon-epos4-50-5.eds"), 1);
    for (at, v) in [
        ((0x6076, 0), rated),
        ((0x3001, 1), 4760),
        ((0x3001, 5), torque_constant),
    ] {
        f.entries.get_mut(&at).unwrap().value = Some(v);
    }
    f
}

#[test]
fn maxon_gives_its_rated_torque_in_micro_newton_metres() {
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        max_torque_permille: 3000,
        ..DriveConfig::default()
    };
    let k = keys(&["velocity_unit", "max_torque_permille"]);
    // 512 871 uNm (= 4.76 A x 0.107746 Nm/A) is 0.513 Nm, not 513 Nm.
    let p = plan(&input(&d, &k), &epos4_50_15(512_871, 107_746));
    assert!(p.usable(), "{:?}", p.missing);
    assert!((p.scaling.rated_torque_nm - 0.512_871).abs() < 1e-12);
    let words = p.scaling.torque_words();
    assert!(
        words.starts_with("0.0005129 Nm per per mille (0x6076 = 512871 uNm, maxon's unit)"),
        "{words}"
    );
    assert!(
        words.ends_with("limit 3000 per mille = 1.539 Nm"),
        "{words}"
    );
    // The limit is low for the paper's load, and said in Nm.
    assert!(
        p.warnings.iter().any(|w| w.contains("1.54 Nm")),
        "{:?}",
        p.warnings
    );
}

#[test]
fn a_rated_torque_that_disagrees_with_current_times_torque_constant_is_refused() {
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        ..DriveConfig::default()
    };
    let k = keys(&["velocity_unit", "max_torque_permille"]);
    // A torque constant of 50 000 uNm/A gives 0.238 Nm against 0x6076's 0.513 Nm.
    let p = plan(&input(&d, &k), &epos4_50_15(512_871, 50_000));
    assert_eq!(p.missing.len(), 1, "{:?}", p.missing);
    let m = &p.missing[0];
    for both in [
        "0x6076 = 512871 uNm",
        "0.5129 Nm",
        "0x3001:01 4.760 A",
        "0x3001:05 0.05000 Nm/A",
        "0.2380 Nm",
        "drive.rated_torque_mnm",
    ] {
        assert!(m.contains(both), "{both}: {m}");
    }
    // Within a few per cent it is the same torque (the maker's tool rounds).
    let p = plan(&input(&d, &k), &epos4_50_15(512_871, 105_000));
    assert!(p.usable(), "{:?}", p.missing);
    // The config's key settles a disagreement: it is the scale, with a warning.
    let k = keys(&["velocity_unit", "max_torque_permille", "rated_torque_mnm"]);
    let d = DriveConfig {
        rated_torque_mnm: 240,
        ..d
    };
    let p = plan(&input(&d, &k), &epos4_50_15(512_871, 50_000));
    assert!(p.usable(), "{:?}", p.missing);
    assert!((p.scaling.rated_torque_nm - 0.24).abs() < 1e-12);
    assert!(
        p.warnings
            .iter()
            .any(|w| w.contains("0.2380 Nm")
                && w.contains("drive.rated_torque_mnm = 240 is the scale")),
        "{:?}",
        p.warnings
    );
}

#[test]
fn the_velocity_unit_is_the_one_the_drive_reports_unless_the_config_sets_it() {
    let d = DriveConfig::default();
    let k = keys(&["max_torque_permille", "rated_torque_mnm"]);
    let rpm_per_rad_s = 60.0 / std::f64::consts::TAU;
    // EPOS4 and C5-E report rpm in a writable 0x60A9: 0.001 rpm is set, and used.
    for (file, n) in [
        (fixture!("maxon-epos4-50-5.eds"), 1),
        (fixture!("nanotec-c5e-2-09.eds"), 3),
    ] {
        let d = DriveConfig { node_id: n, ..d };
        let p = plan(&input(&d, &k), &eds_facts(file, n));
        assert!(
            p.writes
                .iter()
                .any(|w| w.index == 0x60A9 && w.value == Value::U32(0xFDB4_4700))
        );
        assert!((p.scaling.velocity_units_per_rad_s - 1000.0 * rpm_per_rad_s).abs() < 1e-9);
        assert!(p.scaling.velocity_unit.ends_with("from 0x60A9"));
        assert!(
            !p.warnings.iter().any(|w| w.contains("0x60A9")),
            "{:?}",
            p.warnings
        );
    }
    // Read-only at 1 rpm: nothing written, 1 rpm used (coarse: said so).
    let mut f = eds_facts(fixture!("maxon-epos4-50-5.eds"), 1);
    f.entries.get_mut(&(0x60A9, 0)).unwrap().writable = Some(false);
    let p = plan(&input(&d, &k), &f);
    assert!(!p.writes.iter().any(|w| w.index == 0x60A9));
    assert!((p.scaling.velocity_units_per_rad_s - rpm_per_rad_s).abs() < 1e-12);
    assert!(p.warnings.iter().any(|w| w.contains("coarse")));
    // Read-only in rev/s, a unit of no config key: its factor is used as it is.
    f.entries.get_mut(&(0x60A9, 0)).unwrap().value = Some(0xFDB4_0300);
    let p = plan(&input(&d, &k), &f);
    assert!((p.scaling.velocity_units_per_rad_s - 1000.0 / std::f64::consts::TAU).abs() < 1e-9);
    assert!(
        p.scaling.velocity_unit.contains("rev/s"),
        "{}",
        p.scaling.velocity_unit
    );
    // A config that sets its factor keeps it, with a warning naming both.
    let k = keys(&["max_torque_permille", "rated_torque_mnm", "velocity_unit"]);
    let p = plan(&input(&d, &k), &f);
    assert_eq!(
        p.scaling.velocity_units_per_rad_s,
        d.velocity_units_per_rad_s
    );
    assert!(
        p.warnings
            .iter()
            .any(|w| w.contains("0x60A9 SI unit velocity = 1e-3 rev/s") && w.contains("1000000")),
        "{:?}",
        p.warnings
    );
    // A config's rpm against a read-only rad/s: the config's, with a warning naming both.
    let d = DriveConfig {
        velocity_unit: VelocityUnit::Rpm,
        velocity_prefix: Some(-3),
        ..d
    };
    f.entries.get_mut(&(0x60A9, 0)).unwrap().value = Some(0xFD10_0300);
    let p = plan(&input(&d, &k), &f);
    assert!(p.usable(), "{:?}", p.missing);
    assert!((p.scaling.velocity_units_per_rad_s - 1000.0 * rpm_per_rad_s).abs() < 1e-9);
    assert!(
        p.warnings
            .iter()
            .any(|w| w.contains("1e-3 rad/s") && w.contains("1e-3 rev/min")),
        "{:?}",
        p.warnings
    );
}
