//! The object dictionary (CiA 301 v4.2, 7.4): typed entries with access rights, PDO
//! mappability, value limits and a device-state gate, and the SDO abort code a real device
//! returns for every way an access can fail.

use std::borrow::Cow;
use std::collections::BTreeMap;

use crate::nmt::NmtState;
use crate::sdo::{SdoAbortCode, SdoTarget};

/// Basic data types (CiA 301 7.4.7.1, Table 44), with their data type index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DataType {
    /// 0x0001.
    Boolean,
    /// 0x0002.
    Integer8,
    /// 0x0003.
    Integer16,
    /// 0x0004.
    Integer32,
    /// 0x0005.
    Unsigned8,
    /// 0x0006.
    Unsigned16,
    /// 0x0007.
    Unsigned32,
    /// 0x0008.
    Real32,
    /// 0x0009.
    VisibleString,
    /// 0x000A.
    OctetString,
    /// 0x000F: an opaque block of bytes (firmware, files).
    Domain,
    /// 0x0015.
    Integer64,
    /// 0x001B.
    Unsigned64,
}

impl DataType {
    /// Every type this dictionary holds.
    pub const ALL: [DataType; 13] = [
        Self::Boolean,
        Self::Integer8,
        Self::Integer16,
        Self::Integer32,
        Self::Unsigned8,
        Self::Unsigned16,
        Self::Unsigned32,
        Self::Real32,
        Self::VisibleString,
        Self::OctetString,
        Self::Domain,
        Self::Integer64,
        Self::Unsigned64,
    ];

    /// Size in bytes, for the fixed-size types.
    pub fn size(self) -> Option<usize> {
        Some(match self {
            Self::Boolean | Self::Integer8 | Self::Unsigned8 => 1,
            Self::Integer16 | Self::Unsigned16 => 2,
            Self::Integer32 | Self::Unsigned32 | Self::Real32 => 4,
            Self::Integer64 | Self::Unsigned64 => 8,
            Self::VisibleString | Self::OctetString | Self::Domain => return None,
        })
    }

    /// True for the signed integer types.
    pub fn is_signed(self) -> bool {
        matches!(
            self,
            Self::Integer8 | Self::Integer16 | Self::Integer32 | Self::Integer64
        )
    }

    /// True for the integer types (booleans included), whose values are numbers.
    pub fn is_integer(self) -> bool {
        !matches!(
            self,
            Self::Real32 | Self::VisibleString | Self::OctetString | Self::Domain
        )
    }

    /// The data type's object index (0x0001 = BOOLEAN, ...).
    pub fn code(self) -> u16 {
        match self {
            Self::Boolean => 0x0001,
            Self::Integer8 => 0x0002,
            Self::Integer16 => 0x0003,
            Self::Integer32 => 0x0004,
            Self::Unsigned8 => 0x0005,
            Self::Unsigned16 => 0x0006,
            Self::Unsigned32 => 0x0007,
            Self::Real32 => 0x0008,
            Self::VisibleString => 0x0009,
            Self::OctetString => 0x000A,
            Self::Domain => 0x000F,
            Self::Integer64 => 0x0015,
            Self::Unsigned64 => 0x001B,
        }
    }

    /// The type of a data type index, if this dictionary holds it.
    pub fn from_code(code: u16) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.code() == code)
    }

    /// The value a freshly created entry of this type holds: zero, or empty.
    pub fn zero(self) -> Value {
        match self {
            Self::Real32 => Value::Real32(0),
            Self::VisibleString => Value::VisibleString(String::new()),
            Self::OctetString => Value::OctetString(Vec::new()),
            Self::Domain => Value::Domain(Vec::new()),
            t => Value::from_i64(t, 0).unwrap_or(Value::U8(0)),
        }
    }
}

/// A typed value.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Value {
    /// BOOLEAN.
    Boolean(bool),
    /// INTEGER8.
    I8(i8),
    /// INTEGER16.
    I16(i16),
    /// INTEGER32.
    I32(i32),
    /// UNSIGNED8.
    U8(u8),
    /// UNSIGNED16.
    U16(u16),
    /// UNSIGNED32.
    U32(u32),
    /// REAL32, as its IEEE 754 bits (so values compare exactly).
    Real32(u32),
    /// INTEGER64.
    I64(i64),
    /// UNSIGNED64.
    U64(u64),
    /// VISIBLE_STRING.
    VisibleString(String),
    /// OCTET_STRING.
    OctetString(Vec<u8>),
    /// DOMAIN.
    Domain(Vec<u8>),
}

