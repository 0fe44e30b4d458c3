//! Writing an EDS (CiA 306 v1.3, EDSVersion 4.0) from an object dictionary.

use std::fmt::Write as _;

use crate::cob::NodeId;
use crate::od::{DataType, ObjectDictionary, Value};

use super::{DeviceInfo, ObjectType};

/// What the file says of itself and of the device, beside the dictionary.
#[derive(Clone, Debug)]
pub struct WriteInfo {
    /// `[FileInfo]` `Description`.
    pub description: String,
    /// `[FileInfo]` `CreatedBy`.
    pub created_by: String,
    /// `[DeviceInfo]`.
    pub device: DeviceInfo,
    /// Values equal to this node id plus a base are written as `$NODEID+base` (COB-IDs of
    /// SYNC, EMCY, SDO and PDOs), so the file serves every node id.
    pub node: NodeId,
}

/// True for the entries whose value is a COB-ID that follows the node id.
fn node_relative(index: u16, sub: u8) -> bool {
    matches!((index, sub), (0x1014, 0) | (0x1200, 1) | (0x1200, 2))
        || ((0x1400..=0x15FF).contains(&index) || (0x1800..=0x19FF).contains(&index)) && sub == 1
}

fn value_text(index: u16, sub: u8, value: &Value, node: NodeId) -> Option<String> {
    let n = i64::from(node.get());
    Some(match value {
        Value::VisibleString(s) => s.clone(),
        Value::OctetString(b) | Value::Domain(b) => {
            if b.is_empty() {
                return None;
            }
            b.iter().map(|x| format!("{x:02X}")).collect()
        }
        Value::Real32(bits) => format!("0x{bits:08X}"),
        v => {
            let raw = v.as_i64()?;
            let cob = raw & 0x7FF;
            if node_relative(index, sub) && cob > n && (cob - n) % 0x80 == 0 {
                format!("$NODEID+0x{:08X}", raw - n)
            } else if v.data_type().is_signed() || v.data_type() == DataType::Boolean {
                raw.to_string()
            } else {
                format!("0x{raw:X}")
            }
        }
    })
}

/// The object type CiA 301 gives an object whose sub-entries would pass for an array's by
/// their types alone: the identity, the SDO parameters, and each PDO's communication and
/// mapping parameters are records (DEFSTRUCTs 0x20 to 0x23), as makers' EDS files have
/// them. A reader that takes a mapping for an array sizes it by its count, which a remap
/// sets to 0 first: python canopen's `PdoMap.save()` then writes no entry at all.
fn cia301_structure(index: u16) -> Option<ObjectType> {
    matches!(index, 0x1018 | 0x1200..=0x12FF | 0x1400..=0x1BFF).then_some(ObjectType::Record)
}

/// The EDS text of a dictionary. Objects with sub-index 0 only are VARs; the others
/// ARRAYs when their sub-entries 1.. share one type, else RECORDs, but for the records of
/// CiA 301's communication profile (the identity, SDO and PDO parameters), whatever
/// their sub-entries' types.
pub fn write_eds(od: &ObjectDictionary, info: &WriteInfo) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "; Written by hil-can (CiA 306 v1.3)\n");
    let _ = writeln!(s, "[FileInfo]");
    let _ = writeln!(s, "FileName=device.eds\nFileVersion=1\nFileRevision=0");
    let _ = writeln!(s, "EDSVersion=4.0\nDescription={}", info.description);
    let _ = writeln!(s, "CreatedBy={}\n", info.created_by);
    device_info(&mut s, &info.device);
    let _ = writeln!(s, "[DummyUsage]");
    for n in 1..=7 {
        let _ = writeln!(s, "Dummy000{n}=0");
    }
    let _ = writeln!(s, "\n[Comments]\nLines=0\n");
    object_lists(&mut s, &od.indices());
    for index in od.indices() {
        object(&mut s, od, index, info.node);
    }
    s
}

