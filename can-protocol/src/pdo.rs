//! Process data objects (CiA 301 v4.2, 7.2.2 and 7.5.2.35-7.5.2.38): communication
//! parameters, mapping entries, packing of mapped values, the remapping procedure, and the
//! checks a device applies to writes of its PDO parameters.

use crate::od::{Entry, ObjectDictionary, Value};
use crate::sdo::SdoAbortCode;

/// Receive (consumed by the device) or transmit (produced by it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PdoKind {
    /// RPDO: communication 0x1400+, mapping 0x1600+.
    Receive,
    /// TPDO: communication 0x1800+, mapping 0x1A00+.
    Transmit,
}

/// The largest number of entries one PDO maps (8 bytes of 8 bits each).
pub const MAX_ENTRIES: usize = 8;

impl PdoKind {
    /// Communication parameter index of PDO `n` (1-based).
    pub fn comm_index(self, n: u16) -> u16 {
        match self {
            Self::Receive => 0x1400 + (n - 1),
            Self::Transmit => 0x1800 + (n - 1),
        }
    }

    /// Mapping parameter index of PDO `n` (1-based).
    pub fn mapping_index(self, n: u16) -> u16 {
        self.comm_index(n) + 0x200
    }

    /// Which PDO parameter object `index` is, if any: (kind, number, is_mapping).
    pub fn classify(index: u16) -> Option<(Self, u16, bool)> {
        match index {
            0x1400..=0x15FF => Some((Self::Receive, index - 0x1400 + 1, false)),
            0x1600..=0x17FF => Some((Self::Receive, index - 0x1600 + 1, true)),
            0x1800..=0x19FF => Some((Self::Transmit, index - 0x1800 + 1, false)),
            0x1A00..=0x1BFF => Some((Self::Transmit, index - 0x1A00 + 1, true)),
            _ => None,
        }
    }
}

/// Sub-index 1 of a communication parameter: the COB-ID used by the PDO (CiA 301 Table 65).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoCobId {
    /// Bit 31 clear: the PDO exists and is valid.
    pub valid: bool,
    /// Bit 30 clear: RTR allowed on this PDO.
    pub rtr_allowed: bool,
    /// Bit 29: 29-bit CAN id.
    pub extended: bool,
    /// The CAN id.
    pub can_id: u32,
}

impl PdoCobId {
    /// A valid 11-bit PDO COB-ID without RTR.
    pub fn valid(can_id: u16) -> Self {
        Self {
            valid: true,
            rtr_allowed: false,
            extended: false,
            can_id: can_id.into(),
        }
    }

    /// Decodes the 32-bit parameter.
    pub fn from_u32(raw: u32) -> Self {
        let extended = raw & (1 << 29) != 0;
        Self {
            valid: raw & (1 << 31) == 0,
            rtr_allowed: raw & (1 << 30) == 0,
            extended,
            can_id: raw & if extended { 0x1FFF_FFFF } else { 0x7FF },
        }
    }

    /// Encodes the 32-bit parameter.
    pub fn to_u32(self) -> u32 {
        (u32::from(!self.valid) << 31)
            | (u32::from(!self.rtr_allowed) << 30)
            | (u32::from(self.extended) << 29)
            | self.can_id
    }

    /// The same COB-ID with bit 31 set (PDO invalid), as step 1 of remapping.
    pub fn invalidated(self) -> Self {
        Self {
            valid: false,
            ..self
        }
    }
}

/// Transmission type (sub-index 2; CiA 301 Table 66 and Table 67).
pub mod transmission {
    /// Synchronous, acyclic.
    pub const SYNC_ACYCLIC: u8 = 0;
    /// Synchronous, on every SYNC (1..=240 is every n-th SYNC).
    pub const SYNC_EVERY: u8 = 1;
    /// RTR-only, synchronous (TPDO only).
    pub const RTR_SYNC: u8 = 252;
    /// RTR-only, event-driven (TPDO only).
    pub const RTR_EVENT: u8 = 253;
    /// Event-driven, manufacturer specific.
    pub const EVENT_MANUFACTURER: u8 = 254;
    /// Event-driven, device profile specific.
    pub const EVENT_PROFILE: u8 = 255;