impl Value {
    /// The value's type.
    pub fn data_type(&self) -> DataType {
        match self {
            Self::Boolean(_) => DataType::Boolean,
            Self::I8(_) => DataType::Integer8,
            Self::I16(_) => DataType::Integer16,
            Self::I32(_) => DataType::Integer32,
            Self::U8(_) => DataType::Unsigned8,
            Self::U16(_) => DataType::Unsigned16,
            Self::U32(_) => DataType::Unsigned32,
            Self::Real32(_) => DataType::Real32,
            Self::I64(_) => DataType::Integer64,
            Self::U64(_) => DataType::Unsigned64,
            Self::VisibleString(_) => DataType::VisibleString,
            Self::OctetString(_) => DataType::OctetString,
            Self::Domain(_) => DataType::Domain,
        }
    }

    /// Little-endian bytes as transferred by SDO and PDO.
    pub fn to_bytes(&self) -> Vec<u8> {
        match self {
            Self::Boolean(b) => vec![u8::from(*b)],
            Self::I8(v) => v.to_le_bytes().to_vec(),
            Self::I16(v) => v.to_le_bytes().to_vec(),
            Self::I32(v) => v.to_le_bytes().to_vec(),
            Self::U8(v) => vec![*v],
            Self::U16(v) => v.to_le_bytes().to_vec(),
            Self::U32(v) | Self::Real32(v) => v.to_le_bytes().to_vec(),
            Self::I64(v) => v.to_le_bytes().to_vec(),
            Self::U64(v) => v.to_le_bytes().to_vec(),
            Self::VisibleString(s) => s.as_bytes().to_vec(),
            Self::OctetString(b) | Self::Domain(b) => b.clone(),
        }
    }

    /// Decodes bytes of type `ty`, with the abort codes of CiA 301 for a wrong length.
    pub fn from_bytes(ty: DataType, bytes: &[u8]) -> Result<Self, SdoAbortCode> {
        if let Some(size) = ty.size() {
            if bytes.len() > size {
                return Err(SdoAbortCode::LengthTooHigh);
            }
            if bytes.len() < size {
                return Err(SdoAbortCode::LengthTooLow);
            }
        }
        let mut b8 = [0u8; 8];
        b8[..bytes.len().min(8)].copy_from_slice(&bytes[..bytes.len().min(8)]);
        let u = u64::from_le_bytes(b8);
        Ok(match ty {
            DataType::Boolean => match bytes[0] {
                0 => Self::Boolean(false),
                1 => Self::Boolean(true),
                _ => return Err(SdoAbortCode::InvalidValue),
            },
            DataType::Real32 => Self::Real32(u as u32),
            DataType::VisibleString => Self::VisibleString(
                // VISIBLE_STRING is ISO 646 printable; anything else is an invalid value.
                std::str::from_utf8(bytes)
                    .ok()
                    .filter(|s| s.chars().all(|c| c.is_ascii() && !c.is_ascii_control()))
                    .ok_or(SdoAbortCode::InvalidValue)?
                    .to_owned(),
            ),
            DataType::OctetString => Self::OctetString(bytes.to_vec()),
            DataType::Domain => Self::Domain(bytes.to_vec()),
            t => Self::from_i64(t, u as i64).ok_or(SdoAbortCode::InvalidValue)?,
        })
    }

    /// The value as an integer (booleans as 0/1, UNSIGNED64 as its bits); `None` for
    /// strings, domains and reals.
    pub fn as_i64(&self) -> Option<i64> {
        Some(match self {
            Self::Boolean(b) => i64::from(*b),
            Self::I8(v) => (*v).into(),
            Self::I16(v) => (*v).into(),
            Self::I32(v) => (*v).into(),
            Self::U8(v) => (*v).into(),
            Self::U16(v) => (*v).into(),
            Self::U32(v) => (*v).into(),
            Self::I64(v) => *v,
            Self::U64(v) => *v as i64,
            Self::Real32(_) | Self::VisibleString(_) | Self::OctetString(_) | Self::Domain(_) => {
                return None;
            }
        })
    }