/// The `[DeviceInfo]` section.
fn device_info(s: &mut String, d: &DeviceInfo) {
    let _ = writeln!(s, "[DeviceInfo]");
    let _ = writeln!(s, "VendorName={}", d.vendor_name);
    let _ = writeln!(s, "ProductName={}", d.product_name);
    for (key, v) in [
        ("VendorNumber", d.vendor_number),
        ("ProductNumber", d.product_number),
        ("RevisionNumber", d.revision_number),
    ] {
        if let Some(v) = v {
            let _ = writeln!(s, "{key}=0x{v:08X}");
        }
    }
    let _ = writeln!(s, "OrderCode={}", d.order_code);
    for kbit in [10u32, 20, 50, 125, 250, 500, 800, 1000] {
        let _ = writeln!(
            s,
            "BaudRate_{kbit}={}",
            u8::from(d.baud_rates_kbit.contains(&kbit))
        );
    }
    let _ = writeln!(
        s,
        "SimpleBootUpMaster={}\nSimpleBootUpSlave={}\nGranularity={}\nDynamicChannelsSupported=0\nGroupMessaging=0",
        u8::from(d.simple_boot_up_master),
        u8::from(d.simple_boot_up_slave),
        d.granularity
    );
    let _ = writeln!(
        s,
        "NrOfRXPDO={}\nNrOfTXPDO={}\nLSS_Supported={}\n",
        d.nr_of_rx_pdo,
        d.nr_of_tx_pdo,
        u8::from(d.lss_supported)
    );
}

/// The mandatory, optional and manufacturer object lists.
fn object_lists(s: &mut String, indices: &[u16]) {
    let mandatory: Vec<u16> = [0x1000u16, 0x1001, 0x1018]
        .into_iter()
        .filter(|i| indices.contains(i))
        .collect();
    let optional: Vec<u16> = indices
        .iter()
        .copied()
        .filter(|i| !mandatory.contains(i) && !(0x2000..=0x5FFF).contains(i))
        .collect();
    let manufacturer: Vec<u16> = indices
        .iter()
        .copied()
        .filter(|i| (0x2000..=0x5FFF).contains(i))
        .collect();
    for (list, items) in [
        ("MandatoryObjects", &mandatory),
        ("OptionalObjects", &optional),
        ("ManufacturerObjects", &manufacturer),
    ] {
        let _ = writeln!(s, "[{list}]\nSupportedObjects={}", items.len());
        for (k, i) in items.iter().enumerate() {
            let _ = writeln!(s, "{}=0x{i:04X}", k + 1);
        }
        s.push('\n');
    }
}

/// One object's sections: a VAR's one, or an ARRAY's or RECORD's and each sub-entry's.
fn object(s: &mut String, od: &ObjectDictionary, index: u16, node: NodeId) {
    let subs: Vec<_> = od.subs(index).collect();
    let var = subs.len() == 1 && subs[0].0 == 0 && od.object_name(index) == Some(&subs[0].1.name);
    if var {
        entry(s, format!("{index:04X}"), index, 0, subs[0].1, node);
        return;
    }
    let first = subs
        .iter()
        .find(|(n, _)| *n > 0)
        .map(|(_, e)| e.data_type());
    let array = subs.first().is_some_and(|(n, _)| *n == 0)
        && subs
            .iter()
            .filter(|(n, _)| *n > 0)
            .all(|(_, e)| Some(e.data_type()) == first);
    let ty = match cia301_structure(index) {
        Some(ty) => ty,
        None if array => ObjectType::Array,
        None => ObjectType::Record,
    };
    let _ = writeln!(s, "[{index:04X}]");
    let _ = writeln!(s, "SubNumber={}", subs.len());
    let _ = writeln!(
        s,
        "ParameterName={}",
        od.object_name(index).unwrap_or("object")
    );
    let _ = writeln!(s, "ObjectType=0x{:X}\n", ty.code());
    for (sub, e) in subs {
        entry(s, format!("{index:04X}sub{sub:X}"), index, sub, e, node);
    }
}

/// One entry's section.
fn entry(s: &mut String, section: String, index: u16, sub: u8, e: &crate::od::Entry, node: NodeId) {
    let _ = writeln!(s, "[{section}]");
    let _ = writeln!(s, "ParameterName={}", e.name);
    let _ = writeln!(s, "ObjectType=0x7");
    let _ = writeln!(s, "DataType=0x{:04X}", e.data_type().code());
    let _ = writeln!(s, "AccessType={}", e.access.as_str());
    if let Some(v) = value_text(index, sub, &e.value, node) {
        let _ = writeln!(s, "DefaultValue={v}");
    }
    if let Some(lo) = e.min {
        let _ = writeln!(s, "LowLimit={lo}");
    }
    if let Some(hi) = e.max {
        let _ = writeln!(s, "HighLimit={hi}");
    }
    let _ = writeln!(s, "PDOMapping={}\n", u8::from(e.pdo_mappable));
}
