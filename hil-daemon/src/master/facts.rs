//! What the drive has: the objects the plan needs, read by SDO into `DriveFacts`.

use super::*;

/// Reads what the plan needs to know of the drive: [`drive_plan::QUERIED`], the PDO
/// parameters, and whether 0x6072 and 0x60A9 take writes (by writing back what they hold:
/// no change on the drive). An absent object is a fact, not an error.
pub async fn gather_facts(
    sdo: &mut Sdo<'_>,
    want_max_torque_write: bool,
) -> Result<DriveFacts, BringUpError> {
    let mut facts = DriveFacts {
        source: "SDO".into(),
        from_drive: true,
        ..DriveFacts::default()
    };
    for (i, s) in drive_plan::QUERIED {
        read(sdo, &mut facts, i, s).await?;
    }
    // The maker's motor data, for the cross-check of 0x6076.
    for (i, s) in facts.maker().objects() {
        read(sdo, &mut facts, i, s).await?;
    }
    // The heartbeats it watches beyond the first, for the plan to choose an entry.
    let watches = facts.value(0x1016, 0).unwrap_or(0).clamp(0, 127) as u8;
    for sub in 2..=watches {
        read(sdo, &mut facts, 0x1016, sub).await?;
    }
    for kind in [PdoKind::Receive, PdoKind::Transmit] {
        read_pdos(sdo, &mut facts, kind).await?;
    }
    if let Some(v) = facts.value(0x60A9, 0) {
        probe_write(sdo, &mut facts, 0x60A9, Value::U32(v as u32)).await?;
    }
    if want_max_torque_write && let Some(v) = facts.value(0x6072, 0) {
        probe_write(sdo, &mut facts, 0x6072, Value::U16(v as u16)).await?;
    }
    Ok(facts)
}

/// Reads `i:s` into `facts` if the drive has it; the bytes read.
async fn read(
    sdo: &mut Sdo<'_>,
    facts: &mut DriveFacts,
    i: u16,
    s: u8,
) -> Result<Option<Vec<u8>>, BringUpError> {
    let b = sdo.read_optional(i, s).await?;
    if let Some(bytes) = &b {
        let raw = le_u64(bytes);
        // Sign-extend the signed objects the plan compares (0x60C2:02, 0x6060).
        let value = if (i, s) == (0x60C2, 2) || i == 0x6060 {
            i64::from(raw as u8 as i8)
        } else {
            raw as i64
        };
        facts.entries.entry((i, s)).or_default().value = Some(value);
    }
    Ok(b)
}

/// The drive's PDOs of `kind`: which exist (up to the first absent one), and the
/// parameters and mapping of the first two.
async fn read_pdos(
    sdo: &mut Sdo<'_>,
    facts: &mut DriveFacts,
    kind: PdoKind,
) -> Result<(), BringUpError> {
    for n in 1..=512u16 {
        let ci = kind.comm_index(n);
        if read(sdo, facts, ci, 1).await?.is_none() {
            break;
        }
        if n <= 2 {
            for sub in [2, 3, 5] {
                read(sdo, facts, ci, sub).await?;
            }
            let mi = kind.mapping_index(n);
            for sub in 0..=3 {
                read(sdo, facts, mi, sub).await?;
            }
        }
    }
    Ok(())
}

/// Whether object `i` takes a write, found by writing `value` (what it holds) back.
async fn probe_write(
    sdo: &mut Sdo<'_>,
    facts: &mut DriveFacts,
    i: u16,
    value: Value,
) -> Result<(), BringUpError> {
    let writable = match sdo.write(i, 0, &value).await {
        Ok(()) => true,
        Err(BringUpError::Sdo {
            source:
                SdoError::Aborted {
                    code:
                        SdoAbortCode::ReadOnly
                        | SdoAbortCode::UnsupportedAccess
                        | SdoAbortCode::DeviceState,
                    ..
                },
            ..
        }) => false,
        Err(e) => return Err(e),
    };
    if let Some(f) = facts.entries.get_mut(&(i, 0)) {
        f.writable = Some(writable);
    }
    Ok(())
}

/// A planned write the drive refused for its access or its limits.
#[derive(Clone, Debug)]
pub struct Refused {
    /// The write.
    pub write: drive_plan::PlannedWrite,
    /// The drive's abort code.
    pub code: SdoAbortCode,
}

impl Refused {
    /// `e`, if it is the drive refusing `write` as read-only or beyond its limits.
    pub fn of(write: &drive_plan::PlannedWrite, e: &BringUpError) -> Option<Self> {
        match e {
            BringUpError::Sdo {
                what: "writing",
                source:
                    SdoError::Aborted {
                        code:
                            code @ (SdoAbortCode::ReadOnly
                            | SdoAbortCode::ValueTooHigh
                            | SdoAbortCode::ValueTooLow),
                        ..
                    },
                ..
            } => Some(Self {
                write: write.clone(),
                code: *code,
            }),
            _ => None,
        }
    }
}

/// What a refused write teaches of the drive, into `facts`: read-only (with the value it
/// holds, read now), or a limit just short of the value written.
pub async fn learn(
    sdo: &mut Sdo<'_>,
    facts: &mut DriveFacts,
    refused: &Refused,
) -> Result<(), BringUpError> {
    let (i, s) = (refused.write.index, refused.write.sub);
    let v = refused.write.value.as_i64().unwrap_or(0);
    read(sdo, facts, i, s).await?;
    let fact = facts.entries.entry((i, s)).or_default();
    match refused.code {
        SdoAbortCode::ReadOnly => fact.writable = Some(false),
        SdoAbortCode::ValueTooHigh => fact.high = Some(v - 1),
        _ => fact.low = Some(v + 1),
    }
    Ok(())
}