    /// An integer value of type `ty` from a raw integer (truncating, as a PDO does).
    pub fn from_i64(ty: DataType, raw: i64) -> Option<Self> {
        Some(match ty {
            DataType::Boolean => Self::Boolean(raw != 0),
            DataType::Integer8 => Self::I8(raw as i8),
            DataType::Integer16 => Self::I16(raw as i16),
            DataType::Integer32 => Self::I32(raw as i32),
            DataType::Unsigned8 => Self::U8(raw as u8),
            DataType::Unsigned16 => Self::U16(raw as u16),
            DataType::Unsigned32 => Self::U32(raw as u32),
            DataType::Integer64 => Self::I64(raw),
            DataType::Unsigned64 => Self::U64(raw as u64),
            DataType::Real32
            | DataType::VisibleString
            | DataType::OctetString
            | DataType::Domain => return None,
        })
    }

    /// The integer range a type holds, for limit checks and EDS values.
    pub fn range_of(ty: DataType) -> Option<(i128, i128)> {
        Some(match ty {
            DataType::Boolean => (0, 1),
            DataType::Integer8 => (i8::MIN.into(), i8::MAX.into()),
            DataType::Integer16 => (i16::MIN.into(), i16::MAX.into()),
            DataType::Integer32 => (i32::MIN.into(), i32::MAX.into()),
            DataType::Integer64 => (i64::MIN.into(), i64::MAX.into()),
            DataType::Unsigned8 => (0, u8::MAX.into()),
            DataType::Unsigned16 => (0, u16::MAX.into()),
            DataType::Unsigned32 => (0, u32::MAX.into()),
            DataType::Unsigned64 => (0, u64::MAX.into()),
            _ => return None,
        })
    }
}

/// Access rights (CiA 301 7.4.5, Table 43; CiA 306 adds `rwr` and `rww`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    /// Read only; the device may change it.
    Ro,
    /// Write only.
    Wo,
    /// Read and write.
    Rw,
    /// Read and write; process input (mapped into TPDOs).
    Rwr,
    /// Read and write; process output (mapped into RPDOs).
    Rww,
    /// Read only, never changes.
    Const,
}

impl Access {
    /// Readable over SDO.
    pub fn readable(self) -> bool {
        !matches!(self, Self::Wo)
    }
    /// Writable over SDO.
    pub fn writable(self) -> bool {
        matches!(self, Self::Wo | Self::Rw | Self::Rwr | Self::Rww)
    }
    /// The CiA 306 spelling (`ro`, `wo`, `rw`, `rwr`, `rww`, `const`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ro => "ro",
            Self::Wo => "wo",
            Self::Rw => "rw",
            Self::Rwr => "rwr",
            Self::Rww => "rww",
            Self::Const => "const",
        }
    }
    /// Parses the CiA 306 spelling, in any case.
    pub fn parse(text: &str) -> Option<Self> {
        Some(match text.trim().to_ascii_lowercase().as_str() {
            "ro" => Self::Ro,
            "wo" => Self::Wo,
            "rw" => Self::Rw,
            "rwr" => Self::Rwr,
            "rww" => Self::Rww,
            "const" => Self::Const,
            _ => return None,
        })
    }
}

/// One sub-entry of the dictionary.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Entry {
    /// Human-readable name (the parameter name of the profile or the EDS).
    pub name: Cow<'static, str>,
    /// Access right.
    pub access: Access,
    /// May be mapped into a PDO.
    pub pdo_mappable: bool,
    /// Inclusive lower limit of a write (integers).
    pub min: Option<i64>,
    /// Inclusive upper limit of a write (integers).
    pub max: Option<i64>,
    /// Writes are refused (0x08000022) unless the node is pre-operational.
    pub pre_operational_only: bool,
    /// The current value; its variant is the entry's type.
    pub value: Value,
}

impl Entry {
    /// A read-write entry with no limits.
    pub fn rw(name: &'static str, value: Value) -> Self {
        Self::new(name, Access::Rw, value)
    }
    /// A read-only entry.
    pub fn ro(name: &'static str, value: Value) -> Self {
        Self::new(name, Access::Ro, value)
    }
    /// A constant entry.
    pub fn constant(name: &'static str, value: Value) -> Self {
        Self::new(name, Access::Const, value)
    }
    /// A write-only entry.
    pub fn wo(name: &'static str, value: Value) -> Self {
        Self::new(name, Access::Wo, value)
    }

