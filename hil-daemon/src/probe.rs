//! `hil-daemon probe`: what a user runs first on a real bus. What one drive is and holds
//! (NMT state, identity, device type, modes, CiA 402 state, PDO mappings, errors, torque
//! objects), or which nodes answer at all (`--scan`). Reads only: it writes nothing to
//! the drive and sends no NMT command.

use std::time::{Duration, Instant};

use can_protocol::bus::{AsyncBus, CanFilter};
use can_protocol::cia402::State;
use can_protocol::cob::{self, NodeId};
use can_protocol::heartbeat::{ConsumerEntry, Heartbeat};
use can_protocol::makers;
use can_protocol::nmt::NmtState;
use can_protocol::pdo::{MapEntry, PdoCobId, PdoKind};
use can_protocol::sdo::SdoClient;
use serde::Serialize;

use crate::master::{BringUpError, Sdo, hex, le_u64 as le};

/// One PDO as the drive holds it now.
#[derive(Clone, Debug, Serialize)]
pub struct ProbedPdo {
    /// `RPDO1`, `TPDO2`, ...
    pub name: String,
    /// COB-ID (sub 1), raw.
    pub cob_id: u32,
    /// Bit 31 clear.
    pub valid: bool,
    /// Transmission type (sub 2).
    pub transmission_type: Option<u8>,
    /// Mapped objects as `0xIIII:SS/bits`.
    pub mapping: Vec<String>,
}

/// A heartbeat the drive watches (an entry of 0x1016 in use).
#[derive(Clone, Debug, Serialize)]
pub struct Watch {
    /// The sub-index.
    pub sub: u8,
    /// The producer it watches.
    pub node: u8,
    /// Lost after this long \[ms\].
    pub timeout_ms: u64,
}

/// What `probe --node-id N` found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ProbeReport {
    /// The node.
    pub node: u8,
    /// From its heartbeat or boot-up message, if one was seen.
    pub nmt_state: Option<NmtState>,
    /// 0x1000.
    pub device_type: Option<u32>,
    /// 0x1018:01-04.
    pub vendor_id: Option<u32>,
    /// 0x1018:02.
    pub product_code: Option<u32>,
    /// 0x1018:03.
    pub revision: Option<u32>,
    /// 0x1018:04.
    pub serial: Option<u32>,
    /// 0x1008.
    pub device_name: Option<String>,
    /// 0x100A.
    pub software_version: Option<String>,
    /// 0x6502.
    pub supported_modes: Option<u32>,
    /// 0x6041.
    pub statusword: Option<u16>,
    /// 0x6041 decoded.
    pub state: Option<String>,
    /// 0x6040, as the drive holds it (the last master's controlword).
    pub controlword: Option<u16>,
    /// 0x6061.
    pub mode_display: Option<i8>,
    /// 0x1001.
    pub error_register: Option<u8>,
    /// 0x1003 sub 1.. (newest first).
    pub error_history: Vec<u32>,
    /// 0x6076 as the drive holds it, in `rated_torque_unit`.
    pub rated_torque: Option<u32>,
    /// The unit of 0x6076: its maker's (by vendor ID; maxon's uNm), else CiA 402's mNm.
    pub rated_torque_unit: makers::TorqueUnit,
    /// 0x6076 \[Nm\].
    pub rated_torque_nm: Option<f64>,
    /// 0x6072 [per mille].
    pub max_torque_permille: Option<u16>,
    /// 0x60A9.
    pub si_unit_velocity: Option<u32>,
    /// 0x1006 \[us\].
    pub cycle_period_us: Option<u32>,
    /// 0x1017 \[ms\]: its own heartbeat (0: none).
    pub heartbeat_ms: Option<u16>,
    /// 0x1016: the heartbeats it watches, each a master it reacts to losing (a run's
    /// bring-up sets one for the daemon; its end clears it).
    pub watches: Vec<Watch>,
    /// Every PDO the drive has.
    pub pdos: Vec<ProbedPdo>,
}

async fn listen_heartbeat(bus: &mut AsyncBus, node: NodeId, wait: Duration) -> Option<NmtState> {
    let end = Instant::now() + wait;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        match bus.read_frame_timeout(left).await {
            Ok(Some(r)) => {
                if let Ok(hb) = Heartbeat::decode(&r.frame)
                    && hb.node == node
                {
                    return Some(hb.state);
                }
            }
            _ => return None,
        }
    }
    None
}

/// An unsigned object read over SDO, if the drive has it.
async fn number(sdo: &mut Sdo<'_>, i: u16, s: u8) -> Result<Option<u64>, BringUpError> {
    Ok(sdo.read_optional(i, s).await?.map(|b| le(&b)))
}

