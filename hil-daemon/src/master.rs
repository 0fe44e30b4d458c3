//! Drive bring-up over SDO and NMT (tokio side, before the cycle starts): find the drive,
//! check what it is, configure the PDOs, SYNC and heartbeats, read every value back, start
//! it and walk the CiA 402 state machine to operation enabled in CST.

use std::time::{Duration, Instant};

use can_protocol::bus::{AsyncBus, CanFilter};
use can_protocol::cia402::{self, Command, Mode, State, Target};
use can_protocol::cob::{self, NodeId};
use can_protocol::heartbeat::{ConsumerEntry, Heartbeat};
use can_protocol::nmt::{NmtCommand, NmtMessage, NmtState};
use can_protocol::od::Value;
use can_protocol::pdo::{self, CommParams, PdoKind, PdoMapping};
use can_protocol::sdo::{SdoClient, SdoError};
use plant_emulator::drive::objects;

/// Why bring-up failed. Each variant names the step and what did not answer or fit.
#[derive(Debug, thiserror::Error)]
pub enum BringUpError {
    /// No boot-up or heartbeat, even after NMT reset communication.
    #[error(
        "node {node} did not answer: no boot-up message or heartbeat within {waited:?}, also not after NMT reset communication"
    )]
    NoBootUp {
        /// The node.
        node: NodeId,
        /// How long each wait was.
        waited: Duration,
    },
    /// 0x1000 is not a CiA 402 device.
    #[error(
        "node {node} is not a CiA 402 drive: device type 0x1000 = 0x{value:08X} (expected profile 0x0192 in the low word)"
    )]
    NotCia402 {
        /// The node.
        node: NodeId,
        /// The device type read.
        value: u32,
    },
    /// 0x6502 does not list CST.
    #[error(
        "node {node} does not support cyclic synchronous torque: 0x6502 supported drive modes = 0x{value:08X} (bit 9 clear)"
    )]
    CstNotSupported {
        /// The node.
        node: NodeId,
        /// The value read.
        value: u32,
    },
    /// An SDO transfer failed.
    #[error("{what} {object}{}: {source}", value.as_ref().map(|v| format!(" = {v}")).unwrap_or_default())]
    Sdo {
        /// `reading` or `writing`.
        what: &'static str,
        /// The object, e.g. `0x6060:00 (modes of operation)`.
        object: String,
        /// The value written, if a write.
        value: Option<String>,
        /// The SDO error (with the abort code and its meaning).
        #[source]
        source: SdoError,
    },
    /// A value read back differs from what was written.
    #[error("{object}: wrote {wrote}, read back {read}")]
    ReadBack {
        /// The object.
        object: String,
        /// Written.
        wrote: String,
        /// Read.
        read: String,
    },
    /// A reply of the wrong size.
    #[error("{object}: {got} bytes read, expected {expected}")]
    Size {
        /// The object.
        object: String,
        /// Bytes read.
        got: usize,
        /// Expected.
        expected: usize,
    },
    /// A CiA 402 transition did not complete.
    #[error(
        "drive did not reach {target:?} within {waited:?}: stuck in {state} (statusword 0x{statusword:04X})"
    )]
    Transition {
        /// Where it should have gone.
        target: Target,
        /// How long we waited.
        waited: Duration,
        /// Where it stayed.
        state: String,
        /// Its last statusword.
        statusword: u16,
    },
    /// 0x6061 does not confirm CST.
    #[error("drive reports mode 0x6061 = {0}, not 10 (cyclic synchronous torque)")]
    ModeNotConfirmed(i8),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] can_protocol::bus::BusError),
}

/// What bring-up learnt about the drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveInfo {
    /// 0x1000.
    pub device_type: u32,
    /// 0x6502.
    pub supported_modes: u32,
    /// 0x6076 [mNm].
    pub rated_torque_mnm: u32,
    /// 0x6072 [per mille].
    pub max_torque_permille: u16,
}

/// Bring-up settings.
#[derive(Clone, Debug)]
pub struct BringUp {
    /// The drive.
    pub node: NodeId,
    /// The daemon's own node id (heartbeat producer).
    pub master: NodeId,
    /// Each step's timeout.
    pub timeout: Duration,
    /// Write 0x1006 (the daemon is the SYNC producer) with this period [us].
    pub sync_period_us: Option<u32>,
    /// The drive's heartbeat period (0x1017) [ms].
    pub drive_heartbeat_ms: u16,
    /// The daemon's heartbeat period [ms]; the drive's consumer gets 3x this.
    pub master_heartbeat_ms: u16,
}

fn name(index: u16) -> &'static str {
    match index {
        0x1000 => "device type",
        0x1006 => "communication cycle period",
        0x1016 => "consumer heartbeat time",
        0x1017 => "producer heartbeat time",
        0x1400..=0x15FF => "RPDO communication parameter",
        0x1600..=0x17FF => "RPDO mapping",
        0x1800..=0x19FF => "TPDO communication parameter",
        0x1A00..=0x1BFF => "TPDO mapping",
        0x6040 => "controlword",
        0x6041 => "statusword",
        0x6060 => "modes of operation",
        0x6061 => "modes of operation display",
        0x6072 => "max torque",
        0x6076 => "motor rated torque",
        0x6502 => "supported drive modes",
        _ => "object",
    }
}