    /// An entry with the given access and no limits.
    pub fn new(name: impl Into<Cow<'static, str>>, access: Access, value: Value) -> Self {
        Self {
            name: name.into(),
            access,
            pdo_mappable: false,
            min: None,
            max: None,
            pre_operational_only: false,
            value,
        }
    }

    /// Marks the entry PDO-mappable.
    pub fn mappable(mut self) -> Self {
        self.pdo_mappable = true;
        self
    }

    /// Sets inclusive write limits.
    pub fn range(mut self, min: i64, max: i64) -> Self {
        self.min = Some(min);
        self.max = Some(max);
        self
    }

    /// Refuses writes outside pre-operational.
    pub fn pre_operational_only(mut self) -> Self {
        self.pre_operational_only = true;
        self
    }

    /// The entry's type.
    pub fn data_type(&self) -> DataType {
        self.value.data_type()
    }
}

/// A device's own check of a write before it is stored (the PDO parameter rules of the
/// `pdo` module above this one, for instance), given to the dictionary with
/// [`ObjectDictionary::add_write_check`]: the generic dictionary knows no profile's rules.
pub type WriteCheck = fn(&ObjectDictionary, u16, u8, &Value) -> Result<(), SdoAbortCode>;

/// An entry's key: index and sub-index in one integer, ordered as the pair is.
fn key(index: u16, sub: u8) -> u32 {
    (u32::from(index) << 8) | u32::from(sub)
}

/// [`key`] taken apart.
fn unkey(k: u32) -> (u16, u8) {
    ((k >> 8) as u16, k as u8)
}

/// The entries: kept in the order they were added (so an entry stays where it is), found
/// by a hash of the packed key, iterated in key order through a sorted view built when
/// first asked for after a change.
#[derive(Clone, Debug, Default)]
struct Entries {
    keys: Vec<u32>,
    values: Vec<Entry>,
    index: rustc_hash::FxHashMap<u32, usize>,
    /// Positions in key order; reset by every insertion and removal.
    order: std::sync::OnceLock<Vec<usize>>,
}

impl Entries {
    fn insert(&mut self, k: u32, e: Entry) {
        if let Some(&i) = self.index.get(&k) {
            self.values[i] = e;
            return;
        }
        self.index.insert(k, self.keys.len());
        self.keys.push(k);
        self.values.push(e);
        self.order = std::sync::OnceLock::new();
    }

    fn get(&self, k: u32) -> Option<&Entry> {
        self.index.get(&k).map(|&i| &self.values[i])
    }

    fn get_mut(&mut self, k: u32) -> Option<&mut Entry> {
        self.index.get(&k).map(|&i| &mut self.values[i])
    }

    fn slot(&self, k: u32) -> Slot {
        let pos = self.index.get(&k).map_or(u32::MAX, |&i| i as u32);
        Slot { pos, key: k }
    }

    /// Where the entry of `s` is: at its position, or found by its key if it moved (or
    /// was added since).
    fn position(&self, s: Slot) -> Option<usize> {
        let pos = s.pos as usize;
        match self.keys.get(pos) {
            Some(&k) if k == s.key => Some(pos),
            _ => self.index.get(&s.key).copied(),
        }
    }

    fn at(&self, s: Slot) -> Option<&Entry> {
        self.position(s).map(|i| &self.values[i])
    }

    fn at_mut(&mut self, s: Slot) -> Option<&mut Entry> {
        self.position(s).map(|i| &mut self.values[i])
    }

    fn order(&self) -> &[usize] {
        self.order.get_or_init(|| {
            let mut o: Vec<usize> = (0..self.keys.len()).collect();
            o.sort_unstable_by_key(|&i| self.keys[i]);
            o
        })
    }

    /// The entries with keys in `lo..=hi`, in key order.
    fn range(&self, lo: u32, hi: u32) -> impl Iterator<Item = (&u32, &Entry)> {
        let o = self.order();
        let a = o.partition_point(|&i| self.keys[i] < lo);
        let b = o.partition_point(|&i| self.keys[i] <= hi);
        o[a..b].iter().map(|&i| (&self.keys[i], &self.values[i]))
    }

