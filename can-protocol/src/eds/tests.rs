use super::*;
use crate::sdo::SdoAbortCode;
use proptest::prelude::*;

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

macro_rules! fixture {
    ($name:literal) => {
        include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/fixtures/eds/",
            $name
        ))
    };
}

const EPOS4: &str = fixture!("maxon-epos4-50-5.eds");
const C5E: &str = fixture!("nanotec-c5e-2-09.eds");
const IPOS: &str = fixture!("technosoft-ipos-d-v1.04.eds");

/// A minimal, standard-conforming file: one VAR, one RECORD, lists and counts right.
const MINIMAL: &str = "\
[FileInfo]
EDSVersion=4.0
[DeviceInfo]
VendorName=Acme
VendorNumber=0x0000ABCD
ProductName=Drive
BaudRate_1000=1
BaudRate_500=1
SimpleBootUpSlave=1
Granularity=8
NrOfRXPDO=1
NrOfTXPDO=1
[MandatoryObjects]
SupportedObjects=2
1=0x1000
2=0x1018
[1000]
ParameterName=Device type
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x00020192
PDOMapping=0
[1018]
ParameterName=Identity
ObjectType=0x9
SubNumber=2
[1018sub0]
ParameterName=Highest sub-index supported
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=1
PDOMapping=0
[1018sub1]
ParameterName=Vendor-ID
ObjectType=0x7
DataType=0x0007
AccessType=ro
DefaultValue=0x0000ABCD
PDOMapping=0
";

fn with(extra: &str) -> String {
    format!("{MINIMAL}{extra}")
}

#[test]
fn a_conforming_file_reads_without_warnings() {
    let eds = Eds::parse(MINIMAL).unwrap();
    assert_eq!(eds.warnings, vec![]);
    assert_eq!(eds.device_info.vendor_number, Some(0xABCD));
    assert_eq!(eds.device_info.baud_rates_kbit, vec![500, 1000]);
    assert!(eds.device_info.simple_boot_up_slave);
    assert_eq!(eds.device_info.granularity, 8);
    assert_eq!(eds.object(0x1018).unwrap().object_type, ObjectType::Record);
    assert_eq!(eds.value(0x1000, 0, node(3)), Some(Value::U32(0x0002_0192)));
    let (od, missing) = eds.to_dictionary(node(3));
    assert!(missing.is_empty());
    assert_eq!(od.get(0x1018, 1), Some(&Value::U32(0xABCD)));
    assert_eq!(od.object_name(0x1018), Some("Identity"));
}

#[test]
fn numbers_hex_decimal_octal_and_node_id_arithmetic() {
    let n = |t| match parse_number(t) {
        Some(RawValue::Number { constant, relative }) => (constant, relative),
        other => panic!("{t}: {other:?}"),
    };
    assert_eq!(n("0x1A"), (26, false));
    assert_eq!(n("0X1a"), (26, false));
    assert_eq!(n("26"), (26, false));
    assert_eq!(n("032"), (26, false));
    assert_eq!(n("0"), (0, false));
    assert_eq!(n("-3"), (-3, false));
    assert_eq!(n("$NODEID+0x180"), (0x180, true));
    assert_eq!(n("$nodeid + 0x180"), (0x180, true));
    assert_eq!(n("0x600+$NODEID"), (0x600, true));
    assert_eq!(n("$NODEID+0x80000300"), (0x8000_0300, true));
    assert_eq!(parse_number("0xZZ"), None);
    assert_eq!(parse_number("08"), None);
    assert_eq!(parse_number(""), None);
    assert_eq!(parse_number("-$NODEID"), None);
    let v = parse_number("$NODEID+0x180").unwrap();
    assert_eq!(
        v.resolve(DataType::Unsigned32, node(5)),
        Some(Value::U32(0x185))
    );
    assert_eq!(
        parse_number("300")
            .unwrap()
            .resolve(DataType::Unsigned8, node(1)),
        None
    );
    assert_eq!(
        parse_number("-3")
            .unwrap()
            .resolve(DataType::Integer8, node(1)),
        Some(Value::I8(-3))
    );
}