    /// True if `tt` is a synchronous type (0..=240).
    pub fn is_synchronous(tt: u8) -> bool {
        tt <= 240
    }

    /// True if `tt` is allowed for an RPDO (`receive`) or a TPDO.
    pub fn is_valid(tt: u8, receive: bool) -> bool {
        match tt {
            0..=240 | 254 | 255 => true,
            252 | 253 => !receive,
            _ => false,
        }
    }
}

/// The communication parameter record of one PDO.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CommParams {
    /// Sub 1.
    pub cob_id: PdoCobId,
    /// Sub 2.
    pub transmission_type: u8,
    /// Sub 3, in multiples of 100 us (TPDO).
    pub inhibit_time_100us: u16,
    /// Sub 5, in ms (0 = off).
    pub event_timer_ms: u16,
    /// Sub 6, SYNC start value (TPDO).
    pub sync_start: u8,
}

impl CommParams {
    /// A valid synchronous PDO on `can_id`, sent or applied on every SYNC.
    pub fn synchronous(can_id: u16) -> Self {
        Self {
            cob_id: PdoCobId::valid(can_id),
            transmission_type: transmission::SYNC_EVERY,
            inhibit_time_100us: 0,
            event_timer_ms: 0,
            sync_start: 0,
        }
    }
}

/// One mapping entry: `index << 16 | sub << 8 | bits` (CiA 301 Figure 73).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct MapEntry {
    /// Mapped object index.
    pub index: u16,
    /// Mapped sub-index.
    pub sub: u8,
    /// Length in bits.
    pub bits: u8,
}

impl MapEntry {
    /// An entry.
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        Self { index, sub, bits }
    }

    /// Decodes the 32-bit mapping value.
    pub fn from_u32(raw: u32) -> Self {
        Self {
            index: (raw >> 16) as u16,
            sub: (raw >> 8) as u8,
            bits: raw as u8,
        }
    }

    /// Encodes the 32-bit mapping value.
    pub fn to_u32(self) -> u32 {
        u32::from(self.index) << 16 | u32::from(self.sub) << 8 | u32::from(self.bits)
    }
}

/// Why a PDO payload does not fit its mapping.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PdoError {
    /// The frame's length is not the mapped length.
    #[error("PDO has {got} data bytes, its mapping needs {expected}")]
    WrongLength {
        /// Mapped length in bytes.
        expected: u8,
        /// Received length.
        got: u8,
    },
    /// The number of values does not match the number of entries.
    #[error("PDO mapping has {expected} entries, {got} values were given")]
    WrongValueCount {
        /// Number of entries.
        expected: usize,
        /// Number of values.
        got: usize,
    },
    /// The mapping is longer than 64 bits or has more than 8 entries.
    #[error("PDO mapping of {bits} bits in {entries} entries exceeds 64 bits / 8 entries")]
    TooLong {
        /// Total bits.
        bits: u32,
        /// Entries.
        entries: usize,
    },
}

/// A PDO mapping: the objects carried, in order, least significant bit first. Held
/// inline (at most 8 entries): a copy costs no allocation, on the drive's per-PDO path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct PdoMapping {
    slots: [MapEntry; MAX_ENTRIES],
    len: u8,
}

impl PdoMapping {
    /// A mapping of up to 8 entries totalling at most 64 bits.
    pub fn new(entries: &[MapEntry]) -> Result<Self, PdoError> {
        let bits: u32 = entries.iter().map(|e| u32::from(e.bits)).sum();
        if bits > 64 || entries.len() > MAX_ENTRIES || entries.iter().any(|e| e.bits == 0) {
            return Err(PdoError::TooLong {
                bits,
                entries: entries.len(),
            });
        }
        let mut slots = [MapEntry::default(); MAX_ENTRIES];
        slots[..entries.len()].copy_from_slice(entries);
        Ok(Self {
            slots,
            len: entries.len() as u8,
        })
    }