    fn retain(&mut self, keep: impl Fn(u32) -> bool) {
        let (keys, values): (Vec<u32>, Vec<Entry>) = std::mem::take(&mut self.keys)
            .into_iter()
            .zip(std::mem::take(&mut self.values))
            .filter(|(k, _)| keep(*k))
            .unzip();
        self.index = keys.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        self.keys = keys;
        self.values = values;
        self.order = std::sync::OnceLock::new();
    }
}

/// Where an entry sits in an [`ObjectDictionary`], for code that reads or writes it every
/// cycle (PDO mappings, a drive's actual values): found by its key once, then reached
/// without hashing. A slot stays valid whatever changes: if its entry has moved (an object
/// was removed) or did not exist when the slot was taken, the key finds it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Slot {
    pos: u32,
    key: u32,
}

impl Slot {
    /// The entry's index and sub-index.
    pub fn address(self) -> (u16, u8) {
        unkey(self.key)
    }
}

/// `value` into `entry` if there is one of its type (the device's own, unchecked write).
fn assign(entry: Option<&mut Entry>, value: Value) -> bool {
    match entry {
        Some(e) if e.data_type() == value.data_type() => {
            e.value = value;
            true
        }
        _ => false,
    }
}

/// The object dictionary of one device.
///
/// Writes through [`SdoTarget`] (or [`ObjectDictionary::write`]) are checked as a device
/// checks them; [`ObjectDictionary::set`] is the device's own, unchecked, update path.
#[derive(Clone, Debug, Default)]
pub struct ObjectDictionary {
    /// Found by a hash of the packed key (the drive looks entries up a dozen times a
    /// cycle; a B-tree of tuple keys was a quarter of a lockstep cycle).
    entries: Entries,
    object_names: BTreeMap<u16, Cow<'static, str>>,
    nmt_state: Option<NmtState>,
    write_checks: Vec<WriteCheck>,
}

impl ObjectDictionary {
    /// An empty dictionary.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a check every checked write passes before it is stored, after the entry's own
    /// access, type, range and device-state checks.
    pub fn add_write_check(&mut self, check: WriteCheck) {
        self.write_checks.push(check);
    }

    /// Adds or replaces an entry.
    pub fn insert(&mut self, index: u16, sub: u8, entry: Entry) {
        self.entries.insert(key(index, sub), entry);
    }

    /// Names an object (a record's or an array's own name, beside its sub-entries').
    pub fn set_object_name(&mut self, index: u16, name: impl Into<Cow<'static, str>>) {
        self.object_names.insert(index, name.into());
    }

    /// The object's own name: the one set, else its sub-index 0's.
    pub fn object_name(&self, index: u16) -> Option<&str> {
        self.object_names
            .get(&index)
            .map(|n| n.as_ref())
            .or_else(|| self.entry(index, 0).map(|e| e.name.as_ref()))
    }

    /// The indices present, in order.
    pub fn indices(&self) -> Vec<u16> {
        let mut v: Vec<u16> = self
            .entries
            .range(0, u32::MAX)
            .map(|(k, _)| unkey(*k).0)
            .collect();
        v.dedup();
        v
    }

    /// The sub-entries of one object, in order.
    pub fn subs(&self, index: u16) -> impl Iterator<Item = (u8, &Entry)> {
        self.entries
            .range(key(index, 0), key(index, u8::MAX))
            .map(|(k, e)| (unkey(*k).1, e))
    }

    /// Removes an object with all its sub-entries.
    pub fn remove_object(&mut self, index: u16) {
        self.entries.retain(|k| unkey(k).0 != index);
        self.object_names.remove(&index);
    }

    /// The NMT state that device-state checks use (`pre_operational_only` entries).
    pub fn set_nmt_state(&mut self, state: NmtState) {
        self.nmt_state = Some(state);
    }

    /// An entry, if present.
    pub fn entry(&self, index: u16, sub: u8) -> Option<&Entry> {
        self.entries.get(key(index, sub))
    }

    /// True if any sub-index of `index` exists.
    pub fn has_object(&self, index: u16) -> bool {
        self.entries
            .range(key(index, 0), key(index, u8::MAX))
            .next()
            .is_some()
    }