fn object(index: u16, sub: u8) -> String {
    format!("0x{index:04X}:{sub:02X} ({})", name(index))
}

/// The SDO channel to one drive over an async bus endpoint.
pub struct Sdo<'a> {
    bus: &'a mut AsyncBus,
    client: SdoClient,
}

impl<'a> Sdo<'a> {
    /// A client for `node` with a per-response timeout.
    pub fn new(bus: &'a mut AsyncBus, node: NodeId, timeout: Duration) -> Self {
        Self {
            bus,
            client: SdoClient::new(node, timeout),
        }
    }

    async fn transfer(&mut self, first: can_protocol::CanFrame) -> Result<Vec<u8>, SdoError> {
        let _ = self.bus.write_frame(&first);
        loop {
            let wait = self
                .client
                .next_deadline()
                .map_or(Duration::from_millis(10), |d| {
                    d.saturating_duration_since(Instant::now())
                });
            let frame = self.bus.read_frame_timeout(wait).await.ok().flatten();
            let now = Instant::now();
            let step = match frame {
                Some(r) => self.client.on_frame(&r.frame, now),
                None => self.client.poll(now),
            };
            if let Some(step) = step {
                if let Some(f) = step.send {
                    let _ = self.bus.write_frame(&f);
                }
                if let Some(done) = step.done {
                    return done;
                }
            }
        }
    }

    /// Reads an object.
    pub async fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, BringUpError> {
        let f = self
            .client
            .upload(index, sub, Instant::now())
            .map_err(|source| BringUpError::Sdo {
                what: "reading",
                object: object(index, sub),
                value: None,
                source,
            })?;
        self.transfer(f).await.map_err(|source| BringUpError::Sdo {
            what: "reading",
            object: object(index, sub),
            value: None,
            source,
        })
    }

    /// Reads an object of a fixed size as an unsigned integer.
    pub async fn read_uint(
        &mut self,
        index: u16,
        sub: u8,
        size: usize,
    ) -> Result<u64, BringUpError> {
        let b = self.read(index, sub).await?;
        if b.len() != size {
            return Err(BringUpError::Size {
                object: object(index, sub),
                got: b.len(),
                expected: size,
            });
        }
        let mut le = [0u8; 8];
        le[..size].copy_from_slice(&b);
        Ok(u64::from_le_bytes(le))
    }

    /// Writes a value and reads it back.
    pub async fn write_checked(
        &mut self,
        index: u16,
        sub: u8,
        value: &Value,
    ) -> Result<(), BringUpError> {
        let bytes = value.to_bytes();
        let shown = format!("{value:?}");
        let f = self
            .client
            .download(index, sub, &bytes, Instant::now())
            .map_err(|source| BringUpError::Sdo {
                what: "writing",
                object: object(index, sub),
                value: Some(shown.clone()),
                source,
            })?;
        self.transfer(f).await.map_err(|source| BringUpError::Sdo {
            what: "writing",
            object: object(index, sub),
            value: Some(shown.clone()),
            source,
        })?;
        let back = self.read(index, sub).await?;
        if back != bytes {
            return Err(BringUpError::ReadBack {
                object: object(index, sub),
                wrote: shown,
                read: format!("{back:02X?}"),
            });
        }
        Ok(())
    }

    /// Writes a value without reading it back (controlword: the drive acts on it).
    pub async fn write(&mut self, index: u16, sub: u8, value: &Value) -> Result<(), BringUpError> {
        let f = self
            .client
            .download(index, sub, &value.to_bytes(), Instant::now())
            .map_err(|source| BringUpError::Sdo {
                what: "writing",
                object: object(index, sub),
                value: Some(format!("{value:?}")),
                source,
            })?;
        self.transfer(f)
            .await
            .map(|_| ())
            .map_err(|source| BringUpError::Sdo {
                what: "writing",
                object: object(index, sub),
                value: Some(format!("{value:?}")),
                source,
            })
    }
}

/// Waits for the node's boot-up or heartbeat.
async fn wait_alive(bus: &mut AsyncBus, node: NodeId, timeout: Duration) -> bool {
    let end = Instant::now() + timeout;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        match bus.read_frame_timeout(left).await {
            Ok(Some(r)) => {
                if let Ok(hb) = Heartbeat::decode(&r.frame)
                    && hb.node == node
                {
                    return true;
                }
            }
            _ => return false,
        }
    }
    false
}