    /// The entries.
    pub fn entries(&self) -> &[MapEntry] {
        &self.slots[..usize::from(self.len)]
    }

    /// Total mapped bits.
    pub fn bits(&self) -> u32 {
        self.entries().iter().map(|e| u32::from(e.bits)).sum()
    }

    /// The PDO length in bytes.
    pub fn byte_len(&self) -> u8 {
        self.bits().div_ceil(8) as u8
    }

    /// Packs one raw value per entry (low `bits` of each are used) into the PDO payload.
    /// Returns the bytes and the length.
    pub fn pack(&self, values: &[u64]) -> Result<([u8; 8], u8), PdoError> {
        if values.len() != self.entries().len() {
            return Err(PdoError::WrongValueCount {
                expected: self.entries().len(),
                got: values.len(),
            });
        }
        let mut acc: u64 = 0;
        let mut shift = 0u32;
        for (e, &v) in self.entries().iter().zip(values) {
            acc |= (v & mask(e.bits)) << shift;
            shift += u32::from(e.bits);
        }
        Ok((acc.to_le_bytes(), self.byte_len()))
    }

    /// Unpacks a payload into one raw value per entry. The payload must have exactly the
    /// mapped length: shorter or longer frames are rejected, not guessed at.
    pub fn unpack_into(&self, data: &[u8], out: &mut [u64]) -> Result<(), PdoError> {
        if data.len() != usize::from(self.byte_len()) {
            return Err(PdoError::WrongLength {
                expected: self.byte_len(),
                got: data.len().min(255) as u8,
            });
        }
        if out.len() != self.entries().len() {
            return Err(PdoError::WrongValueCount {
                expected: self.entries().len(),
                got: out.len(),
            });
        }
        let mut b = [0u8; 8];
        b[..data.len()].copy_from_slice(data);
        let mut acc = u64::from_le_bytes(b);
        for (e, slot) in self.entries().iter().zip(out.iter_mut()) {
            *slot = acc & mask(e.bits);
            acc = acc.checked_shr(u32::from(e.bits)).unwrap_or(0);
        }
        Ok(())
    }

    /// [`unpack_into`](Self::unpack_into) into a new vector.
    pub fn unpack(&self, data: &[u8]) -> Result<Vec<u64>, PdoError> {
        let mut out = vec![0; self.entries().len()];
        self.unpack_into(data, &mut out)?;
        Ok(out)
    }
}

fn mask(bits: u8) -> u64 {
    if bits >= 64 {
        u64::MAX
    } else {
        (1u64 << bits) - 1
    }
}

/// Sign-extends the low `bits` of `raw` (for signed mapped objects).
pub fn sign_extend(raw: u64, bits: u8) -> i64 {
    if bits == 0 || bits >= 64 {
        return raw as i64;
    }
    let shift = 64 - u32::from(bits);
    ((raw << shift) as i64) >> shift
}

/// One SDO write of the remapping procedure.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParameterWrite {
    /// Object index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// The value.
    pub value: Value,
}

/// The SDO writes that configure PDO `n` (CiA 301 7.5.2.36 "dynamic mapping"): invalidate
/// the COB-ID, set the transmission type (and event timer), clear the mapping count, write
/// the entries, set the count, validate the COB-ID.
pub fn remap_sequence(
    kind: PdoKind,
    n: u16,
    comm: &CommParams,
    mapping: &PdoMapping,
) -> Vec<ParameterWrite> {
    let ci = kind.comm_index(n);
    let mi = kind.mapping_index(n);
    let w = |index, sub, value| ParameterWrite { index, sub, value };
    let mut seq = vec![
        w(ci, 1, Value::U32(comm.cob_id.invalidated().to_u32())),
        w(ci, 2, Value::U8(comm.transmission_type)),
    ];
    if kind == PdoKind::Transmit {
        seq.push(w(ci, 3, Value::U16(comm.inhibit_time_100us)));
    }
    seq.push(w(ci, 5, Value::U16(comm.event_timer_ms)));
    seq.push(w(mi, 0, Value::U8(0)));
    for (i, e) in mapping.entries().iter().enumerate() {
        seq.push(w(mi, i as u8 + 1, Value::U32(e.to_u32())));
    }
    seq.push(w(mi, 0, Value::U8(mapping.entries().len() as u8)));
    seq.push(w(ci, 1, Value::U32(comm.cob_id.to_u32())));
    seq
}