#[test]
fn access_types_in_any_case() {
    for (t, a) in [
        ("ro", Access::Ro),
        ("RO", Access::Ro),
        ("wo", Access::Wo),
        ("rw", Access::Rw),
        ("Rw", Access::Rw),
        ("rwr", Access::Rwr),
        ("RWW", Access::Rww),
        ("const", Access::Const),
        ("CONST", Access::Const),
    ] {
        let text = with(&format!(
            "[2000]\nParameterName=x\nObjectType=0x7\nDataType=0x6\nAccessType={t}\nDefaultValue=1\nPDOMapping=1\n"
        ));
        let eds = Eds::parse(&text).unwrap();
        assert_eq!(eds.entry(0x2000, 0).unwrap().access, a, "{t}");
    }
    let eds = Eds::parse(&with(
        "[2000]\nParameterName=x\nObjectType=0x7\nDataType=0x6\nAccessType=readwrite\n",
    ))
    .unwrap();
    assert_eq!(eds.entry(0x2000, 0).unwrap().access, Access::Ro);
    assert!(eds.warnings.iter().any(|w| w.message.contains("readwrite")));
}

#[test]
fn comments_without_lines_is_a_warning() {
    // Nanotec writes `Lines=0x00`; some tools write no Lines key at all.
    let eds = Eds::parse(&with("[Comments]\nLine1=hello\n")).unwrap();
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("without `Lines`")),
        "{:?}",
        eds.warnings
    );
    let eds = Eds::parse(&with("[Comments]\nLines=2\nLine1=hello\n")).unwrap();
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("Lines=2 but has 1"))
    );
    let eds = Eds::parse(&with("[Comments]\nLines=0x00\n")).unwrap();
    assert!(eds.warnings.is_empty(), "{:?}", eds.warnings);
}

#[test]
fn eds_version_other_than_4_0_is_a_warning() {
    // Technosoft's iPOS file says EDSVersion=5.
    let eds = Eds::parse(&MINIMAL.replace("EDSVersion=4.0", "EDSVersion=5")).unwrap();
    assert_eq!(eds.warnings.len(), 1);
    assert_eq!(eds.warnings[0].line, 2);
    assert!(eds.warnings[0].message.contains("EDSVersion `5`"));
}

#[test]
fn decimal_object_type_and_data_type() {
    let eds = Eds::parse(&with(
        "[2001]\nParameterName=x\nObjectType=7\nDataType=6\nAccessType=rw\nDefaultValue=10\n",
    ))
    .unwrap();
    let e = eds.entry(0x2001, 0).unwrap();
    assert_eq!(e.data_type, DataType::Unsigned16);
    assert_eq!(eds.value(0x2001, 0, node(1)), Some(Value::U16(10)));
}

#[test]
fn missing_mapping_count_is_computed_and_warned() {
    let text = with(
        "[1A00]\nParameterName=TPDO1 mapping\nObjectType=0x9\nSubNumber=3\n\
         [1A00sub0]\nParameterName=count\nObjectType=0x7\nDataType=0x5\nAccessType=rw\n\
         [1A00sub1]\nParameterName=e1\nObjectType=0x7\nDataType=0x7\nAccessType=rw\nDefaultValue=0x60410010\n\
         [1A00sub2]\nParameterName=e2\nObjectType=0x7\nDataType=0x7\nAccessType=rw\nDefaultValue=0x0\n",
    );
    let eds = Eds::parse(&text).unwrap();
    assert_eq!(eds.value(0x1A00, 0, node(1)), Some(Value::U8(1)));
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("mapping count"))
    );
    // No sub 0 at all.
    let text = with(
        "[1A01]\nParameterName=TPDO2 mapping\nObjectType=0x9\nSubNumber=1\n\
         [1A01sub1]\nParameterName=e1\nObjectType=0x7\nDataType=0x7\nAccessType=rw\nDefaultValue=0x606C0020\n",
    );
    let eds = Eds::parse(&text).unwrap();
    assert_eq!(eds.value(0x1A01, 0, node(1)), Some(Value::U8(1)));
}

#[test]
fn missing_sub_number_and_unlisted_objects_are_warnings() {
    let text = with(
        "[2100]\nParameterName=rec\nObjectType=0x9\n\
         [2100sub0]\nParameterName=n\nObjectType=0x7\nDataType=0x5\nAccessType=ro\nDefaultValue=1\n",
    );
    let eds = Eds::parse(&text).unwrap();
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("no SubNumber"))
    );
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("in no object list"))
    );
    let eds = Eds::parse(&MINIMAL.replace("2=0x1018", "2=0x1018\n3=0x6502")).unwrap();
    assert!(
        eds.warnings
            .iter()
            .any(|w| w.message.contains("0x6502 is listed but not described"))
    );
}