    /// Looks an entry up with the abort code for "no object" or "no sub-index".
    pub fn lookup(&self, index: u16, sub: u8) -> Result<&Entry, SdoAbortCode> {
        self.entry(index, sub).ok_or(if self.has_object(index) {
            SdoAbortCode::NoSubindex
        } else {
            SdoAbortCode::NoObject
        })
    }

    /// The current value (no access check: the device's own view).
    pub fn get(&self, index: u16, sub: u8) -> Option<&Value> {
        self.entry(index, sub).map(|e| &e.value)
    }

    /// An integer value (no access check).
    pub fn get_i64(&self, index: u16, sub: u8) -> Option<i64> {
        self.get(index, sub).and_then(Value::as_i64)
    }

    /// The [`Slot`] of `index:sub`, to be used with [`ObjectDictionary::entry_at`],
    /// [`ObjectDictionary::get_i64_at`] and [`ObjectDictionary::set_at`].
    pub fn slot(&self, index: u16, sub: u8) -> Slot {
        self.entries.slot(key(index, sub))
    }

    /// [`ObjectDictionary::entry`] by slot.
    pub fn entry_at(&self, slot: Slot) -> Option<&Entry> {
        self.entries.at(slot)
    }

    /// [`ObjectDictionary::get_i64`] by slot.
    pub fn get_i64_at(&self, slot: Slot) -> Option<i64> {
        self.entries.at(slot).and_then(|e| e.value.as_i64())
    }

    /// [`ObjectDictionary::set`] by slot.
    pub fn set_at(&mut self, slot: Slot, value: Value) -> bool {
        assign(self.entries.at_mut(slot), value)
    }

    /// Sets a value from the device side, bypassing access rights and limits. The type
    /// must match the entry's; returns false (and changes nothing) otherwise.
    pub fn set(&mut self, index: u16, sub: u8, value: Value) -> bool {
        assign(self.entries.get_mut(key(index, sub)), value)
    }

    /// Reads as an SDO client would: the write-only check applies.
    pub fn read(&self, index: u16, sub: u8) -> Result<&Value, SdoAbortCode> {
        let e = self.lookup(index, sub)?;
        if !e.access.readable() {
            return Err(SdoAbortCode::WriteOnly);
        }
        Ok(&e.value)
    }

    /// Writes as an SDO client would: existence, access, length, limits, device state and
    /// the PDO parameter rules, in that order, each with its abort code.
    pub fn write(&mut self, index: u16, sub: u8, bytes: &[u8]) -> Result<(), SdoAbortCode> {
        let e = self.lookup(index, sub)?;
        if !e.access.writable() {
            return Err(SdoAbortCode::ReadOnly);
        }
        let value = Value::from_bytes(e.data_type(), bytes)?;
        if let Some(v) = value.as_i64() {
            if e.max.is_some_and(|max| v > max) {
                return Err(SdoAbortCode::ValueTooHigh);
            }
            if e.min.is_some_and(|min| v < min) {
                return Err(SdoAbortCode::ValueTooLow);
            }
        }
        if e.pre_operational_only
            && self
                .nmt_state
                .is_some_and(|s| s != NmtState::PreOperational)
        {
            return Err(SdoAbortCode::DeviceState);
        }
        for check in &self.write_checks {
            check(self, index, sub, &value)?;
        }
        self.set(index, sub, value);
        Ok(())
    }

    /// Checks that `index:sub` can be mapped with `bits` into an RPDO (`receive`) or TPDO.
    pub fn check_mappable(
        &self,
        index: u16,
        sub: u8,
        bits: u8,
        receive: bool,
    ) -> Result<(), SdoAbortCode> {
        let e = self.lookup(index, sub)?;
        let direction_ok = if receive {
            e.access.writable()
        } else {
            e.access.readable()
        };
        let size_ok = e
            .data_type()
            .size()
            .is_some_and(|s| usize::from(bits) == s * 8);
        if !e.pdo_mappable || !direction_ok || !size_ok {
            return Err(SdoAbortCode::NotMappable);
        }
        Ok(())
    }

    /// Iterates over all entries in index order.
    pub fn iter(&self) -> impl Iterator<Item = ((u16, u8), &Entry)> {
        self.entries.range(0, u32::MAX).map(|(k, v)| (unkey(*k), v))
    }
}