/// Adds the communication and mapping objects of PDO `n` to a dictionary. They are
/// writable in pre-operational only, as on most CiA 402 drives.
pub fn insert_objects(
    od: &mut ObjectDictionary,
    kind: PdoKind,
    n: u16,
    comm: &CommParams,
    mapping: &PdoMapping,
) {
    let ci = kind.comm_index(n);
    let mi = kind.mapping_index(n);
    let transmit = kind == PdoKind::Transmit;
    let word = if transmit { "transmit" } else { "receive" };
    od.set_object_name(ci, format!("{word} PDO {n} communication parameter"));
    od.set_object_name(mi, format!("{word} PDO {n} mapping parameter"));
    let highest: u8 = if transmit { 6 } else { 5 };
    od.insert(
        ci,
        0,
        Entry::constant("highest sub-index supported", Value::U8(highest)),
    );
    od.insert(
        ci,
        1,
        Entry::rw("COB-ID used by PDO", Value::U32(comm.cob_id.to_u32())).pre_operational_only(),
    );
    od.insert(
        ci,
        2,
        Entry::rw("transmission type", Value::U8(comm.transmission_type)).pre_operational_only(),
    );
    if transmit {
        od.insert(
            ci,
            3,
            Entry::rw("inhibit time", Value::U16(comm.inhibit_time_100us)).pre_operational_only(),
        );
        od.insert(
            ci,
            6,
            Entry::rw("SYNC start value", Value::U8(comm.sync_start)).pre_operational_only(),
        );
    }
    od.insert(
        ci,
        5,
        Entry::rw("event timer", Value::U16(comm.event_timer_ms)).pre_operational_only(),
    );
    od.insert(
        mi,
        0,
        Entry::rw(
            "number of mapped objects",
            Value::U8(mapping.entries().len() as u8),
        )
        .pre_operational_only(),
    );
    for s in 1..=MAX_ENTRIES as u8 {
        let raw = mapping
            .entries()
            .get(usize::from(s) - 1)
            .map_or(0, |e| e.to_u32());
        od.insert(
            mi,
            s,
            Entry::rw("mapping entry", Value::U32(raw)).pre_operational_only(),
        );
    }
}

/// Reads the communication parameters of PDO `n` from a dictionary.
pub fn read_comm(od: &ObjectDictionary, kind: PdoKind, n: u16) -> Option<CommParams> {
    let ci = kind.comm_index(n);
    let get = |sub| od.get_i64(ci, sub);
    Some(CommParams {
        cob_id: PdoCobId::from_u32(get(1)? as u32),
        transmission_type: get(2)? as u8,
        inhibit_time_100us: get(3).unwrap_or(0) as u16,
        event_timer_ms: get(5).unwrap_or(0) as u16,
        sync_start: get(6).unwrap_or(0) as u8,
    })
}

/// Reads the active mapping of PDO `n` (its first sub-0 entries) from a dictionary.
pub fn read_mapping(od: &ObjectDictionary, kind: PdoKind, n: u16) -> Option<PdoMapping> {
    let mi = kind.mapping_index(n);
    let count = od.get_i64(mi, 0)? as u8;
    let entries: Option<Vec<MapEntry>> = (1..=count)
        .map(|s| od.get_i64(mi, s).map(|v| MapEntry::from_u32(v as u32)))
        .collect();
    PdoMapping::new(&entries?).ok()
}