#[test]
fn unsupported_data_type_skips_the_entry() {
    let eds = Eds::parse(&with(
        "[2002]\nParameterName=x\nObjectType=0x7\nDataType=0x0010\nAccessType=rw\n",
    ))
    .unwrap();
    assert!(eds.object(0x2002).is_none());
    assert!(eds.warnings.iter().any(|w| w.message.contains("0x0010")));
}

#[test]
fn unreadable_files_name_line_section_and_key() {
    let e = Eds::parse(&with(
        "[2003]\nParameterName=x\nObjectType=0x7\nAccessType=rw\n",
    ))
    .unwrap_err();
    assert_eq!((e.section.as_str(), e.key.as_str()), ("2003", "DataType"));
    assert_eq!(e.line, MINIMAL.lines().count() + 1);
    let e = Eds::parse(&with(
        "[2004]\nParameterName=x\nObjectType=0x7\nDataType=0x6\nAccessType=rw\nDefaultValue=banana\n",
    ))
    .unwrap_err();
    assert_eq!(e.key, "DefaultValue");
    assert_eq!(e.line, MINIMAL.lines().count() + 6);
    assert!(e.to_string().contains("banana"), "{e}");
    let e = Eds::parse(&with(
        "[2005]\nParameterName=x\nObjectType=0x7\nDataType=0x5\nAccessType=rw\nDefaultValue=0x1FF\n",
    ))
    .unwrap_err();
    assert!(e.message.contains("does not fit"), "{e}");
    let e = Eds::parse("[DeviceInfo]\nNrOfRXPDO=many\n").unwrap_err();
    assert_eq!((e.line, e.key.as_str()), (2, "NrOfRXPDO"));
    let e = Eds::parse("[DeviceInfo\nx=1\n").unwrap_err();
    assert!(
        e.message.starts_with("not an INI file") && e.line > 0,
        "{e}"
    );
}

#[test]
fn dcf_parameter_value_wins_over_default() {
    let text = with(
        "[6502]\nParameterName=Supported drive modes\nObjectType=0x7\nDataType=0x7\nAccessType=ro\nPDOMapping=1\nParameterValue=0x000003A5\n\
         [DeviceComissioning]\nNodeID=5\n",
    );
    let eds = Eds::parse(&text).unwrap();
    assert_eq!(eds.value(0x6502, 0, node(5)), Some(Value::U32(0x3A5)));
    assert_eq!(eds.node_id, Some(5));
}

#[test]
fn the_three_vendor_files_read() {
    let epos = Eds::parse(EPOS4).unwrap();
    assert_eq!(epos.device_info.vendor_number, Some(0xFB));
    assert_eq!(
        (epos.device_info.nr_of_rx_pdo, epos.device_info.nr_of_tx_pdo),
        (4, 4)
    );
    assert!(epos.object(0x1006).is_none());
    assert!(epos.object(0x6072).is_none());
    assert!(epos.object(0x60C2).is_some());
    assert_eq!(epos.entry(0x6502, 0).unwrap().default, None);
    // TPDOs without an event-timer sub-index; PDOs 2-4 disabled (bit 31).
    assert!(epos.entry(0x1800, 5).is_none());
    assert_eq!(
        epos.value(0x1801, 1, node(1)),
        Some(Value::U32(0xC000_0281))
    );
    assert_eq!(epos.value(0x60C2, 2, node(1)), Some(Value::I8(-3)));
    assert_eq!(epos.entry(0x60C2, 1).unwrap().access, Access::Rww);

    let c5e = Eds::parse(C5E).unwrap();
    assert_eq!(
        (c5e.device_info.nr_of_rx_pdo, c5e.device_info.nr_of_tx_pdo),
        (8, 8)
    );
    assert!(c5e.object(0x6076).is_none());
    assert_eq!(c5e.value(0x6072, 0, node(1)), Some(Value::U16(100)));
    assert_eq!(c5e.value(0x6502, 0, node(1)), Some(Value::U32(0x3EF)));
    assert_eq!(c5e.value(0x1800, 3, node(1)), Some(Value::U16(100)));
    assert_eq!(c5e.entry(0x1018, 4).unwrap().default, None);

    let ipos = Eds::parse(IPOS).unwrap();
    assert!(
        ipos.warnings
            .iter()
            .any(|w| w.message.contains("EDSVersion `5`"))
    );
    for absent in [0x1016, 0x6072, 0x6076] {
        assert!(ipos.object(absent).is_none(), "0x{absent:04X}");
    }
    let modes = ipos
        .value(0x6502, 0, node(1))
        .and_then(|v| v.as_i64())
        .unwrap();
    assert_eq!(modes & (1 << 9), 0);
    for eds in [&epos, &c5e, &ipos] {
        let (od, _) = eds.to_dictionary(node(1));
        if let Some(t) = eds.value(0x1000, 0, node(1)) {
            assert_eq!(t.as_i64().unwrap() & 0xFFFF, 0x0192);
        }
        assert!(od.has_object(0x1000));
        assert_eq!(od.read(0x9999, 0), Err(SdoAbortCode::NoObject));
    }
}

