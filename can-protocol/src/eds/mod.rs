//! Electronic data sheets and device configuration files (CiA 306 v1.3): reading a drive
//! maker's EDS (or a DCF written by its tool) into an [`ObjectDictionary`], and writing one.
//!
//! The file layer is an INI parser (`rust-ini`); this module gives its sections their CiA 306
//! meaning. Vendor files bend the standard, so the reader is tolerant where a master can
//! be: a `[Comments]` section without `Lines`, an `EDSVersion` other than 4.0, a mapping
//! object without its count, a record without `SubNumber`, an object listed but not
//! described (or described but not listed), a data type this dictionary does not hold.
//! Each is a [`Warning`] with its line. What no master can read (INI syntax, a sub-entry
//! without a data type, a number that is not one) is an [`EdsError`] naming the line and
//! the key.

mod write;

use std::collections::{BTreeMap, HashMap};

use ini::{Ini, ParseOption, Properties};

use crate::cob::NodeId;
use crate::od::{Access, DataType, Entry, ObjectDictionary, Value};

pub use write::{WriteInfo, write_eds};

/// CiA 306 object types (the `ObjectType` key).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectType {
    /// 0x2: a DOMAIN object.
    Domain,
    /// 0x7: a single variable (sub-index 0 only).
    Var,
    /// 0x8: an array: sub 0 the count, subs of one type.
    Array,
    /// 0x9: a record: sub 0 the highest sub-index, subs of any type.
    Record,
}

impl ObjectType {
    /// The code written in an EDS.
    pub fn code(self) -> u8 {
        match self {
            Self::Domain => 0x2,
            Self::Var => 0x7,
            Self::Array => 0x8,
            Self::Record => 0x9,
        }
    }
}

/// `[DeviceInfo]`: what the device says of itself.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceInfo {
    /// `VendorName`.
    pub vendor_name: String,
    /// `VendorNumber` (0x1018:01).
    pub vendor_number: Option<u32>,
    /// `ProductName`.
    pub product_name: String,
    /// `ProductNumber` (0x1018:02).
    pub product_number: Option<u32>,
    /// `RevisionNumber` (0x1018:03).
    pub revision_number: Option<u32>,
    /// `OrderCode`.
    pub order_code: String,
    /// Bit rates the device supports [kbit/s] (`BaudRate_N=1`).
    pub baud_rates_kbit: Vec<u32>,
    /// `SimpleBootUpMaster`.
    pub simple_boot_up_master: bool,
    /// `SimpleBootUpSlave`.
    pub simple_boot_up_slave: bool,
    /// `Granularity`: the mapping granularity in bits (8: byte-wise; 0: no mapping).
    pub granularity: u8,
    /// `NrOfRXPDO`.
    pub nr_of_rx_pdo: u16,
    /// `NrOfTXPDO`.
    pub nr_of_tx_pdo: u16,
    /// `LSS_Supported`.
    pub lss_supported: bool,
}

/// A value as the file writes it: a number, possibly relative to the node id, or text.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RawValue {
    /// `constant + node_id * (1 if relative)`: `0x180`, `$NODEID+0x180`.
    Number {
        /// The constant part.
        constant: i128,
        /// `$NODEID` is added.
        relative: bool,
    },
    /// Text (strings; octet strings as hex digits).
    Text(String),
}

impl RawValue {
    /// The value for a node, of type `ty`; `None` if it does not fit the type.
    pub fn resolve(&self, ty: DataType, node: NodeId) -> Option<Value> {
        match (self, ty) {
            (Self::Text(t), DataType::VisibleString) => Some(Value::VisibleString(t.clone())),
            (Self::Text(t), DataType::OctetString) => hex_bytes(t).map(Value::OctetString),
            (Self::Text(t), DataType::Domain) => hex_bytes(t).map(Value::Domain),
            (Self::Number { .. }, ty) => {
                let v = self.absolute(node)?;
                if ty == DataType::Real32 {
                    return u32::try_from(v).ok().map(Value::Real32);
                }
                let (lo, hi) = Value::range_of(ty)?;
                (lo..=hi)
                    .contains(&v)
                    .then(|| Value::from_i64(ty, v as i64))
                    .flatten()
            }
            (Self::Text(_), _) => None,
        }
    }