/// A VISIBLE_STRING object read over SDO, if the drive has it (trailing NULs dropped).
async fn text(sdo: &mut Sdo<'_>, i: u16) -> Result<Option<String>, BringUpError> {
    Ok(sdo.read_optional(i, 0).await?.map(|b| {
        String::from_utf8_lossy(&b)
            .trim_end_matches('\0')
            .to_owned()
    }))
}

/// 0x1003: the errors the drive keeps, newest first.
async fn error_history(sdo: &mut Sdo<'_>) -> Result<Vec<u32>, BringUpError> {
    let mut history = Vec::new();
    let count = number(sdo, 0x1003, 0).await?.unwrap_or(0).min(254) as u8;
    for s in 1..=count {
        if let Some(v) = number(sdo, 0x1003, s).await? {
            history.push(v as u32);
        }
    }
    Ok(history)
}

/// 0x1016: the heartbeats the drive watches.
async fn watches(sdo: &mut Sdo<'_>) -> Result<Vec<Watch>, BringUpError> {
    let mut watches = Vec::new();
    let entries = number(sdo, 0x1016, 0).await?.unwrap_or(0).min(127) as u8;
    for sub in 1..=entries {
        if let Some(e) = number(sdo, 0x1016, sub)
            .await?
            .and_then(|v| ConsumerEntry::from_u32(v as u32))
        {
            watches.push(Watch {
                sub,
                node: e.node.get(),
                timeout_ms: e.timeout.as_millis() as u64,
            });
        }
    }
    Ok(watches)
}

/// Every PDO the drive has, of each kind up to the first absent one.
async fn pdos(sdo: &mut Sdo<'_>) -> Result<Vec<ProbedPdo>, BringUpError> {
    let mut pdos = Vec::new();
    for kind in [PdoKind::Receive, PdoKind::Transmit] {
        for n in 1..=512u16 {
            match pdo(sdo, kind, n).await? {
                Some(p) => pdos.push(p),
                None => break,
            }
        }
    }
    Ok(pdos)
}

/// PDO `n` of `kind`: its COB-ID, transmission type and mapping; `None` if absent.
async fn pdo(sdo: &mut Sdo<'_>, kind: PdoKind, n: u16) -> Result<Option<ProbedPdo>, BringUpError> {
    let ci = kind.comm_index(n);
    let Some(raw) = number(sdo, ci, 1).await? else {
        return Ok(None);
    };
    let tt = number(sdo, ci, 2).await?.map(|v| v as u8);
    let mi = kind.mapping_index(n);
    let count = number(sdo, mi, 0).await?.unwrap_or(0).min(64) as u8;
    let mut mapping = Vec::new();
    for s in 1..=count {
        if let Some(e) = number(sdo, mi, s).await? {
            let e = MapEntry::from_u32(e as u32);
            mapping.push(format!("0x{:04X}:{:02X}/{}", e.index, e.sub, e.bits));
        }
    }
    let name = match kind {
        PdoKind::Receive => "RPDO",
        PdoKind::Transmit => "TPDO",
    };
    Ok(Some(ProbedPdo {
        name: format!("{name}{n}"),
        cob_id: raw as u32,
        valid: PdoCobId::from_u32(raw as u32).valid,
        transmission_type: tt,
        mapping,
    }))
}

/// Probes one node: listens `listen` for its heartbeat, then reads over SDO.
pub async fn probe(
    bus: &mut AsyncBus,
    node: NodeId,
    listen: Duration,
    sdo_timeout: Duration,
) -> Result<ProbeReport, BringUpError> {
    bus.set_filters(&[
        CanFilter::standard(cob::sdo_tx(node)),
        CanFilter::standard(cob::heartbeat(node)),
    ])?;
    let nmt_state = listen_heartbeat(bus, node, listen).await;
    let mut sdo = Sdo::new(bus, node, sdo_timeout).with_retries(1);
    let sdo = &mut sdo;
    let device_type = number(sdo, 0x1000, 0).await?.map(|v| v as u32);
    let mut id = [None; 4];
    for (k, slot) in id.iter_mut().enumerate() {
        *slot = number(sdo, 0x1018, k as u8 + 1).await?.map(|v| v as u32);
    }
    let statusword = number(sdo, 0x6041, 0).await?.map(|v| v as u16);
    let error_history = error_history(sdo).await?;
    let watches = watches(sdo).await?;
    let pdos = pdos(sdo).await?;
    let rated_torque = number(sdo, 0x6076, 0).await?.map(|v| v as u32);
    let rated_torque_unit = makers::units_of(id[0], id[1]).rated_torque;
    Ok(ProbeReport {
        node: node.get(),
        nmt_state,
        device_type,
        vendor_id: id[0],
        product_code: id[1],
        revision: id[2],
        serial: id[3],
        device_name: text(sdo, 0x1008).await?,
        software_version: text(sdo, 0x100A).await?,
        supported_modes: number(sdo, 0x6502, 0).await?.map(|v| v as u32),
        statusword,
        state: statusword.map(|w| {
            State::from_statusword(w).map_or_else(|| "undefined".to_owned(), |s| s.to_string())
        }),
        controlword: number(sdo, 0x6040, 0).await?.map(|v| v as u16),
        mode_display: number(sdo, 0x6061, 0).await?.map(|v| v as u8 as i8),
        error_register: number(sdo, 0x1001, 0).await?.map(|v| v as u8),
        error_history,
        rated_torque,
        rated_torque_unit,
        rated_torque_nm: rated_torque.map(|v| f64::from(v) * rated_torque_unit.nm_per_unit()),
        max_torque_permille: number(sdo, 0x6072, 0).await?.map(|v| v as u16),
        si_unit_velocity: number(sdo, 0x60A9, 0).await?.map(|v| v as u32),
        cycle_period_us: number(sdo, 0x1006, 0).await?.map(|v| v as u32),
        heartbeat_ms: number(sdo, 0x1017, 0).await?.map(|v| v as u16),
        watches,
        pdos,
    })
}