/// One entry as a comparable tuple: key, name, type, access, value, mappable, limits.
type Row = (
    (u16, u8),
    String,
    DataType,
    Access,
    Value,
    bool,
    Option<i64>,
    Option<i64>,
);

/// The dictionary's content as comparable tuples.
fn content(od: &ObjectDictionary) -> Vec<Row> {
    od.iter()
        .map(|(k, e)| {
            (
                k,
                e.name.to_string(),
                e.data_type(),
                e.access,
                e.value.clone(),
                e.pdo_mappable,
                e.min,
                e.max,
            )
        })
        .collect()
}

#[test]
fn written_files_read_back_with_the_same_objects() {
    for (text, n) in [(EPOS4, 1u8), (C5E, 7), (IPOS, 42), (MINIMAL, 1)] {
        let eds = Eds::parse(text).unwrap();
        let (od, _) = eds.to_dictionary(node(n));
        let info = WriteInfo {
            description: "round trip".into(),
            created_by: "test".into(),
            device: eds.device_info.clone(),
            node: node(n),
        };
        let out = write_eds(&od, &info);
        let back = Eds::parse(&out).unwrap();
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        // The communication profile's structures as the maker wrote them (a PDO mapping
        // a record, not an array: readers size an array by its count).
        for o in eds
            .objects
            .iter()
            .filter(|o| (0x1000..0x2000).contains(&o.index))
        {
            let written = back.object(o.index).map(|b| b.object_type);
            assert_eq!(written, Some(o.object_type), "0x{:04X}", o.index);
        }
        assert_eq!(back.device_info, eds.device_info);
        let (od2, missing) = back.to_dictionary(node(n));
        assert_eq!(content(&od2), content(&od));
        // Empty strings and domains are the only values a written file leaves out.
        for (i, s) in missing {
            assert!(
                !od.get(i, s).unwrap().data_type().is_integer(),
                "0x{i:04X}:{s}"
            );
        }
        // COB-IDs follow the node id.
        let (od3, _) = back.to_dictionary(node(9));
        if let (Some(a), Some(b)) = (od.get_i64(0x1800, 1), od3.get_i64(0x1800, 1)) {
            assert_eq!(b - a, 9 - i64::from(n));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]
    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,400}") {
        let _ = Eds::parse(&text);
    }

    #[test]
    fn mangled_vendor_files_never_panic(cut in 0usize..4000, junk in "[\\[\\]=0-9a-zA-Z$+x\n ]{0,40}") {
        let head: String = MINIMAL.chars().take(cut % MINIMAL.len()).collect();
        let _ = Eds::parse(&format!("{head}{junk}{}", &C5E[..2000]));
    }

    #[test]
    fn arbitrary_numbers_never_panic(t in "\\PC{0,30}") {
        if let Some(v) = parse_number(&t) {
            for ty in DataType::ALL {
                let _ = v.resolve(ty, node(127));
            }
        }
    }
}