    /// The number for a node, unbounded (a limit need not fit the entry's type: a
    /// `HighLimit` of `0xFFFFFFFF` on an INTEGER32 is common); `None` for text.
    pub fn number_for(&self, node: NodeId) -> Option<i64> {
        self.absolute(node)
            .map(|v| v.clamp(i64::MIN.into(), i64::MAX.into()) as i64)
    }

    /// `constant`, plus the node id where it is relative; `None` for text.
    fn absolute(&self, node: NodeId) -> Option<i128> {
        match self {
            Self::Number { constant, relative } => {
                Some(constant + if *relative { i128::from(node.get()) } else { 0 })
            }
            Self::Text(_) => None,
        }
    }
}

/// One sub-entry as the file describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdsEntry {
    /// Sub-index.
    pub sub: u8,
    /// `ParameterName`.
    pub name: String,
    /// `DataType`.
    pub data_type: DataType,
    /// `AccessType`.
    pub access: Access,
    /// `DefaultValue`, if the file gives one.
    pub default: Option<RawValue>,
    /// `ParameterValue` (a DCF: the value configured for this device).
    pub parameter_value: Option<RawValue>,
    /// `LowLimit`, possibly relative to the node id (`$NODEID+0x600`); see
    /// [`EdsEntry::limits`].
    pub low_limit: Option<RawValue>,
    /// `HighLimit`, likewise.
    pub high_limit: Option<RawValue>,
    /// `PDOMapping`.
    pub pdo_mapping: bool,
    /// The line of its section header.
    pub line: usize,
}

impl EdsEntry {
    /// `LowLimit` and `HighLimit` for `node` (`$NODEID` resolved).
    pub fn limits(&self, node: NodeId) -> (Option<i64>, Option<i64>) {
        let of = |l: &Option<RawValue>| l.as_ref().and_then(|r| r.number_for(node));
        (of(&self.low_limit), of(&self.high_limit))
    }
}

/// One object (an index) as the file describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EdsObject {
    /// Index.
    pub index: u16,
    /// `ParameterName` of the object.
    pub name: String,
    /// `ObjectType`.
    pub object_type: ObjectType,
    /// Its sub-entries in sub-index order (a VAR has one, sub 0).
    pub entries: Vec<EdsEntry>,
}

/// Something the reader tolerated.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Warning {
    /// 1-based line (0: the file as a whole).
    pub line: usize,
    /// What was bent.
    pub message: String,
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "line {}: {}", self.line, self.message)
    }
}

/// A file that cannot be read. Names the line, the section and the key.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: [{section}] {key}: {message}")]
pub struct EdsError {
    /// 1-based line.
    pub line: usize,
    /// The section.
    pub section: String,
    /// The key (empty for the section itself).
    pub key: String,
    /// What is wrong.
    pub message: String,
}

/// A parsed EDS or DCF.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Eds {
    /// `[FileInfo]` keys, as written.
    pub file_info: BTreeMap<String, String>,
    /// `[DeviceInfo]`.
    pub device_info: DeviceInfo,
    /// The objects, in index order.
    pub objects: Vec<EdsObject>,
    /// `[DeviceComissioning]` `NodeID` (a DCF's node).
    pub node_id: Option<u8>,
    /// What the reader tolerated.
    pub warnings: Vec<Warning>,
}

/// Parses a CiA 306 number: `0x` hex, a leading `0` octal, else decimal, optionally signed,
/// optionally `$NODEID` plus or minus constants (`$NODEID+0x180`, `0x600+$NODEID`).
pub fn parse_number(text: &str) -> Option<RawValue> {
    let t = text.trim();
    if t.is_empty() {
        return None;
    }
    let mut constant: i128 = 0;
    let mut relative = false;
    // Split into signed terms.
    let mut terms = Vec::new();
    let mut start = 0;
    for (i, c) in t.char_indices() {
        if (c == '+' || c == '-') && i > 0 {
            terms.push(&t[start..i]);
            start = i;
        }
    }
    terms.push(&t[start..]);
    for term in terms {
        let term = term.trim();
        let (neg, body) = match term.strip_prefix('-') {
            Some(b) => (true, b.trim()),
            None => (false, term.strip_prefix('+').unwrap_or(term).trim()),
        };
        if body.eq_ignore_ascii_case("$NODEID") {
            if neg || relative {
                return None;
            }
            relative = true;
            continue;
        }
        let v = if let Some(h) = body.strip_prefix("0x").or_else(|| body.strip_prefix("0X")) {
            i128::from_str_radix(h, 16).ok()?
        } else if body.len() > 1 && body.starts_with('0') {
            i128::from_str_radix(&body[1..], 8).ok()?
        } else {
            body.parse::<i128>().ok()?
        };
        constant += if neg { -v } else { v };
    }
    Some(RawValue::Number { constant, relative })
}