/// Brings the drive up to operation enabled in CST. `bus` is the tokio side's endpoint;
/// its filters are set for SDO responses, heartbeat and EMCY of the drive.
pub async fn bring_up(bus: &mut AsyncBus, b: &BringUp) -> Result<DriveInfo, BringUpError> {
    let node = b.node;
    bus.set_filters(&[
        CanFilter::standard(cob::sdo_tx(node)),
        CanFilter::standard(cob::heartbeat(node)),
        CanFilter::standard(cob::emcy(node)),
    ])?;
    // 1. Alive? Otherwise reset its communication and wait for the boot-up.
    if !wait_alive(bus, node, b.timeout).await {
        bus.write_frame(
            &NmtMessage {
                command: NmtCommand::ResetCommunication,
                target: Some(node),
            }
            .encode(),
        )?;
        if !wait_alive(bus, node, b.timeout).await {
            return Err(BringUpError::NoBootUp {
                node,
                waited: b.timeout,
            });
        }
    }
    // Whatever state it is in, configure in pre-operational.
    bus.write_frame(
        &NmtMessage {
            command: NmtCommand::EnterPreOperational,
            target: Some(node),
        }
        .encode(),
    )?;
    let mut sdo = Sdo::new(bus, node, b.timeout);
    // 2. What is it?
    let device_type = sdo.read_uint(0x1000, 0, 4).await? as u32;
    if !cia402::is_cia402_device(device_type) {
        return Err(BringUpError::NotCia402 {
            node,
            value: device_type,
        });
    }
    let supported_modes = sdo.read_uint(0x6502, 0, 4).await? as u32;
    if !cia402::supports(supported_modes, Mode::CyclicSyncTorque) {
        return Err(BringUpError::CstNotSupported {
            node,
            value: supported_modes,
        });
    }
    let rated_torque_mnm = sdo.read_uint(0x6076, 0, 4).await? as u32;
    let max_torque_permille = sdo.read_uint(0x6072, 0, 2).await? as u16;
    // 3. PDOs by the remapping procedure, each write read back.
    let layout: [(PdoKind, u16, u16, PdoMapping); 3] = [
        (
            PdoKind::Receive,
            1,
            cob::rpdo(1, node),
            objects::default_rpdo1(),
        ),
        (
            PdoKind::Transmit,
            1,
            cob::tpdo(1, node),
            objects::default_tpdo1(),
        ),
        (
            PdoKind::Transmit,
            2,
            cob::tpdo(2, node),
            objects::default_tpdo2(),
        ),
    ];
    for (kind, n, id, mapping) in &layout {
        for w in pdo::remap_sequence(*kind, *n, &CommParams::synchronous(*id), mapping) {
            sdo.write_checked(w.index, w.sub, &w.value).await?;
        }
    }
    // 4. SYNC period, heartbeats, mode.
    if let Some(us) = b.sync_period_us {
        sdo.write_checked(0x1006, 0, &Value::U32(us)).await?;
    }
    sdo.write_checked(0x1017, 0, &Value::U16(b.drive_heartbeat_ms))
        .await?;
    let consumer = ConsumerEntry {
        node: b.master,
        timeout: Duration::from_millis(u64::from(b.master_heartbeat_ms) * 3),
    };
    sdo.write_checked(0x1016, 1, &Value::U32(consumer.to_u32()))
        .await?;
    sdo.write_checked(0x6060, 0, &Value::I8(Mode::CyclicSyncTorque.code()))
        .await?;
    // 5. Start, then CiA 402 to operation enabled (fault reset first if faulted).
    sdo.bus.write_frame(
        &NmtMessage {
            command: NmtCommand::Start,
            target: Some(node),
        }
        .encode(),
    )?;
    let display = sdo.read_uint(0x6061, 0, 1).await? as u8 as i8;
    if display != Mode::CyclicSyncTorque.code() {
        return Err(BringUpError::ModeNotConfirmed(display));
    }
    walk_to(&mut sdo, Target::OperationEnabled, b.timeout).await?;
    let _ = NmtState::Operational;
    Ok(DriveInfo {
        device_type,
        supported_modes,
        rated_torque_mnm,
        max_torque_permille,
    })
}

/// Steps the drive towards `target` by controlword writes, confirming the statusword at
/// each step, each within `timeout`.
pub async fn walk_to(
    sdo: &mut Sdo<'_>,
    target: Target,
    timeout: Duration,
) -> Result<(), BringUpError> {
    let start = Instant::now();
    let mut last_cmd = None;
    loop {
        let sw = sdo.read_uint(0x6041, 0, 2).await? as u16;
        let state = State::from_statusword(sw);
        let Some(current) = state else {
            return Err(BringUpError::Transition {
                target,
                waited: start.elapsed(),
                state: "an undefined state".into(),
                statusword: sw,
            });
        };
        match cia402::next_command(current, target) {
            None if current == target.state() => return Ok(()),
            cmd => {
                if start.elapsed() > timeout {
                    return Err(BringUpError::Transition {
                        target,
                        waited: timeout,
                        state: current.to_string(),
                        statusword: sw,
                    });
                }
                if let Some(cmd) = cmd
                    && last_cmd != Some((cmd, current))
                {
                    if cmd == Command::FaultReset {
                        sdo.write(0x6040, 0, &Value::U16(0)).await?;
                    }
                    sdo.write(0x6040, 0, &Value::U16(cmd.controlword())).await?;
                    last_cmd = Some((cmd, current));
                } else {
                    tokio::time::sleep(Duration::from_millis(2)).await;
                }
            }
        }
    }
}