/// One node `--scan` found.
#[derive(Clone, Debug, Serialize)]
pub struct ScannedNode {
    /// Node id.
    pub node: u8,
    /// NMT state from a heartbeat or boot-up seen during the scan.
    pub nmt_state: Option<NmtState>,
    /// 0x1000, if it answered the SDO read.
    pub device_type: Option<u32>,
}

/// Finds the nodes on the bus: heartbeats heard during `listen`, and an SDO read of 0x1000
/// sent to every node id, each answer awaited `sdo_timeout` (all in parallel).
pub async fn scan(
    bus: &mut AsyncBus,
    listen: Duration,
    sdo_timeout: Duration,
) -> Result<Vec<ScannedNode>, BringUpError> {
    bus.set_filters(&[
        CanFilter::standard_masked(0x580, 0x780),
        CanFilter::standard_masked(0x700, 0x780),
    ])?;
    let mut found: std::collections::BTreeMap<u8, ScannedNode> = Default::default();
    let mut clients: Vec<SdoClient> = Vec::new();
    for n in 1..=127u8 {
        let node = NodeId::new(n).map_err(|_| BringUpError::Unusable {
            node: NodeId::new(1).unwrap_or_else(|_| unreachable!()),
            reasons: vec![format!("node id {n}")],
        })?;
        let mut c = SdoClient::new(node, sdo_timeout);
        if let Ok(f) = c.upload(0x1000, 0, Instant::now()) {
            bus.write_frame(&f)?;
        }
        clients.push(c);
    }
    let end = Instant::now() + listen.max(sdo_timeout);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        let Ok(Some(r)) = bus.read_frame_timeout(left).await else {
            break;
        };
        let now = Instant::now();
        if let Ok(hb) = Heartbeat::decode(&r.frame) {
            found
                .entry(hb.node.get())
                .or_insert(ScannedNode {
                    node: hb.node.get(),
                    nmt_state: None,
                    device_type: None,
                })
                .nmt_state = Some(hb.state);
            continue;
        }
        let Some(id) = r.frame.standard_id() else {
            continue;
        };
        let n = (id & 0x7F) as u8;
        if (id & 0x780) == 0x580
            && n >= 1
            && let Some(c) = clients.get_mut(usize::from(n) - 1)
            && let Some(step) = c.on_frame(&r.frame, now)
            && let Some(Ok(bytes)) = step.done
        {
            found
                .entry(n)
                .or_insert(ScannedNode {
                    node: n,
                    nmt_state: None,
                    device_type: None,
                })
                .device_type = Some(le(&bytes) as u32);
        }
    }
    Ok(found.into_values().collect())
}

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "absent".to_owned(), |v| v.to_string())
}

/// The report as text.
pub fn render(r: &ProbeReport) -> String {
    let mut s = String::new();
    for lines in [identity, state, scaling, supervision, pdo_lines] {
        lines(r, &mut s);
    }
    s
}

/// Node, NMT state, device type, identity, name and version.
fn identity(r: &ProbeReport, s: &mut String) {
    use std::fmt::Write;
    let _ = writeln!(s, "node {}", r.node);
    let _ = writeln!(
        s,
        "  NMT state          {}",
        r.nmt_state
            .map_or_else(|| "no heartbeat seen".to_owned(), |n| format!("{n:?}"))
    );
    let _ = writeln!(s, "  device type 0x1000 {}", hex(r.device_type));
    let _ = writeln!(
        s,
        "  identity 0x1018    vendor {}, product {}, revision {}, serial {}",
        hex(r.vendor_id),
        hex(r.product_code),
        hex(r.revision),
        hex(r.serial)
    );
    let _ = writeln!(s, "  device name        {}", opt(r.device_name.as_ref()));
    let _ = writeln!(
        s,
        "  software version   {}",
        opt(r.software_version.as_ref())
    );
}