fn hex_bytes(t: &str) -> Option<Vec<u8>> {
    let t: String = t.chars().filter(|c| !c.is_whitespace()).collect();
    if !t.len().is_multiple_of(2) {
        return None;
    }
    (0..t.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(t.get(i..i + 2)?, 16).ok())
        .collect()
}

/// Where each section and key is, for error messages (the INI layer keeps no lines).
struct Lines {
    sections: HashMap<String, usize>,
    keys: HashMap<(String, String), usize>,
}

impl Lines {
    fn of(text: &str) -> Self {
        let mut sections = HashMap::new();
        let mut keys = HashMap::new();
        let mut current = String::new();
        for (n, line) in text.lines().enumerate() {
            let l = line.trim();
            if let Some(name) = l.strip_prefix('[').and_then(|r| r.split(']').next()) {
                current = name.trim().to_ascii_uppercase();
                sections.entry(current.clone()).or_insert(n + 1);
            } else if let Some((k, _)) = l.split_once('=')
                && !l.starts_with(';')
                && !l.starts_with('#')
            {
                keys.entry((current.clone(), k.trim().to_ascii_uppercase()))
                    .or_insert(n + 1);
            }
        }
        Self { sections, keys }
    }

    fn section(&self, section: &str) -> usize {
        self.sections
            .get(&section.to_ascii_uppercase())
            .copied()
            .unwrap_or(0)
    }

    fn key(&self, section: &str, key: &str) -> usize {
        self.keys
            .get(&(section.to_ascii_uppercase(), key.to_ascii_uppercase()))
            .copied()
            .unwrap_or_else(|| self.section(section))
    }
}

struct Reader<'a> {
    ini: &'a Ini,
    lines: Lines,
    warnings: Vec<Warning>,
}

