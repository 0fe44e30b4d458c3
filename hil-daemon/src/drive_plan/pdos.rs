//! The PDOs: the daemon's set mapped by the CiA 301 procedure, every other PDO disabled.

use super::*;

/// The daemon's PDO set by the CiA 301 procedure; every other PDO disabled.
pub(super) fn pdos(input: &PlanInput<'_>, facts: &DriveFacts, p: &mut Plan) {
    let ours: Vec<(PdoKind, u16)> = pdo_set().iter().map(|(k, n, _)| (*k, *n)).collect();
    for kind in [PdoKind::Receive, PdoKind::Transmit] {
        for n in facts.pdo_numbers(kind) {
            let ci = kind.comm_index(n);
            let cur = PdoCobId::from_u32(facts.value(ci, 1).unwrap_or(0) as u32);
            if !ours.contains(&(kind, n)) && cur.valid {
                p.write(
                    ci,
                    1,
                    Value::U32(cur.invalidated().to_u32()),
                    "not used: disabled",
                );
            }
        }
    }
    for (kind, n, mapping) in pdo_set() {
        let ci = kind.comm_index(n);
        let mi = kind.mapping_index(n);
        let name = match kind {
            PdoKind::Receive => format!("RPDO{n}"),
            PdoKind::Transmit => format!("TPDO{n}"),
        };
        if !facts.has(ci, 1) || !facts.has(mi, 0) {
            p.missing.push(format!(
                "{name} (0x{ci:04X}/0x{mi:04X}) is absent: the cycle needs RPDO1, TPDO1 and TPDO2"
            ));
            continue;
        }
        let cur = PdoCobId::from_u32(facts.value(ci, 1).unwrap_or(0) as u32);
        // Keep bit 30 (RTR) as the drive has it: some drives refuse a change of it.
        let id = PdoCobId {
            valid: true,
            rtr_allowed: cur.rtr_allowed,
            extended: false,
            can_id: cob_for(kind, n, input.node).into(),
        };
        let why = format!("{name} remap");
        p.write(ci, 1, Value::U32(id.invalidated().to_u32()), &why);
        p.write(mi, 0, Value::U8(0), &why);
        for (k, e) in mapping.entries().iter().enumerate() {
            let sub = k as u8 + 1;
            if !facts.has(mi, sub) {
                p.missing.push(format!(
                    "{name} mapping 0x{mi:04X} has no sub-index {sub}: cannot map {} entries",
                    mapping.entries().len()
                ));
            }
            p.write(mi, sub, Value::U32(e.to_u32()), &why);
        }
        p.write(mi, 0, Value::U8(mapping.entries().len() as u8), &why);
        p.write(ci, 2, Value::U8(transmission::SYNC_EVERY), &why);
        if kind == PdoKind::Transmit && facts.has(ci, 5) {
            p.write(ci, 5, Value::U16(0), &format!("{name}: no event timer"));
        }
        p.write(ci, 1, Value::U32(id.to_u32()), &why);
    }
}