/// The checks a device applies to a write of a PDO parameter, before storing it: a
/// [`crate::od::WriteCheck`], for [`ObjectDictionary::add_write_check`] (then
/// [`ObjectDictionary::write`] calls it for every index; other objects pass).
///
/// The abort codes follow CANopenNode (CO_PDO.c), a widely deployed stack: a mapping change
/// while the PDO is valid, or of an entry while sub 0 is not 0, is "unsupported access".
pub fn check_parameter_write(
    od: &ObjectDictionary,
    index: u16,
    sub: u8,
    value: &Value,
) -> Result<(), SdoAbortCode> {
    let Some((kind, n, is_mapping)) = PdoKind::classify(index) else {
        return Ok(());
    };
    let receive = kind == PdoKind::Receive;
    let raw = value.as_i64().unwrap_or(0);
    let pdo_valid = read_comm(od, kind, n).is_some_and(|c| c.cob_id.valid);
    if !is_mapping {
        match sub {
            1 => {
                let new = PdoCobId::from_u32(raw as u32);
                if !new.extended && raw as u32 & 0x1FFF_F800 != 0 {
                    return Err(SdoAbortCode::InvalidValue);
                }
                let old = read_comm(od, kind, n).map(|c| c.cob_id);
                // CiA 301 7.5.2.35: bits 0-29 may not change while the PDO exists.
                if let Some(old) = old
                    && old.valid
                    && new.valid
                    && (old.can_id != new.can_id || old.extended != new.extended)
                {
                    return Err(SdoAbortCode::InvalidValue);
                }
            }
            2 if !transmission::is_valid(raw as u8, receive) => {
                return Err(SdoAbortCode::InvalidValue);
            }
            _ => {}
        }
        return Ok(());
    }
    if pdo_valid {
        return Err(SdoAbortCode::UnsupportedAccess);
    }
    let mi = kind.mapping_index(n);
    if sub == 0 {
        let count = raw as usize;
        if count > MAX_ENTRIES {
            return Err(SdoAbortCode::PdoLength);
        }
        let mut bits = 0u32;
        for s in 1..=count as u8 {
            let e = MapEntry::from_u32(od.get_i64(mi, s).unwrap_or(0) as u32);
            od.check_mappable(e.index, e.sub, e.bits, receive)
                .map_err(|_| SdoAbortCode::NotMappable)?;
            bits += u32::from(e.bits);
        }
        if bits > 64 {
            return Err(SdoAbortCode::PdoLength);
        }
        return Ok(());
    }
    if od.get_i64(mi, 0).unwrap_or(0) != 0 {
        return Err(SdoAbortCode::UnsupportedAccess);
    }
    let e = MapEntry::from_u32(raw as u32);
    if raw != 0 {
        od.check_mappable(e.index, e.sub, e.bits, receive)
            .map_err(|_| SdoAbortCode::NotMappable)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nmt::NmtState;
    use proptest::prelude::*;

    /// The default TPDO1 (ARCHITECTURE.md, Principles): statusword, position actual, torque actual.
    fn tpdo1() -> PdoMapping {
        PdoMapping::new(&[
            MapEntry::new(0x6041, 0, 16),
            MapEntry::new(0x6064, 0, 32),
            MapEntry::new(0x6077, 0, 16),
        ])
        .unwrap()
    }

    #[test]
    fn mapping_entry_bytes() {
        // CiA 402 default mapping entry for the statusword: 0x60410010.
        assert_eq!(MapEntry::new(0x6041, 0, 16).to_u32(), 0x6041_0010);
        assert_eq!(
            MapEntry::from_u32(0x6064_0020),
            MapEntry::new(0x6064, 0, 32)
        );
    }

    #[test]
    fn cob_id_bits() {
        // CiA 301 Table 65: 0x80000182 is TPDO1 of node 2, not valid.
        let c = PdoCobId::from_u32(0x8000_0182);
        assert!(!c.valid && !c.extended && c.can_id == 0x182);
        assert_eq!(PdoCobId::valid(0x182).to_u32(), 0x4000_0182);
        assert_eq!(PdoCobId::valid(0x182).invalidated().to_u32(), 0xC000_0182);
    }

    #[test]
    fn pack_tpdo1_on_literal_bytes() {
        // Statusword 0x0637 (operation enabled, remote, target reached), position -2 counts,
        // torque 100 per mille: 37 06 FE FF FF FF 64 00.
        let m = tpdo1();
        let (b, n) = m.pack(&[0x0637, (-2i32) as u32 as u64, 100]).unwrap();
        assert_eq!(
            &b[..n as usize],
            &[0x37, 0x06, 0xFE, 0xFF, 0xFF, 0xFF, 0x64, 0x00]
        );
        let raw = m.unpack(&b[..n as usize]).unwrap();
        assert_eq!(sign_extend(raw[1], 32), -2);
        assert_eq!(
            m.unpack(&b[..7]),
            Err(PdoError::WrongLength {
                expected: 8,
                got: 7
            })
        );
    }

    #[test]
    fn bit_level_mapping() {
        let m = PdoMapping::new(&[
            MapEntry::new(1, 0, 1),
            MapEntry::new(2, 0, 3),
            MapEntry::new(3, 0, 4),
        ])
        .unwrap();
        let (b, n) = m.pack(&[1, 0b101, 0xA]).unwrap();
        assert_eq!((b[0], n), (0b1010_1011, 1));
        assert!(PdoMapping::new(&[MapEntry::new(1, 0, 32), MapEntry::new(2, 0, 33)]).is_err());
    }

    #[test]
    fn remap_sequence_follows_the_procedure() {
        let seq = remap_sequence(
            PdoKind::Transmit,
            1,
            &CommParams::synchronous(0x182),
            &tpdo1(),
        );
        let steps: Vec<(u16, u8, Value)> =
            seq.into_iter().map(|w| (w.index, w.sub, w.value)).collect();
        assert_eq!(steps.first(), Some(&(0x1800, 1, Value::U32(0xC000_0182))));
        assert_eq!(steps[1], (0x1800, 2, Value::U8(1)));
        let sub0: Vec<_> = steps.iter().filter(|s| s.0 == 0x1A00 && s.1 == 0).collect();
        assert_eq!(
            sub0,
            [&(0x1A00, 0, Value::U8(0)), &(0x1A00, 0, Value::U8(3))]
        );
        assert_eq!(steps.last(), Some(&(0x1800, 1, Value::U32(0x4000_0182))));
    }

    fn drive_od() -> ObjectDictionary {
        let mut od = ObjectDictionary::new();
        od.add_write_check(check_parameter_write);
        od.insert(0x6041, 0, Entry::ro("statusword", Value::U16(0)).mappable());
        od.insert(
            0x6064,
            0,
            Entry::ro("position actual", Value::I32(0)).mappable(),
        );
        od.insert(
            0x6077,
            0,
            Entry::ro("torque actual", Value::I16(0)).mappable(),
        );
        od.insert(0x6072, 0, Entry::rw("max torque", Value::U16(0)));
        insert_objects(
            &mut od,
            PdoKind::Transmit,
            1,
            &CommParams::synchronous(0x182),
            &tpdo1(),
        );
        od.set_nmt_state(NmtState::PreOperational);
        od
    }

    #[test]
    fn device_rules_for_pdo_parameters() {
        let mut od = drive_od();
        // Mapping may not change while the PDO is valid.
        assert_eq!(
            od.write(0x1A00, 0, &[0]),
            Err(SdoAbortCode::UnsupportedAccess)
        );
        // COB-ID may not change while valid; invalidating is fine.
        assert_eq!(
            od.write(0x1800, 1, &0x4000_0183u32.to_le_bytes()),
            Err(SdoAbortCode::InvalidValue)
        );
        assert_eq!(od.write(0x1800, 2, &[245]), Err(SdoAbortCode::InvalidValue));
        od.write(0x1800, 1, &0xC000_0182u32.to_le_bytes()).unwrap();
        // Entries only with sub 0 = 0.
        assert_eq!(
            od.write(0x1A00, 1, &0x6041_0010u32.to_le_bytes()),
            Err(SdoAbortCode::UnsupportedAccess)
        );
        od.write(0x1A00, 0, &[0]).unwrap();
        assert_eq!(
            od.write(0x1A00, 1, &0x6072_0010u32.to_le_bytes()),
            Err(SdoAbortCode::NotMappable)
        );
        assert_eq!(
            od.write(0x1A00, 1, &0x1234_0010u32.to_le_bytes()),
            Err(SdoAbortCode::NotMappable)
        );
        assert_eq!(
            od.write(0x1A00, 9, &0u32.to_le_bytes()),
            Err(SdoAbortCode::NoSubindex)
        );
        od.write(0x1A00, 1, &0x6064_0020u32.to_le_bytes()).unwrap();
        od.write(0x1A00, 2, &0x6064_0020u32.to_le_bytes()).unwrap();
        od.write(0x1A00, 3, &0x6041_0010u32.to_le_bytes()).unwrap();
        assert_eq!(od.write(0x1A00, 0, &[3]), Err(SdoAbortCode::PdoLength));
        assert_eq!(od.write(0x1A00, 0, &[9]), Err(SdoAbortCode::PdoLength));
        od.write(0x1A00, 0, &[2]).unwrap();
        od.write(0x1800, 1, &0x4000_0182u32.to_le_bytes()).unwrap();
        let m = read_mapping(&od, PdoKind::Transmit, 1).unwrap();
        assert_eq!(
            m.entries(),
            &[MapEntry::new(0x6064, 0, 32), MapEntry::new(0x6064, 0, 32)]
        );
        // In operational every PDO parameter is refused with the device-state code.
        od.set_nmt_state(NmtState::Operational);
        assert_eq!(
            od.write(0x1800, 1, &0xC000_0182u32.to_le_bytes()),
            Err(SdoAbortCode::DeviceState)
        );
    }

    fn arb_mapping() -> impl Strategy<Value = PdoMapping> {
        proptest::collection::vec(1u8..=32, 1..=8)
            .prop_filter("fits in 64 bits", |b| {
                b.iter().map(|&x| u32::from(x)).sum::<u32>() <= 64
            })
            .prop_map(|bits| {
                let entries: Vec<_> = bits
                    .iter()
                    .enumerate()
                    .map(|(i, &b)| MapEntry::new(0x2000 + i as u16, 0, b))
                    .collect();
                PdoMapping::new(&entries).unwrap()
            })
    }

    proptest! {
        #[test]
        fn pack_unpack_round_trip(m in arb_mapping(), seed in any::<[u64; 8]>()) {
            let values: Vec<u64> = m.entries().iter().zip(seed).map(|(e, v)| v & mask(e.bits)).collect();
            let (b, n) = m.pack(&values).unwrap();
            prop_assert_eq!(m.unpack(&b[..n as usize]).unwrap(), values);
        }

        #[test]
        fn parameter_round_trips(raw in any::<u32>()) {
            prop_assert_eq!(MapEntry::from_u32(raw).to_u32(), raw);
            let c = PdoCobId::from_u32(raw);
            prop_assert_eq!(PdoCobId::from_u32(c.to_u32()), c);
        }

        #[test]
        fn arbitrary_payloads_never_panic(m in arb_mapping(), data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let _ = m.unpack(&data);
        }

        #[test]
        fn arbitrary_parameter_writes_never_panic(index in prop_oneof![Just(0x1800u16), Just(0x1A00)], sub in 0u8..10, v in any::<u32>()) {
            let mut od = drive_od();
            let _ = od.write(index, sub, &v.to_le_bytes());
            let _ = od.write(index, sub, &[v as u8]);
        }
    }
}