impl Reader<'_> {
    fn error(&self, section: &str, key: &str, message: impl Into<String>) -> EdsError {
        EdsError {
            line: self.lines.key(section, key),
            section: section.to_owned(),
            key: key.to_owned(),
            message: message.into(),
        }
    }

    fn warn(&mut self, line: usize, message: impl Into<String>) {
        self.warnings.push(Warning {
            line,
            message: message.into(),
        });
    }

    fn section(&self, name: &str) -> Option<&Properties> {
        self.ini.section(Some(name))
    }

    /// A number key of a section: absent or empty is `None`; garbage (or `$NODEID`,
    /// which only values and limits may hold) is an error.
    fn number(&self, section: &str, key: &str) -> Result<Option<i128>, EdsError> {
        match self.node_number(section, key)? {
            Some(RawValue::Number {
                constant,
                relative: false,
            }) => Ok(Some(constant)),
            Some(_) => Err(self.not_a_number(section, key)),
            None => Ok(None),
        }
    }

    /// A number key that may be relative to the node id (`$NODEID+0x180`): absent or
    /// empty is `None`; garbage is an error.
    fn node_number(&self, section: &str, key: &str) -> Result<Option<RawValue>, EdsError> {
        let Some(text) = self.section(section).and_then(|p| p.get(key)) else {
            return Ok(None);
        };
        if text.trim().is_empty() {
            return Ok(None);
        }
        match parse_number(text) {
            Some(raw) => Ok(Some(raw)),
            None => Err(self.not_a_number(section, key)),
        }
    }

    fn not_a_number(&self, section: &str, key: &str) -> EdsError {
        let text = self.section(section).and_then(|p| p.get(key)).unwrap_or("");
        self.error(section, key, format!("`{text}` is not a number"))
    }

    fn flag(&self, section: &str, key: &str) -> Result<bool, EdsError> {
        Ok(self.number(section, key)?.unwrap_or(0) != 0)
    }

    fn text(&self, section: &str, key: &str) -> String {
        self.section(section)
            .and_then(|p| p.get(key))
            .unwrap_or("")
            .trim()
            .to_owned()
    }

    fn device_info(&mut self) -> Result<DeviceInfo, EdsError> {
        const S: &str = "DeviceInfo";
        if self.section(S).is_none() {
            self.warn(0, "no [DeviceInfo] section: device information unknown");
        }
        let u32_of = |r: &Self, key: &str| -> Result<Option<u32>, EdsError> {
            r.number(S, key)?
                .map(|v| {
                    u32::try_from(v)
                        .map_err(|_| r.error(S, key, format!("{v} is not a UNSIGNED32")))
                })
                .transpose()
        };
        let mut baud_rates_kbit = Vec::new();
        for kbit in [10u32, 20, 50, 125, 250, 500, 800, 1000] {
            if self.flag(S, &format!("BaudRate_{kbit}"))? {
                baud_rates_kbit.push(kbit);
            }
        }
        let small = |r: &Self, key: &str| -> Result<u16, EdsError> {
            let v = r.number(S, key)?.unwrap_or(0);
            u16::try_from(v).map_err(|_| r.error(S, key, format!("{v} is out of range")))
        };
        Ok(DeviceInfo {
            vendor_name: self.text(S, "VendorName"),
            vendor_number: u32_of(self, "VendorNumber")?,
            product_name: self.text(S, "ProductName"),
            product_number: u32_of(self, "ProductNumber")?,
            revision_number: u32_of(self, "RevisionNumber")?,
            order_code: self.text(S, "OrderCode"),
            baud_rates_kbit,
            simple_boot_up_master: self.flag(S, "SimpleBootUpMaster")?,
            simple_boot_up_slave: self.flag(S, "SimpleBootUpSlave")?,
            granularity: small(self, "Granularity")?.min(64) as u8,
            nr_of_rx_pdo: small(self, "NrOfRXPDO")?,
            nr_of_tx_pdo: small(self, "NrOfTXPDO")?,
            lss_supported: self.flag(S, "LSS_Supported")?,
        })
    }

    fn check_file_info(&mut self) {
        let version = self.text("FileInfo", "EDSVersion");
        if self.section("FileInfo").is_none() {
            self.warn(0, "no [FileInfo] section");
        } else if version != "4.0" {
            let line = self.lines.key("FileInfo", "EDSVersion");
            self.warn(
                line,
                format!("EDSVersion `{version}`, not 4.0: read as CiA 306 v1.3"),
            );
        }
        if self.section("Comments").is_some() {
            let line = self.lines.section("Comments");
            let declared = self
                .number("Comments", "Lines")
                .ok()
                .flatten()
                .unwrap_or(-1);
            let present = self.section("Comments").map_or(0, |p| {
                p.iter()
                    .filter(|(k, _)| {
                        k.to_ascii_lowercase().starts_with("line")
                            && !k.eq_ignore_ascii_case("lines")
                    })
                    .count()
            });
            if declared < 0 {
                self.warn(line, "[Comments] without `Lines`");
            } else if declared as usize != present {
                self.warn(
                    line,
                    format!("[Comments] says Lines={declared} but has {present}"),
                );
            }
        }
    }

    /// The indices the object lists name, with the line of the list entry.
    fn listed(&mut self) -> Result<BTreeMap<u16, usize>, EdsError> {
        let mut out = BTreeMap::new();
        for list in ["MandatoryObjects", "OptionalObjects", "ManufacturerObjects"] {
            let Some(props) = self.section(list) else {
                continue;
            };
            let declared = self.number(list, "SupportedObjects")?;
            let mut count = 0i128;
            let items: Vec<(String, String)> = props
                .iter()
                .filter(|(k, _)| !k.eq_ignore_ascii_case("SupportedObjects"))
                .map(|(k, v)| (k.to_owned(), v.to_owned()))
                .collect();
            for (k, v) in items {
                count += 1;
                match parse_number(&v) {
                    Some(RawValue::Number {
                        constant,
                        relative: false,
                    }) if (0..=0xFFFF).contains(&constant) => {
                        out.insert(constant as u16, self.lines.key(list, &k));
                    }
                    _ => return Err(self.error(list, &k, format!("`{v}` is not an object index"))),
                }
            }
            if let Some(d) = declared
                && d != count
            {
                let line = self.lines.key(list, "SupportedObjects");
                self.warn(
                    line,
                    format!("[{list}] says SupportedObjects={d} but lists {count}"),
                );
            }
        }
        Ok(out)
    }

    fn entry(
        &mut self,
        section: &str,
        sub: u8,
        object: Option<&str>,
    ) -> Result<Option<EdsEntry>, EdsError> {
        let line = self.lines.section(section);
        let Some(dt) = self.number(section, "DataType")? else {
            return Err(self.error(
                section,
                "DataType",
                "missing: every sub-entry needs a data type",
            ));
        };
        let Some(data_type) = u16::try_from(dt).ok().and_then(DataType::from_code) else {
            self.warn(
                line,
                format!("[{section}] DataType 0x{dt:04X} is not supported here: entry skipped"),
            );
            return Ok(None);
        };
        let access_text = self.text(section, "AccessType");
        let access = match Access::parse(&access_text) {
            Some(a) => a,
            None => {
                self.warn(
                    self.lines.key(section, "AccessType"),
                    format!("[{section}] AccessType `{access_text}` unknown: read as ro"),
                );
                Access::Ro
            }
        };
        let mut name = self.text(section, "ParameterName");
        if name.is_empty() {
            name = object.map_or_else(|| format!("sub-index {sub}"), |o| format!("{o} {sub}"));
        }
        Ok(Some(EdsEntry {
            sub,
            name,
            data_type,
            access,
            default: self.value(section, "DefaultValue", data_type)?,
            parameter_value: self.value(section, "ParameterValue", data_type)?,
            low_limit: self.limit(section, "LowLimit", data_type)?,
            high_limit: self.limit(section, "HighLimit", data_type)?,
            pdo_mapping: self.flag(section, "PDOMapping")?,
            line,
        }))
    }

    /// A value key (`DefaultValue`, `ParameterValue`) of an entry of `data_type`: a number
    /// (possibly node-relative) that fits the type, or text of a string type.
    fn value(
        &self,
        section: &str,
        key: &str,
        data_type: DataType,
    ) -> Result<Option<RawValue>, EdsError> {
        let Some(text) = self.section(section).and_then(|p| p.get(key)) else {
            return Ok(None);
        };
        let raw = if data_type.is_integer() || data_type == DataType::Real32 {
            match self.node_number(section, key)? {
                Some(raw) => raw,
                None => return Ok(None),
            }
        } else if text.is_empty() && data_type != DataType::VisibleString {
            return Ok(None);
        } else {
            RawValue::Text(text.to_owned())
        };
        let probe = NodeId::new(1).map_err(|_| self.error(section, key, "node id"))?;
        if raw.resolve(data_type, probe).is_none() {
            let why = match raw {
                RawValue::Number { .. } => format!("`{text}` does not fit {data_type:?}"),
                RawValue::Text(_) => format!("`{text}` is not a {data_type:?}"),
            };
            return Err(self.error(section, key, why));
        }
        Ok(Some(raw))
    }

    /// A limit key (`LowLimit`, `HighLimit`): a number, possibly node-relative, for an
    /// integer entry; none for others.
    fn limit(
        &self,
        section: &str,
        key: &str,
        data_type: DataType,
    ) -> Result<Option<RawValue>, EdsError> {
        if !data_type.is_integer() {
            return Ok(None);
        }
        self.node_number(section, key)
    }

    fn object(&mut self, index: u16, section: &str) -> Result<Option<EdsObject>, EdsError> {
        let line = self.lines.section(section);
        let name = self.text(section, "ParameterName");
        let Some(object_type) = self.object_type(section, line)? else {
            return Ok(None);
        };
        if matches!(object_type, ObjectType::Var | ObjectType::Domain) {
            let entry = self.var_entry(section, object_type, &name, line)?;
            return Ok(entry.map(|e| EdsObject {
                index,
                name,
                object_type,
                entries: vec![e],
            }));
        }
        if self.number(section, "CompactSubObj")?.unwrap_or(0) != 0 {
            self.warn(
                line,
                format!("[{section}] CompactSubObj is not supported: skipped"),
            );
            return Ok(None);
        }
        let subs = self.sub_sections(index, section, line)?;
        let mut entries = Vec::with_capacity(subs.len());
        for (n, s) in subs {
            if let Some(e) = self.entry(&s, n, Some(&name))? {
                entries.push(e);
            }
        }
        if (0x1600..=0x17FF).contains(&index) || (0x1A00..=0x1BFF).contains(&index) {
            self.complete_mapping_count(section, line, &mut entries);
        }
        Ok(Some(EdsObject {
            index,
            name,
            object_type,
            entries,
        }))
    }

    /// The section's object type; `None` for one without data (NULL, DEFTYPE, DEFSTRUCT)
    /// or unknown (a warning).
    fn object_type(&mut self, section: &str, line: usize) -> Result<Option<ObjectType>, EdsError> {
        let code = self.number(section, "ObjectType")?.unwrap_or(0x7);
        Ok(match code {
            0x2 => Some(ObjectType::Domain),
            0x7 => Some(ObjectType::Var),
            0x8 => Some(ObjectType::Array),
            0x9 => Some(ObjectType::Record),
            0x0 | 0x5 | 0x6 => None,
            other => {
                self.warn(
                    line,
                    format!("[{section}] ObjectType {other} unknown: skipped"),
                );
                None
            }
        })
    }

    /// The one entry of a VAR or DOMAIN (a DOMAIN may give no data type).
    fn var_entry(
        &mut self,
        section: &str,
        object_type: ObjectType,
        name: &str,
        line: usize,
    ) -> Result<Option<EdsEntry>, EdsError> {
        if object_type == ObjectType::Domain && self.number(section, "DataType")?.is_none() {
            return Ok(Some(EdsEntry {
                sub: 0,
                name: name.to_owned(),
                data_type: DataType::Domain,
                access: Access::parse(&self.text(section, "AccessType")).unwrap_or(Access::Rw),
                default: None,
                parameter_value: None,
                low_limit: None,
                high_limit: None,
                pdo_mapping: false,
                line,
            }));
        }
        self.entry(section, 0, None)
    }

    /// The sub-entry sections of an ARRAY or RECORD (`[1018sub1]`, any case), in order;
    /// a `SubNumber` missing or not matching them is a warning.
    fn sub_sections(
        &mut self,
        index: u16,
        section: &str,
        line: usize,
    ) -> Result<Vec<(u8, String)>, EdsError> {
        let declared = self.number(section, "SubNumber")?;
        let prefix = format!("{index:04X}SUB").to_ascii_uppercase();
        let mut subs: Vec<(u8, String)> = self
            .ini
            .sections()
            .flatten()
            .filter_map(|s| {
                let up = s.to_ascii_uppercase();
                let rest = up.strip_prefix(&prefix)?;
                u8::from_str_radix(rest, 16).ok().map(|n| (n, s.to_owned()))
            })
            .collect();
        subs.sort_by_key(|(n, _)| *n);
        subs.dedup_by_key(|(n, _)| *n);
        match declared {
            None => self.warn(
                line,
                format!(
                    "[{section}] has no SubNumber: {} sub-entries found",
                    subs.len()
                ),
            ),
            Some(d) if d != subs.len() as i128 => self.warn(
                line,
                format!(
                    "[{section}] says SubNumber={d} but has {} sub-entries",
                    subs.len()
                ),
            ),
            _ => {}
        }
        Ok(subs)
    }

    /// A PDO mapping object without its count (sub 0, or its value): the entries that map
    /// something, with a warning.
    fn complete_mapping_count(&mut self, section: &str, line: usize, entries: &mut Vec<EdsEntry>) {
        let mapped = entries
            .iter()
            .filter(|e| e.sub > 0)
            .filter(|e| {
                matches!(e.parameter_value.as_ref().or(e.default.as_ref()),
                    Some(RawValue::Number { constant, .. }) if *constant != 0)
            })
            .count();
        let count_value = Some(RawValue::Number {
            constant: mapped as i128,
            relative: false,
        });
        match entries.iter_mut().find(|e| e.sub == 0) {
            Some(count) if count.default.is_none() && count.parameter_value.is_none() => {
                self.warnings.push(Warning {
                    line: count.line,
                    message: format!(
                        "[{section}] mapping count (sub 0) has no value: {mapped}, the entries that map an object"
                    ),
                });
                count.default = count_value;
            }
            Some(_) => {}
            None => {
                self.warnings.push(Warning {
                    line,
                    message: format!(
                        "[{section}] has no mapping count (sub 0): {mapped}, the entries that map an object"
                    ),
                });
                entries.insert(
                    0,
                    EdsEntry {
                        sub: 0,
                        name: "Number of mapped objects".into(),
                        data_type: DataType::Unsigned8,
                        access: Access::Rw,
                        default: count_value,
                        parameter_value: None,
                        low_limit: None,
                        high_limit: None,
                        pdo_mapping: false,
                        line,
                    },
                );
            }
        }
    }
}