impl SdoTarget for ObjectDictionary {
    fn sdo_upload(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, SdoAbortCode> {
        self.read(index, sub).map(Value::to_bytes)
    }

    fn sdo_download_check(
        &mut self,
        index: u16,
        sub: u8,
        size: Option<u32>,
    ) -> Result<(), SdoAbortCode> {
        let e = self.lookup(index, sub)?;
        if !e.access.writable() {
            return Err(SdoAbortCode::ReadOnly);
        }
        match (e.data_type().size(), size) {
            (Some(n), Some(s)) if s as usize > n => Err(SdoAbortCode::LengthTooHigh),
            (Some(n), Some(s)) if (s as usize) < n => Err(SdoAbortCode::LengthTooLow),
            _ => Ok(()),
        }
    }

    fn sdo_download(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), SdoAbortCode> {
        self.write(index, sub, data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Whatever the order entries are added, replaced and removed in, the dictionary
        /// finds each by its key and lists them in key order, as a sorted map would.
        #[test]
        fn lookups_and_key_order_match_a_sorted_map(
            ops in proptest::collection::vec((0x1000u16..0x1008, 0u8..4, 0u32..1000, any::<bool>()), 1..80)
        ) {
            let mut od = ObjectDictionary::new();
            let mut model = std::collections::BTreeMap::new();
            // Slots taken along the way: removals move entries after them.
            let mut slots = Vec::new();
            for (index, sub, v, remove) in ops {
                if remove && v % 5 == 0 {
                    od.remove_object(index);
                    model.retain(|(i, _): &(u16, u8), _| *i != index);
                } else {
                    od.insert(index, sub, Entry::rw("x", Value::U32(v)));
                    model.insert((index, sub), v);
                }
                slots.push(od.slot(index, sub));
                slots.push(od.slot(index ^ 1, sub));
                let listed: Vec<((u16, u8), i64)> =
                    od.iter().map(|(k, e)| (k, e.value.as_i64().unwrap())).collect();
                let want: Vec<((u16, u8), i64)> =
                    model.iter().map(|(k, v)| (*k, i64::from(*v))).collect();
                prop_assert_eq!(listed, want);
            }
            for index in 0x1000u16..0x1008 {
                for sub in 0u8..4 {
                    prop_assert_eq!(od.get_i64(index, sub), model.get(&(index, sub)).map(|v| i64::from(*v)));
                }
                let subs: Vec<u8> = od.subs(index).map(|(s, _)| s).collect();
                let want: Vec<u8> = model.keys().filter(|(i, _)| *i == index).map(|(_, s)| *s).collect();
                prop_assert_eq!(subs, want);
            }
            for slot in slots {
                let (index, sub) = slot.address();
                let want = model.get(&(index, sub)).map(|v| i64::from(*v));
                prop_assert_eq!(od.get_i64_at(slot), want);
                prop_assert_eq!(od.set_at(slot, Value::U32(7777)), want.is_some());
                prop_assert_eq!(od.set_at(slot, Value::U16(1)), false);
                if want.is_some() {
                    prop_assert_eq!(od.get_i64(index, sub), Some(7777));
                    od.set(index, sub, Value::U32(model[&(index, sub)]));
                }
            }
            let mut idx: Vec<u16> = model.keys().map(|(i, _)| *i).collect();
            idx.dedup();
            prop_assert_eq!(od.indices(), idx);
        }
    }

    fn od() -> ObjectDictionary {
        let mut od = ObjectDictionary::new();
        od.insert(
            0x1000,
            0,
            Entry::constant("device type", Value::U32(0x0002_0192)),
        );
        od.insert(
            0x6040,
            0,
            Entry::rw("controlword", Value::U16(0)).mappable(),
        );
        od.insert(
            0x6041,
            0,
            Entry::ro("statusword", Value::U16(0x0250)).mappable(),
        );
        od.insert(
            0x6072,
            0,
            Entry::rw("max torque", Value::U16(1000)).range(0, 3000),
        );
        od.insert(
            0x6060,
            0,
            Entry::rw("modes of operation", Value::I8(0)).range(-1, 10),
        );
        od.insert(0x2000, 0, Entry::wo("password", Value::U32(0)));
        od.insert(
            0x1008,
            0,
            Entry::constant("name", Value::VisibleString("hil-can drive".into())),
        );
        od
    }

    #[test]
    fn each_failure_has_its_abort_code() {
        let mut od = od();
        assert_eq!(od.read(0x1234, 0), Err(SdoAbortCode::NoObject));
        assert_eq!(od.read(0x6040, 1), Err(SdoAbortCode::NoSubindex));
        assert_eq!(od.read(0x2000, 0), Err(SdoAbortCode::WriteOnly));
        assert_eq!(od.write(0x6041, 0, &[0, 0]), Err(SdoAbortCode::ReadOnly));
        assert_eq!(od.write(0x1000, 0, &[0; 4]), Err(SdoAbortCode::ReadOnly));
        assert_eq!(od.write(0x6040, 0, &[0]), Err(SdoAbortCode::LengthTooLow));
        assert_eq!(
            od.write(0x6040, 0, &[0; 3]),
            Err(SdoAbortCode::LengthTooHigh)
        );
        assert_eq!(
            od.write(0x6072, 0, &3001u16.to_le_bytes()),
            Err(SdoAbortCode::ValueTooHigh)
        );
        assert_eq!(
            od.write(0x6060, 0, &[(-2i8) as u8]),
            Err(SdoAbortCode::ValueTooLow)
        );
        assert_eq!(
            od.check_mappable(0x6072, 0, 16, true),
            Err(SdoAbortCode::NotMappable)
        );
        assert_eq!(
            od.check_mappable(0x6041, 0, 16, true),
            Err(SdoAbortCode::NotMappable)
        );
        assert_eq!(
            od.check_mappable(0x6040, 0, 8, true),
            Err(SdoAbortCode::NotMappable)
        );
        assert_eq!(od.check_mappable(0x6041, 0, 16, false), Ok(()));
        assert_eq!(od.write(0x6072, 0, &1500u16.to_le_bytes()), Ok(()));
        assert_eq!(od.get(0x6072, 0), Some(&Value::U16(1500)));
    }

    #[test]
    fn device_state_gate() {
        let mut od = od();
        od.insert(
            0x1017,
            0,
            Entry::rw("producer heartbeat time", Value::U16(0)).pre_operational_only(),
        );
        od.set_nmt_state(NmtState::Operational);
        assert_eq!(
            od.write(0x1017, 0, &[100, 0]),
            Err(SdoAbortCode::DeviceState)
        );
        od.set_nmt_state(NmtState::PreOperational);
        assert_eq!(od.write(0x1017, 0, &[100, 0]), Ok(()));
    }

    #[test]
    fn device_side_set_checks_the_type() {
        let mut od = od();
        assert!(od.set(0x6041, 0, Value::U16(0x0237)));
        assert!(!od.set(0x6041, 0, Value::U32(1)));
        assert!(!od.set(0x9999, 0, Value::U16(1)));
        assert_eq!(od.get_i64(0x6041, 0), Some(0x0237));
    }

    fn arb_value() -> impl Strategy<Value = Value> {
        prop_oneof![
            any::<bool>().prop_map(Value::Boolean),
            any::<i8>().prop_map(Value::I8),
            any::<i16>().prop_map(Value::I16),
            any::<i32>().prop_map(Value::I32),
            any::<u8>().prop_map(Value::U8),
            any::<u16>().prop_map(Value::U16),
            any::<u32>().prop_map(Value::U32),
            "[ -~]{0,40}".prop_map(Value::VisibleString),
        ]
    }

    proptest! {
        #[test]
        fn value_bytes_round_trip(v in arb_value()) {
            prop_assert_eq!(Value::from_bytes(v.data_type(), &v.to_bytes()), Ok(v));
        }

        #[test]
        fn arbitrary_writes_never_panic(index in prop_oneof![Just(0x6040u16), Just(0x6072), Just(0x1008), Just(0x6060), any::<u16>()],
                                        sub in 0u8..3, bytes in proptest::collection::vec(any::<u8>(), 0..12)) {
            let mut od = od();
            let _ = od.write(index, sub, &bytes);
            let _ = od.sdo_download_check(index, sub, Some(bytes.len() as u32));
        }
    }
}