/// An SDO server parameter as a maker writes it (an AccelNet's EDS): every value and both
/// limits `$NODEID` plus the client-to-server base, in the form given.
fn sdo_server_with(form: &str) -> String {
    with(&format!(
        "[OptionalObjects]
SupportedObjects=1
1=0x1200
[1200]
ParameterName=Server SDO parameter
ObjectType=0x9
SubNumber=2
[1200sub0]
ParameterName=Highest sub-index supported
ObjectType=0x7
DataType=0x0005
AccessType=ro
DefaultValue=1
PDOMapping=0
[1200sub1]
ParameterName=COB-ID client to server
ObjectType=0x7
DataType=0x0007
AccessType=rw
DefaultValue={form}
ParameterValue={form}
LowLimit={form}
HighLimit={form}
PDOMapping=0
"
    ))
}

#[test]
fn node_id_expressions_in_values_and_limits_in_every_form() {
    for form in [
        "$NODEID+1536",
        "1536+$NODEID",
        "$NODEID+0x600",
        "0x600+$NODEID",
        "0X600 + $nodeid",
        "$NodeId + 1536",
        " $NODEID+0x600 ",
    ] {
        let eds = Eds::parse(&sdo_server_with(form)).unwrap_or_else(|e| panic!("{form}: {e}"));
        let e = eds.entry(0x1200, 1).unwrap();
        let want = RawValue::Number {
            constant: 0x600,
            relative: true,
        };
        assert_eq!(e.default.as_ref(), Some(&want), "DefaultValue {form}");
        assert_eq!(
            e.parameter_value.as_ref(),
            Some(&want),
            "ParameterValue {form}"
        );
        assert_eq!(e.low_limit.as_ref(), Some(&want), "LowLimit {form}");
        assert_eq!(e.high_limit.as_ref(), Some(&want), "HighLimit {form}");
        // Resolved for the node the file is loaded for, and checked as the drive would.
        for n in [1u8, 5, 127] {
            let at = 0x600 + i64::from(n);
            assert_eq!(e.limits(node(n)), (Some(at), Some(at)), "{form} node {n}");
            let (mut od, _) = eds.to_dictionary(node(n));
            assert_eq!(od.get(0x1200, 1), Some(&Value::U32(at as u32)), "{form}");
            let bytes = |v: i64| (v as u32).to_le_bytes();
            assert_eq!(
                od.write(0x1200, 1, &bytes(at + 1)),
                Err(SdoAbortCode::ValueTooHigh)
            );
            assert_eq!(
                od.write(0x1200, 1, &bytes(at - 1)),
                Err(SdoAbortCode::ValueTooLow)
            );
            assert_eq!(od.write(0x1200, 1, &bytes(at)), Ok(()));
        }
    }
}

#[test]
fn a_limit_that_is_not_a_number_is_still_refused_naming_it() {
    let err = Eds::parse(
        &sdo_server_with("$NODEID+0x600").replace("LowLimit=$NODEID+0x600", "LowLimit=$NODE+0x600"),
    )
    .unwrap_err();
    assert_eq!(err.key, "LowLimit");
    assert!(
        err.message.contains("`$NODE+0x600` is not a number"),
        "{err}"
    );
    // A node-relative limit below zero (minus the node id) is no CiA 306 form either.
    let err = Eds::parse(
        &sdo_server_with("$NODEID+0x600")
            .replace("HighLimit=$NODEID+0x600", "HighLimit=0x600-$NODEID"),
    )
    .unwrap_err();
    assert_eq!(err.key, "HighLimit");
}

#[test]
fn an_identity_without_value_is_the_device_info_s_vendor_and_product() {
    // maxon's file gives 0x1018:01 and :02 no value; its [DeviceInfo] names both.
    let epos = Eds::parse(EPOS4).unwrap();
    assert_eq!(epos.entry(0x1018, 1).unwrap().default, None);
    assert_eq!(epos.value(0x1018, 1, node(1)), Some(Value::U32(0xFB)));
    assert_eq!(
        epos.value(0x1018, 2, node(1)),
        Some(Value::U32(0x6150_0000))
    );
    // A value the file gives is the value.
    let minimal =
        Eds::parse(&MINIMAL.replace("DefaultValue=0x0000ABCD", "DefaultValue=0x42")).unwrap();
    assert_eq!(minimal.value(0x1018, 1, node(1)), Some(Value::U32(0x42)));
}