impl Eds {
    /// Parses EDS or DCF text. Errors name the line, section and key.
    pub fn parse(text: &str) -> Result<Self, EdsError> {
        let opt = ParseOption {
            enabled_quote: false,
            enabled_escape: false,
            enabled_indented_mutiline_value: false,
            enabled_preserve_key_leading_whitespace: false,
        };
        let ini = Ini::load_from_str_opt(text, opt).map_err(|e| EdsError {
            line: e.line,
            section: String::new(),
            key: String::new(),
            message: format!("not an INI file: {}", e.msg),
        })?;
        let mut r = Reader {
            ini: &ini,
            lines: Lines::of(text),
            warnings: Vec::new(),
        };
        r.check_file_info();
        let device_info = r.device_info()?;
        let listed = r.listed()?;
        let mut described: BTreeMap<u16, String> = BTreeMap::new();
        for s in ini.sections().flatten() {
            if s.len() == 4
                && let Ok(i) = u16::from_str_radix(s, 16)
            {
                described.entry(i).or_insert_with(|| s.to_owned());
            }
        }
        let mut objects = Vec::new();
        for (&index, section) in &described {
            if !listed.is_empty() && !listed.contains_key(&index) {
                let line = r.lines.section(section);
                r.warn(
                    line,
                    format!("[{section}] is described but in no object list: read anyway"),
                );
            }
            if let Some(o) = r.object(index, section)? {
                objects.push(o);
            }
        }
        for (index, line) in &listed {
            if !described.contains_key(index) {
                r.warn(
                    *line,
                    format!("object 0x{index:04X} is listed but not described: absent"),
                );
            }
        }
        let node_id = r
            .number("DeviceComissioning", "NodeID")?
            .and_then(|v| u8::try_from(v).ok());
        let file_info = ini
            .section(Some("FileInfo"))
            .map(|p| {
                p.iter()
                    .map(|(k, v)| (k.to_owned(), v.to_owned()))
                    .collect()
            })
            .unwrap_or_default();
        let warnings = r.warnings;
        Ok(Self {
            file_info,
            device_info,
            objects,
            node_id,
            warnings,
        })
    }

