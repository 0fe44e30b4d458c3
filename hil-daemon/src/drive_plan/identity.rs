//! Identity and modes: a CiA 402 drive, the one the config was written for, with cyclic
//! synchronous torque; the mode set last before the enable.

use super::*;

/// The device type a CiA 402 drive's, and the identity the config expects
/// (`drive.expect`).
pub(super) fn identity(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    match facts.value(index::DEVICE_TYPE, 0) {
        Some(t) if !cia402::is_cia402_device(t as u32) => p.missing.push(format!(
            "0x1000 device type = 0x{t:08X}: not a CiA 402 drive (profile 0x0192 in the low word)"
        )),
        _ if !facts.has(index::DEVICE_TYPE, 0) => p
            .missing
            .push("0x1000 device type is absent: not a CANopen device".into()),
        _ => {}
    }
    if let Some(e) = &input.drive.expect {
        let checks = [
            (
                "device_type",
                "0x1000",
                facts.value(index::DEVICE_TYPE, 0),
                e.device_type,
            ),
            (
                "vendor_id",
                "0x1018:01",
                facts.value(index::IDENTITY, 1),
                e.vendor_id,
            ),
            (
                "product_code",
                "0x1018:02",
                facts.value(index::IDENTITY, 2),
                e.product_code,
            ),
            (
                "revision",
                "0x1018:03",
                facts.value(index::IDENTITY, 3),
                e.revision,
            ),
        ];
        for (key, object, actual, expected) in checks {
            let Some(expected) = expected else { continue };
            match actual {
                Some(a) if a as u32 == expected => {}
                Some(a) => {
                    let text = format!(
                        "{object} = 0x{a:08X}, drive.expect.{key} = 0x{expected:08X}: not the drive this config was written for"
                    );
                    match e.policy {
                        IdentityPolicy::Warn => p.warnings.push(text),
                        IdentityPolicy::Refuse => p.missing.push(text),
                    }
                }
                None => p.warnings.push(format!(
                    "{object} is not known before bring-up: drive.expect.{key} checked then"
                )),
            }
        }
    }
}

/// Cyclic synchronous torque among the supported modes (0x6502), or a fallback.
pub(super) fn modes(facts: &DriveFacts, p: &mut Plan) {
    if facts.has(index::SUPPORTED_MODES, 0) {
        match facts.value(index::SUPPORTED_MODES, 0) {
            Some(m) if !cia402::supports(m as u32, Mode::CyclicSyncTorque) => p.missing.push(format!(
                "0x6502 supported drive modes = 0x{m:08X}: no cyclic synchronous torque (bit 9 clear)"
            )),
            Some(_) => {}
            None => p.warnings.push(
                "0x6502 has no value in the EDS: read from the drive at bring-up (CST needs bit 9)"
                    .into(),
            ),
        }
    } else {
        p.fallbacks.push(
            "no 0x6502 supported drive modes: mode 10 written to 0x6060 and confirmed through 0x6061"
                .into(),
        );
    }
}

/// The mode, last before the enable sequence; halt cleared first where a master left it
/// set, for drives refuse or ignore a change of mode under halt.
pub(super) fn mode(facts: &DriveFacts, p: &mut Plan) {
    if facts.has(index::MODES, 0) {
        if let Some(word) = facts
            .value(index::CONTROLWORD, 0)
            .filter(|w| *w as u16 & cia402::cw::HALT != 0)
        {
            p.write(
                index::CONTROLWORD,
                0,
                Value::U16(0),
                &format!(
                    "halt cleared (controlword 0x{word:04X} has bit 8 set): drives refuse or ignore a change of mode while it is"
                ),
            );
            p.warnings.push(format!(
                "controlword 0x{word:04X}: halt (bit 8) left set, by another master or an earlier session; cleared (0x6040 = 0) before the mode is set"
            ));
        }
        p.write(
            index::MODES,
            0,
            Value::I8(Mode::CyclicSyncTorque.code()),
            "cyclic synchronous torque",
        );
    } else {
        p.missing
            .push("no 0x6060 modes of operation: the mode cannot be selected".into());
    }
}