/// Modes, the power state, the controlword, the mode and the errors.
fn state(r: &ProbeReport, s: &mut String) {
    use std::fmt::Write;
    let cst = r
        .supported_modes
        .map(|m| {
            if m & (1 << 9) != 0 {
                " (CST: yes)"
            } else {
                " (CST: no)"
            }
        })
        .unwrap_or("");
    let _ = writeln!(s, "  modes 0x6502       {}{cst}", hex(r.supported_modes));
    let _ = writeln!(
        s,
        "  state 0x6041       {} ({})",
        r.statusword
            .map_or_else(|| "absent".to_owned(), |w| format!("0x{w:04X}")),
        opt(r.state.as_ref())
    );
    let halt = r
        .controlword
        .filter(|w| w & can_protocol::cia402::cw::HALT != 0)
        .map_or("", |_| " (halt set: some drives refuse or ignore a change of mode under it; the bring-up clears it)");
    let _ = writeln!(
        s,
        "  control 0x6040     {}{halt}",
        r.controlword
            .map_or_else(|| "absent".to_owned(), |w| format!("0x{w:04X}"))
    );
    let _ = writeln!(
        s,
        "  mode 0x6061        {}",
        r.mode_display
            .map_or_else(|| "absent".to_owned(), crate::master::mode_shown)
    );
    let _ = writeln!(
        s,
        "  error register     {}; history 0x1003: {}",
        r.error_register
            .map_or_else(|| "absent".to_owned(), |e| format!("0x{e:02X}")),
        if r.error_history.is_empty() {
            "empty".to_owned()
        } else {
            r.error_history
                .iter()
                .map(|e| format!("0x{e:08X}"))
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
}

/// Rated and max torque, the velocity unit.
fn scaling(r: &ProbeReport, s: &mut String) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "  rated torque 0x6076 {}",
        match (r.rated_torque, r.rated_torque_nm) {
            (Some(raw), Some(nm)) => format!(
                "{raw} {} = {} Nm ({} Nm per per mille)",
                r.rated_torque_unit,
                crate::drive_plan::significant(nm),
                crate::drive_plan::significant(nm / 1000.0)
            ),
            _ => "absent".to_owned(),
        }
    );
    let _ = writeln!(
        s,
        "  max torque 0x6072  {} per mille",
        opt(r.max_torque_permille)
    );
    let _ = writeln!(s, "  velocity 0x60A9    {}", hex(r.si_unit_velocity));
}

/// The SYNC cycle, its own heartbeat, the heartbeats it watches.
fn supervision(r: &ProbeReport, s: &mut String) {
    use std::fmt::Write;
    let _ = writeln!(s, "  cycle 0x1006       {} us", opt(r.cycle_period_us));
    let _ = writeln!(s, "  heartbeat 0x1017   {} ms", opt(r.heartbeat_ms));
    let _ = writeln!(
        s,
        "  watches 0x1016     {}",
        if r.watches.is_empty() {
            "no heartbeat (no master's loss is noticed)".to_owned()
        } else {
            r.watches
                .iter()
                .map(|w| format!("node {} within {} ms (sub {})", w.node, w.timeout_ms, w.sub))
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
}

/// Every PDO with its COB-ID, validity, transmission type and mapping.
fn pdo_lines(r: &ProbeReport, s: &mut String) {
    use std::fmt::Write;
    for p in &r.pdos {
        let _ = writeln!(
            s,
            "  {:<6} 0x{:08X} {} type {}: {}",
            p.name,
            p.cob_id,
            if p.valid { "valid   " } else { "disabled" },
            opt(p.transmission_type),
            if p.mapping.is_empty() {
                "nothing mapped".to_owned()
            } else {
                p.mapping.join(" ")
            }
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_names_the_mode_and_a_halt_left_set() {
        let r = ProbeReport {
            node: 1,
            controlword: Some(0x0106),
            mode_display: Some(-1),
            ..ProbeReport::default()
        };
        let text = render(&r);
        assert!(
            text.contains("control 0x6040     0x0106 (halt set: ")
                && text.contains("mode 0x6061        -1 (manufacturer specific)"),
            "{text}"
        );
        let r = ProbeReport {
            controlword: Some(0x000F),
            mode_display: Some(10),
            ..r
        };
        let text = render(&r);
        assert!(
            text.contains("control 0x6040     0x000F\n")
                && text.contains("mode 0x6061        10 (cyclic synchronous torque)"),
            "{text}"
        );
        let text = render(&ProbeReport::default());
        assert!(
            text.contains("control 0x6040     absent")
                && text.contains("mode 0x6061        absent"),
            "{text}"
        );
    }
}