    /// The object at `index`.
    pub fn object(&self, index: u16) -> Option<&EdsObject> {
        self.objects.iter().find(|o| o.index == index)
    }

    /// The sub-entry `index:sub`.
    pub fn entry(&self, index: u16, sub: u8) -> Option<&EdsEntry> {
        self.object(index)?.entries.iter().find(|e| e.sub == sub)
    }

    /// The value the device starts with at `index:sub` for `node`: the DCF's
    /// ParameterValue, else the DefaultValue; `None` where the file gives neither. The
    /// identity's vendor ID and product code (0x1018:01, :02), which makers' files often
    /// leave without a value, are `[DeviceInfo]`'s VendorNumber and ProductNumber then.
    pub fn value(&self, index: u16, sub: u8, node: NodeId) -> Option<Value> {
        let e = self.entry(index, sub)?;
        let from_device_info = match (index, sub) {
            (0x1018, 1) => self.device_info.vendor_number,
            (0x1018, 2) => self.device_info.product_number,
            _ => None,
        };
        match e.parameter_value.as_ref().or(e.default.as_ref()) {
            Some(raw) => raw.resolve(e.data_type, node),
            None => from_device_info
                .filter(|_| e.data_type == DataType::Unsigned32)
                .map(Value::U32),
        }
    }

    /// The device's dictionary for `node`. Entries without a value hold zero (or empty);
    /// they are returned beside it, for the caller to fill in or report.
    pub fn to_dictionary(&self, node: NodeId) -> (ObjectDictionary, Vec<(u16, u8)>) {
        let mut od = ObjectDictionary::new();
        let mut without_value = Vec::new();
        for o in &self.objects {
            if o.object_type != ObjectType::Var {
                od.set_object_name(o.index, o.name.clone());
            }
            for e in &o.entries {
                let value = match self.value(o.index, e.sub, node) {
                    Some(v) => v,
                    None => {
                        without_value.push((o.index, e.sub));
                        e.data_type.zero()
                    }
                };
                let mut entry = Entry::new(e.name.clone(), e.access, value);
                entry.pdo_mappable = e.pdo_mapping;
                (entry.min, entry.max) = e.limits(node);
                od.insert(o.index, e.sub, entry);
            }
        }
        (od, without_value)
    }
}

#[cfg(test)]
mod tests;
